// Conservative surface voxelization of triangles into one brick of the grid.
//
// A voxel is set exactly when a triangle intersects its closed box: the
// triangle/box separating-axis test (Akenine-Möller 2001) in the form of
// Schwarz & Seidel 2010: bounding box, the triangle's plane, and the three
// edge normals of each of the triangle's three axis-aligned 2-D projections.
//
// Each triangle has a dominant axis w (the largest component of its normal; for
// a degenerate triangle the longest side of its bounding box) and two others
// u = (w + 1) % 3, v = (w + 2) % 3. The (u, v) plane is cut into tiles of 4x4
// columns, the footprints of the leaves. One work-item handles a run of tiles
// of one tile row of the triangle's bounding box. A tile inside the triangle's
// (u, v) projection is filled from the plane alone: in each column, the voxels w
// the plane touches (at most three, w being dominant). In a tile across the
// projection's edges each column is tested against the (u, v) projection and
// each voxel the plane touches against the (v, w) and (w, u) projections.
//
// Coordinates are grid coordinates (voxel (i, j, k) is the box [i, i+1] x
// [j, j+1] x [k, k+1]), computed on the host in double precision; the kernels
// work in double as well, so a triangle much larger than a voxel, or far from
// the mesh's origin, is tested as exactly as a small one near it. They are the
// whole grid's coordinates, not a brick's, so the same voxel gets the same
// arithmetic whichever brick holds it: the result does not depend on bricks.
//
// The brick is stored leaf by leaf: one 64-bit word per 4x4x4 leaf, indexed by
// the leaf's Morton code inside the brick; voxel (x, y, z) of a leaf is bit
// x + 4 y + 16 z. The first work-item that sets a bit of an empty leaf appends
// that leaf's index to `touched`, so the host reads back only occupied leaves.

#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable

#include "common.h"
#include "voxelize.h"

// Per-triangle constants, TRI_DOUBLES doubles, written by setup_triangles:
//   0..3   plane: w_lo, w_hi, dw/du, dw/dv: the voxels w of column (u, v) that the
//          plane touches are ceil(w_lo + du u + dv v) .. floor(w_hi + du u + dv v)
//   4..39  nine edge axes, four doubles each: alpha, beta, lo, hi. A box whose
//          minimum corner projects to (a, b) overlaps the triangle along that axis
//          when lo <= alpha a + beta b <= hi. Axes 0-2 live in the (u, v) plane,
//          3-5 in the (v, w) plane, 6-8 in the (w, u) plane.
//   40..45 inner bounds of axes 0-2: a column whose square lies inside the
//          triangle's (u, v) projection (in_lo <= alpha u + beta v <= in_hi for
//          all three) meets the triangle in every voxel its plane range holds.
// Per-triangle ints, TRI_INTS of them, from the host: u_min, v_min, w_min, u_max,
// v_max, w_max (voxel index ranges, clipped to the brick), w axis (0, 1, 2 = x, y,
// z), degenerate (1 when the triangle is too thin for a reliable plane: it is
// then voxelized as the segment it nearly is, by bounding box and edge axes).
// (TRI_DOUBLES and TRI_INTS come from the host with -D: svdag_opencl/constants.py.)

// --------------------------------------------------------------------- set-up

inline double3 permute(double3 p, int w) {
    // (u, v, w) components of p.
    if (w == 0) return (double3)(p.y, p.z, p.x);
    if (w == 1) return (double3)(p.z, p.x, p.y);
    return p;
}

