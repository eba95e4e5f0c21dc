// The triangle/box tests of the voxelizer, shared by voxelize.cl (which sets the
// voxels) and color_sample.cl (which visits the same voxels again, triangle by
// triangle, to find each voxel's nearest triangle). Both walk a triangle's tiles
// with these functions, so that they agree on every voxel a triangle meets: the
// same expressions, on the same doubles (voxelize.cl describes the per-triangle
// constants, the tiles and the tests).

#include "common.h"

// A triangle's constants as the setup kernel wrote them (voxelize.cl): plane, nine
// edge axes, inner bounds of the (u, v) axes.
typedef struct {
    double plane[4];
    double edge[9][4];
    double inner[3][2];
} Setup;

// ceil and floor to int without PoCL's library calls (common.h).
inline int iceil(double x) {  // for |x| < 2^31
    const int t = (int)x;
    return t + (x > (double)t);
}
inline int ifloor(double x) {
    const int t = (int)x;
    return t - (x < (double)t);
}
inline int4 iceil4(double4 x) {
    const int4 t = __builtin_convertvector(x, int4);
    // A comparison of doubles gives 64-bit lanes, -1 where true.
    return t - __builtin_convertvector(x > __builtin_convertvector(t, double4), int4);
}
inline int4 ifloor4(double4 x) {
    const int4 t = __builtin_convertvector(x, int4);
    return t + __builtin_convertvector(x < __builtin_convertvector(t, double4), int4);
}

// Spread the low LEAF_CODE_BITS = 10 bits of x to every third bit.
#if LEAF_CODE_BITS != 10
#error "spread3 is written for 10-bit leaf coordinates (LEAF_CODE_BITS 10)"
#endif
inline uint spread3(uint x) {
    x &= (1u << LEAF_CODE_BITS) - 1u;
    x = (x | (x << 16)) & 0x030000ffu;
    x = (x | (x << 8)) & 0x0300f00fu;
    x = (x | (x << 4)) & 0x030c30c3u;
    x = (x | (x << 2)) & 0x09249249u;
    return x;
}

// Morton code of the leaf at leaf coordinates (x, y, z) inside the brick.
inline uint leaf_code(int x, int y, int z) {
    return spread3((uint)x) | (spread3((uint)y) << 1) | (spread3((uint)z) << 2);
}

inline Setup load_setup(__global const double *d) {
    Setup s;
    for (int i = 0; i < 4; ++i) s.plane[i] = d[i];
    for (int e = 0; e < 9; ++e) {
        for (int i = 0; i < 4; ++i) s.edge[e][i] = d[4 + 4 * e + i];
    }
    for (int e = 0; e < 3; ++e) {
        s.inner[e][0] = d[40 + 2 * e];
        s.inner[e][1] = d[41 + 2 * e];
    }
    return s;
}

// The tests below combine comparisons with & rather than &&: evaluating all of
// them costs less than the mispredicted branches of short-circuit evaluation.
inline int axis_ok(const double *axis, double a, double b) {
    const double p = axis[0] * a + axis[1] * b;
    return (p >= axis[2]) & (p <= axis[3]);
}

inline int inside_ok(const double *axis, const double *inner, double a, double b) {
    const double p = axis[0] * a + axis[1] * b;
    return (p >= inner[0]) & (p <= inner[1]);
}

// Column (u, v) overlaps the triangle's (u, v) projection (edge axes 0-2).
inline int column_ok(const Setup *s, int u, int v) {
    return axis_ok(s->edge[0], u, v) & axis_ok(s->edge[1], u, v) & axis_ok(s->edge[2], u, v);
}

// Voxel (u, v, w) overlaps the triangle's (v, w) and (w, u) projections (axes 3-8).
inline int side_views_ok(const Setup *s, int u, int v, int w) {
    return axis_ok(s->edge[3], v, w) & axis_ok(s->edge[4], v, w) & axis_ok(s->edge[5], v, w) &
           axis_ok(s->edge[6], w, u) & axis_ok(s->edge[7], w, u) & axis_ok(s->edge[8], w, u);
}

