// Ray tracing through a sparse voxel DAG, read from the `.svdag` payload
// (docs/format.md): an interior node at word p is a child mask (bits 0-7)
// followed by one word index per present child, in increasing child index
// c = dx | dy << 1 | dz << 2; a leaf is a 4x4x4 block stored as a 64-bit mask in
// two words, voxel (x, y, z) of the block at bit x + 4 y + 16 z.
//
// Device copy ("packed words", made by trace.py's pack_words at upload): the
// child's 8-bit mask moves into the top byte of every child pointer, ptr | mask <<
// 24: for an interior child its child mask, for a leaf child its block mask (bit c
// set when the leaf's 2x2x2 block c, same child numbering, holds a set voxel). A
// descent then costs one dependent load instead of two (pointer, then mask),
// which is what the traversal waits on, and an interior node below the root is
// its child pointers alone (no mask word: a sixth fewer words to cache); ptr is
// the index of its first pointer (of a leaf, its first word). The root's mask
// stays at word 0, its pointers from word 1. It needs word indices below 2^24;
// larger payloads are uploaded unchanged and the kernels built with
// -DTRACE_UNPACKED, which loads the child's mask (or computes the leaf's block
// mask) instead.
//
// Rays are given in grid coordinates: the grid is the box [0, N]^3, N = 2^depth,
// voxel (i, j, k) is the closed box [i, i+1] x [j, j+1] x [k, k+1]. A ray is
// o + t d, t >= 0. The result is the smallest t >= 0 at which the ray is inside a
// set voxel (0 when the origin is inside one), the voxel, and the axis of the
// voxel face it entered through.
//
// Traversal (in the spirit of Laine & Karras' ESVO and of HashDAG's tracer):
//
// * Box. A ray is traced only where it crosses the box of the set voxels
//   (box_lo <= (i, j, k) < box_hi, trace.py's occupied_box; the whole grid at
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
// * Speed. PoCL's CPU driver does not inline the OpenCL builtins (fmin, select,
//   popcount...) into kernels: each is a real call. The traversal therefore uses
//   plain operators and clang's __builtin_popcount / __builtin_clz only, and
//   scalar components rather than 3-vectors.
//
// Kernels: trace_rays (one ray per work-item: trace_start + trace_step),
// trace_rays_simd (the same arithmetic on 16 rays per work-item in vector lanes,
// the fast one, bit-identical results) and the three passes of a picture
// (render_primary, render_secondary, render_shade: their rays go through
// trace_rays_simd).

#define MAX_STACK_LEVELS 23  // levels on the stack: interior nodes and leaves, depth - 1 <= 23
#define TINY_DIRECTION 1e-20f    // what a zero direction component becomes

// A packed child pointer or stack entry: word index (bits 0-23) and mask (24-31).
#define NODE_INDEX(e) ((e) & 0xffffff)
#define NODE_MASK(e) (((e) >> 24) & 0xff)
#ifdef TRACE_UNPACKED
#define STACK_ENTRY(node, mask) (node)
#else
#define STACK_ENTRY(node, mask) ((node) | ((mask) << 24))
#endif

// 2x2x2 block at the corner of a 4x4x4 leaf: bits x + 4y + 16z for x, y, z in {0, 1}.
#define LEAF_BLOCK2 0x330033u

// The block mask of a leaf (words lo, hi): bit c = bx | by << 1 | bz << 2 set when
// the 2x2x2 block at (2 bx, 2 by, 2 bz) holds a set voxel. Block c lies in word bz,
// at bit 2 bx + 8 by of the word.
static inline uint leaf_blocks(uint lo, uint hi) {
    uint m = 0;
    for (int c = 0; c < 8; ++c) {
        const uint w = (c & 4) ? hi : lo;
        m |= (uint)(((w >> (2 * (c & 1) + 8 * ((c >> 1) & 1))) & LEAF_BLOCK2) != 0) << c;
    }
    return m;
}

// The voxel mask of the leaf's 2x2x2 block c (bit v = vx | vy << 1 | vz << 2, the
// numbering of a node's children), from the leaf word w holding it (word c >> 2):
// its voxels are bits 0, 1, 4, 5, 16, 17, 20, 21 of w >> (2 bx + 8 by).
static inline uint block_voxels(uint w, uint c) {
    const uint s = w >> (((c & 1) << 1) | ((c & 2) << 2));
    return (s & 3) | ((s >> 2) & 0xc) | ((s >> 12) & 0x30) | ((s >> 14) & 0xc0);
}

