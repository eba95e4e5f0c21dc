// The SIMD tracer: W = 16 rays a work-item (trace_rays_simd), the fast one.
//
// PoCL runs a work-group's work-items one after the other in a loop, and its
// vectorizer gives up on a loop as divergent as this traversal: one work-item is
// one scalar ray. trace_rays_simd vectorizes by hand instead: one work-item
// traces W = 16 rays in the lanes of OpenCL vectors (AVX-512 registers here, two
// AVX2 ones elsewhere), every lane doing the very arithmetic of trace_start and
// trace_step, so that the results are bit for bit those of trace_rays. Memory
// accesses of single lanes (child pointers, the stack) are masked gathers and
// scatters (simd_lanes.h). New rays are set up W at a
// time (a queue of rays that meet the box: queue_rays) and taken by the idle
// lanes a few at a time (expanding loads, vexpandps): a lane ends every few steps,
// and setting up one ray at a time cost as much as all 16. Results are written
// lane by lane with plain stores (a few lanes finish per step; scatters cost more).

// Groups of W lanes per work-item, stepped in turn. The nodes that one group's
// descents prefetch arrive while the other steps: on a DAG larger than the caches
// a single group's step waits for them (bunny at depth 12, random rays: +30 %;
// on DAGs that the caches hold, within -9 % .. +5 %).
#define GROUPS 2

// The state of W rays in the lanes of one group: the names of Trace, one lane per ray.
typedef struct {
    floatw ox, oy, oz, ix, iy, iz, tmax, t;
    intw mx, my, mz;  // -1 on mirrored axes
    intw bx, by, bz, mirror, axis;  // b - m: N + 1 on mirrored axes, else 0
    intw level, px, py, pz, node, mask;
    intw active, ray;
    // box_lo, box_hi: read by each refill from here (as kernel arguments the compiler
    // keeps them in vector registers across the loop, and the step spills more).
    int box[6];
#ifdef TRACE_SSVDAG
    // Lane l's entry of level L at 2 (L * W + l): its node, then SSVDAG_MASK_WORD
    // (ssvdag.h); rows L < START_LEVELS are refilled as node rows (stack) and mask
    // rows (stack_mask) from the queue.
    int stack[2 * MAX_STACK_LEVELS * W];
#else
    int stack[MAX_STACK_LEVELS * W];  // lane l's entry of level L at L * W + l
#endif
} Lanes;

// No ray, box_lo .. box_hi.
static inline void lanes_init(Lanes *g, const int4 box_lo, const int4 box_hi) {
    g->ox = g->oy = g->oz = g->tmax = g->t = 0;
    g->ix = g->iy = g->iz = 1;
    g->mx = g->my = g->mz = g->bx = g->by = g->bz = 0;
    g->mirror = 0;
    g->axis = -1;
    g->level = g->px = g->py = g->pz = g->node = g->mask = 0;
    g->active = g->ray = 0;
    g->box[0] = box_lo.x, g->box[1] = box_lo.y, g->box[2] = box_lo.z;
    g->box[3] = box_hi.x, g->box[4] = box_hi.y, g->box[5] = box_hi.z;
}

// Rays set up for the lanes (trace_start's work, done W rays at a time) and not yet
// in one: entries head .. tail - 1 of each array, in ray order. The lanes take
// them a few at a time; set-up fills all W lanes at once. tail stays below 2 W, so
// that W more entries fit.
//
// Set-up also makes each ray's first descents (trace_step's own, into the child
// that holds the ray at its entry, for at most START_LEVELS levels and down to
// interior nodes only): the queue keeps the node a ray starts in and the stack
// entries above it.
#define QUEUE (3 * W)
#define START_LEVELS 4
typedef struct {
    float ox[QUEUE], oy[QUEUE], oz[QUEUE], ix[QUEUE], iy[QUEUE], iz[QUEUE];
    float t[QUEUE], tmax[QUEUE];  // the entry into the box, t_max (the box's exit at most)
    int axis[QUEUE], ray[QUEUE];
    int level[QUEUE], px[QUEUE], py[QUEUE], pz[QUEUE], node[QUEUE], mask[QUEUE];
    int stack[START_LEVELS][QUEUE];
#ifdef TRACE_SSVDAG
    int mirror[QUEUE];  // the ray's mirror XOR its node's (ssvdag.h)
    int stack_mask[START_LEVELS][QUEUE];
#endif
    int head, tail;
} Queue;

