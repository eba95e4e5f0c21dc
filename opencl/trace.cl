// Ray tracing through a sparse voxel DAG, read straight from the `.svdag` payload
// (shared/FORMAT.md): an interior node at word p is a child mask (bits 0-7)
// followed by one word index per present child, in increasing child index
// c = dx | dy << 1 | dz << 2; a leaf is a 4x4x4 block stored as a 64-bit mask in
// two words, voxel (x, y, z) of the block at bit x + 4 y + 16 z.
//
// Rays are given in grid coordinates: the grid is the box [0, N]^3, N = 2^depth,
// voxel (i, j, k) is the closed box [i, i+1] x [j, j+1] x [k, k+1]. A ray is
// o + t d, t >= 0. The result is the smallest t >= 0 at which the ray is inside a
// set voxel (0 when the origin is inside one), the voxel, and the axis of the
// voxel face it entered through.
//
// Traversal (in the spirit of Laine & Karras' ESVO and of HashDAG's tracer):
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
// * Descent. In the current node (mirrored corner P, size S) the child holding
//   the ray at the current t has bit a set exactly when the ray has crossed the
//   node's mid plane P_a + S/2 at or before t. Occupied child: descend (push the
//   node's word index on a small private stack). Empty child: advance t to the
//   child's exit, the nearest of its three far planes.
//
// * Ascent. After an advance the integer corner of the next cell is known (the
//   child's corner plus S/2 along the axes whose far plane was the exit). The
//   highest bit in which it differs from the child's corner gives, in one step,
//   the level of the deepest node that holds both (ESVO's "pop"); leaving the
//   grid makes that level negative.
//
// * Leaves. A 4x4x4 leaf is traversed as two more levels of the same loop: at
//   the leaf level, a child (a 2x2x2 block) is occupied when any of its 8 bits is
//   set, at the level below a child is a voxel.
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

#define MAX_INTERIOR_LEVELS 22  // interior levels on the stack: depth - 2, depth <= 24
#define TINY_DIRECTION 1e-20f    // what a zero direction component becomes

// 2x2x2 block at the corner of a 4x4x4 leaf: bits x + 4y + 16z for x, y, z in {0, 1}.
#define LEAF_BLOCK2 0x330033UL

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
    uint node;   // word index of the current interior node (or leaf)
    uint mask;   // child mask of the current interior node
    ulong leaf;  // mask of the current leaf
    uint stack[MAX_INTERIOR_LEVELS];  // word index of the interior node of each level above
    // The result.
    int vx, vy, vz;  // hit voxel
} Trace;

// The t at which the ray crosses the plane of mirrored integer coordinate xm along
// one axis: unmirror exactly in integers, then one subtraction and one product.
#define PLANE_T(tr, a, xm) (((float)((tr)->b##a + (tr)->s##a * (xm)) - (tr)->o##a) * (tr)->i##a)

// Sets up the ray o + t d (grid coordinates) and enters the grid. Returns
// TRACE_GOING, or TRACE_MISS when the ray does not meet the grid within t_max.
static inline int trace_start(Trace *tr, global const uint *restrict words, const int depth,
                              float ox, float oy, float oz, float dx, float dy, float dz,
                              float t_max) {
    const int n = 1 << depth;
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
    tr->t_max = t_max;

    // Ray / grid box slabs: enter at the last entry plane, leave at the first exit.
    const float ex = PLANE_T(tr, x, 0), ey = PLANE_T(tr, y, 0), ez = PLANE_T(tr, z, 0);
    const float lx = PLANE_T(tr, x, n), ly = PLANE_T(tr, y, n), lz = PLANE_T(tr, z, n);
    const float t_enter = max2(max2(ex, ey), ez);
    const float t_leave = min2(min2(lx, ly), lz);
    const float t = max2(t_enter, 0.0f);
    tr->t = t;
    tr->axis = t_enter >= 0.0f ? (ex == t_enter ? 0 : ey == t_enter ? 1 : 2) : -1;
    tr->level = 0;
    tr->px = tr->py = tr->pz = 0;
    tr->node = 0;
    const uint w0 = words[0];
    tr->mask = w0;
    tr->leaf = (ulong)w0 | ((ulong)words[1] << 32);  // only read when the root is a leaf
    return (t <= t_max && t < t_leave) ? TRACE_GOING : TRACE_MISS;
}