// Where a node's child pointers start (from the word index that names it), and the
// root's index.
#ifdef TRACE_UNPACKED
#define POINTERS_AT 1  // after the mask word
#else
#define POINTERS_AT 0
#endif
static inline int root_node(const int depth) { return POINTERS_AT == 0 && depth > 2 ? 1 : 0; }

// The root's mask: its child mask, or the block mask when the root is a leaf.
static inline uint root_mask(global const uint *restrict words, const int depth) {
    return depth == 2 ? leaf_blocks(words[0], words[1]) : words[0];
}

// Status of a traversal step.
#define TRACE_GOING 0
#define TRACE_HIT 1
#define TRACE_MISS 2

static inline float min2(float a, float b) { return a < b ? a : b; }
static inline float max2(float a, float b) { return a > b ? a : b; }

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
    int mirror;        // mirror bits (bit a set: axis a mirrored)
    float t_max;
    // The descent.
    float t;     // the ray's parameter at the current position
    int axis;    // axis of the last plane crossed (-1: none, the origin's cell)
    int level;   // level of the current node (0 = root); depth - 2 = leaf, depth - 1 = 2x2x2 block
    int px, py, pz;  // mirrored corner of the current node
    uint node;   // word index of the current interior node or leaf (also in a block)
    uint mask;   // child mask of an interior node, block mask of a leaf, voxel mask of a block
    uint stack[MAX_STACK_LEVELS];  // STACK_ENTRY of the node of each level above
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
    const float t_enter = max2(max2(ex, ey), ez);
    const float t_leave = min2(min2(lx, ly), lz);
    const float t = max2(t_enter, 0.0f);
    tr->t_max = min2(t_max, t_leave);
    tr->t = t;
    tr->axis = t_enter >= 0.0f ? (ex == t_enter ? 0 : ey == t_enter ? 1 : 2) : -1;
    tr->level = 0;
    tr->px = tr->py = tr->pz = 0;
    tr->node = root_node(depth);
    tr->mask = root_mask(words, depth);
    return (t <= t_max && t < t_leave) ? TRACE_GOING : TRACE_MISS;
}

