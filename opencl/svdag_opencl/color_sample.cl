// The colours of the set voxels of one brick (issue 14's rule, docs/format.md
// "Colours"): a voxel takes the colour of the triangle, among those that meet its
// box, whose point nearest to the voxel's centre is nearest; at that point, the
// material's base colour factor x its texture sampled bilinearly at the
// interpolated UV x the interpolated vertex colour, in linear RGB, encoded to
// 8-bit sRGB. Alpha plays no part.
//
// Runs after voxelize.cl has filled the brick, in four steps:
//
// 1. collect_blocks_indexed (in place of voxelize.cl's collect_blocks): the set
//    leaves in increasing Morton code, and in the leaf grid, for set leaf i, the
//    value i + 1 (0: not set), so that a voxel finds its place among the brick's
//    set voxels: leaf i's voxels are base[i] .. base[i] + popcount(mask[i]) - 1,
//    in increasing bit x + 4 y + 16 z (the depth-first order, svdag.voxel_order).
// 2. nearest_triangles: voxelize.cl's walk again (voxelize.h), one work-item per
//    segment of a tile row of a triangle, visiting every voxel the triangle meets.
//    For each set voxel it computes the squared distance d from the voxel's centre
//    to the triangle (in double, rounded to float) and keeps, with one 64-bit atomic
//    minimum, the smallest key (bits of d) << 32 | triangle: the nearest triangle,
//    ties to the lower triangle index (the brick's triangles are in the mesh's order).
// 3. shade_leaves: one work-item per set leaf, the colour of each of its voxels at
//    the chosen triangle's nearest point. A set voxel no triangle visited (the walk
//    is the voxelizer's, so none is expected) is listed for
// 4. nearest_fallback and shade_listed: the nearest of all the brick's triangles
//    whose bounding box meets the voxel's box, then its colour.
//
// Grid coordinates as in voxelize.cl (voxel (i, j, k) is [i, i+1] x [j, j+1] x
// [k, k+1]; its centre (i, j, k) + 0.5), in double. Per-triangle data, by the
// brick's triangle index t: vertices tri[9 t ..] (grid coordinates, vertex-major),
// material tri_material[t], UVs tri_uv[6 t ..] (u0, v0, u1, v1, u2, v2; v up, the
// image's top row at v = 1), vertex colours tri_rgb[9 t ..] (linear RGB, vertex-major).
// Per material m: factor mat_rgb[3 m ..] (linear RGB), texture mat_texture[m] (-1:
// none). Per texture x: tex_info[TEX_INFO_INTS x ..] = first texel, width, height,
// wrap along u, wrap along v (COLOR_WRAP_*); texels are RGBA8 words (r in the low
// byte), row by row from the image's top. srgb_to_linear[256]: the linear value of
// each 8-bit sRGB code; srgb_steps[255]: the linear value at which code c + 1 starts
// (the 8-bit code of a linear value is the number of steps at or below it);
// srgb_start[SRGB_START_BINS]: the code of each value b / SRGB_START_BINS.

#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable

#include "common.h"
#include "voxelize.h"

#define NO_KEY 0xffffffffffffffffUL

