// The scalar tracer: one ray per work-item (trace_rays), and the reference for
// the arithmetic of the SIMD tracer, which repeats it lane by lane.
//
// Traversal (in the spirit of Laine & Karras' ESVO and of HashDAG's tracer):
//
// * Box. A ray is traced only where it crosses the box of the set voxels
//   (box_lo <= (i, j, k) < box_hi, layout.py's occupied_box; the whole grid at
//   most): it starts at the box's entry, which is the t of one of its planes,
//   computed as every plane's (below), so that the traversal from there gives
//   the very t and voxel it would from the grid's entry; and t_max becomes at
//   most the t of the box's exit planes moved out by one voxel (a set voxel is
//   entered before that even when its plane's t and the box plane's round apart),
//   the grid's at most (a ray must start inside the grid).
//
// * Mirroring. Along every axis where d < 0 the grid is mirrored (x -> N - x),
//   so that in the mirrored frame the ray runs towards larger coordinates on all
//   axes: children are then visited front to back simply by turning child bits
//   from 0 to 1, and the child index in the file is the mirrored index XOR the
//   mirror bits. Positions are integers in the mirrored frame; the ray itself is
//   never mirrored: the t of a mirrored plane xm is computed from its unmirrored
//   coordinate, (x - o) / d, with x = N - xm, which is exact integer arithmetic
//   before the one float subtraction. The same plane always gives the same t,
//   bit for bit, which is what keeps the traversal consistent.
//
// * Search. In the current node (mirrored corner P, children of edge S) the
//   ray, at t, runs through at most four children, in order: the child holding
//   it at t (bit a set when the mid plane P_a + S is crossed at or before t),
//   then one more at each mid plane crossed later but before the node's exit
//   t_exit, the nearest of its three far planes P_a + 2S. The child entered at
//   tau has bit a set exactly when mid_a <= tau, so all four are found without a
//   loop (two mid planes crossed at the same t give one child: the ray only
//   touches the one between). The first of them that is occupied (and entered
//   at or before t_max) is descended into: push the node's word index on a small
//   private stack, t moves to the child's entry. None: the ray leaves the node.
//
// * Ascent. Leaving at t_exit, the integer corner of the next cell is known (the
//   last child's corner plus S along the axes whose far plane is t_exit). The
//   highest bit in which it differs from that child's corner gives, in one step,
//   the level of the deepest node that holds both (ESVO's "pop"), whose entry is
//   on the stack; leaving the grid makes that level negative.
//
// * Leaves. A 4x4x4 leaf is two more levels of the same search: at the leaf
//   level the node's mask is the leaf's block mask (its children are the 2x2x2
//   blocks), at the level below (a block) the mask is the block's 8 voxels,
//   taken from the leaf word holding them (the z half of the leaf) on descending.
//   An occupied child of a block is the hit.
//
// * Stack. Descending from a node pushes node | mask << 24 (the node alone with
//   -DTRACE_UNPACKED, which reloads the mask), so that an ascent restores both
//   with one load from the private stack. Leaves are pushed too (their block
//   mask), for the ascent from a block.
//
// * Robustness. A zero direction component is replaced by +-1e-20 (sign kept,
//   -0.0 taken as +0.0), so 1/d is finite and no 0 * inf = NaN ever appears: a
//   ray with d_a = 0 crosses the planes of axis a at t = +-1e20 |x - o_a|, i.e.
//   never within the grid, and a plane through its origin at t = 0 (a face tie).
//   Every advance moves the integer position forward on at least one axis, so
//   the loop ends after at most 3 N advances whatever the rounding.
//
// * Speed. PoCL calls the OpenCL builtins rather than inlining them (common.h):
//   the traversal uses plain operators and clang's __builtin_popcount /
//   __builtin_clz only, and scalar components rather than 3-vectors.

// Status of a traversal step.
#define TRACE_GOING 0
#define TRACE_HIT 1
#define TRACE_MISS 2

static inline float nonzero(float d) {
    return (d > -TINY_DIRECTION && d < TINY_DIRECTION) ? (d < 0.0f ? -TINY_DIRECTION
                                                                    : TINY_DIRECTION)
                                                        : d;
}