// One work-item per triangle: tri is (n, 9) doubles, vertex-major.
__kernel void setup_triangles(__global const double *tri,
                              __global const int *tri_i,
                              __global double *tri_d,
                              uint n) {
    const uint t = get_global_id(0);
    if (t >= n) return;
    __global const double *p = tri + (size_t)t * 9;
    const int w_axis = tri_i[(size_t)t * TRI_INTS + 6];
    const bool degenerate = tri_i[(size_t)t * TRI_INTS + 7] != 0;
    // Vertices in (u, v, w) order: .x = u, .y = v, .z = w.
    double3 vert[3];
    for (int i = 0; i < 3; ++i) {
        vert[i] = permute((double3)(p[3 * i], p[3 * i + 1], p[3 * i + 2]), w_axis);
    }
    __global double *out = tri_d + (size_t)t * TRI_DOUBLES;

    // Plane n . x = d, oriented so that n_w > 0. A box at (u, v, w) touches it when
    // n_u u + n_v v + n_w w + min(n_u, 0) + min(n_v, 0) <= d and
    // n_u u + n_v v + n_w (w + 1) + max(n_u, 0) + max(n_v, 0) >= d.
    if (degenerate) {
        out[0] = out[1] = out[2] = out[3] = 0.0;
    } else {
        double3 n = normalize(cross(vert[1] - vert[0], vert[2] - vert[0]));
        if (n.z < 0) n = -n;
        const double d = dot(n, vert[0]);
        out[0] = (d - fmax(n.x, 0.0) - fmax(n.y, 0.0)) / n.z - 1.0;
        out[1] = (d - fmin(n.x, 0.0) - fmin(n.y, 0.0)) / n.z;
        out[2] = -n.x / n.z;
        out[3] = -n.y / n.z;
    }

    // Edge axes of the three projections. In the plane of coordinates (a, b) the
    // axis of edge e is its normal (-e_b, e_a) (unit length); the triangle spans
    // [t_min, t_max] along it (the edge's ends project alike, the third vertex
    // elsewhere), the unit square at (a, b) spans alpha a + beta b plus
    // [min(alpha, 0) + min(beta, 0), max(alpha, 0) + max(beta, 0)].
    for (int plane = 0; plane < 3; ++plane) {
        for (int e = 0; e < 3; ++e) {
            const double3 s = vert[e], q = vert[(e + 1) % 3], o = vert[(e + 2) % 3];
            double2 sa, qa, oa;  // the three points in the plane's (a, b) coordinates
            if (plane == 0) { sa = s.xy; qa = q.xy; oa = o.xy; }            // (u, v)
            else if (plane == 1) { sa = s.yz; qa = q.yz; oa = o.yz; }       // (v, w)
            else { sa = s.zx; qa = q.zx; oa = o.zx; }                       // (w, u)
            const double2 edge = qa - sa;
            double2 axis = (double2)(-edge.y, edge.x);
            const double len = length(axis);
            axis = len > 0 ? axis / len : (double2)(0.0, 0.0);
            const double pe = dot(axis, sa), po = dot(axis, oa);
            __global double *a = out + 4 + 4 * (3 * plane + e);
            a[0] = axis.x;
            a[1] = axis.y;
            a[2] = fmin(pe, po) - fmax(axis.x, 0.0) - fmax(axis.y, 0.0);
            a[3] = fmax(pe, po) - fmin(axis.x, 0.0) - fmin(axis.y, 0.0);
            if (plane == 0) {
                out[40 + 2 * e] = fmin(pe, po) - fmin(axis.x, 0.0) - fmin(axis.y, 0.0);
                out[41 + 2 * e] = fmax(pe, po) - fmax(axis.x, 0.0) - fmax(axis.y, 0.0);
            }
        }
    }
}

// ------------------------------------------------------------------ voxelize

// Where a brick's bits go: its leaf grid; its occupancy, one bit per leaf, a
// 64-bit word per block of 64 leaves (consecutive Morton codes: a 4x4x4 cube of
// leaves); the list of blocks touched so far; the brick's minimum corner in
// leaves (coordinates here are global).
typedef struct {
    __global ulong *leaves;
    __global ulong *occupancy;
    __global uint *touched;
    __global uint *touched_count;
    uint capacity;
    int3 origin;
} Target;