// The file's plane b + s xm with s = m | 1 (m = -1 on mirrored axes, else 0) is
// (xm ^ m) + (b - m): no multiply. The lanes keep b - m.
#define PT(a, xm) ((to_float(((xm) ^ g->m##a) + g->b##a) - g->o##a) * g->i##a)

#define STORE(p, v) __builtin_memcpy((p), &(v), sizeof(v))  // W entries from p on

// Sets up the next rays, up to W of them (trace_start, vectorized, one ray a lane):
// those that meet the box go to the queue's tail, the others are written as misses.
// Returns how many rays it took. (Not inlined: the refill loop then keeps fewer
// vectors in registers, and the step spills less.)
__attribute__((noinline)) static int queue_rays(Queue *q, const int next, const int end,
                                                global const uint *restrict words,
                                                const int depth, const intw root,
                                                const int *box,
                                                global const float *restrict origins,
                                                global const float *restrict directions,
                                                global const float *restrict t_maxs,
                                                const int t_max_step,
                                                global float *restrict t_out,
                                                global int *restrict voxel_out,
                                                global char *restrict axis_out) {
    const int n = 1 << depth;
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const int k = end - next < W ? end - next : W;
    const uint fresh = k >= 32 ? ~0u : (1u << k) - 1u;
    floatw ox = 0, oy = 0, oz = 0, dx = 0, dy = 0, dz = 0;
    load_triples(origins, next, fresh, &ox, &oy, &oz);
    load_triples(directions, next, fresh, &dx, &dy, &dz);
    floatw tmax = t_max_step ? load_singles(t_maxs, next, fresh, (floatw)(0.0f))
                             : (floatw)(t_maxs[0]);
    // A zero direction is a miss (as in trace_start).
    tmax = ((dx == 0.0f) & (dy == 0.0f) & (dz == 0.0f)) ? (floatw)(-1.0f) : tmax;
    const floatw ix = 1.0f / nonzerow(dx), iy = 1.0f / nonzerow(dy), iz = 1.0f / nonzerow(dz);
    const intw mx = ix < 0.0f, my = iy < 0.0f, mz = iz < 0.0f;
    // The box's entry and exit planes (one voxel out, within the grid), by their
    // unmirrored coordinates: the t of trace_start's mirrored ones, bit for bit.
    const int *lo = box, *hi = box + 3;
#define RT(a, x) ((to_float(x) - o##a) * i##a)
#define OUT_LO(a) (lo[a] > 0 ? lo[a] - 1 : 0)
#define OUT_HI(a) (hi[a] < n ? hi[a] + 1 : n)
    const floatw ex = RT(x, mx ? (intw)(hi[0]) : (intw)(lo[0]));
    const floatw ey = RT(y, my ? (intw)(hi[1]) : (intw)(lo[1]));
    const floatw ez = RT(z, mz ? (intw)(hi[2]) : (intw)(lo[2]));
    const floatw lx = RT(x, mx ? (intw)(OUT_LO(0)) : (intw)(OUT_HI(0)));
    const floatw ly = RT(y, my ? (intw)(OUT_LO(1)) : (intw)(OUT_HI(1)));
    const floatw lz = RT(z, mz ? (intw)(OUT_LO(2)) : (intw)(OUT_HI(2)));
#undef RT
#undef OUT_LO
#undef OUT_HI
    const floatw t_enter = maxw(maxw(ex, ey), ez);
    const floatw t_leave = minw(minw(lx, ly), lz);
    const floatw t0 = maxw(t_enter, (floatw)(0.0f));
    const intw axis0 = t_enter >= 0.0f ? (ex == t_enter ? 0 : ey == t_enter ? 1 : 2) : -1;
    const intw ray = (intw)(next) + lane_id;
    const uint enters = fresh & lane_bits((t0 <= tmax) & (t0 < t_leave));
    // The lines of these rays' results, for writing (they are written a few steps
    // from now, a few at a time: stores that miss hold the step up).
    const int last = next + k - 1;
    prefetch_write(t_out + next), prefetch_write(t_out + last);
    for (int w = 3 * next; w < 3 * last + 3; w += 16) {
        prefetch_write(voxel_out + w);
    }
    prefetch_write(voxel_out + 3 * last + 2);
    prefetch_write(axis_out + next), prefetch_write(axis_out + last);
    const intw minus1 = -1;
    if (fresh & ~enters) {
        write_results(fresh & ~enters, ray, (floatw)(INFINITY), minus1, minus1, minus1, minus1,
                      t_out, voxel_out, axis_out);
    }
    // The first descents, while the child holding the ray at t0 is occupied.
#ifdef TRACE_SSVDAG
    intw mirror = ((mx & 1) | (my & 2) | (mz & 4)) ^ (int)words[SSVDAG_ROOT_MIRROR];
    intw entries_mask[START_LEVELS];
    intw node = (int)words[SSVDAG_ROOT];
#else
    const intw mirror = (mx & 1) | (my & 2) | (mz & 4);
    intw node = root_node(depth);
#endif
    const intw bx = mx & (n + 1), by = my & (n + 1), bz = mz & (n + 1);
#define PTQ(a, xm) ((to_float(((xm) ^ m##a) + b##a) - o##a) * i##a)  // Lanes' PT
    intw level = 0, px = 0, py = 0, pz = 0, mask = root;
    intw entries[START_LEVELS];
    intw going = (intw)(enters) >> lane_id << 31 >> 31;  // -1 in the lanes of `enters`
    const int above_leaves = depth - LEAF_DEPTH - 1;  // levels of interior nodes below the root
    const int levels = above_leaves < START_LEVELS ? above_leaves : START_LEVELS;
    for (int l = 0; l < START_LEVELS; ++l) {
        entries[l] = STACK_ENTRY(node, mask);
#ifdef TRACE_SSVDAG
        entries_mask[l] = SSVDAG_MASK_WORD(mask, mirror);
#endif
        if (l >= levels || !lane_bits(going)) {
            continue;
        }
        const intw edge = (intw)(1 << (depth - 1 - l));
        const intw atx = PTQ(x, px + edge) <= t0, aty = PTQ(y, py + edge) <= t0,
                   atz = PTQ(z, pz + edge) <= t0;
        const intw child = ((atx & 1) | (aty & 2) | (atz & 4)) ^ mirror;
        const intw down = going & (((mask >> child) & 1) != 0);
#ifdef TRACE_SSVDAG
        intw unused;
        ssvdag_downw(words, down, (intw)(l), depth, node, mask, child, &node, &mask, &mirror,
                     (intw)(0), (intw)(0), &unused);
#else
        const intw rank = popcount16w(mask & (((intw)(1) << child) - 1));
        const intw w = gather_global(words, node + POINTERS_AT + rank, down, node);
#endif
#ifdef TRACE_SSVDAG
#elif defined(TRACE_UNPACKED)
        mask = down ? gather_global(words, w, down, 0) : mask;
        node = down ? w : node;
#else
        mask = down ? NODE_MASK(w) : mask;
        node = down ? NODE_INDEX(w) : node;
#endif
        px = down ? px + (atx & edge) : px;
        py = down ? py + (aty & edge) : py;
        pz = down ? pz + (atz & edge) : pz;
        level = down ? l + 1 : level;
        going = down;
    }
#undef PTQ
#ifdef TRACE_SSVDAG
    prefetch_lanes(words, node >> 1);  // (read by the lane's first step: interior nodes)
#else
    prefetch_lanes(words, node);  // (read by the lane's first step)
#endif
    const int at = q->tail;
    floatw f;
    intw i;
    i = compress_i(level, enters), STORE(q->level + at, i);
    i = compress_i(px, enters), STORE(q->px + at, i);
    i = compress_i(py, enters), STORE(q->py + at, i);
    i = compress_i(pz, enters), STORE(q->pz + at, i);
    i = compress_i(node, enters), STORE(q->node + at, i);
    i = compress_i(mask, enters), STORE(q->mask + at, i);
    for (int l = 0; l < START_LEVELS; ++l) {
        i = compress_i(entries[l], enters), STORE(q->stack[l] + at, i);
#ifdef TRACE_SSVDAG
        i = compress_i(entries_mask[l], enters), STORE(q->stack_mask[l] + at, i);
#endif
    }
#ifdef TRACE_SSVDAG
    i = compress_i(mirror, enters), STORE(q->mirror + at, i);
#endif
    f = compress_f(ox, enters), STORE(q->ox + at, f);
    f = compress_f(oy, enters), STORE(q->oy + at, f);
    f = compress_f(oz, enters), STORE(q->oz + at, f);
    f = compress_f(ix, enters), STORE(q->ix + at, f);
    f = compress_f(iy, enters), STORE(q->iy + at, f);
    f = compress_f(iz, enters), STORE(q->iz + at, f);
    f = compress_f(t0, enters), STORE(q->t + at, f);
    f = compress_f(minw(tmax, t_leave), enters), STORE(q->tmax + at, f);
    i = compress_i(axis0, enters), STORE(q->axis + at, i);
    i = compress_i(ray, enters), STORE(q->ray + at, i);
    q->tail = at + __builtin_popcount(enters);
    return k;
}