inline int3 to_xyz(int axis, int u, int v, int w) {
    if (axis == 0) return (int3)(w, u, v);
    if (axis == 1) return (int3)(v, w, u);
    return (int3)(u, v, w);
}

// Does the 4x4 square of tile (tu, tv) lie inside (> 0), outside (< 0) or
// across (0) the triangle's (u, v) projection? Along an edge axis the triangle
// spans [lo + max(alpha, 0) + max(beta, 0), hi + min(alpha, 0) + min(beta, 0)],
// the square alpha a + beta b + 4 [min(alpha, 0) + min(beta, 0), max(...)].
inline int tile_side(const Setup *s, int tu, int tv) {
    int side = 1;
    for (int e = 0; e < 3; ++e) {
        const double *a = s->edge[e];
        const double neg = (a[0] < 0 ? a[0] : 0.0) + (a[1] < 0 ? a[1] : 0.0);
        const double pos = (a[0] > 0 ? a[0] : 0.0) + (a[1] > 0 ? a[1] : 0.0);
        const double t_min = a[2] + pos, t_max = a[3] + neg;
        const double p = a[0] * (4.0 * tu) + a[1] * (4.0 * tv);
        const double p_min = p + 4.0 * neg, p_max = p + 4.0 * pos;
        if (p_min > t_max || p_max < t_min) return -1;
        if (p_min < t_min || p_max > t_max) side = 0;
    }
    return side;
}

// The voxels w of column (u, v) that the plane of a non-degenerate triangle touches,
// clipped to its bounding box: (w0, w1), empty when w0 > w1.
inline int2 column_w_range(const Setup *s, __global const int *k, int u, int v) {
    const double shift = s->plane[2] * u + s->plane[3] * v;
    return (int2)(max_i(k[2], iceil(s->plane[0] + shift)), min_i(k[5], ifloor(s->plane[1] + shift)));
}

// Whether column (u, v), which overlaps the triangle's (u, v) projection, lies inside it
// (then every voxel of its plane range meets the triangle).
inline int column_inside(const Setup *s, int u, int v) {
    return inside_ok(s->edge[0], s->inner[0], u, v) & inside_ok(s->edge[1], s->inner[1], u, v) &
           inside_ok(s->edge[2], s->inner[2], u, v);
}

// The plane ranges of the 16 columns of tile (tu, tv) (a tile inside the triangle's
// projection), a row of four columns (u = 4 tu .. 4 tu + 3) at a time: column (4 tu +
// i, 4 tv + b) holds w = lo[b][i] .. hi[b][i], clipped to the bounding box in w.
inline void tile_plane_ranges(const Setup *s, __global const int *k, int tu, int tv, int4 *lo,
                              int4 *hi) {
    const double4 along_u = s->plane[2] * (double4)(4 * tu, 4 * tu + 1, 4 * tu + 2, 4 * tu + 3);
    for (int b = 0; b < 4; ++b) {
        const double4 shift = along_u + s->plane[3] * (double)(4 * tv + b);
        const int4 c = iceil4(s->plane[0] + shift), f = ifloor4(s->plane[1] + shift);
        lo[b] = c > k[2] ? c : (int4)(k[2]);
        hi[b] = f < k[5] ? f : (int4)(k[5]);
    }
}


// The occupied leaves of block blocks[i], in increasing Morton code, written to codes
// and masks from first[i] on; the block's occupancy is cleared and each leaf's word in
// the leaf grid becomes its output position + 1 when `index_leaves`, else 0.
inline void collect_block(__global ulong *leaves, __global ulong *occupancy,
                          __global const uint *blocks, __global const uint *first,
                          __global uint *codes, __global ulong *masks, uint i,
                          int index_leaves) {
    const uint block = blocks[i];
    ulong word = occupancy[block];
    occupancy[block] = 0;
    uint at = first[i];
    while (word) {
        const uint bit = (uint)__builtin_ctzl(word);
        word &= word - 1;
        const uint code = (block << 6) | bit;
        codes[at] = code;
        masks[at] = leaves[code];
        leaves[code] = index_leaves ? (ulong)at + 1 : 0;
        ++at;
    }
}