// One step of the descent: into the child that holds the ray at t when it is
// occupied, past it otherwise. Returns TRACE_GOING, TRACE_HIT (the voxel is in
// tr->v*, its entry in tr->t) or TRACE_MISS.
static inline int trace_step(Trace *tr, global const uint *restrict words, const int depth) {
    const int n = 1 << depth;
    const int leaf_level = depth - 2;
    const int level = tr->level;
    const int shift_edge = depth - 1 - level;
    const int edge = 1 << shift_edge;  // edge of a child, in voxels
    const float t = tr->t;
    // The child that holds the ray at t: bit a is set when the mid plane is behind.
    // (Branch-free on purpose: these bits are unpredictable; shifts rather than
    // selects keep the compiler from turning them into branches.)
    const int bx = PLANE_T(tr, x, tr->px + edge) <= t;
    const int by = PLANE_T(tr, y, tr->py + edge) <= t;
    const int bz = PLANE_T(tr, z, tr->pz + edge) <= t;
    const int cx = tr->px + (bx << shift_edge);  // its mirrored corner
    const int cy = tr->py + (by << shift_edge);
    const int cz = tr->pz + (bz << shift_edge);
    const int child = (bx | (by << 1) | (bz << 2)) ^ tr->mirror;  // index in the file

    // Occupancy: a bit of the child mask; inside a leaf, any bit of the child's
    // 2x2x2 block (leaf level) or the voxel's bit (the level below).
    ulong bits, block;
    int shift;
    if (level < leaf_level) {
        bits = tr->mask;
        block = 1;
        shift = child;
    } else {
        // The child's lower corner in the file's frame (b + s (c + edge) on mirrored
        // axes is its lower face), local to the leaf.
        const int qx = (tr->bx + tr->sx * (tr->sx < 0 ? cx + edge : cx)) & 3;
        const int qy = (tr->by + tr->sy * (tr->sy < 0 ? cy + edge : cy)) & 3;
        const int qz = (tr->bz + tr->sz * (tr->sz < 0 ? cz + edge : cz)) & 3;
        bits = tr->leaf;
        block = level == leaf_level ? LEAF_BLOCK2 : 1;
        shift = qx + 4 * qy + 16 * qz;
    }

    if ((bits >> shift) & block) {
        if (level == depth - 1) {  // a set voxel
            tr->vx = tr->sx < 0 ? n - 1 - cx : cx;
            tr->vy = tr->sy < 0 ? n - 1 - cy : cy;
            tr->vz = tr->sz < 0 ? n - 1 - cz : cz;
            return TRACE_HIT;
        }
        if (level < leaf_level) {  // descend to an interior node or a leaf
            tr->stack[level] = tr->node;
            const uint node = words[tr->node + 1 + __builtin_popcount(tr->mask & ((1u << child) - 1u))];
            tr->node = node;
            const uint w0 = words[node];
            if (level + 1 < leaf_level) {
                tr->mask = w0;
            } else {
                tr->leaf = (ulong)w0 | ((ulong)words[node + 1] << 32);
            }
        }
        tr->level = level + 1;
        tr->px = cx;
        tr->py = cy;
        tr->pz = cz;
        return TRACE_GOING;
    }

    // An empty child: skip it. t moves to its exit, the nearest far plane.
    const float fx = PLANE_T(tr, x, cx + edge);
    const float fy = PLANE_T(tr, y, cy + edge);
    const float fz = PLANE_T(tr, z, cz + edge);
    const float t_next = min2(min2(fx, fy), fz);
    if (!(t_next <= tr->t_max)) {
        return TRACE_MISS;
    }
    // The axes crossed (several at an edge or corner) and the next cell's corner.
    const int sx = fx == t_next, sy = fy == t_next, sz = fz == t_next;
    tr->axis = (1 - sx) * (2 - sy);  // the first crossed of x, y, z
    tr->t = t_next;
    const int nx = cx + (sx << shift_edge);
    const int ny = cy + (sy << shift_edge);
    const int nz = cz + (sz << shift_edge);
    // The deepest node holding both cells: its edge is above the highest bit in
    // which they differ. Reaching N (bit `depth`) means leaving the grid.
    const int high = 31 - __builtin_clz((cx ^ nx) | (cy ^ ny) | (cz ^ nz));  // >= log2(edge)
    const int up = depth - 1 - high;                                         // its level
    if (up < 0) {
        return TRACE_MISS;
    }
    if (up != level && up < leaf_level) {  // back up into an interior node
        tr->node = tr->stack[up];
        tr->mask = words[tr->node];
    }
    tr->level = up;
    const int corner = -(2 << high);  // clears the bits below that node's edge
    tr->px = nx & corner;
    tr->py = ny & corner;
    tr->pz = nz & corner;
    return TRACE_GOING;
}