// One step of the descent: into the first occupied child along the ray, or out
// of the node. Returns TRACE_GOING, TRACE_HIT (the voxel is in tr->v*, its entry
// in tr->t) or TRACE_MISS.
static inline int trace_step(Trace *tr, global const uint *restrict words, const int depth) {
    const int n = 1 << depth;
    const int leaf_level = depth - 2;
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
    const float t_exit = min2(min2(fx, fy), fz);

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
        if (AHEAD(my)) tc = min2(tc, my);
        if (AHEAD(mz)) tc = min2(tc, mz);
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
#ifdef TRACE_UNPACKED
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
// t (INFINITY for a miss) and (i, j, k, axis), all -1 for a miss.
static inline float trace_one(global const uint *restrict words, const int depth,
                              const int4 box_lo, const int4 box_hi, float ox, float oy,
                              float oz, float dx, float dy, float dz, float t_max, int4 *hit) {
    Trace tr;
    int status = trace_start(&tr, words, depth, box_lo, box_hi, ox, oy, oz, dx, dy, dz, t_max);
    while (status == TRACE_GOING) {
        status = trace_step(&tr, words, depth);
    }
    if (status == TRACE_HIT) {
        *hit = (int4)(tr.vx, tr.vy, tr.vz, tr.axis);
        return tr.t;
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
kernel void trace_rays(global const uint *restrict words, const int depth,
                       const int4 box_lo, const int4 box_hi,
                       global const float *restrict origins,
                       global const float *restrict directions,
                       global const float *restrict t_max, const int t_max_step,
                       const int count,
                       global float *restrict t_out, global int *restrict voxel_out,
                       global char *restrict axis_out) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    int4 hit;
    t_out[i] = trace_one(words, depth, box_lo, box_hi, origins[3 * i], origins[3 * i + 1],
                         origins[3 * i + 2], directions[3 * i], directions[3 * i + 1],
                         directions[3 * i + 2], t_max[t_max_step * i], &hit);
    voxel_out[3 * i] = hit.x;
    voxel_out[3 * i + 1] = hit.y;
    voxel_out[3 * i + 2] = hit.z;
    axis_out[i] = (char)hit.w;
}

// ----------------------------------------------------------------------------- rendering
//
// A picture is traced in three passes over its pixels, the rays of each pass by
// trace_rays_simd (render.py runs them, a slice of pixels at a time):
//   render_primary   the camera ray of each pixel;
//   render_secondary from each first hit, a shadow ray towards a directional light
//                    and ao_samples cosine-distributed ambient-occlusion rays of
//                    length ao_radius (where there is nothing to cast, a zero
//                    direction: no ray, a miss);
//   render_shade     the colour: the face's tint by its axis, Lambert lighting
//                    darkened by the shadow ray and the open AO rays.
// Pixel p of a slice is pixel first + p of the picture (rows top to bottom); its
// secondary rays are k p .. k p + k - 1, k = shadows + ao_samples, the shadow ray
// first.
//   camera: 16 floats, grid coordinates: eye (3), forward (3), right (3) and up (3),
//           right and up scaled to the half-width and half-height of the image
//           plane at distance 1; light (3), unit, towards the light; ao_radius.

// A 32-bit integer hash (the finalizer of MurmurHash3): per-pixel random numbers.
static inline uint hash32(uint x) {
    x ^= x >> 16;
    x *= 0x85ebca6bu;
    x ^= x >> 13;
    x *= 0xc2b2ae35u;
    x ^= x >> 16;
    return x;
}

static inline float unit_random(uint *state) {  // uniform in [0, 1)
    *state = hash32(*state + 0x9e3779b9u);
    return (float)(*state >> 8) * (1.0f / 16777216.0f);
}

// The direction of pixel (px, py)'s camera ray.
static inline float3 pixel_direction(global const float *restrict camera, int width, int height,
                                     int px, int py) {
    const float u = 2.0f * ((float)px + 0.5f) / (float)width - 1.0f;
    const float v = 1.0f - 2.0f * ((float)py + 0.5f) / (float)height;
    return (float3)(camera[3] + u * camera[6] + v * camera[9],
                    camera[4] + u * camera[7] + v * camera[10],
                    camera[5] + u * camera[8] + v * camera[11]);
}

// The light a hit face gets directly: Lambert for a face entered along `axis`
// (its normal points against the ray), 0.5 when the eye is inside a voxel (axis -1).
static inline float direct_light(global const float *restrict camera, float3 d, int axis) {
    if (axis < 0) {
        return 0.5f;
    }
    const float dir[3] = {d.x, d.y, d.z};
    const float sign = dir[axis] > 0.0f ? -1.0f : 1.0f;
    return fmax(sign * camera[12 + axis], 0.0f);
}

kernel void render_primary(const int width, const int height, const int first, const int count,
                           global const float *restrict camera, global float *restrict origins,
                           global float *restrict directions) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    const int pixel = first + i;
    const float3 d = pixel_direction(camera, width, height, pixel % width, pixel / width);
    origins[3 * i] = camera[0];
    origins[3 * i + 1] = camera[1];
    origins[3 * i + 2] = camera[2];
    directions[3 * i] = d.x;
    directions[3 * i + 1] = d.y;
    directions[3 * i + 2] = d.z;
}

// One secondary ray: slot r of the slice, from p along w up to t_max.
static inline void put_ray(global float *restrict origins, global float *restrict directions,
                           global float *restrict t_maxs, int r, const float *p, const float *w,
                           float t_max) {
    origins[3 * r] = p[0];
    origins[3 * r + 1] = p[1];
    origins[3 * r + 2] = p[2];
    directions[3 * r] = w[0];
    directions[3 * r + 1] = w[1];
    directions[3 * r + 2] = w[2];
    t_maxs[r] = t_max;
}

// t, voxel (3 ints) and axis: the first hits of the slice's camera rays.
kernel void render_secondary(const int depth, const int width, const int height, const int first,
                             const int count, global const float *restrict camera,
                             const int shadows, const int ao_samples,
                             global const float *restrict t, global const int *restrict voxel,
                             global const char *restrict axis, global float *restrict origins,
                             global float *restrict directions, global float *restrict t_maxs) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    const int pixel = first + i, px = pixel % width, py = pixel / width;
    const int hit = t[i] < INFINITY, a = hit ? axis[i] : -1;
    const float3 d = pixel_direction(camera, width, height, px, py);
    const float dir[3] = {d.x, d.y, d.z};
    const float ti = hit ? t[i] : 0.0f;
    float p[3] = {camera[0] + ti * d.x, camera[1] + ti * d.y, camera[2] + ti * d.z};
    float nrm[3] = {0.0f, 0.0f, 0.0f};
    if (a >= 0) {
        // The hit point, put exactly on the face plane, then just off it (on the
        // ray's side) so that secondary rays start outside the voxel.
        const float sign = dir[a] > 0.0f ? -1.0f : 1.0f;
        const float eps = 1e-3f + (float)(1 << depth) * 4e-7f;
        nrm[a] = sign;
        p[a] = (float)(voxel[3 * i + a] + (sign > 0.0f ? 1 : 0)) + sign * eps;
    }
    const float none[3] = {0.0f, 0.0f, 0.0f};  // a zero direction: no ray
    int r = (shadows + ao_samples) * i;
    if (shadows) {
        const float light[3] = {camera[12], camera[13], camera[14]};
        const int lit = hit && direct_light(camera, d, a) > 0.0f;
        put_ray(origins, directions, t_maxs, r++, lit ? p : none, lit ? light : none,
                INFINITY);
    }
    // Cosine-weighted directions about the normal.
    const int t1 = a == 0 ? 1 : 0, t2 = a == 2 ? 1 : 2;  // the face's axes
    uint state = hash32((uint)(py * width + px) * 0x27d4eb2du + 0x165667b1u);
    for (int s = 0; s < ao_samples; ++s, ++r) {
        float w[3] = {0.0f, 0.0f, 0.0f};
        if (a >= 0) {
            const float u1 = unit_random(&state), u2 = unit_random(&state);
            const float rad = sqrt(u1), phi = 6.2831853f * u2;
            w[a] = nrm[a] * sqrt(fmax(1.0f - u1, 0.0f));
            w[t1] = rad * cos(phi);
            w[t2] = rad * sin(phi);
        }
        put_ray(origins, directions, t_maxs, r, a >= 0 ? p : none, w, camera[15]);
    }
}