// OR bits into the leaf at global leaf coordinates `leaf`. The first writer to
// an empty leaf marks it in the occupancy; the first to mark a block lists it.
inline void flush_leaf(const Target *out, int3 leaf, ulong bits) {
    const int3 at = leaf - out->origin;
    const uint code = leaf_code(at.x, at.y, at.z);
    const ulong old = __atomic_fetch_or(&out->leaves[code], bits, __ATOMIC_RELAXED);
    if (old != 0) return;
    const ulong was = __atomic_fetch_or(&out->occupancy[code >> 6], (ulong)1 << (code & 63),
                                        __ATOMIC_RELAXED);
    if (was != 0) return;
    const uint slot = counter_next(out->touched_count);
    if (slot < out->capacity) out->touched[slot] = code >> 6;
}

// A leaf being filled by one work-item: its global coordinates (in leaves) and the
// bits gathered so far, written with one atomic OR when the work-item moves on to
// another leaf.
typedef struct {
    int3 xyz;
    ulong bits;
} Pending;

inline void pending_flush(Pending *p, const Target *out) {
    if (p->bits) flush_leaf(out, p->xyz, p->bits);
    p->bits = 0;
}

inline void pending_set(Pending *p, int3 voxel, const Target *out) {
    const int3 leaf = voxel >> 2;
    if (leaf.x != p->xyz.x || leaf.y != p->xyz.y || leaf.z != p->xyz.z) {
        pending_flush(p, out);
        p->xyz = leaf;
    }
    const int3 q = voxel & 3;
    p->bits |= (ulong)1 << LEAF_BIT(q.x, q.y, q.z);
}

// Every voxel of column (u, v) that meets the triangle, tested one by one.
inline void column_voxels(const Setup *s, __global const int *k, int u, int v, Pending *p,
                          const Target *out) {
    if (!column_ok(s, u, v)) return;
    const bool degenerate = k[7] != 0;
    const bool inside = !degenerate && column_inside(s, u, v);
    const int2 range = degenerate ? (int2)(k[2], k[5]) : column_w_range(s, k, u, v);
    for (int w = range.x; w <= range.y; ++w) {
        if (!inside && !side_views_ok(s, u, v, w)) continue;
        pending_set(p, to_xyz(k[6], u, v, w), out);
    }
}

// The 4-bit runs along w of four columns, spread to their bit positions in a
// leaf column: stride 1 when w is x, 4 when w is y, 16 when w is z.
inline ulong4 spread_runs(uint4 run, int axis) {
    const ulong4 r = __builtin_convertvector(run, ulong4);
    if (axis == 0) return r;
    if (axis == 1) return (r & 1) | ((r & 2) << 3) | ((r & 4) << 6) | ((r & 8) << 9);
    return (r & 1) | ((r & 2) << 15) | ((r & 4) << 30) | ((r & 8) << 45);
}

// Bit, at w = 0, of the leaf-local columns (a, b) = (0..3, b).
inline ulong4 column_bits(int axis, int b) {
    if (axis == 0) return (ulong4)(0, 4, 8, 12) + 16 * b;   // x = w, y = u, z = v
    if (axis == 1) return (ulong4)(0, 16, 32, 48) + b;      // x = v, y = w, z = u
    return (ulong4)(0, 1, 2, 3) + 4 * b;                    // x = u, y = v, z = w
}