// Moves the queue's entries to its start (fewer than W: one vector each).
static inline void queue_compact(Queue *q) {
    const int h = q->head;
    floatw f;
    intw i;
    __builtin_memcpy(&f, q->ox + h, sizeof(f)), STORE(q->ox, f);
    __builtin_memcpy(&f, q->oy + h, sizeof(f)), STORE(q->oy, f);
    __builtin_memcpy(&f, q->oz + h, sizeof(f)), STORE(q->oz, f);
    __builtin_memcpy(&f, q->ix + h, sizeof(f)), STORE(q->ix, f);
    __builtin_memcpy(&f, q->iy + h, sizeof(f)), STORE(q->iy, f);
    __builtin_memcpy(&f, q->iz + h, sizeof(f)), STORE(q->iz, f);
    __builtin_memcpy(&f, q->t + h, sizeof(f)), STORE(q->t, f);
    __builtin_memcpy(&f, q->tmax + h, sizeof(f)), STORE(q->tmax, f);
    __builtin_memcpy(&i, q->axis + h, sizeof(i)), STORE(q->axis, i);
    __builtin_memcpy(&i, q->ray + h, sizeof(i)), STORE(q->ray, i);
    __builtin_memcpy(&i, q->level + h, sizeof(i)), STORE(q->level, i);
    __builtin_memcpy(&i, q->px + h, sizeof(i)), STORE(q->px, i);
    __builtin_memcpy(&i, q->py + h, sizeof(i)), STORE(q->py, i);
    __builtin_memcpy(&i, q->pz + h, sizeof(i)), STORE(q->pz, i);
    __builtin_memcpy(&i, q->node + h, sizeof(i)), STORE(q->node, i);
    __builtin_memcpy(&i, q->mask + h, sizeof(i)), STORE(q->mask, i);
    for (int l = 0; l < START_LEVELS; ++l) {
        __builtin_memcpy(&i, q->stack[l] + h, sizeof(i)), STORE(q->stack[l], i);
#ifdef TRACE_SSVDAG
        __builtin_memcpy(&i, q->stack_mask[l] + h, sizeof(i)), STORE(q->stack_mask[l], i);
#endif
    }
#ifdef TRACE_SSVDAG
    __builtin_memcpy(&i, q->mirror + h, sizeof(i)), STORE(q->mirror, i);
#endif
    q->tail -= h;
    q->head = 0;
}
#undef STORE