// One ray's traversal: the ray, and where the descent stands.
typedef struct {
    // The ray, grid coordinates.
    float ox, oy, oz;  // origin
    float ix, iy, iz;  // 1 / d per axis (finite)
    int bx, by, bz;    // mirrored plane xm is the plane x = b + s xm of the file's frame:
    int sx, sy, sz;    //   b = N, s = -1 on mirrored axes (d < 0); b = 0, s = 1 elsewhere
    int mirror;        // mirror bits (bit a set: axis a mirrored); with -DTRACE_SSVDAG
                       //   XOR the mirror the current node is seen under (ssvdag.h)
    float t_max;
    // The descent.
    float t;     // the ray's parameter at the current position
    int axis;    // axis of the last plane crossed (-1: none, the origin's cell)
    int level;   // level of the current node (0 = root); depth - 2 = leaf, depth - 1 = 2x2x2 block
    int px, py, pz;  // mirrored corner of the current node
    uint node;   // word index of the current interior node or leaf (also in a block)
    uint mask;   // child mask of an interior node, block mask of a leaf, voxel mask of a block
    uint stack[MAX_STACK_LEVELS];  // STACK_ENTRY of the node of each level above
#ifdef TRACE_SSVDAG
    uint stack_mask[MAX_STACK_LEVELS];  // SSVDAG_MASK_WORD(its mask, its mirror)
#endif
    // The result.
    int vx, vy, vz;  // hit voxel
} Trace;

// The t at which the ray crosses the plane of mirrored integer coordinate xm along
// one axis: unmirror exactly in integers, then one subtraction and one product.
#define PLANE_T(tr, a, xm) (((float)((tr)->b##a + (tr)->s##a * (xm)) - (tr)->o##a) * (tr)->i##a)

// Sets up the ray o + t d (grid coordinates) and enters the grid. Returns
// TRACE_GOING, or TRACE_MISS when the ray does not meet the grid within t_max.
static inline int trace_start(Trace *tr, global const uint *restrict words, const int depth,
                              const int4 box_lo, const int4 box_hi, float ox, float oy,
                              float oz, float dx, float dy, float dz, float t_max) {
    const int n = 1 << depth;
    if (dx == 0.0f && dy == 0.0f && dz == 0.0f) {
        t_max = -1.0f;  // no direction: no ray, a miss
    }
    dx = nonzero(dx);
    dy = nonzero(dy);
    dz = nonzero(dz);
    tr->ox = ox;
    tr->oy = oy;
    tr->oz = oz;
    tr->ix = 1.0f / dx;
    tr->iy = 1.0f / dy;
    tr->iz = 1.0f / dz;
    const int mx = dx < 0.0f, my = dy < 0.0f, mz = dz < 0.0f;
    tr->mirror = mx | (my << 1) | (mz << 2);
    tr->bx = mx ? n : 0;
    tr->by = my ? n : 0;
    tr->bz = mz ? n : 0;
    tr->sx = mx ? -1 : 1;
    tr->sy = my ? -1 : 1;
    tr->sz = mz ? -1 : 1;

    // Ray / box slabs: enter at the last entry plane, leave at the first exit plane
    // (one voxel out, within the grid). The box's mirrored corners lo_m, hi_m:
    const int lo_mx = mx ? n - box_hi.x : box_lo.x, hi_mx = mx ? n - box_lo.x : box_hi.x;
    const int lo_my = my ? n - box_hi.y : box_lo.y, hi_my = my ? n - box_lo.y : box_hi.y;
    const int lo_mz = mz ? n - box_hi.z : box_lo.z, hi_mz = mz ? n - box_lo.z : box_hi.z;
    const float ex = PLANE_T(tr, x, lo_mx), ey = PLANE_T(tr, y, lo_my), ez = PLANE_T(tr, z, lo_mz);
    const float lx = PLANE_T(tr, x, hi_mx < n ? hi_mx + 1 : n);
    const float ly = PLANE_T(tr, y, hi_my < n ? hi_my + 1 : n);
    const float lz = PLANE_T(tr, z, hi_mz < n ? hi_mz + 1 : n);
    const float t_enter = max_f(max_f(ex, ey), ez);
    const float t_leave = min_f(min_f(lx, ly), lz);
    const float t = max_f(t_enter, 0.0f);
    tr->t_max = min_f(t_max, t_leave);
    tr->t = t;
    tr->axis = t_enter >= 0.0f ? (ex == t_enter ? 0 : ey == t_enter ? 1 : 2) : -1;
    tr->level = 0;
    tr->px = tr->py = tr->pz = 0;
#ifdef TRACE_SSVDAG
    tr->mirror ^= (int)words[SSVDAG_ROOT_MIRROR];
    tr->node = words[SSVDAG_ROOT];
    tr->mask = ssvdag_root_mask(words, depth);
#else
    tr->node = root_node(depth);
    tr->mask = root_mask(words, depth);
#endif
    return (t <= t_max && t < t_leave) ? TRACE_GOING : TRACE_MISS;
}