// rgb: width * height * 3 bytes of the whole picture; t and axis of the camera
// rays; t2 of the secondary rays.
kernel void render_shade(const int width, const int height, const int first, const int count,
                         global const float *restrict camera, const int shadows,
                         const int ao_samples, global const float *restrict t,
                         global const char *restrict axis, global const float *restrict t2,
                         global uchar *restrict rgb) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    const int pixel = first + i, py = pixel / width;
    const float v = 1.0f - 2.0f * ((float)py + 0.5f) / (float)height;
    float r, g, b;
    if (!(t[i] < INFINITY)) {
        // Background: a soft vertical gradient.
        const float s = 0.5f + 0.5f * v;
        r = 0.80f - 0.25f * s;
        g = 0.84f - 0.20f * s;
        b = 0.90f - 0.10f * s;
    } else {
        const int a = axis[i];
        const int k = shadows + ao_samples;
        // Tint by the normal: x faces warm, y faces neutral, z faces cool.
        const float tints[3][3] = {{0.90f, 0.62f, 0.50f}, {0.85f, 0.85f, 0.80f},
                                   {0.55f, 0.68f, 0.90f}};
        const float tr = a >= 0 ? tints[a][0] : 0.75f, tg = a >= 0 ? tints[a][1] : 0.75f,
                    tb = a >= 0 ? tints[a][2] : 0.75f;
        const float3 d = pixel_direction(camera, width, height, pixel % width, py);
        float direct = direct_light(camera, d, a);
        if (shadows && direct > 0.0f && t2[k * i] < INFINITY) {
            direct = 0.0f;
        }
        float ambient = 1.0f;
        if (ao_samples > 0 && a >= 0) {
            int open = 0;
            for (int s = 0; s < ao_samples; ++s) {
                open += !(t2[k * i + shadows + s] < INFINITY);
            }
            ambient = (float)open / (float)ao_samples;
        }
        const float light = 0.25f + 0.20f * ambient + 0.55f * direct;
        r = tr * light;
        g = tg * light;
        b = tb * light;
    }
    // Gamma 2.2 encoding (exp2 and log2: PoCL's pow is several times slower).
    const int o = 3 * pixel;
    rgb[o] = (uchar)(255.0f * exp2(log2(clamp(r, 0.0f, 1.0f)) * (1.0f / 2.2f)) + 0.5f);
    rgb[o + 1] = (uchar)(255.0f * exp2(log2(clamp(g, 0.0f, 1.0f)) * (1.0f / 2.2f)) + 0.5f);
    rgb[o + 2] = (uchar)(255.0f * exp2(log2(clamp(b, 0.0f, 1.0f)) * (1.0f / 2.2f)) + 0.5f);
}