// Idle lanes take the queue's next rays (the queue set up W more first when it
// holds fewer than there are idle lanes).
static inline void lanes_refill(Lanes *g, Queue *q, int *next, const int end,
                                global const uint *restrict words, const int depth,
                                const intw root, global const float *restrict origins,
                                global const float *restrict directions,
                                global const float *restrict t_maxs, const int t_max_step,
                                global float *restrict t_out, global int *restrict voxel_out,
                                global char *restrict axis_out) {
    const int n = 1 << depth;
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const uint idle = lane_bits(~g->active);
    if (!idle) {
        return;
    }
    const int want = __builtin_popcount(idle);
    while (q->tail - q->head < want && *next < end) {
        if (q->head > 0) {
            queue_compact(q);
        }
        *next += queue_rays(q, *next, end, words, depth, root, g->box, origins, directions,
                            t_maxs, t_max_step, t_out, voxel_out, axis_out);
    }
    const int have = q->tail - q->head;
    if (!have) {
        return;
    }
    // The first min(want, have) idle lanes: those with fewer idle lanes below them.
    const intw below = popcount16w((intw)(idle) & (((intw)(1) << lane_id) - 1));
    const intw take = ~g->active & (below < have);
    const uint m = lane_bits(take);
    const int h = q->head;
    g->ox = expand_load_f(q->ox + h, m, g->ox);
    g->oy = expand_load_f(q->oy + h, m, g->oy);
    g->oz = expand_load_f(q->oz + h, m, g->oz);
    g->ix = expand_load_f(q->ix + h, m, g->ix);
    g->iy = expand_load_f(q->iy + h, m, g->iy);
    g->iz = expand_load_f(q->iz + h, m, g->iz);
    g->t = expand_load_f(q->t + h, m, g->t);
    g->tmax = expand_load_f(q->tmax + h, m, g->tmax);
    g->axis = expand_load_i(q->axis + h, m, g->axis);
    g->ray = expand_load_i(q->ray + h, m, g->ray);
    q->head = h + __builtin_popcount(m);
    g->mx = g->ix < 0.0f;
    g->my = g->iy < 0.0f;
    g->mz = g->iz < 0.0f;
#ifdef TRACE_SSVDAG
    g->mirror = expand_load_i(q->mirror + h, m, g->mirror);
#else
    g->mirror = (g->mx & 1) | (g->my & 2) | (g->mz & 4);
#endif
    g->bx = g->mx & (n + 1), g->by = g->my & (n + 1), g->bz = g->mz & (n + 1);
    g->level = expand_load_i(q->level + h, m, g->level);
    g->px = expand_load_i(q->px + h, m, g->px);
    g->py = expand_load_i(q->py + h, m, g->py);
    g->pz = expand_load_i(q->pz + h, m, g->pz);
    g->node = expand_load_i(q->node + h, m, g->node);
    g->mask = expand_load_i(q->mask + h, m, g->mask);
    // (A lane's rows from its own level down are its descents' to write.)
    for (int l = 0; l < START_LEVELS; ++l) {
        intw row;
#ifdef TRACE_SSVDAG
        ssvdag_refill_row(g->stack + 2 * l * W, q->stack[l] + h, q->stack_mask[l] + h, m);
        (void)row;
#else
        __builtin_memcpy(&row, g->stack + l * W, sizeof(row));
        row = expand_load_i(q->stack[l] + h, m, row);
        __builtin_memcpy(g->stack + l * W, &row, sizeof(row));
#endif
    }
    g->active |= take;
}