// All voxels of a tile inside the triangle's projection: in each of its 16
// columns those the plane touches, w = ceil(w_lo + du u + dv v) .. floor(w_hi +
// du u + dv v), gathered leaf by leaf along w as 4-bit runs, a row of four
// columns at a time.
inline void inside_tile(const Setup *s, __global const int *k, int tu, int tv,
                        const Target *out) {
    const int axis = k[6];
    int4 lo[4], hi[4];
    tile_plane_ranges(s, k, tu, tv, lo, hi);
    int4 low = (int4)(INT_MAX), high = (int4)(INT_MIN);
    for (int b = 0; b < 4; ++b) {
        const int4 some = lo[b] <= hi[b];
        low = some && lo[b] < low ? lo[b] : low;
        high = some && hi[b] > high ? hi[b] : high;
    }
    const int w_min = min_i(min_i(low.x, low.y), min_i(low.z, low.w));
    const int w_max = max_i(max_i(high.x, high.y), max_i(high.z, high.w));
    if (w_min > w_max) return;
    for (int leaf_w = w_min >> 2; leaf_w <= w_max >> 2; ++leaf_w) {
        const int base = 4 * leaf_w;
        ulong4 bits = (ulong4)(0);
        for (int b = 0; b < 4; ++b) {
            const int4 l = (lo[b] > base ? lo[b] : (int4)(base)) - base;
            const int4 h = (hi[b] < base + 3 ? hi[b] : (int4)(base + 3)) - base;
            const int4 some = l <= h;
            // Where some is false, l or h may be out of 0..3: the run is masked off.
            const uint4 lc = __builtin_convertvector(l & 3, uint4);
            const uint4 hc = __builtin_convertvector(h & 3, uint4);
            const uint4 run =
                ((uint4)(2) << hc) - ((uint4)(1) << lc) & __builtin_convertvector(some, uint4);
            bits |= spread_runs(run, axis) << column_bits(axis, b);
        }
        const ulong all = bits.x | bits.y | bits.z | bits.w;
        if (all) flush_leaf(out, to_xyz(axis, tu, tv, leaf_w), all);
    }
}

// The leaves along w that one tile can touch: the plane's w varies by at most 3
// per column step (|dw/du|, |dw/dv| <= 1, w being dominant) and its slab is at
// most 3 voxels thick, so a tile's voxels span at most 10 values of w.
#define TILE_LEAVES 4

// A tile across the edges of the triangle's (u, v) projection, column by column
// and voxel by voxel, its bits gathered per leaf along w and written once each.
inline void border_tile(const Setup *s, __global const int *k, int tu, int tv,
                        const Target *out) {
    const int axis = k[6];
    const int u_first = max_i(4 * tu, k[0]), u_last = min_i(4 * tu + 3, k[3]);
    const int v_first = max_i(4 * tv, k[1]), v_last = min_i(4 * tv + 3, k[4]);
    // Lowest w the plane reaches in the tile: the minimum of a linear function,
    // at one of the corner columns.
    double lowest = INFINITY;
    for (int c = 0; c < 4; ++c) {
        const int u = (c & 1) ? u_last : u_first, v = (c & 2) ? v_last : v_first;
        lowest = min_d(lowest, s->plane[0] + s->plane[2] * u + s->plane[3] * v);
    }
    const int base = max_i(k[2], iceil(lowest)) >> 2;
    ulong acc[TILE_LEAVES] = {0, 0, 0, 0};
    for (int v = v_first; v <= v_last; ++v) {
        for (int u = u_first; u <= u_last; ++u) {
            if (!column_ok(s, u, v)) continue;
            const bool inside = column_inside(s, u, v);
            const int2 range = column_w_range(s, k, u, v);
            for (int w = range.x; w <= range.y; ++w) {
                if (!inside && !side_views_ok(s, u, v, w)) continue;
                const int3 q = to_xyz(axis, u & 3, v & 3, w & 3);
                const ulong bit = (ulong)1 << LEAF_BIT(q.x, q.y, q.z);
                const int slot = (w >> 2) - base;
                if (slot >= 0 && slot < TILE_LEAVES) {
                    acc[slot] |= bit;
                } else {  // not expected (see TILE_LEAVES); still correct
                    flush_leaf(out, to_xyz(axis, tu, tv, w >> 2), bit);
                }
            }
        }
    }
    for (int i = 0; i < TILE_LEAVES; ++i) {
        if (acc[i]) flush_leaf(out, to_xyz(axis, tu, tv, base + i), acc[i]);
    }
}