// The first set voxel along o + t d, 0 <= t <= t_max (grid coordinates):
// t (INFINITY for a miss) and (i, j, k, axis), all -1 for a miss.
static inline float trace_one(global const uint *restrict words, const int depth, float ox,
                              float oy, float oz, float dx, float dy, float dz, float t_max,
                              int4 *hit) {
    Trace tr;
    int status = trace_start(&tr, words, depth, ox, oy, oz, dx, dy, dz, t_max);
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

// One ray per work-item. Rays are packed float triples (count, 3), grid coordinates.
//   t_out[i]   : entry parameter of the hit voxel, INFINITY for a miss
//   hit_out[i] : (i, j, k, axis) of the hit voxel, all -1 for a miss
kernel void trace_rays(global const uint *restrict words, const int depth,
                       global const float *restrict origins,
                       global const float *restrict directions,
                       global const float *restrict t_max, const int count,
                       global float *restrict t_out, global int4 *restrict hit_out) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    int4 hit;
    t_out[i] = trace_one(words, depth, origins[3 * i], origins[3 * i + 1], origins[3 * i + 2],
                         directions[3 * i], directions[3 * i + 1], directions[3 * i + 2],
                         t_max[i], &hit);
    hit_out[i] = hit;
}

// ----------------------------------------------------------------------------- rendering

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