#ifdef TRACE_SSVDAG
// lanes_step's descents in the lanes of `down` into their stored child `child`
// (as the plain ones below, the pointer's decoding ssvdag_downw's): push the node,
// then follow the pointer, or into a 2x2x2 block take its voxels. Not inlined:
// the step then keeps its own vectors in registers (bunny 11, random rays: -25 %).
__attribute__((noinline)) static void ssvdag_descend(Lanes *g, global const uint *restrict words,
                                                     const int depth, const intw down,
                                                     const intw child, intw *new_node,
                                                     intw *new_mask, intw *new_mirror) {
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const int leaf_level = depth - LEAF_DEPTH;
    const intw lev = g->level, node = g->node, mask = g->mask, mirror = g->mirror;
    scatter_pairs(g->stack, lev * W + lane_id, down, node, SSVDAG_MASK_WORD(mask, mirror));
    const intw fetch = down & (lev < leaf_level);
    const intw into_block = down & (lev == leaf_level);
    intw w;
    ssvdag_downw(words, fetch, lev, depth, node, mask, child, new_node, new_mask, new_mirror,
                 into_block, node + (child >> 2), &w);
    prefetch_lanes(words, *new_node >> 1);  // (a leaf's: harmless)
    *new_mask = into_block ? block_voxelsw(w, child) : *new_mask;
}
#endif