// ----------------------------------------------------------------------------- W rays at a time
//
// PoCL runs a work-group's work-items one after the other in a loop, and its
// vectorizer gives up on a loop as divergent as this traversal: one work-item is
// one scalar ray. trace_rays_simd vectorizes by hand instead: one work-item
// traces W = 16 rays in the lanes of OpenCL vectors (AVX-512 registers here, two
// AVX2 ones elsewhere), every lane doing the very arithmetic of trace_start and
// trace_step, so that the results are bit for bit those of trace_rays. Memory
// accesses of single lanes (child pointers, the stack) are masked gathers and
// scatters: AVX-512 instructions where the compiler has them, lane-by-lane loops
// otherwise (or when built with -DTRACE_NO_GATHER). New rays are set up W at a
// time (a queue of rays that meet the box: queue_rays) and taken by the idle
// lanes a few at a time (expanding loads, vexpandps): a lane ends every few steps,
// and setting up one ray at a time cost as much as all 16. Results are written
// lane by lane with plain stores (a few lanes finish per step; scatters cost more).

#define W 16
// Groups of W lanes per work-item, stepped in turn. The nodes that one group's
// descents prefetch arrive while the other steps: on a DAG larger than the caches
// a single group's step waits for them (bunny at depth 12, random rays: +30 %;
// on DAGs that the caches hold, within -9 % .. +5 %).
#define GROUPS 2
typedef int16 intw;
typedef float16 floatw;

typedef union {
    intw v;
    int s[W];
} lanes_i;

typedef union {
    floatw v;
    float s[W];
} lanes_f;

static inline floatw to_float(intw x) { return __builtin_convertvector(x, floatw); }
static inline floatw minw(floatw a, floatw b) { return a < b ? a : b; }
static inline floatw maxw(floatw a, floatw b) { return a > b ? a : b; }

#if defined(__AVX512CD__) && defined(__AVX512VPOPCNTDQ__) && !defined(TRACE_NO_GATHER)
typedef int v16i_ __attribute__((vector_size(64)));
// floor(log2(x)) of positive integers (vplzcntd).
static inline intw ilog2w(intw x) { return 31 - as_int16(__builtin_ia32_vplzcntd_512((v16i_)x)); }
// Number of set bits of each lane's low 16 bits (vpopcntd).
static inline intw popcount16w(intw x) {
    return as_int16(__builtin_ia32_vpopcntd_512((v16i_)(x & 0xffff)));
}
#else
// floor(log2(x)) of positive integers below 2^24, from the float's exponent.
static inline intw ilog2w(intw x) { return ((as_int16(to_float(x)) >> 23) & 0xff) - 127; }

// Number of set bits of each lane's low 16 bits, by SWAR.
static inline intw popcount16w(intw x) {
    x = x - ((x >> 1) & 0x5555);
    x = (x & 0x3333) + ((x >> 2) & 0x3333);
    x = (x + (x >> 4)) & 0x0f0f;
    return (x + (x >> 8)) & 0x1f;
}
#endif

#if defined(__AVX512F__) && defined(__AVX512DQ__) && !defined(TRACE_NO_GATHER)
typedef int v16i __attribute__((vector_size(64)));
// Bit l set when lane l of m is true (-1).
static inline uint lane_bits(intw m) { return __builtin_ia32_cvtd2mask512((v16i)m); }
// Lanes on in m read base[index] (or write value there); the others keep src.
static inline intw gather_global(global const uint *base, intw index, intw m, intw src) {
    return as_int16(__builtin_ia32_gathersiv16si((v16i)src, base, (v16i)index,
                                                 (ushort)lane_bits(m), 4));
}
static inline intw gather_private(const int *base, intw index, intw m, intw src) {
    return as_int16(__builtin_ia32_gathersiv16si((v16i)src, base, (v16i)index,
                                                 (ushort)lane_bits(m), 4));
}
static inline void scatter_private(int *base, intw index, intw m, intw value) {
    __builtin_ia32_scattersiv16si(base, (ushort)lane_bits(m), (v16i)index, (v16i)value, 4);
}
#else
static inline uint lane_bits(intw m) {
    lanes_i u;
    u.v = m;
    uint bits = 0;
    for (int l = 0; l < W; ++l) {
        bits |= (uint)(u.s[l] & 1) << l;
    }
    return bits;
}
static inline intw gather_global(global const uint *base, intw index, intw m, intw src) {
    lanes_i i, r;
    i.v = index;
    r.v = src;
    for (uint bits = lane_bits(m); bits; bits &= bits - 1) {
        const int l = __builtin_ctz(bits);
        r.s[l] = base[i.s[l]];
    }
    return r.v;
}
static inline intw gather_private(const int *base, intw index, intw m, intw src) {
    lanes_i i, r;
    i.v = index;
    r.v = src;
    for (uint bits = lane_bits(m); bits; bits &= bits - 1) {
        const int l = __builtin_ctz(bits);
        r.s[l] = base[i.s[l]];
    }
    return r.v;
}
static inline void scatter_private(int *base, intw index, intw m, intw value) {
    lanes_i i, v;
    i.v = index;
    v.v = value;
    for (uint bits = lane_bits(m); bits; bits &= bits - 1) {
        const int l = __builtin_ctz(bits);
        base[i.s[l]] = v.s[l];
    }
}
#endif