// One pixel per work-item: a camera ray, its first hit shaded by the face normal
// (Lambert from a directional light), a shadow ray towards the light, and
// ambient occlusion from `ao_samples` cosine-distributed rays of length ao_radius.
//   camera: 16 floats, grid coordinates: eye (3), forward (3), right (3) and up (3),
//           right and up scaled to the half-width and half-height of the image
//           plane at distance 1; light (3), unit, towards the light; ao_radius.
//   rgb   : width * height * 3 bytes, rows top to bottom.
kernel void render(global const uint *restrict words, const int depth, const int width,
                   const int height, global const float *restrict camera, const int shadows,
                   const int ao_samples, global uchar *restrict rgb) {
    const int px = get_global_id(0), py = get_global_id(1);
    if (px >= width || py >= height) {
        return;
    }
    const int n = 1 << depth;
    const float u = 2.0f * ((float)px + 0.5f) / (float)width - 1.0f;
    const float v = 1.0f - 2.0f * ((float)py + 0.5f) / (float)height;
    const float ex = camera[0], ey = camera[1], ez = camera[2];
    const float dx = camera[3] + u * camera[6] + v * camera[9];
    const float dy = camera[4] + u * camera[7] + v * camera[10];
    const float dz = camera[5] + u * camera[8] + v * camera[11];
    const float lx = camera[12], ly = camera[13], lz = camera[14];
    const float ao_radius = camera[15];

    float r, g, b;
    int4 hit;
    const float t = trace_one(words, depth, ex, ey, ez, dx, dy, dz, INFINITY, &hit);
    if (!(t < INFINITY)) {
        // Background: a soft vertical gradient.
        const float s = 0.5f + 0.5f * v;
        r = 0.80f - 0.25f * s;
        g = 0.84f - 0.20f * s;
        b = 0.90f - 0.10f * s;
    } else {
        const int axis = hit.w;
        // The face normal: along the entry axis, against the ray.
        float nrm[3] = {0.0f, 0.0f, 0.0f};
        const float dir[3] = {dx, dy, dz};
        const int vox[3] = {hit.x, hit.y, hit.z};
        float tint[3] = {0.75f, 0.75f, 0.75f};
        float p[3] = {ex + t * dx, ey + t * dy, ez + t * dz};
        if (axis >= 0) {
            const float sign = dir[axis] > 0.0f ? -1.0f : 1.0f;
            nrm[axis] = sign;
            // Tint by the normal: x faces warm, y faces neutral, z faces cool.
            const float tints[3][3] = {{0.90f, 0.62f, 0.50f}, {0.85f, 0.85f, 0.80f},
                                       {0.55f, 0.68f, 0.90f}};
            tint[0] = tints[axis][0];
            tint[1] = tints[axis][1];
            tint[2] = tints[axis][2];
            // The hit point, put exactly on the face plane, then just off it (on the
            // ray's side) so that secondary rays start outside the voxel.
            const float eps = 1e-3f + (float)n * 4e-7f;
            p[axis] = (float)(vox[axis] + (sign > 0.0f ? 1 : 0)) + sign * eps;
        }
        const float ndotl = nrm[0] * lx + nrm[1] * ly + nrm[2] * lz;
        float direct = axis >= 0 ? fmax(ndotl, 0.0f) : 0.5f;
        if (shadows && direct > 0.0f) {
            int4 shadow_hit;
            const float ts =
                trace_one(words, depth, p[0], p[1], p[2], lx, ly, lz, INFINITY, &shadow_hit);
            if (ts < INFINITY) {
                direct = 0.0f;
            }
        }
        float ambient = 1.0f;
        if (ao_samples > 0 && axis >= 0) {
            uint state = hash32((uint)(py * width + px) * 0x27d4eb2du + 0x165667b1u);
            const int t1 = axis == 0 ? 1 : 0, t2 = axis == 2 ? 1 : 2;  // the face's axes
            int open = 0;
            for (int s = 0; s < ao_samples; ++s) {
                // Cosine-weighted direction about the normal.
                const float u1 = unit_random(&state), u2 = unit_random(&state);
                const float rad = sqrt(u1), phi = 6.2831853f * u2;
                float w[3];
                w[axis] = nrm[axis] * sqrt(fmax(1.0f - u1, 0.0f));
                w[t1] = rad * cos(phi);
                w[t2] = rad * sin(phi);
                int4 ao_hit;
                const float ta =
                    trace_one(words, depth, p[0], p[1], p[2], w[0], w[1], w[2], ao_radius, &ao_hit);
                open += !(ta < INFINITY);
            }
            ambient = (float)open / (float)ao_samples;
        }
        const float light = 0.25f + 0.20f * ambient + 0.55f * direct;
        r = tint[0] * light;
        g = tint[1] * light;
        b = tint[2] * light;
    }
    // Gamma 2.2 encoding.
    const int i = 3 * (py * width + px);
    rgb[i] = (uchar)(255.0f * pow(clamp(r, 0.0f, 1.0f), 1.0f / 2.2f) + 0.5f);
    rgb[i + 1] = (uchar)(255.0f * pow(clamp(g, 0.0f, 1.0f), 1.0f / 2.2f) + 0.5f);
    rgb[i + 2] = (uchar)(255.0f * pow(clamp(b, 0.0f, 1.0f), 1.0f / 2.2f) + 0.5f);
}

