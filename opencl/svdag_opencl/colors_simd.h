// The colours of trace_rays_simd's hits (trace_simd.h, -DTRACE_COLORS), W at a time.
//
// A hit's colour is a chain of dependent loads (colors.h: the index walk's pointers,
// then the stream's tables, records and weight), each a likely cache miss on a DAG
// and stream larger than the caches; lane by lane those misses come one after the
// other. Here every load is a gather of W lanes, whose misses overlap:
//   * a step's hits wait in a queue (DecodeQueue: ray, voxel) until W of them are
//     there (the step itself only appends them: work in it slows every step);
//   * then their index walks run in the lanes: the node of level `top` and the
//     voxels before it from a table of the top levels (layout.py's top_table, after
//     the prefixes' header), then one gather per level for the pointers and one
//     for the prefixes;
//   * and their decodes: one gather each for the chunk's first block, the group's
//     blocks and the chunk's weight base, one pair per step of the binary search
//     (rarely more than one), four words for the block's record, one pair for the
//     weight.
// For streams of fewer than 2^32 voxels and bits (Svcc.narrow: uint lanes); the
// others take colors.h's lane-by-lane write_color.

#ifdef TRACE_COLORS
typedef uint16 uintw;

// Number of set bits of each lane.
static inline uintw popcount32w(uintw x) {
#if SIMD_AVX512_BITS
    return as_uint16(__builtin_ia32_vpopcntd_512((v16i_)x));
#else
    x = x - ((x >> 1) & 0x55555555u);
    x = (x & 0x33333333u) + ((x >> 2) & 0x33333333u);
    x = (x + (x >> 4)) & 0x0f0f0f0fu;
    return (x * 0x01010101u) >> 24;
#endif
}

// The depth-first indices of the voxels (vx, vy, vz) in the lanes m: voxel_index of
// colors.h, every lane at once, for a narrow stream's DAG (no prefix64 level: every
// node holds fewer than 2^32 voxels).
static inline uintw index_walk_w(global const uint *restrict words,
                                 global const uint *restrict prefixes, const int depth,
                                 const intw m, const intw vx, const intw vy, const intw vz) {
    const int leaf_level = depth - LEAF_DEPTH;
    intw node = root_node(depth), mask = (int)words[0];
    uintw index = 0;
    // The top levels from the table (layout.py's top_table): the cell of level `top`.
    const int top = (int)prefixes[2 * PREFIX_LEVELS + 1];
    if (top > 0) {
        intw cell = 0;
        for (int level = 0; level < top; ++level) {
            const int s = depth - 1 - level;
            cell = (cell << 3) | ((vx >> s) & 1) | (((vy >> s) & 1) << 1) | (((vz >> s) & 1) << 2);
        }
        const intw at = (int)prefixes[2 * PREFIX_LEVELS] + 2 * cell;
        const intw e = gather_global(prefixes, at, m, 0);
        index = as_uint16(gather_global(prefixes, at + 1, m, 0));
#ifdef TRACE_UNPACKED
        node = e;
        mask = gather_global(words, e, m, 0);
#else
        node = NODE_INDEX(e);
        mask = NODE_MASK(e);
#endif
    }
    for (int level = top; level < leaf_level; ++level) {
        const int s = depth - 1 - level;
        const intw c = ((vx >> s) & 1) | (((vy >> s) & 1) << 1) | (((vz >> s) & 1) << 2);
        const intw slot = node + POINTERS_AT + popcount16w(mask & (((intw)(1) << c) - 1));
        const uint first = prefixes[2 * level], info = prefixes[2 * level + 1];
        const uint width_log2 = info >> 30;
        const uintw pos = as_uint16(slot - (int)first) << width_log2;
        const uintw word = as_uint16(
            gather_global(prefixes, (int)(info & 0x3fffffffu) + as_int16(pos >> 2), m, 0));
        index += (word >> ((pos & 3) << 3)) & (0xffffffffu >> (32 - (8 << width_log2)));
        const intw p = gather_global(words, slot, m, 0);
#ifdef TRACE_UNPACKED
        node = p;
        mask = gather_global(words, p, m, 0);
#else
        node = NODE_INDEX(p);
        mask = NODE_MASK(p);
#endif
    }
    const uintw w0 = as_uint16(gather_global(words, node, m, 0));
    const uintw w1 = as_uint16(gather_global(words, node + 1, m, 0));
    const uintw b = as_uint16(LEAF_BIT(vx & 3, vy & 3, vz & 3));  // 0 .. 63
    const intw low_word = b < 32u;
    const uintw below = ((uintw)(1) << (b & 31)) - 1;  // the bits below b in its word
    const uintw first = low_word ? w0 & below : w0, second = low_word ? 0 : w1 & below;
    return index + popcount32w(first) + popcount32w(second);
}