// Ray loads. The k fresh lanes (bits `fresh`, k = popcount) take the rays
// first .. first + k - 1, in lane order: lane l takes ray first + rank, rank the
// number of fresh lanes below l. The other lanes keep src.
#if defined(__AVX512F__) && defined(__AVX512DQ__) && !defined(TRACE_NO_GATHER)
typedef float v16f __attribute__((vector_size(64)));
// The first k <= 16 floats at p in lanes 0 .. k-1 (masked load: nothing read beyond).
// The builtin takes a generic pointer: on the CPU device global memory is plain
// memory, so the address is passed through an integer.
static inline floatw load_first(global const float *p, int k) {
    const ushort m = k >= 16 ? 0xffff : k <= 0 ? 0 : (ushort)((1u << k) - 1u);
    const float *q = (const float *)(size_t)p;
    return as_float16(__builtin_ia32_loadups512_mask(q, (v16f)(floatw)(0.0f), m));
}
// Lanes 0, 1, ... of v into the lanes of `fresh`, in order (vexpandps).
static inline floatw expand(floatw v, uint fresh, floatw src) {
    return as_float16(__builtin_ia32_expandsf512_mask((v16f)v, (v16f)src, (ushort)fresh));
}
// Component c of the packed triples of rays first .. first + k - 1: three masked
// loads of 16 floats and a deinterleave (ray r's component c is float 3 r + c).
static inline void load_triples(global const float *base, int first, uint fresh, floatw *x,
                                floatw *y, floatw *z) {
    const int k = __builtin_popcount(fresh);
    global const float *p = base + 3 * first;
    const floatw a = load_first(p, 3 * k), b = load_first(p + 16, 3 * k - 16),
                 c = load_first(p + 32, 3 * k - 32);
    // Floats 0, 3, ..., 30 of a:b (x of rays 0-10), then 33, ..., 45 from c.
    const floatw ax = __builtin_shufflevector(a, b, 0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, -1,
                                              -1, -1, -1, -1);
    const floatw ay = __builtin_shufflevector(a, b, 1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, -1,
                                              -1, -1, -1, -1);
    const floatw az = __builtin_shufflevector(a, b, 2, 5, 8, 11, 14, 17, 20, 23, 26, 29, -1, -1,
                                              -1, -1, -1, -1);
    const floatw vx = __builtin_shufflevector(ax, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 17, 20,
                                              23, 26, 29);
    const floatw vy = __builtin_shufflevector(ay, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 18, 21,
                                              24, 27, 30);
    const floatw vz = __builtin_shufflevector(az, c, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 16, 19, 22,
                                              25, 28, 31);
    *x = expand(vx, fresh, *x);
    *y = expand(vy, fresh, *y);
    *z = expand(vz, fresh, *z);
}
static inline floatw load_singles(global const float *base, int first, uint fresh, floatw src) {
    return expand(load_first(base + first, __builtin_popcount(fresh)), fresh, src);
}
#else
static inline void load_triples(global const float *base, int first, uint fresh, floatw *x,
                                floatw *y, floatw *z) {
    lanes_f ux, uy, uz;
    ux.v = *x;
    uy.v = *y;
    uz.v = *z;
    for (int r = first; fresh; fresh &= fresh - 1, ++r) {
        const int l = __builtin_ctz(fresh);
        ux.s[l] = base[3 * r];
        uy.s[l] = base[3 * r + 1];
        uz.s[l] = base[3 * r + 2];
    }
    *x = ux.v;
    *y = uy.v;
    *z = uz.v;
}
static inline floatw load_singles(global const float *base, int first, uint fresh, floatw src) {
    lanes_f u;
    u.v = src;
    for (int r = first; fresh; fresh &= fresh - 1, ++r) {
        u.s[__builtin_ctz(fresh)] = base[r];
    }
    return u.v;
}
#endif