// ----------------------------------------------------------------------------- W rays at a time
//
// PoCL runs a work-group's work-items one after the other in a loop, and its
// vectorizer gives up on a loop as divergent as this traversal: one work-item is
// one scalar ray. trace_rays_simd vectorizes by hand instead: one work-item
// traces W = 16 rays in the lanes of OpenCL vectors (AVX-512 registers here, two
// AVX2 ones elsewhere), every lane doing the very arithmetic of trace_step, so
// the results are bit for bit those of trace_rays.

#define W 16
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

// Bit l set when lane l of m is true (-1).
#if defined(__AVX512DQ__) && !defined(TRACE_NO_GATHER)
typedef int v16i_mask __attribute__((vector_size(64)));
static inline uint lane_bits(intw m) { return __builtin_ia32_cvtd2mask512((v16i_mask)m); }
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
#endif

// floor(log2(x)) of positive integers below 2^24, from the float's exponent.
static inline intw ilog2w(intw x) { return ((as_int16(to_float(x)) >> 23) & 0xff) - 127; }

// Number of set bits of each lane's low 8 bits (child masks), by SWAR.
static inline intw popcount8w(intw x) {
    x = x - ((x >> 1) & 0x55);
    x = (x & 0x33) + ((x >> 2) & 0x33);
    return (x + (x >> 4)) & 0x0f;
}

#if defined(__AVX512F__) && !defined(TRACE_NO_GATHER)
// AVX-512 masked gathers and scatters (lanes off in m neither read nor write).
// Building with -DTRACE_NO_GATHER takes the portable per-lane path instead.
typedef int v16i __attribute__((vector_size(64)));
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
#endif