// The fields at bits p (< 2^32 - 64) of the stream, each `mask` wide (mask = 2^width
// - 1, width <= 32), in the lanes m (0 elsewhere).
static inline uintw svcc_bits_w(global const uint *restrict s, const uintw p, const uintw mask,
                                const intw m) {
    const intw w = as_int16(p >> 5);
    const uintw a = as_uint16(gather_global(s, w, m, 0));
    const uintw b = as_uint16(gather_global(s, w + 1, m, 0));
    const uintw sh = p & 31;
    return ((a >> sh) | ((b << 1) << (31 - sh))) & mask;
}

// The field at bit q (< 96) of the 128 bits w0 | w1 << 32 | w2 << 64 | w3 << 96, `mask`
// wide (mask = 2^width - 1, width <= 32).
static inline uintw record_field(const uintw w0, const uintw w1, const uintw w2, const uintw w3,
                                 const uintw q, const uint mask) {
    const uintw i = q >> 5, sh = q & 31;
    const uintw a = i == 0u ? w0 : i == 1u ? w1 : w2;
    const uintw b = i == 0u ? w1 : i == 1u ? w2 : w3;
    return ((a >> sh) | ((b << 1) << (31 - sh))) & mask;
}

// floor(num / d), num < 2^24, 1 <= d < 2^24: a float quotient, corrected by one.
static inline uintw divide_w(const uintw num, const uintw d) {
    const floatw q = __builtin_convertvector(num, floatw) / __builtin_convertvector(d, floatw);
    intw r = __builtin_convertvector(q, intw);
    const intw rest = as_int16(num) - r * as_int16(d);
    r = rest < 0 ? r - 1 : rest >= as_int16(d) ? r + 1 : r;
    return as_uint16(r);
}

// The colours of voxels v of a narrow stream in the lanes m (r | g << 8 | b << 16):
// svcc_color of colors.h, every lane at once.
static inline uintw svcc_color_w(global const uint *restrict s, const Svcc *h, const uintw v,
                                 const intw m) {
    const uint k = h->k, R = h->record_bits, H = h->group_log2;
    const uintw chunk = v >> k, g = v >> H;
    const uintw place = v - (chunk << k);
    const uintw first = as_uint16(gather_global(s, as_int16(8 + 2 * chunk), m, 0));
    const uintw group = as_uint16(gather_global(s, (int)h->groups_at + as_int16(g), m, 0));
    const uintw base = as_uint16(gather_global(s, as_int16((uint)h->base_at + 2 * chunk), m, 0));
    uintw lo = first + (group & 0xffff), hi = first + (group >> 16);
    const uint records = (uint)h->records_bit;
    for (intw going = m & (hi - lo > 1u); lane_bits(going); going &= hi - lo > 1u) {
        const uintw mid = (lo + hi) >> 1;
        const intw before = svcc_bits_w(s, records + mid * R, (1u << k) - 1u, going) <= place;
        lo = going & before ? mid : lo;
        hi = going & ~before ? mid : hi;
    }
    // The record: its R <= 81 bits lie in 4 words from bit r & ~31.
    const uintw r = records + lo * R, sh = r & 31;
    const intw word = as_int16(r >> 5);
    const uintw w0 = as_uint16(gather_global(s, word, m, 0));
    const uintw w1 = as_uint16(gather_global(s, word + 1, m, 0));
    const uintw w2 = as_uint16(gather_global(s, word + 2, m, 0));
    const uintw w3 = as_uint16(gather_global(s, word + 3, m, 0));
    const uintw head = record_field(w0, w1, w2, w3, sh, (1u << (2 * k + 5)) - 1u);  // start | offset << k
    const uintw mode_e0 = record_field(w0, w1, w2, w3, sh + (2 * k + 5), 0x0fffffffu);
    const uintw e1 = record_field(w0, w1, w2, w3, sh + (2 * k + 33), 0xffffffu);
    const uintw mode = mode_e0 & 15, e0 = mode_e0 >> 4;
    const intw raw = mode == SVCC_RAW_MODE;
    const uintw bits = raw ? (uintw)(24) : mode;
    const uintw at = (uint)h->weights_bit + base + (head >> k) +
                     (place - (head & ((1u << k) - 1u))) * bits;
    const uintw ones = ((uintw)(1) << bits) - 1;
    const uintw w = svcc_bits_w(s, at, ones, m & (bits > 0u));
    const intw lerp = ~raw & (bits > 0u);
    const uintw d = lerp ? ones : (uintw)(1), bias = (d - 1) >> 1, wl = lerp ? w : 0;
    uintw rgb = 0;
    for (int ch = 0; ch < 24; ch += 8) {
        const uintw a = (e0 >> ch) & 0xff, b = (e1 >> ch) & 0xff;
        rgb |= divide_w(a * (d - wl) + b * wl + bias, d) << ch;
    }
    return raw ? w : bits == 0u ? e0 : rgb;
}