// One step of every active lane (trace_step).
static inline void lanes_step(Lanes *g, global const uint *restrict words, const int depth,
                              global float *restrict t_out, global int *restrict voxel_out,
                              global char *restrict axis_out, Colors *colors) {
    const int n = 1 << depth;
    const int leaf_level = depth - LEAF_DEPTH;
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const intw active = g->active;
    const intw lev = g->level;
    const intw edge = (intw)(1) << ((intw)(depth - 1) - lev);
    const intw px = g->px, py = g->py, pz = g->pz, mask = g->mask, node = g->node;
    const intw mirror = g->mirror;
    const floatw t = g->t, tmax = g->tmax;
    const floatw midx = PT(x, px + edge), midy = PT(y, py + edge), midz = PT(z, pz + edge);
    const intw edge2 = edge + edge;
    const floatw farx = PT(x, px + edge2), fary = PT(y, py + edge2), farz = PT(z, pz + edge2);
    const floatw t_exit = minw(minw(farx, fary), farz);
    // The first occupied child along the ray: o0 for the child holding it at t,
    // o1..o3 for those entered at the mid planes x, y, z ahead; tc its entry
    // (INFINITY: none), axc the axis of the face it is entered through.
    // (The child entered at mid_a has bit a and the bits of the mid planes crossed
    // no later: compared pairwise, both ways, as equal ones are crossed together.)
#define OCCUPIED(c) (((mask >> ((c) ^ mirror)) & 1) != 0)
    const intw atx = midx <= t, aty = midy <= t, atz = midz <= t;
    const intw xy = midx <= midy, xz = midx <= midz, yx = midy <= midx;
    const intw yz = midy <= midz, zx = midz <= midx, zy = midz <= midy;
    const intw o0 = OCCUPIED((atx & 1) | (aty & 2) | (atz & 4));
    const intw o1 = OCCUPIED(1 | (yx & 2) | (zx & 4)) & ~atx & (midx < t_exit) & (midx <= tmax);
    const intw o2 = OCCUPIED((xy & 1) | 2 | (zy & 4)) & ~aty & (midy < t_exit) & (midy <= tmax);
    const intw o3 = OCCUPIED((xz & 1) | (yz & 2) | 4) & ~atz & (midz < t_exit) & (midz <= tmax);
    const floatw inf = (floatw)(INFINITY);
    const floatw tc = o0 ? t : minw(minw(o1 ? midx : inf, o2 ? midy : inf), o3 ? midz : inf);
    const intw found = active & (o0 | o1 | o2 | o3);
    const intw bx = midx <= tc, by = midy <= tc, bz = midz <= tc;
    const intw axc = o0 ? g->axis : midx == tc ? (intw)(0) : midy == tc ? (intw)(1) : (intw)(2);
    const intw cx = px + (bx & edge), cy = py + (by & edge), cz = pz + (bz & edge);
    const intw child = ((bx & 1) | (by & 2) | (bz & 4)) ^ mirror;
#undef OCCUPIED
    const intw in_block = lev == depth - 1;
    const intw is_hit = found & in_block;
    const intw down = found & ~in_block;
    // Descents: push the node, then to an interior node or a leaf follow the child
    // pointer (the child's rank among the present children: popcount below it);
    // to a 2x2x2 block take its voxels from the leaf word holding it (its z half).
    intw new_node = node, new_mask = mask;
#ifdef TRACE_SSVDAG
    intw new_mirror = mirror;
    if (lane_bits(down)) {
        ssvdag_descend(g, words, depth, down, child, &new_node, &new_mask, &new_mirror);
    }
#else
    if (lane_bits(down)) {
        scatter_private(g->stack, lev * W + lane_id, down, STACK_ENTRY(node, mask));
        const intw fetch = down & (lev < leaf_level);
        const intw rank = popcount16w(mask & (((intw)(1) << child) - 1));
        const intw into_block = down & (lev == leaf_level);
        const intw at = fetch ? node + POINTERS_AT + rank : node + (child >> 2);
        const intw w = gather_global(words, at, down, node);
#ifdef TRACE_UNPACKED
        const intw to_leaf = fetch & (lev + 1 == leaf_level);
        const intw w0 = gather_global(words, w, fetch, 0);
        const intw w1 = gather_global(words, w + 1, to_leaf, 0);
        new_node = fetch ? w : node;
        new_mask = fetch ? (to_leaf ? leaf_blocksw(w0, w1) : w0) : mask;
#else
        new_node = fetch ? NODE_INDEX(w) : node;
        new_mask = fetch ? NODE_MASK(w) : mask;
#endif
        prefetch_lanes(words, new_node);  // (the other lanes' nodes are cached)
        new_mask = into_block ? block_voxelsw(w, child) : new_mask;
    }
#endif
    // No occupied child ahead: out of the node at t_exit, up to the deepest node
    // holding the next cell (as trace_step).
    const intw ahead = t < t_exit;
    const intw sx = (farx == t_exit) | (ahead & (midx == t_exit));
    const intw sy = (fary == t_exit) | (ahead & (midy == t_exit));
    const intw lx = px + ((midx <= t_exit) & edge), ly = py + ((midy <= t_exit) & edge),
               lz = pz + ((midz <= t_exit) & edge);  // the last child's corner
    const intw nx = lx + ((farx == t_exit) & edge), ny = ly + ((fary == t_exit) & edge),
               nz = lz + ((farz == t_exit) & edge);
    const intw diff = (lx ^ nx) | (ly ^ ny) | (lz ^ nz);
    const intw high = ilog2w(diff > 0 ? diff : (intw)(1));
    const intw up = (intw)(depth - 1) - high;
    const intw ended = active & ~found;
    const intw gone = ended & ((up < 0) | ~(t_exit <= tmax));
    const intw moved = ended & ~gone;
    const intw corner = -((intw)(2) << high);
    if (lane_bits(moved)) {
#ifdef TRACE_SSVDAG
        intw e = SSVDAG_MASK_WORD(new_mask, new_mirror);
        gather_private_pairs(g->stack, up * W + lane_id, moved, &new_node, &e);
        new_mask = SSVDAG_WORD_MASK(e);
        new_mirror = SSVDAG_WORD_MIRROR(e);
#elif defined(TRACE_UNPACKED)
        new_node = gather_private(g->stack, up * W + lane_id, moved, new_node);
        const intw at_leaf = moved & (up == leaf_level);
        const intw w0 = gather_global(words, new_node, moved, new_mask);
        const intw w1 = gather_global(words, new_node + 1, at_leaf, 0);
        new_mask = moved ? (at_leaf ? leaf_blocksw(w0, w1) : w0) : new_mask;
#else
        const intw e =
            gather_private(g->stack, up * W + lane_id, moved, STACK_ENTRY(new_node, new_mask));
        new_node = NODE_INDEX(e);
        new_mask = NODE_MASK(e);
#endif
    }
    g->node = new_node;
    g->mask = new_mask;
#ifdef TRACE_SSVDAG
    g->mirror = new_mirror;  // (the plain tracer's is the ray's)
#endif
    g->t = found ? tc : moved ? t_exit : t;
    g->axis = found ? axc : moved ? (sx ? (intw)(0) : sy ? (intw)(1) : (intw)(2)) : g->axis;
    g->level = down ? lev + 1 : moved ? up : lev;
    g->px = down ? cx : moved ? (nx & corner) : px;
    g->py = down ? cy : moved ? (ny & corner) : py;
    g->pz = down ? cz : moved ? (nz & corner) : pz;

    // Finished lanes: write the hits and the misses.
    const intw done = is_hit | gone;
    if (lane_bits(done)) {
        const intw vx = g->mx ? (n - 1) - cx : cx, vy = g->my ? (n - 1) - cy : cy,
                   vz = g->mz ? (n - 1) - cz : cz;
        write_results(lane_bits(done), g->ray, is_hit ? tc : (floatw)(INFINITY),
                      is_hit ? vx : -1, is_hit ? vy : -1, is_hit ? vz : -1, is_hit ? axc : -1,
                      t_out, voxel_out, axis_out);
#ifdef TRACE_COLORS
        if (lane_bits(is_hit)) {
            lanes_colors(colors, words, depth, is_hit, g->ray, vx, vy, vz);
        }
#else
        (void)colors;
#endif
        g->active = active & ~done;
    }
}
#undef PT