// Each work-item traces the rays [first, first + per_item), W at a time: a lane
// takes the next untraced ray as soon as its own ends, so that the lanes stay
// busy whatever the rays' lengths. The step is trace_step's on all lanes at once
// (selects instead of branches); the memory traffic of single lanes (child
// pointers, the stack) is done lane by lane, for the lanes that need it.
// Arguments as trace_rays, plus per_item; launch with a small work-group (the
// private state is about 3.5 KiB a work-item).
kernel void trace_rays_simd(global const uint *restrict words, const int depth,
                            global const float *restrict origins,
                            global const float *restrict directions,
                            global const float *restrict t_maxs, const int count,
                            const int per_item, global float *restrict t_out,
                            global int4 *restrict hit_out) {
    const int first = get_global_id(0) * per_item;
    const int end = count < first + per_item ? count : first + per_item;
    if (first >= end) {
        return;
    }
    const int n = 1 << depth;
    const int leaf_level = depth - 2;

    // The lanes' state (see Trace), as arrays so that single lanes can be reset.
    lanes_f ox, oy, oz, ix, iy, iz, tmax, tt;
    lanes_i bx, by, bz, sx, sy, sz, mirror, axis, level, px, py, pz;
    lanes_i node, mask, leaf_lo, leaf_hi, active, ray;
    int stack_v[MAX_INTERIOR_LEVELS * W];  // lane l's node of level L at L * W + l
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    int next = first;  // the next ray to start

    // Starts the next rays in lane l until one enters the grid (misses are written).
#define START_LANE(l)                                                                       \
    do {                                                                                    \
        active.s[l] = 0;                                                                    \
        while (next < end) {                                                                \
            const int r = next++;                                                           \
            Trace tr;                                                                       \
            if (trace_start(&tr, words, depth, origins[3 * r], origins[3 * r + 1],          \
                            origins[3 * r + 2], directions[3 * r], directions[3 * r + 1],   \
                            directions[3 * r + 2], t_maxs[r]) != TRACE_GOING) {             \
                t_out[r] = INFINITY;                                                        \
                hit_out[r] = (int4)(-1);                                                    \
                continue;                                                                   \
            }                                                                               \
            ox.s[l] = tr.ox, oy.s[l] = tr.oy, oz.s[l] = tr.oz;                              \
            ix.s[l] = tr.ix, iy.s[l] = tr.iy, iz.s[l] = tr.iz;                              \
            bx.s[l] = tr.bx, by.s[l] = tr.by, bz.s[l] = tr.bz;                              \
            sx.s[l] = tr.sx, sy.s[l] = tr.sy, sz.s[l] = tr.sz;                              \
            mirror.s[l] = tr.mirror, tmax.s[l] = tr.t_max, tt.s[l] = tr.t;                  \
            axis.s[l] = tr.axis, level.s[l] = 0, px.s[l] = py.s[l] = pz.s[l] = 0;           \
            node.s[l] = 0, mask.s[l] = tr.mask;                                             \
            leaf_lo.s[l] = (uint)tr.leaf, leaf_hi.s[l] = (uint)(tr.leaf >> 32);             \
            active.s[l] = -1, ray.s[l] = r;                                                 \
            break;                                                                          \
        }                                                                                   \
    } while (0)

    for (int l = 0; l < W; ++l) {
        START_LANE(l);
    }
#define PTV(a, xm) ((to_float(b##a.v + s##a.v * (xm)) - o##a.v) * i##a.v)

    while (lane_bits(active.v)) {
        const intw lev = level.v;
        const floatw t = tt.v;
        const intw edge = (intw)(1) << ((intw)(depth - 1) - lev);
        // The child holding the ray at t (bit set: the mid plane is behind).
        const intw cbx = PTV(x, px.v + edge) <= t;
        const intw cby = PTV(y, py.v + edge) <= t;
        const intw cbz = PTV(z, pz.v + edge) <= t;
        const intw cx = px.v + (cbx & edge), cy = py.v + (cby & edge), cz = pz.v + (cbz & edge);
        const intw child = ((cbx & 1) | (cby & 2) | (cbz & 4)) ^ mirror.v;
        const intw interior = lev < leaf_level;
        // Occupancy: child mask bit, or the leaf bits of the child's block.
        const intw qx = (bx.v + sx.v * (sx.v < 0 ? cx + edge : cx)) & 3;
        const intw qy = (by.v + sy.v * (sy.v < 0 ? cy + edge : cy)) & 3;
        const intw qz = (bz.v + sz.v * (sz.v < 0 ? cz + edge : cz)) & 3;
        const intw shift = qx + 4 * qy + 16 * qz;  // a block never straddles the halves
        const intw leaf_word = (shift < 32 ? leaf_lo.v : leaf_hi.v) >> (shift & 31);
        const intw bits = interior ? (mask.v >> child) : leaf_word;
        const intw block = lev == leaf_level ? (intw)(LEAF_BLOCK2) : (intw)(1);
        const intw occupied = active.v & ((bits & block) != 0);
        const intw is_hit = occupied & (lev == depth - 1);
        const intw down = occupied & ~is_hit;
        const intw skip = active.v & ~occupied;

        // Descents into interior nodes and leaves: push the node, follow the child pointer
        // (the child's rank among the present children: popcount of the mask below it).
        const intw fetch_m = down & interior;
#if defined(__AVX512F__) && !defined(TRACE_NO_GATHER)
        if (lane_bits(fetch_m)) {
            scatter_private(stack_v, lev * W + lane_id, fetch_m, node.v);
            const intw rank = popcount8w(mask.v & (((intw)(1) << child) - 1));
            const intw nd = gather_global(words, node.v + 1 + rank, fetch_m, node.v);
            node.v = nd;
            const intw w0 = gather_global(words, nd, fetch_m, (intw)(0));
            const intw to_leaf = fetch_m & (lev + 1 >= leaf_level);
            const intw w1 = gather_global(words, nd + 1, to_leaf, (intw)(0));
            mask.v = (fetch_m & ~to_leaf) ? w0 : mask.v;
            leaf_lo.v = to_leaf ? w0 : leaf_lo.v;
            leaf_hi.v = to_leaf ? w1 : leaf_hi.v;
        }
#else
        uint fetch = lane_bits(fetch_m);
        if (fetch) {
            lanes_i ch;
            ch.v = child;
            do {
                const int l = __builtin_ctz(fetch);
                fetch &= fetch - 1;
                const int lv = level.s[l];
                stack_v[lv * W + l] = node.s[l];
                const uint m = (uint)mask.s[l];
                const uint below = m & ((1u << ch.s[l]) - 1u);
                const uint nd = words[node.s[l] + 1 + __builtin_popcount(below)];
                node.s[l] = nd;
                const uint w0 = words[nd];
                if (lv + 1 < leaf_level) {
                    mask.s[l] = w0;
                } else {
                    leaf_lo.s[l] = w0;
                    leaf_hi.s[l] = words[nd + 1];
                }
            } while (fetch);
        }
#endif

        // Skips: t moves to the child's exit, up to the deepest node holding the next cell.
        const floatw fx = PTV(x, cx + edge), fy = PTV(y, cy + edge), fz = PTV(z, cz + edge);
        const floatw t_next = minw(minw(fx, fy), fz);
        const intw stx = fx == t_next, sty = fy == t_next, stz = fz == t_next;
        const intw nx = cx + (stx & edge), ny = cy + (sty & edge), nz = cz + (stz & edge);
        const intw diff = (cx ^ nx) | (cy ^ ny) | (cz ^ nz);
        const intw high = ilog2w(diff > 0 ? diff : (intw)(1));
        const intw up = (intw)(depth - 1) - high;
        const intw gone = skip & ((up < 0) | ~(t_next <= tmax.v));
        const intw moved = skip & ~gone;
        const intw corner = -((intw)(2) << high);
        tt.v = moved ? t_next : t;
        axis.v = moved ? (stx ? (intw)(0) : sty ? (intw)(1) : (intw)(2)) : axis.v;
        // Back up into an interior node: pop it from the stack.
        const intw pop_m = moved & (up != lev) & (up < leaf_level);
#if defined(__AVX512F__) && !defined(TRACE_NO_GATHER)
        if (lane_bits(pop_m)) {
            node.v = gather_private(stack_v, up * W + lane_id, pop_m, node.v);
            mask.v = gather_global(words, node.v, pop_m, mask.v);
        }
#else
        uint pop = lane_bits(pop_m);
        if (pop) {
            lanes_i upl;
            upl.v = up;
            do {
                const int l = __builtin_ctz(pop);
                pop &= pop - 1;
                node.s[l] = stack_v[upl.s[l] * W + l];
                mask.s[l] = words[node.s[l]];
            } while (pop);
        }
#endif
        level.v = down ? lev + 1 : moved ? up : lev;
        px.v = down ? cx : moved ? (nx & corner) : px.v;
        py.v = down ? cy : moved ? (ny & corner) : py.v;
        pz.v = down ? cz : moved ? (nz & corner) : pz.v;

        // Finished lanes: write their result, start their next ray.
        uint done = lane_bits(is_hit | gone);
        if (done) {
            lanes_i hx, hy, hz;
            hx.v = sx.v < 0 ? (n - 1) - cx : cx;
            hy.v = sy.v < 0 ? (n - 1) - cy : cy;
            hz.v = sz.v < 0 ? (n - 1) - cz : cz;
            const uint hits = lane_bits(is_hit);
            do {
                const int l = __builtin_ctz(done);
                done &= done - 1;
                const int r = ray.s[l];
                if ((hits >> l) & 1) {
                    t_out[r] = tt.s[l];
                    hit_out[r] = (int4)(hx.s[l], hy.s[l], hz.s[l], axis.s[l]);
                } else {
                    t_out[r] = INFINITY;
                    hit_out[r] = (int4)(-1);
                }
                START_LANE(l);
            } while (done);
        }
    }
#undef PTV
#undef START_LANE
}
