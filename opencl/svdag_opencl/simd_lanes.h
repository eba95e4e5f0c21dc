// 16-lane vectors for trace_rays_simd (trace_simd.h): one ray a lane, W rays in
// the lanes of OpenCL int16 / float16 vectors (one AVX-512 register, or two AVX2
// ones). Lane-wise arithmetic is the vectors' own; what the lanes do one by one
// (gathers and scatters of single lanes, loads of fresh rays into idle lanes,
// compressing the lanes of a mask, writing results) is here, with AVX-512
// instructions where the compiler targets them, lane-by-lane loops otherwise.
//
// Feature macros (1 or 0), both 0 when built with -DTRACE_NO_GATHER:
//   SIMD_AVX512       AVX-512 F and DQ: mask registers, gathers, scatters,
//                     compressing stores and expanding loads;
//   SIMD_AVX512_BITS  AVX-512 CD and VPOPCNTDQ: leading-zero counts and popcounts.
#if defined(__AVX512F__) && defined(__AVX512DQ__) && !defined(TRACE_NO_GATHER)
#define SIMD_AVX512 1
#else
#define SIMD_AVX512 0
#endif
#if defined(__AVX512CD__) && defined(__AVX512VPOPCNTDQ__) && !defined(TRACE_NO_GATHER)
#define SIMD_AVX512_BITS 1
#else
#define SIMD_AVX512_BITS 0
#endif

#if SIMD_LANES != 16
#error "the lane operations are written for 16 lanes (SIMD_LANES 16)"
#endif
#define W SIMD_LANES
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

#if SIMD_AVX512_BITS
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

#if SIMD_AVX512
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
#if SIMD_AVX512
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
#if SIMD_AVX512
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