// One step of the descent: into the first occupied child along the ray, or out
// of the node. Returns TRACE_GOING, TRACE_HIT (the voxel is in tr->v*, its entry
// in tr->t) or TRACE_MISS.
static inline int trace_step(Trace *tr, global const uint *restrict words, const int depth) {
    const int n = 1 << depth;
    const int leaf_level = depth - LEAF_DEPTH;
    const int level = tr->level;
    const int shift_edge = depth - 1 - level;
    const int edge = 1 << shift_edge;  // edge of a child, in voxels
    const float t = tr->t;
    const uint mask = tr->mask;
    const float mx = PLANE_T(tr, x, tr->px + edge);  // the mid planes
    const float my = PLANE_T(tr, y, tr->py + edge);
    const float mz = PLANE_T(tr, z, tr->pz + edge);
    const float fx = PLANE_T(tr, x, tr->px + 2 * edge);  // the far planes
    const float fy = PLANE_T(tr, y, tr->py + 2 * edge);
    const float fz = PLANE_T(tr, z, tr->pz + 2 * edge);
    const float t_exit = min_f(min_f(fx, fy), fz);

    // The first occupied child along the ray: its entry tc (INFINITY: none).
    // CHILD_AT(tau): the index in the file of the child entered at tau.
#define CHILD_AT(tau) ((((mx <= (tau)) | ((my <= (tau)) << 1) | ((mz <= (tau)) << 2)) ^ tr->mirror))
#define AHEAD(tau) \
    ((tau) > t && (tau) < t_exit && (tau) <= tr->t_max && ((mask >> CHILD_AT(tau)) & 1))
    float tc = INFINITY;
    int axis = tr->axis;  // of the face the ray enters that child through
    if ((mask >> CHILD_AT(t)) & 1) {
        tc = t;
    } else {
        if (AHEAD(mx)) tc = mx;
        if (AHEAD(my)) tc = min_f(tc, my);
        if (AHEAD(mz)) tc = min_f(tc, mz);
        axis = mx == tc ? 0 : my == tc ? 1 : 2;
    }
    if (tc < INFINITY) {
        const int bx = mx <= tc, by = my <= tc, bz = mz <= tc;
        const int cx = tr->px + (bx << shift_edge);  // its mirrored corner
        const int cy = tr->py + (by << shift_edge);
        const int cz = tr->pz + (bz << shift_edge);
        const int child = CHILD_AT(tc);
        tr->t = tc;
        tr->axis = axis;
        if (level == depth - 1) {  // a set voxel
            tr->vx = tr->sx < 0 ? n - 1 - cx : cx;
            tr->vy = tr->sy < 0 ? n - 1 - cy : cy;
            tr->vz = tr->sz < 0 ? n - 1 - cz : cz;
            return TRACE_HIT;
        }
        tr->stack[level] = STACK_ENTRY(tr->node, mask);
#ifdef TRACE_SSVDAG
        tr->stack_mask[level] = SSVDAG_MASK_WORD(mask, (uint)tr->mirror);
        if (level < leaf_level) {  // the child pointer, and the child's mirror
            ssvdag_down(words, level, depth, tr->node, mask, child, &tr->node, &tr->mask,
                        &tr->mirror);
        } else
#endif
        if (level < leaf_level) {  // to an interior node or a leaf: the child pointer
            const uint p =
                words[tr->node + POINTERS_AT + __builtin_popcount(mask & ((1u << child) - 1u))];
#ifdef TRACE_UNPACKED
            tr->node = p;
            tr->mask = level + 1 < leaf_level ? words[p] : leaf_blocks(words[p], words[p + 1]);
#else
            tr->node = NODE_INDEX(p);
            tr->mask = NODE_MASK(p);
#endif
        } else {  // to a 2x2x2 block of the leaf: its voxels
            const uint w = words[tr->node + (child >> 2)];
            tr->mask = block_voxels(w, child);
        }
        tr->level = level + 1;
        tr->px = cx;
        tr->py = cy;
        tr->pz = cz;
        return TRACE_GOING;
    }
#undef AHEAD
#undef CHILD_AT

    // Out of the node at t_exit, into the next cell: the last child's corner plus
    // an edge along the axes whose far plane is crossed.
    if (!(t_exit <= tr->t_max)) {
        return TRACE_MISS;
    }
    const int ahead = t < t_exit;  // (mid planes crossed at t_exit, not before)
    const int sx = fx == t_exit || (ahead && mx == t_exit);
    const int sy = fy == t_exit || (ahead && my == t_exit);
    const int lx = tr->px + ((mx <= t_exit) << shift_edge);
    const int ly = tr->py + ((my <= t_exit) << shift_edge);
    const int lz = tr->pz + ((mz <= t_exit) << shift_edge);
    const int nx = lx + ((fx == t_exit) << shift_edge);
    const int ny = ly + ((fy == t_exit) << shift_edge);
    const int nz = lz + ((fz == t_exit) << shift_edge);
    // The deepest node holding both cells: its edge is above the highest bit in
    // which they differ. Reaching N (bit `depth`) means leaving the grid.
    const int high = 31 - __builtin_clz((lx ^ nx) | (ly ^ ny) | (lz ^ nz));  // > log2(edge)
    const int up = depth - 1 - high;                                         // its level
    if (up < 0) {
        return TRACE_MISS;
    }
    const uint e = tr->stack[up];
#ifdef TRACE_SSVDAG
    tr->node = e;
    tr->mask = SSVDAG_WORD_MASK(tr->stack_mask[up]);
    tr->mirror = (int)SSVDAG_WORD_MIRROR(tr->stack_mask[up]);
#elif defined(TRACE_UNPACKED)
    tr->node = e;
    tr->mask = up == leaf_level ? leaf_blocks(words[e], words[e + 1]) : words[e];
#else
    tr->node = NODE_INDEX(e);
    tr->mask = NODE_MASK(e);
#endif
    tr->axis = sx ? 0 : sy ? 1 : 2;  // the first crossed of x, y, z
    tr->t = t_exit;
    tr->level = up;
    const int corner = -(2 << high);  // clears the bits below that node's edge
    tr->px = nx & corner;
    tr->py = ny & corner;
    tr->pz = nz & corner;
    return TRACE_GOING;
}