// Lanes of m packed into lanes 0, 1, ... (the others undefined), and the reverse
// from private memory: the lanes of m, in order, take p[0], p[1], ... (the others
// keep src). Floats go through as their bits.
#if defined(__AVX512F__) && defined(__AVX512DQ__) && !defined(TRACE_NO_GATHER)
static inline intw compress_i(intw v, uint m) {
    return as_int16(__builtin_ia32_compresssi512_mask((v16i)v, (v16i)v, (ushort)m));
}
static inline intw expand_load_i(const int *p, uint m, intw src) {
    return as_int16(__builtin_ia32_expandloadsi512_mask((const v16i *)p, (v16i)src, (ushort)m));
}
#else
static inline intw compress_i(intw v, uint m) {
    lanes_i u, r;
    u.v = v;
    r.v = v;
    for (int k = 0; m; m &= m - 1, ++k) {
        r.s[k] = u.s[__builtin_ctz(m)];
    }
    return r.v;
}
static inline intw expand_load_i(const int *p, uint m, intw src) {
    lanes_i r;
    r.v = src;
    for (; m; m &= m - 1) {
        r.s[__builtin_ctz(m)] = *p++;
    }
    return r.v;
}
#endif
static inline floatw compress_f(floatw v, uint m) { return as_float16(compress_i(as_int16(v), m)); }
static inline floatw expand_load_f(const float *p, uint m, floatw src) {
    return as_float16(expand_load_i((const int *)p, m, as_int16(src)));
}

// The results of the lanes `done` (a few at a time: plain stores, lane by lane).
static inline void write_results(uint done, intw ray, floatw t, intw vx, intw vy, intw vz,
                                 intw axis, global float *restrict t_out,
                                 global int *restrict voxel_out, global char *restrict axis_out) {
    lanes_i r, x, y, z, a;
    lanes_f tt;
    r.v = ray;
    x.v = vx;
    y.v = vy;
    z.v = vz;
    a.v = axis;
    tt.v = t;
    for (; done; done &= done - 1) {
        const int l = __builtin_ctz(done), i = r.s[l];
        t_out[i] = tt.s[l];
        voxel_out[3 * i] = x.s[l];
        voxel_out[3 * i + 1] = y.s[l];
        voxel_out[3 * i + 2] = z.s[l];
        axis_out[i] = (char)a.s[l];
    }
}

#ifdef TRACE_UNPACKED
// leaf_blocks, lane by lane.
static inline intw leaf_blocksw(intw lo, intw hi) {
    intw m = 0;
    for (int c = 0; c < 8; ++c) {
        const intw w = (c & 4) ? hi : lo;
        m |= (((w >> (2 * (c & 1) + 8 * ((c >> 1) & 1))) & (int)LEAF_BLOCK2) != 0) & (1 << c);
    }
    return m;
}
#endif

// block_voxels, lane by lane.
static inline intw block_voxelsw(intw w, intw c) {
    const intw s = w >> (((c & 1) << 1) | ((c & 2) << 2));
    return (s & 3) | ((s >> 2) & 0xc) | ((s >> 12) & 0x30) | ((s >> 14) & 0xc0);
}

// Asks the cache for words[index] of every lane. A descent's next step reads the
// new node's child pointers: on DAGs larger than the L2 cache that load is issued
// as soon as the node is known instead of waited for then.
static inline void prefetch_lanes(global const uint *words, intw index) {
    lanes_i u;
    u.v = index;
    for (int l = 0; l < W; ++l) {
        __builtin_prefetch((const void *)(size_t)(words + u.s[l]));
    }
}

// Asks the cache for the line of p, to be written.
#define prefetch_write(p) __builtin_prefetch((const void *)(size_t)(p), 1)

static inline floatw nonzerow(floatw d) {
    const floatw tiny = (floatw)(TINY_DIRECTION);
    return (d > -tiny && d < tiny) ? (d < 0.0f ? -tiny : tiny) : d;
}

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
    int stack[MAX_STACK_LEVELS * W];  // lane l's entry of level L at L * W + l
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
    const intw mirror = (mx & 1) | (my & 2) | (mz & 4);
    const intw bx = mx & (n + 1), by = my & (n + 1), bz = mz & (n + 1);