// The colours of the queue's first n <= W hits, written out.
__attribute__((noinline)) static void decode_queued(Colors *c, global const uint *restrict words,
                                                    const int depth, const int n) {
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    DecodeQueue *q = &c->queue;
    lanes_i r, x, y, z, rgb;
    __builtin_memcpy(&r.v, q->ray, sizeof(r.v));
    __builtin_memcpy(&x.v, q->vx, sizeof(x.v));
    __builtin_memcpy(&y.v, q->vy, sizeof(y.v));
    __builtin_memcpy(&z.v, q->vz, sizeof(z.v));
    if (c->h.narrow) {
        const intw m = lane_id < n;
        const uintw index = index_walk_w(words, c->prefixes, depth, m, x.v, y.v, z.v);
        rgb.v = as_int16(svcc_color_w(c->svcc, &c->h, index, m));
        for (int l = 0; l < n; ++l) {
            const int i = r.s[l];
            c->out[3 * i] = (uchar)rgb.s[l];
            c->out[3 * i + 1] = (uchar)(rgb.s[l] >> 8);
            c->out[3 * i + 2] = (uchar)(rgb.s[l] >> 16);
        }
    } else {
        for (int l = 0; l < n; ++l) {
            write_color(c, words, depth, r.s[l], x.s[l], y.s[l], z.s[l]);
        }
    }
}

#define QUEUE_STORE(field, v, m) \
    (tmp = compress_i((v), (m)), __builtin_memcpy(q->field + q->count, &tmp, sizeof(tmp)))
#define QUEUE_SHIFT(field) \
    (__builtin_memcpy(&tmp, q->field + W, sizeof(tmp)), __builtin_memcpy(q->field, &tmp, sizeof(tmp)))

// The hits in the lanes `hit` (rays ray, voxels vx, vy, vz) join the queue; W of them
// are decoded as soon as there are.
static inline void lanes_colors(Colors *c, global const uint *restrict words, const int depth,
                                const intw hit, const intw ray, const intw vx, const intw vy,
                                const intw vz) {
    const uint hits = lane_bits(hit);
    DecodeQueue *q = &c->queue;
    intw tmp;
    QUEUE_STORE(ray, ray, hits);
    QUEUE_STORE(vx, vx, hits);
    QUEUE_STORE(vy, vy, hits);
    QUEUE_STORE(vz, vz, hits);
    q->count += __builtin_popcount(hits);
    if (q->count >= W) {
        decode_queued(c, words, depth, W);
        q->count -= W;
        QUEUE_SHIFT(ray);
        QUEUE_SHIFT(vx);
        QUEUE_SHIFT(vy);
        QUEUE_SHIFT(vz);
    }
}
#undef QUEUE_STORE
#undef QUEUE_SHIFT

// voxel_indices (colors.h) in the lanes, W voxels at a time, work-items taking every
// get_global_size(0)-th W (a DAG of fewer than 2^32 voxels): the lane index walk
// alone, for the tests.
kernel void voxel_indices_w(global const uint *restrict words, const int depth,
                            global const uint *restrict prefixes,
                            global const int *restrict voxels, const int count,
                            global uint *restrict out) {
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    for (int first = get_global_id(0) * W; first < count; first += get_global_size(0) * W) {
        const intw m = first + lane_id < count;
        lanes_i x, y, z, index;
        for (int l = 0; l < W; ++l) {
            const int i = first + l < count ? first + l : first;
            x.s[l] = voxels[3 * i], y.s[l] = voxels[3 * i + 1], z.s[l] = voxels[3 * i + 2];
        }
        index.v = as_int16(index_walk_w(words, prefixes, depth, m, x.v, y.v, z.v));
        for (int l = 0; l < W && first + l < count; ++l) {
            out[first + l] = (uint)index.s[l];
        }
    }
}

// decode_colors (colors.h) in the lanes, W indices at a time, work-items taking every
// get_global_size(0)-th W (a narrow stream): the lane decoder alone, for the tests.
kernel void decode_colors_w(global const uint *restrict svcc, global const ulong *restrict index,
                            const int count, global uchar *restrict out) {
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const Svcc h = svcc_open(svcc);
    for (int first = get_global_id(0) * W; first < count; first += get_global_size(0) * W) {
        const intw m = first + lane_id < count;
        lanes_i v, rgb;
        for (int l = 0; l < W; ++l) {
            v.s[l] = first + l < count ? (int)index[first + l] : 0;
        }
        rgb.v = as_int16(svcc_color_w(svcc, &h, as_uint16(v.v), m));
        for (int l = 0; l < W && first + l < count; ++l) {
            const int i = first + l;
            out[3 * i] = (uchar)rgb.s[l];
            out[3 * i + 1] = (uchar)(rgb.s[l] >> 8);
            out[3 * i + 2] = (uchar)(rgb.s[l] >> 16);
        }
    }
}

// The colours of the hits still queued (at the end of a work-item's rays).
static inline void flush_colors(Colors *c, global const uint *restrict words, const int depth) {
    if (c->queue.count > 0) {
        decode_queued(c, words, depth, c->queue.count);
        c->queue.count = 0;
    }
}
#endif
