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
// * Robustness. 1/d is +-inf for a zero component; a plane through the origin
//   of such an axis gives 0 * inf = NaN, which fmin/fmax ignore and comparisons
//   read as false (the ray lies on that plane: the lower child, in the mirrored
//   frame, holds it). Every advance moves the integer position forward on at
//   least one axis, so the loop ends; a NaN t ends it as a miss.

#define MAX_INTERIOR_LEVELS 22  // interior levels on the stack: depth - 2, depth <= 24

// 2x2x2 block at the corner of a 4x4x4 leaf: bits x + 4y + 16z for x, y, z in {0, 1}.
#define LEAF_BLOCK2 0x330033UL

typedef struct {
    float3 o;    // origin, grid coordinates
    float3 inv;  // 1 / d per axis (+-inf for a zero component)
    int3 mir;    // -1 on the axes where the ray runs towards smaller coordinates, else 0
    int n;       // N = 2^depth
} Ray;

// The t at which the ray crosses, on each axis, the plane of mirrored integer
// coordinate xm (a plane x = N - xm of the file's frame on the mirrored axes).
static inline float3 plane_t(const Ray *r, int3 xm) {
    const int3 x = select(xm, (int3)(r->n) - xm, r->mir);
    return (convert_float3(x) - r->o) * r->inv;
}

typedef struct {
    float t;   // entry parameter of the hit voxel; INFINITY for a miss
    int4 hit;  // (i, j, k, axis) of the hit voxel; axis of the entry face, -1 when
               // the ray starts inside the voxel; all -1 for a miss
} Hit;

static inline Hit miss(void) {
    Hit h;
    h.t = INFINITY;
    h.hit = (int4)(-1);
    return h;
}

// The first set voxel along o + t d, 0 <= t <= t_max (grid coordinates).
static Hit trace_dag(global const uint *restrict words, const int depth, const float3 o,
                     const float3 d, const float t_max) {
    Ray r;
    r.o = o;
    r.inv = 1.0f / d;
    r.mir = r.inv < 0.0f;  // -0.0 gives -inf: mirrored, consistently with its inv
    r.n = 1 << depth;
    const int n = r.n;
    const int mirror_bits = (r.mir.x & 1) | (r.mir.y & 2) | (r.mir.z & 4);

    // Ray / grid box slabs: enter at the last entry plane, leave at the first exit.
    const float3 t_lo = plane_t(&r, (int3)(0));
    const float3 t_hi = plane_t(&r, (int3)(n));
    const float t_enter = fmax(fmax(t_lo.x, t_lo.y), t_lo.z);
    const float t_leave = fmin(fmin(t_hi.x, t_hi.y), t_hi.z);
    float t = fmax(t_enter, 0.0f);
    if (!(t <= t_max) || !(t < t_leave)) {
        return miss();
    }
    int axis = -1;  // the ray starts inside the grid
    if (t_enter >= 0.0f) {
        axis = (t_lo.x == t_enter) ? 0 : (t_lo.y == t_enter) ? 1 : 2;
    }

    const int leaf_level = depth - 2;  // the level of the 4x4x4 leaves
    uint stack[MAX_INTERIOR_LEVELS];    // word index of the node of each interior level
    int level = 0;
    int3 p = (int3)(0);                 // mirrored corner of the current node
    uint node = 0;                      // word index of the current node
    uint mask = 0;                      // child mask of the current (interior) node
    ulong leaf = 0;                     // mask of the current leaf
    if (leaf_level == 0) {
        leaf = (ulong)words[0] | ((ulong)words[1] << 32);
    } else {
        mask = words[0];
    }

    for (;;) {
        const int edge = n >> (level + 1);  // edge of a child, in voxels
        // The child that holds the ray at t: bit a is set when the mid plane is behind.
        const int3 below = plane_t(&r, p + edge) <= t;
        const int3 c = p + (below & edge);  // its mirrored corner
        const int child = ((below.x & 1) | (below.y & 2) | (below.z & 4)) ^ mirror_bits;

        bool occupied;
        if (level < leaf_level) {
            occupied = (mask >> child) & 1u;
        } else {
            // The child's corner in the file's frame, local to the leaf (0..3).
            const int3 q = select(c, (int3)(n - edge) - c, r.mir) & 3;
            const ulong block = (level == leaf_level) ? LEAF_BLOCK2 : 1UL;
            occupied = ((leaf >> (q.x + 4 * q.y + 16 * q.z)) & block) != 0;
        }

        if (occupied) {
            if (level == depth - 1) {  // a set voxel
                Hit h;
                h.t = t;
                h.hit = (int4)(select(c, (int3)(n - 1) - c, r.mir), axis);
                return h;
            }
            if (level < leaf_level) {
                stack[level] = node;
                node = words[node + 1 + popcount(mask & ((1u << child) - 1u))];
                if (level + 1 < leaf_level) {
                    mask = words[node];
                } else {
                    leaf = (ulong)words[node] | ((ulong)words[node + 1] << 32);
                }
            }
            ++level;
            p = c;
            continue;
        }

        // An empty child: skip it. t moves to its exit, the nearest far plane.
        const float3 t_far = plane_t(&r, c + edge);
        const float t_next = fmin(fmin(t_far.x, t_far.y), t_far.z);
        if (!(t_next <= t_max)) {  // beyond t_max (or NaN: a degenerate ray)
            return miss();
        }
        const int3 step = t_far == t_next;  // the axes crossed (several at an edge)
        axis = step.x ? 0 : step.y ? 1 : 2;
        t = t_next;
        const int3 next = c + (step & edge);  // mirrored corner of the next cell
        // The deepest node holding both cells: its edge is above the highest bit
        // in which they differ. Reaching N (bit `depth`) means leaving the grid.
        const int3 diff = c ^ next;
        const int high = 31 - clz(diff.x | diff.y | diff.z);  // >= log2(edge)
        const int up = depth - 1 - high;                       // that node's level
        if (up < 0) {
            return miss();
        }
        if (up != level) {
            level = up;
            if (level < leaf_level) {
                node = stack[level];
                mask = words[node];
            }
        }
        p = next & (int3)(-(2 << high));  // corner of the node of level `up`
    }
}

// One ray per work-item. Rays are packed float triples (n, 3), grid coordinates.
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
    const Hit h = trace_dag(words, depth, vload3(i, origins), vload3(i, directions), t_max[i]);
    t_out[i] = h.t;
    hit_out[i] = h.hit;
}