#define PTQ(a, xm) ((to_float(((xm) ^ m##a) + b##a) - o##a) * i##a)  // Lanes' PT
    intw level = 0, px = 0, py = 0, pz = 0, node = root_node(depth), mask = root;
    intw entries[START_LEVELS];
    intw going = (intw)(enters) >> lane_id << 31 >> 31;  // -1 in the lanes of `enters`
    const int levels = depth - 3 < START_LEVELS ? depth - 3 : START_LEVELS;
    for (int l = 0; l < START_LEVELS; ++l) {
        entries[l] = STACK_ENTRY(node, mask);
        if (l >= levels || !lane_bits(going)) {
            continue;
        }
        const intw edge = (intw)(1 << (depth - 1 - l));
        const intw atx = PTQ(x, px + edge) <= t0, aty = PTQ(y, py + edge) <= t0,
                   atz = PTQ(z, pz + edge) <= t0;
        const intw child = ((atx & 1) | (aty & 2) | (atz & 4)) ^ mirror;
        const intw down = going & (((mask >> child) & 1) != 0);
        const intw rank = popcount16w(mask & (((intw)(1) << child) - 1));
        const intw w = gather_global(words, node + POINTERS_AT + rank, down, node);
#ifdef TRACE_UNPACKED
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
    prefetch_lanes(words, node);  // (read by the lane's first step)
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
    }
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
    }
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
    g->mirror = (g->mx & 1) | (g->my & 2) | (g->mz & 4);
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
        __builtin_memcpy(&row, g->stack + l * W, sizeof(row));
        row = expand_load_i(q->stack[l] + h, m, row);
        __builtin_memcpy(g->stack + l * W, &row, sizeof(row));
    }
    g->active |= take;
}

// One step of every active lane (trace_step).
static inline void lanes_step(Lanes *g, global const uint *restrict words, const int depth,
                              global float *restrict t_out, global int *restrict voxel_out,
                              global char *restrict axis_out) {
    const int n = 1 << depth;
    const int leaf_level = depth - 2;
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
#ifdef TRACE_UNPACKED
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
    g->t = found ? tc : moved ? t_exit : t;
    g->axis = found ? axc : moved ? (sx ? (intw)(0) : sy ? (intw)(1) : (intw)(2)) : g->axis;
    g->level = down ? lev + 1 : moved ? up : lev;
    g->px = down ? cx : moved ? (nx & corner) : px;
    g->py = down ? cy : moved ? (ny & corner) : py;
    g->pz = down ? cz : moved ? (nz & corner) : pz;

    // Finished lanes: write the hits and the misses.
    const intw done = is_hit | gone;
    if (lane_bits(done)) {
        write_results(lane_bits(done), g->ray, is_hit ? tc : (floatw)(INFINITY),
                      is_hit ? (g->mx ? (n - 1) - cx : cx) : -1,
                      is_hit ? (g->my ? (n - 1) - cy : cy) : -1,
                      is_hit ? (g->mz ? (n - 1) - cz : cz) : -1, is_hit ? axc : -1, t_out,
                      voxel_out, axis_out);
        g->active = active & ~done;
    }
}
#undef PT

// Each work-item traces the rays [first, first + per_item), GROUPS W at a time,
// the groups stepping in turn: a lane takes the next untraced ray as soon as its
// own ends, so that the lanes stay busy whatever the rays' lengths. Arguments as
// trace_rays, plus per_item; launch with a small work-group (the private state is
// about 11 KiB a work-item).
kernel void trace_rays_simd(global const uint *restrict words, const int depth,
                            const int4 box_lo, const int4 box_hi,
                            global const float *restrict origins,
                            global const float *restrict directions,
                            global const float *restrict t_maxs, const int t_max_step,
                            const int count,
                            const int per_item, global float *restrict t_out,
                            global int *restrict voxel_out, global char *restrict axis_out) {
    const int first = get_global_id(0) * per_item;
    const int end = count < first + per_item ? count : first + per_item;
    if (first >= end) {
        return;
    }
    const intw root = (intw)((int)root_mask(words, depth));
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
                lanes_step(g, words, depth, t_out, voxel_out, axis_out);
            }
        }
    }
}