// dot and cross products with plain operators (PoCL calls its builtins: common.h).
inline double dot3(double3 a, double3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline double3 cross3(double3 a, double3 b) {
    return (double3)(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}

// ------------------------------------------------------------------ geometry

// The point of triangle (a, b, c) nearest to the origin, as weights (wa, wb, wc) of
// its vertices (sum 1), for a triangle of non-zero area. The origin's projections on
// the edges (the dot products d1..d6) say which Voronoi region of the triangle it lies
// in: a vertex's, an edge's, or the face's.
inline double3 nearest_on_face(double3 a, double3 b, double3 c) {
    const double3 ab = b - a, ac = c - a;
    const double d1 = -dot3(ab, a), d2 = -dot3(ac, a);  // ab.(p - a), ac.(p - a), p = 0
    if (d1 <= 0.0 && d2 <= 0.0) return (double3)(1.0, 0.0, 0.0);
    const double d3 = -dot3(ab, b), d4 = -dot3(ac, b);
    if (d3 >= 0.0 && d4 <= d3) return (double3)(0.0, 1.0, 0.0);
    const double d5 = -dot3(ab, c), d6 = -dot3(ac, c);
    if (d6 >= 0.0 && d5 <= d6) return (double3)(0.0, 0.0, 1.0);
    // Twice the signed areas of the sub-triangles (p', b, c), (a, p', c), (a, b, p'),
    // p' the origin's projection on the plane, over |ab x ac|: its barycentrics.
    const double vc = d1 * d4 - d3 * d2;
    if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {
        const double t = d1 / (d1 - d3);
        return (double3)(1.0 - t, t, 0.0);
    }
    const double vb = d5 * d2 - d1 * d6;
    if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {
        const double t = d2 / (d2 - d6);
        return (double3)(1.0 - t, 0.0, t);
    }
    const double va = d3 * d6 - d5 * d4;
    if (va <= 0.0 && d4 - d3 >= 0.0 && d5 - d6 >= 0.0) {
        const double t = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (double3)(0.0, 1.0 - t, t);
    }
    const double sum = va + vb + vc;
    return (double3)(va / sum, vb / sum, vc / sum);
}

// The point of segment (a, b) nearest to the origin: the weight of b.
inline double nearest_on_segment(double3 a, double3 b) {
    const double3 ab = b - a;
    const double len2 = dot3(ab, ab);
    if (!(len2 > 0.0)) return 0.0;
    const double t = -dot3(a, ab) / len2;
    return t < 0.0 ? 0.0 : (t > 1.0 ? 1.0 : t);
}

inline double3 mix3(double3 w, double3 a, double3 b, double3 c) {
    return w.x * a + w.y * b + w.z * c;
}

// The weights of the point of triangle (a, b, c) nearest to the origin; a
// triangle of zero area (a segment or a point): the nearest point of its three sides.
inline double3 nearest_weights(double3 a, double3 b, double3 c) {
    const double3 n = cross3(b - a, c - a);
    if (dot3(n, n) > 0.0) return nearest_on_face(a, b, c);
    const double tab = nearest_on_segment(a, b), tbc = nearest_on_segment(b, c),
                 tca = nearest_on_segment(c, a);
    const double3 sides[3] = {(double3)(1.0 - tab, tab, 0.0), (double3)(0.0, 1.0 - tbc, tbc),
                              (double3)(tca, 0.0, 1.0 - tca)};
    double3 best = sides[0];
    double best_d = INFINITY;
    for (int e = 0; e < 3; ++e) {
        const double3 q = mix3(sides[e], a, b, c);
        const double d = dot3(q, q);
        if (d < best_d) {
            best_d = d;
            best = sides[e];
        }
    }
    return best;
}

// Triangle t's vertices relative to the point p.
inline void triangle_at(__global const double *tri, uint t, double3 p, double3 *v) {
    __global const double *q = tri + (size_t)t * 9;
    for (int i = 0; i < 3; ++i) v[i] = (double3)(q[3 * i], q[3 * i + 1], q[3 * i + 2]) - p;
}

inline double3 voxel_centre(int3 voxel) {
    return (double3)((double)voxel.x + 0.5, (double)voxel.y + 0.5, (double)voxel.z + 0.5);
}

// The key of triangle t at the voxel: (the squared distance from the voxel's centre
// to the triangle, as a float's bits: for non-negative floats their order) << 32 | t.
inline ulong nearest_key_of(double3 a, double3 b, double3 c, uint t) {
    const double3 q = mix3(nearest_weights(a, b, c), a, b, c);
    return ((ulong)as_uint((float)dot3(q, q)) << 32) | t;
}

inline ulong nearest_key(__global const double *tri, uint t, int3 voxel) {
    double3 v[3];
    triangle_at(tri, t, voxel_centre(voxel), v);
    return nearest_key_of(v[0], v[1], v[2], t);
}

// ------------------------------------------------------------ 1. set leaves

// As voxelize.cl's collect_blocks, but the leaf grid keeps, for set leaf i, i + 1
// (cleared by clear_leaves once the colours are done).
__kernel void collect_blocks_indexed(__global ulong *leaves,
                                     __global ulong *occupancy,
                                     __global const uint *blocks,
                                     __global const uint *first,
                                     __global uint *codes,
                                     __global ulong *masks,
                                     uint n) {
    const uint i = get_global_id(0);
    if (i >= n) return;
    collect_block(leaves, occupancy, blocks, first, codes, masks, i, 1);
}

__kernel void clear_leaves(__global ulong *leaves, __global const uint *codes, uint n) {
    const uint i = get_global_id(0);
    if (i < n) leaves[codes[i]] = 0;
}

// ------------------------------------------------------ 2. nearest triangles

// One work-item's walk: where the brick's voxels keep their nearest triangle, the
// triangle it walks (its index and vertices), and the last leaf it looked up (the
// voxels of a column and of the next columns mostly share leaves).
typedef struct {
    __global const ulong *leaves;  // set leaf i + 1 by leaf code, 0 elsewhere
    __global const ulong *masks;
    __global const uint *base;
    __global ulong *keys;          // one per set voxel of the brick
    int3 origin;                   // the brick's minimum corner, in leaves
    uint t;
    double3 v[3];
    double3 normal;                // the triangle's unit normal (0 for no area), and
    double offset;                 // normal . v[0]: its plane, for a lower bound
    int3 leaf;                     // the last leaf looked up (global, in leaves)
    ulong mask;                    // its mask (0: not set)
    uint base_slot;                // the slot of its first set voxel
} Walk;

inline void walk_leaf(Walk *w, int3 leaf) {
    w->leaf = leaf;
    const int3 at = leaf - w->origin;
    const ulong entry = w->leaves[leaf_code(at.x, at.y, at.z)];
    w->mask = entry == 0 ? 0 : w->masks[entry - 1];
    w->base_slot = entry == 0 ? 0 : w->base[entry - 1];
}

// Keep the walk's triangle for the voxel (global coordinates) if it is the nearest so far.
inline void offer(Walk *w, int3 voxel) {
    const int3 leaf = voxel >> 2;
    if (leaf.x != w->leaf.x || leaf.y != w->leaf.y || leaf.z != w->leaf.z) walk_leaf(w, leaf);
    const int3 q = voxel & 3;
    const uint bit = LEAF_BIT(q.x, q.y, q.z);
    if (((w->mask >> bit) & 1) == 0) return;  // (the walk is the voxelizer's: not expected)
    const uint slot = w->base_slot + (uint)__builtin_popcountl(w->mask & (((ulong)1 << bit) - 1));
    const double3 p = voxel_centre(voxel);
    // The voxel's best key so far (it only decreases). The squared distance to the
    // plane bounds the distance to the triangle from below: a triangle whose bound
    // exceeds the best distance by more than the float keys' and the doubles' rounding
    // cannot be nearer, nor tie, and is skipped unchanged by the order of the walks.
    const ulong best = __atomic_load_n(&w->keys[slot], __ATOMIC_RELAXED);
    const double plane = dot3(w->normal, p) - w->offset;
    const double bound = (double)as_float((uint)(best >> 32));  // NaN while none: no skip
    if (plane * plane > bound * (1.0 + 1e-6) + 1e-12) return;
    const ulong key = nearest_key_of(w->v[0] - p, w->v[1] - p, w->v[2] - p, w->t);
    if (key < best) __atomic_fetch_min(&w->keys[slot], key, __ATOMIC_RELAXED);
}

// A tile inside the triangle's (u, v) projection: every voxel of each column's plane
// range (voxelize.cl's inside_tile, voxel by voxel).
inline void offer_inside_tile(Walk *s, const Setup *st, __global const int *k, int tu, int tv) {
    int4 lo[4], hi[4];
    tile_plane_ranges(st, k, tu, tv, lo, hi);
    for (int b = 0; b < 4; ++b) {
        const int l[4] = {lo[b].x, lo[b].y, lo[b].z, lo[b].w};
        const int h[4] = {hi[b].x, hi[b].y, hi[b].z, hi[b].w};
        for (int i = 0; i < 4; ++i) {
            for (int w = l[i]; w <= h[i]; ++w) offer(s, to_xyz(k[6], 4 * tu + i, 4 * tv + b, w));
        }
    }
}

// A tile across the projection's edges, or any tile of a degenerate triangle,
// column by column and voxel by voxel (voxelize.cl's border_tile and column_voxels).
inline void offer_columns(Walk *s, const Setup *st, __global const int *k, int tu, int tv) {
    const bool degenerate = k[7] != 0;
    const int u_first = max_i(4 * tu, k[0]), u_last = min_i(4 * tu + 3, k[3]);
    const int v_first = max_i(4 * tv, k[1]), v_last = min_i(4 * tv + 3, k[4]);
    for (int v = v_first; v <= v_last; ++v) {
        for (int u = u_first; u <= u_last; ++u) {
            if (!column_ok(st, u, v)) continue;
            const bool inside = !degenerate && column_inside(st, u, v);
            const int2 range = degenerate ? (int2)(k[2], k[5]) : column_w_range(st, k, u, v);
            for (int w = range.x; w <= range.y; ++w) {
                if (!inside && !side_views_ok(st, u, v, w)) continue;
                offer(s, to_xyz(k[6], u, v, w));
            }
        }
    }
}

// The work-items of voxelize.cl's voxelize_tiles (same arguments, same split).
__kernel void nearest_triangles(__global const double *tri_d,
                                __global const int *tri_i,
                                __global const uint *first,
                                uint n_tri,
                                int segment,
                                int4 brick,
                                __global const double *tri,
                                __global const ulong *leaves,
                                __global const ulong *masks,
                                __global const uint *base,
                                __global ulong *keys) {
    const uint item = get_global_id(0);
    if (item >= first[n_tri]) return;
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
    const Setup st = load_setup(tri_d + (size_t)t * TRI_DOUBLES);
    Walk s = {leaves, masks, base, keys, brick.xyz >> 2, t};
    triangle_at(tri, t, (double3)(0.0, 0.0, 0.0), s.v);
    const double3 n = cross3(s.v[1] - s.v[0], s.v[2] - s.v[0]);
    const double len = sqrt(dot3(n, n));
    s.normal = len > 0.0 ? n / len : (double3)(0.0, 0.0, 0.0);
    s.offset = dot3(s.normal, s.v[0]);
    walk_leaf(&s, brick.xyz >> 2);
    const bool degenerate = k[7] != 0;
    for (int tu = tu_first; tu <= tu_last; ++tu) {
        const int side = tile_side(&st, tu, tv);
        if (side < 0) continue;
        if (!degenerate && side > 0) {
            offer_inside_tile(&s, &st, k, tu, tv);
        } else {
            offer_columns(&s, &st, k, tu, tv);
        }
    }
}

// ------------------------------------------------------------------ 3. colour

// What shading reads: the brick's triangles' attributes, the materials, the textures.
typedef struct {
    __global const double *tri;
    __global const int *tri_material;
    __global const float *tri_uv;
    __global const float *tri_rgb;
    __global const double *mat_rgb;
    __global const int *mat_texture;
    __global const int *tex_info;
    __global const uint *texels;
    __global const double *srgb_to_linear;
    __global const double *srgb_steps;
    __global const uchar *srgb_start;
    uint flags;  // COLOR_HAS_UV | COLOR_HAS_RGB: whether tri_uv, tri_rgb hold data
} Scene;

// floor(x) as an integer, |x| < 2^62.
inline long lfloor(double x) {
    const long t = (long)x;
    return t - (x < (double)t);
}

// The two texels (i, i + 1) that a texel coordinate f (texel centres at integers) lies
// between, along an axis n texels long, by the sampler's wrap mode (OpenGL's: repeat
// modulo n, clamp to the edge, mirror with period 2 n), and f's fraction past i.
inline int2 texel_pair(double f, int n, int mode, double *frac) {
    const long i = lfloor(f);
    *frac = f - (double)i;
    if (mode == COLOR_WRAP_CLAMP) {
        const long lo = i < 0 ? 0 : (i >= n ? n - 1 : i);
        const long hi = i + 1 < 0 ? 0 : (i + 1 >= n ? n - 1 : i + 1);
        return (int2)((int)lo, (int)hi);
    }
    if (i >= 0 && i + 1 < n) return (int2)((int)i, (int)i + 1);  // inside: every mode alike
    const long period = mode == COLOR_WRAP_MIRROR ? 2 * (long)n : (long)n;
    long a = i % period;
    a = a < 0 ? a + period : a;
    const long b = a + 1 == period ? 0 : a + 1;
    if (mode == COLOR_WRAP_REPEAT) return (int2)((int)a, (int)b);
    return (int2)((int)(a < n ? a : period - 1 - a), (int)(b < n ? b : period - 1 - b));
}

inline double3 texel(const Scene *sc, __global const int *info, int x, int y) {
    const uint px = sc->texels[(size_t)info[0] + (size_t)y * (size_t)info[1] + (size_t)x];
    return (double3)(sc->srgb_to_linear[px & 255], sc->srgb_to_linear[(px >> 8) & 255],
                     sc->srgb_to_linear[(px >> 16) & 255]);
}

// Texture x at (u, v), bilinearly between the four nearest texel centres (texel (i, j)
// has its centre at u = (i + 0.5) / width, v = 1 - (j + 0.5) / height), in linear RGB.
inline double3 sample_texture(const Scene *sc, int x, double u, double v) {
    __global const int *info = sc->tex_info + (size_t)x * TEX_INFO_INTS;
    double ax, ay;
    const int2 i = texel_pair(u * info[1] - 0.5, info[1], info[3], &ax);
    const int2 j = texel_pair((1.0 - v) * info[2] - 0.5, info[2], info[4], &ay);
    const double3 top = (1.0 - ax) * texel(sc, info, i.x, j.x) + ax * texel(sc, info, i.y, j.x);
    const double3 bottom =
        (1.0 - ax) * texel(sc, info, i.x, j.y) + ax * texel(sc, info, i.y, j.y);
    return (1.0 - ay) * top + ay * bottom;
}

// The 8-bit sRGB code of a linear value: the number of steps at or below it (below 0
// or NaN: 0; 1 and above: 255). srgb_start[b] is the code at b / SRGB_START_BINS;
// steps are further apart than a bin, so at most one more step lies in x's bin.
inline uchar encode_srgb(const Scene *sc, double x) {
    if (!(x > 0.0)) return 0;
    if (x >= 1.0) return 255;
    uint c = sc->srgb_start[(int)(x * SRGB_START_BINS)];
    while (c < 255 && sc->srgb_steps[c] <= x) ++c;
    return (uchar)c;
}

// The colour of triangle t at its point nearest to the voxel's centre.
inline void shade(const Scene *sc, uint t, int3 voxel, __global uchar *out) {
    double3 v[3];
    triangle_at(sc->tri, t, voxel_centre(voxel), v);
    const double3 w = nearest_weights(v[0], v[1], v[2]);
    const int m = sc->tri_material[t];
    __global const double *f = sc->mat_rgb + (size_t)m * 3;
    double3 rgb = (double3)(f[0], f[1], f[2]);
    if (sc->flags & COLOR_HAS_RGB) {
        __global const float *c = sc->tri_rgb + (size_t)t * 9;
        rgb *= mix3(w, (double3)(c[0], c[1], c[2]), (double3)(c[3], c[4], c[5]),
                    (double3)(c[6], c[7], c[8]));
    }
    const int x = sc->mat_texture[m];
    if (x >= 0 && (sc->flags & COLOR_HAS_UV)) {
        __global const float *uv = sc->tri_uv + (size_t)t * 6;
        const double u = w.x * uv[0] + w.y * uv[2] + w.z * uv[4];
        const double vv = w.x * uv[1] + w.y * uv[3] + w.z * uv[5];
        rgb *= sample_texture(sc, x, u, vv);
    }
    out[0] = encode_srgb(sc, rgb.x);
    out[1] = encode_srgb(sc, rgb.y);
    out[2] = encode_srgb(sc, rgb.z);
}

// Voxel coordinates (x, y, z) of a leaf code inside the brick: every third bit.
inline uint compact3(uint x) {
    x &= 0x09249249u;
    x = (x | (x >> 2)) & 0x030c30c3u;
    x = (x | (x >> 4)) & 0x0300f00fu;
    x = (x | (x >> 8)) & 0x030000ffu;
    x = (x | (x >> 16)) & 0x000003ffu;
    return x;
}

// One work-item per set leaf: the colours of its voxels, at rgb[3 (base[i] + r)] for
// its r-th set voxel. A voxel without a triangle is listed (slot, voxel) in missing.
__kernel void shade_leaves(__global const uint *codes,
                           __global const ulong *masks,
                           __global const uint *base,
                           __global const ulong *keys,
                           uint n,
                           int4 brick,
                           __global const double *tri,
                           __global const int *tri_material,
                           __global const float *tri_uv,
                           __global const float *tri_rgb,
                           __global const double *mat_rgb,
                           __global const int *mat_texture,
                           __global const int *tex_info,
                           __global const uint *texels,
                           __global const double *srgb_to_linear,
                           __global const double *srgb_steps,
                           __global const uchar *srgb_start,
                           uint flags,
                           __global uchar *rgb,
                           __global int4 *missing,
                           __global uint *missing_count,
                           uint missing_capacity) {
    const Scene sc = {tri, tri_material, tri_uv, tri_rgb, mat_rgb, mat_texture, tex_info,
                      texels, srgb_to_linear, srgb_steps, srgb_start, flags};
    const uint i = get_global_id(0);
    if (i >= n) return;
    const uint code = codes[i];
    const int3 leaf = (int3)(compact3(code), compact3(code >> 1), compact3(code >> 2));
    const int3 corner = brick.xyz + 4 * leaf;
    ulong word = masks[i];
    uint slot = base[i];
    while (word) {
        const uint bit = (uint)__builtin_ctzl(word);
        word &= word - 1;
        const int3 voxel = corner + (int3)((int)(bit & 3), (int)((bit >> 2) & 3), (int)(bit >> 4));
        const ulong key = keys[slot];
        if (key != NO_KEY) {
            shade(&sc, (uint)key, voxel, rgb + (size_t)3 * slot);
        } else {
            const uint at = counter_next(missing_count);
            if (at < missing_capacity) missing[at] = (int4)(voxel, (int)slot);
        }
        ++slot;
    }
}

// --------------------------------------------------------------- 4. fallback

// For each listed voxel (x, y, z, slot), the nearest of the brick's n_tri triangles
// whose closed bounding box meets the voxel's box; its key into keys[slot].
__kernel void nearest_fallback(__global const int4 *listed,
                               uint n,
                               __global const double *tri,
                               uint n_tri,
                               __global ulong *keys) {
    const uint i = get_global_id(0);
    if (i >= n) return;
    const int4 e = listed[i];
    const double3 lo = (double3)(e.x, e.y, e.z), hi = lo + 1.0;
    ulong best = NO_KEY;
    for (uint t = 0; t < n_tri; ++t) {
        __global const double *q = tri + (size_t)t * 9;
        const double3 a = (double3)(q[0], q[1], q[2]), b = (double3)(q[3], q[4], q[5]),
                      c = (double3)(q[6], q[7], q[8]);
        const double3 mn = fmin(fmin(a, b), c), mx = fmax(fmax(a, b), c);
        if (any(mn > hi) || any(mx < lo)) continue;
        const ulong key = nearest_key(tri, t, e.xyz);
        best = key < best ? key : best;
    }
    keys[e.w] = best;
}

// The colours of the listed voxels (those nearest_fallback found a triangle for).
__kernel void shade_listed(__global const int4 *listed,
                           uint n,
                           __global const ulong *keys,
                           __global const double *tri,
                           __global const int *tri_material,
                           __global const float *tri_uv,
                           __global const float *tri_rgb,
                           __global const double *mat_rgb,
                           __global const int *mat_texture,
                           __global const int *tex_info,
                           __global const uint *texels,
                           __global const double *srgb_to_linear,
                           __global const double *srgb_steps,
                           __global const uchar *srgb_start,
                           uint flags,
                           __global uchar *rgb) {
    const Scene sc = {tri, tri_material, tri_uv, tri_rgb, mat_rgb, mat_texture, tex_info,
                      texels, srgb_to_linear, srgb_steps, srgb_start, flags};
    const uint i = get_global_id(0);
    if (i >= n) return;
    const int4 e = listed[i];
    const ulong key = keys[e.w];
    if (key != NO_KEY) shade(&sc, (uint)key, e.xyz, rgb + (size_t)3 * (uint)e.w);
}