// The first set voxel along o + t d, 0 <= t <= t_max (grid coordinates):
// t (INFINITY for a miss) and (i, j, k, axis), all -1 for a miss. The traversal
// ends in *tr (at a hit, its stack holds the voxel's path).
static inline float trace_one(Trace *tr, global const uint *restrict words, const int depth,
                              const int4 box_lo, const int4 box_hi, float ox, float oy,
                              float oz, float dx, float dy, float dz, float t_max, int4 *hit) {
    int status = trace_start(tr, words, depth, box_lo, box_hi, ox, oy, oz, dx, dy, dz, t_max);
    while (status == TRACE_GOING) {
        status = trace_step(tr, words, depth);
    }
    if (status == TRACE_HIT) {
        *hit = (int4)(tr->vx, tr->vy, tr->vz, tr->axis);
        return tr->t;
    }
    *hit = (int4)(-1);
    return INFINITY;
}

// One ray per work-item. Rays are packed float triples (count, 3), grid coordinates;
// a zero direction is a miss. box_lo, box_hi (x, y, z; w unused): the box of the set
// voxels, lo <= (i, j, k) < hi (lo = hi = 0 for an empty grid). t_max[t_max_step i]:
// ray i's t_max (t_max_step 0: t_max[0] for every ray).
//   t_out[i]         : entry parameter of the hit voxel, INFINITY for a miss
//   voxel_out[3 i..] : (i, j, k) of the hit voxel, all -1 for a miss
//   axis_out[i]      : axis of the face entered through (-1: origin inside, or a miss)
// With -DTRACE_COLORS, COLOR_PARAMS follow (colors.h): color_out[3 i..] is the hit
// voxel's colour (left as it is for a miss).
kernel void trace_rays(global const uint *restrict words, const int depth,
                       const int4 box_lo, const int4 box_hi,
                       global const float *restrict origins,
                       global const float *restrict directions,
                       global const float *restrict t_max, const int t_max_step,
                       const int count,
                       global float *restrict t_out, global int *restrict voxel_out,
                       global char *restrict axis_out COLOR_PARAMS) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    Colors colors;
    COLOR_INIT(colors);
    Trace tr;
    int4 hit;
    t_out[i] = trace_one(&tr, words, depth, box_lo, box_hi, origins[3 * i],
                         origins[3 * i + 1], origins[3 * i + 2], directions[3 * i],
                         directions[3 * i + 1], directions[3 * i + 2], t_max[t_max_step * i],
                         &hit);
    voxel_out[3 * i] = hit.x;
    voxel_out[3 * i + 1] = hit.y;
    voxel_out[3 * i + 2] = hit.z;
    axis_out[i] = (char)hit.w;
#ifdef TRACE_COLORS
    if (hit.x >= 0) {
        write_color(&colors, words, depth, i, hit.x, hit.y, hit.z);
    }
#else
    (void)colors;
#endif
}