// One work-item per segment of a row of tiles: a tile is the 4x4 columns of one
// leaf's footprint in the (u, v) plane. Triangle t owns the work-items
// first[t] .. first[t + 1] - 1: per tile row of its clipped bounding box,
// ceil(tiles in the row / segment) segments of at most `segment` tiles. Tiles
// inside the triangle's projection are filled from the plane alone; tiles across
// its edges column by column, voxel by voxel. Each leaf a tile touches is
// written with one atomic OR (degenerate triangles: once per change of leaf).
__kernel void voxelize_tiles(__global const double *tri_d,
                             __global const int *tri_i,
                             __global const uint *first,
                             uint n_tri,
                             int segment,
                             int4 brick,
                             __global ulong *leaves,
                             __global ulong *occupancy,
                             __global uint *touched,
                             __global uint *touched_count,
                             uint touched_capacity) {
    const Target out = {leaves, occupancy, touched, touched_count, touched_capacity,
                          brick.xyz >> 2};
    const uint item = get_global_id(0);
    if (item >= first[n_tri]) return;
    // The triangle: the last t with first[t] <= item.
    uint lo = 0, hi = n_tri;
    while (hi - lo > 1) {
        const uint mid = (lo + hi) / 2;
        if (first[mid] <= item) lo = mid; else hi = mid;
    }
    const uint t = lo;
    __global const int *k = tri_i + (size_t)t * TRI_INTS;
    const int tu0 = k[0] >> 2, tu1 = k[3] >> 2;
    const int per_row = (tu1 - tu0 + segment) / segment;
    const int j = (int)(item - first[t]);
    const int tv = (k[1] >> 2) + j / per_row;
    const int tu_first = tu0 + (j % per_row) * segment;
    const int tu_last = min_i(tu_first + segment - 1, tu1);

    const Setup s = load_setup(tri_d + (size_t)t * TRI_DOUBLES);
    const bool degenerate = k[7] != 0;
    const int v_first = max_i(4 * tv, k[1]), v_last = min_i(4 * tv + 3, k[4]);
    Pending p = {(int3)(-1, -1, -1), 0};
    for (int tu = tu_first; tu <= tu_last; ++tu) {
        const int side = tile_side(&s, tu, tv);
        if (side < 0) continue;
        if (!degenerate) {
            if (side > 0) {
                inside_tile(&s, k, tu, tv, &out);
            } else {
                border_tile(&s, k, tu, tv, &out);
            }
            continue;
        }
        // A degenerate triangle: every w of its bounding box, column by column.
        const int u_first = max_i(4 * tu, k[0]), u_last = min_i(4 * tu + 3, k[3]);
        for (int v = v_first; v <= v_last; ++v) {
            for (int u = u_first; u <= u_last; ++u) column_voxels(&s, k, u, v, &p, &out);
        }
    }
    pending_flush(&p, &out);
}

// ------------------------------------------------------------------ read back

// The number of occupied leaves of each touched block (blocks sorted by the host).
__kernel void block_counts(__global const ulong *occupancy,
                           __global const uint *blocks,
                           __global uint *counts,
                           uint n) {
    const uint i = get_global_id(0);
    if (i >= n) return;
    counts[i] = (uint)__builtin_popcountl(occupancy[blocks[i]]);
}

// The occupied leaves of each block, in increasing Morton code, at first[i] ..
// first[i] + counts[i] - 1 of codes and masks; the leaves and the occupancy are
// cleared for the next brick. Blocks sorted, so the output is sorted.
__kernel void collect_blocks(__global ulong *leaves,
                             __global ulong *occupancy,
                             __global const uint *blocks,
                             __global const uint *first,
                             __global uint *codes,
                             __global ulong *masks,
                             uint n) {
    const uint i = get_global_id(0);
    if (i >= n) return;
    collect_block(leaves, occupancy, blocks, first, codes, masks, i, 0);
}