// Each work-item traces the rays [first, first + per_item), GROUPS W at a time,
// the groups stepping in turn: a lane takes the next untraced ray as soon as its
// own ends, so that the lanes stay busy whatever the rays' lengths. Arguments as
// trace_rays, plus per_item (COLOR_PARAMS last, with -DTRACE_COLORS); launch with a
// small work-group (the private state is about 11 KiB a work-item).
kernel void trace_rays_simd(global const uint *restrict words, const int depth,
                            const int4 box_lo, const int4 box_hi,
                            global const float *restrict origins,
                            global const float *restrict directions,
                            global const float *restrict t_maxs, const int t_max_step,
                            const int count,
                            const int per_item, global float *restrict t_out,
                            global int *restrict voxel_out,
                            global char *restrict axis_out COLOR_PARAMS) {
    const int first = get_global_id(0) * per_item;
    const int end = count < first + per_item ? count : first + per_item;
    if (first >= end) {
        return;
    }
    Colors colors;
    COLOR_INIT(colors);
#ifdef TRACE_SSVDAG
    const intw root = (intw)((int)ssvdag_root_mask(words, depth));
#else
    const intw root = (intw)((int)root_mask(words, depth));
#endif
    Lanes groups[GROUPS];
    for (int k = 0; k < GROUPS; ++k) {
        lanes_init(groups + k, box_lo, box_hi);
    }
    Queue q;
    q.head = q.tail = 0;
    int next = first;  // the next ray to set up
    for (int busy = 1; busy;) {
        busy = 0;
        for (int k = 0; k < GROUPS; ++k) {
            Lanes *g = groups + k;
            lanes_refill(g, &q, &next, end, words, depth, root, origins, directions, t_maxs,
                         t_max_step, t_out, voxel_out, axis_out);
            if (lane_bits(g->active)) {  // (else no ray is left: it took every queued one)
                busy = 1;
                lanes_step(g, words, depth, t_out, voxel_out, axis_out, &colors);
            }
        }
    }
#ifdef TRACE_COLORS
    flush_colors(&colors, words, depth);
#endif
}
