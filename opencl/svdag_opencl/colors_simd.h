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
//   * and their decodes from the block table (colors.h): a pair for the group's
//     blocks, one gather per step of the binary search (rarely more than one), four
//     words for the block's record, a pair for the weight; each of these a batch of
//     W hits after the last (colors_turn), its lines asked for by the last.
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

// The set bits of the leaves (w0 | w1 << 32, in the lanes) before the bit of the
// voxels (vx, vy, vz).
static inline uintw leaf_rank_w(const uintw w0, const uintw w1, const intw vx, const intw vy,
                                const intw vz) {
    const uintw b = as_uint16(LEAF_BIT(vx & 3, vy & 3, vz & 3));  // 0 .. 63
    const intw low_word = b < 32u;
    const uintw below = ((uintw)(1) << (b & 31)) - 1;  // the bits below b in its word
    const uintw first = low_word ? w0 & below : w0, second = low_word ? 0 : w1 & below;
    return popcount32w(first) + popcount32w(second);
}

#ifdef TRACE_SSVDAG
// An SSVDAG's lane index walk, through its mirrors: ssvdag_colors_simd.h (included after
// this file).
static inline uintw index_walk_w(global const uint *restrict words,
                                 global const uint *restrict prefixes, const int depth,
                                 const intw m, const intw vx, const intw vy, const intw vz);
#else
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
    return index + leaf_rank_w(w0, w1, vx, vy, vz);
}
#endif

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

// Asks the cache for base[index] of the lanes `bits`.
static inline void prefetch_some(global const uint *base, const intw index, uint bits) {
    lanes_i u;
    u.v = index;
    for (; bits; bits &= bits - 1) {
        __builtin_prefetch((const void *)(size_t)(base + u.s[__builtin_ctz(bits)]));
    }
}

// floor(num / d), num < 2^24, 1 <= d < 2^24: a float quotient, corrected by one.
static inline uintw divide_w(const uintw num, const uintw d) {
    const floatw q = __builtin_convertvector(num, floatw) / __builtin_convertvector(d, floatw);
    intw r = __builtin_convertvector(q, intw);
    const intw rest = as_int16(num) - r * as_int16(d);
    r = rest < 0 ? r - 1 : rest >= as_int16(d) ? r + 1 : r;
    return as_uint16(r);
}

// --- the lane decoder of a narrow stream, in stages (colors.h's block table) -----------
// Each stage's loads depend on the previous stage's: run back to back, each waits for
// its cache misses. The tracer runs them a batch of W hits apart instead (colors_turn):
// a stage asks for the lines of the next (prefetches) and the next runs on them a
// batch later, when they are there.

// Stage 1: the blocks lo .. hi - 1 of voxel v's group (v's block is one of them).
static inline void group_blocks_w(global const uint *restrict s, const Svcc *h, const uintw v,
                                  const intw m, uintw *lo, uintw *hi) {
    const intw g = (int)h->groups_at + as_int16(v >> SVCC_GROUP_LOG2);
    *lo = as_uint16(gather_global(s, g, m, 0));
    *hi = as_uint16(gather_global(s, g + 1, m, 0)) + 1;
}

// Stage 2: v's block (the last of lo .. hi - 1 whose first voxel is <= v), then from
// its record the bit of v's weight (at), e0 | bits << 24 and e1.
static inline void block_record_w(global const uint *restrict s, const Svcc *h, const uintw v,
                                  uintw lo, uintw hi, const intw m, uintw *at, uintw *e0b,
                                  uintw *e1) {
    const int records = (int)h->records_at;
    for (intw going = m & (hi - lo > 1u); lane_bits(going); going &= hi - lo > 1u) {
        const uintw mid = (lo + hi) >> 1;
        const uintw first = as_uint16(gather_global(s, records + 4 * as_int16(mid), going, 0));
        const intw before = first <= v;
        lo = going & before ? mid : lo;
        hi = going & ~before ? mid : hi;
    }
    const intw r = records + 4 * as_int16(lo);
    const uintw first = as_uint16(gather_global(s, r, m, 0));
    const uintw bit = as_uint16(gather_global(s, r + 1, m, 0));
    *e0b = as_uint16(gather_global(s, r + 2, m, 0));
    *e1 = as_uint16(gather_global(s, r + 3, m, 0));
    *at = bit + (v - first) * (*e0b >> 24);
}

// Stage 3: the colours r | g << 8 | b << 16 (block_color of colors.h, every lane at once).
static inline uintw block_color_w(global const uint *restrict s, const uintw at, const uintw e0b,
                                  const uintw e1, const intw m) {
    const uintw bits = e0b >> 24, e0 = e0b & 0xffffffu;
    const uintw ones = ((uintw)(1) << bits) - 1;
    const uintw w = svcc_bits_w(s, at, ones, m & (bits > 0u));
    const intw raw = bits == 24u;
    const intw lerp = ~raw & (bits > 0u);
    const uintw d = lerp ? ones : (uintw)(1), bias = (d - 1) >> 1, wl = lerp ? w : 0;
    uintw rgb = 0;
    for (int ch = 0; ch < 24; ch += 8) {
        const uintw a = (e0 >> ch) & 0xff, b = (e1 >> ch) & 0xff;
        rgb |= divide_w(a * (d - wl) + b * wl + bias, d) << ch;
    }
    return raw ? w : bits == 0u ? e0 : rgb;
}

// The colours of voxels v of a narrow stream in the lanes m: the stages back to back.
static inline uintw svcc_color_w(global const uint *restrict s, const Svcc *h, const uintw v,
                                 const intw m) {
    uintw lo, hi, at, e0b, e1;
    group_blocks_w(s, h, v, m, &lo, &hi);
    block_record_w(s, h, v, lo, hi, m, &at, &e0b, &e1);
    return block_color_w(s, at, e0b, e1, m);
}

// --- the tracer's pipeline -------------------------------------------------------------

#define BATCH_LOAD(field) (__builtin_memcpy(&u, b->field, sizeof(u)), u)
#define BATCH_STORE(field, value) (u = (value), __builtin_memcpy(b->field, &u, sizeof(u)))

// The queue's first n hits enter batch b: their index walks; the lines of their
// groups asked for.
static inline void stage_walk(Colors *c, ColorBatch *b, global const uint *restrict words,
                              const int depth, const int n) {
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const DecodeQueue *q = &c->queue;
    lanes_i x, y, z;
    __builtin_memcpy(&x.v, q->vx, sizeof(x.v));
    __builtin_memcpy(&y.v, q->vy, sizeof(y.v));
    __builtin_memcpy(&z.v, q->vz, sizeof(z.v));
    __builtin_memcpy(b->ray, q->ray, sizeof(b->ray));
    const intw m = lane_id < n;
    const uintw v = index_walk_w(words, c->prefixes, depth, m, x.v, y.v, z.v);
    uintw u;
    BATCH_STORE(f0, v);
    b->n = n;
    const intw g = (int)c->h.groups_at + as_int16(v >> SVCC_GROUP_LOG2);
    const uint lanes = lane_bits(m);
    prefetch_some(c->svcc, g, lanes);
    prefetch_some(c->svcc, g + 1, lanes & lane_bits(((g + 1) & 15) == 0));
}

// Batch b's groups read (stage 1); the lines of their first two records asked for.
static inline void stage_groups(Colors *c, ColorBatch *b, const intw m) {
    uintw u, lo, hi;
    const uintw v = BATCH_LOAD(f0);
    group_blocks_w(c->svcc, &c->h, v, m, &lo, &hi);
    BATCH_STORE(f1, lo);
    BATCH_STORE(f2, hi);
    const intw r = (int)c->h.records_at + 4 * as_int16(lo);
    const uint lanes = lane_bits(m);
    prefetch_some(c->svcc, r, lanes);
    prefetch_some(c->svcc, r + 4, lanes & lane_bits((hi - lo > 1u) & ((r & 15) == 12)));
}

// Batch b's records read (stage 2); the lines of their weights asked for.
static inline void stage_records(Colors *c, ColorBatch *b, const intw m) {
    uintw u, at, e0b, e1;
    const uintw v = BATCH_LOAD(f0), lo = BATCH_LOAD(f1), hi = BATCH_LOAD(f2);
    block_record_w(c->svcc, &c->h, v, lo, hi, m, &at, &e0b, &e1);
    BATCH_STORE(f0, at);
    BATCH_STORE(f1, e0b);
    BATCH_STORE(f2, e1);
    const intw word = as_int16(at >> 5);
    const uint weighted = lane_bits(m & (e0b >= (1u << 24)));
    prefetch_some(c->svcc, word, weighted);
    prefetch_some(c->svcc, word + 1, weighted & lane_bits(((word + 1) & 15) == 0));
}

// Batch b's colours (stage 3), written out.
static inline void stage_colors(Colors *c, ColorBatch *b, const intw m) {
    uintw u;
    const uintw at = BATCH_LOAD(f0), e0b = BATCH_LOAD(f1), e1 = BATCH_LOAD(f2);
    lanes_i rgb;
    rgb.v = as_int16(block_color_w(c->svcc, at, e0b, e1, m));
    for (int l = 0; l < b->n; ++l) {
        const int i = b->ray[l];
        c->out[3 * i] = (uchar)rgb.s[l];
        c->out[3 * i + 1] = (uchar)(rgb.s[l] >> 8);
        c->out[3 * i + 2] = (uchar)(rgb.s[l] >> 16);
    }
}
#undef BATCH_LOAD
#undef BATCH_STORE

// One turn of the pipeline: every batch in it takes its next stage (the oldest first:
// its lines had the longest to come), and the queue's first n hits (n <= W; 0: none)
// enter it. A narrow stream's; the others' hits get write_color, lane by lane.
__attribute__((noinline)) static void colors_turn(Colors *c, global const uint *restrict words,
                                                  const int depth, const int n) {
    if (!c->h.narrow) {
        const DecodeQueue *q = &c->queue;
        for (int l = 0; l < n; ++l) {
            write_color(c, words, depth, q->ray[l], q->vx[l], q->vy[l], q->vz[l]);
        }
        return;
    }
    const intw lane_id = (intw)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    // Batch turn + k (k < COLOR_STAGES) has taken COLOR_STAGES - k stages.
    const int t = c->turn;
    ColorBatch *b = c->batch + t;
    if (b->n) {
        stage_colors(c, b, lane_id < b->n);
    }
    b = c->batch + (t + 1) % COLOR_STAGES;
    if (b->n) {
        stage_records(c, b, lane_id < b->n);
    }
    b = c->batch + (t + 2) % COLOR_STAGES;
    if (b->n) {
        stage_groups(c, b, lane_id < b->n);
    }
    b = c->batch + t;
    b->n = 0;
    if (n) {
        stage_walk(c, b, words, depth, n);
    }
    c->turn = (t + 1) % COLOR_STAGES;
}

#define QUEUE_STORE(field, v, m) \
    (tmp = compress_i((v), (m)), __builtin_memcpy(q->field + q->count, &tmp, sizeof(tmp)))
#define QUEUE_SHIFT(field) \
    (__builtin_memcpy(&tmp, q->field + W, sizeof(tmp)), __builtin_memcpy(q->field, &tmp, sizeof(tmp)))

// The hits in the lanes `hit` (rays ray, voxels vx, vy, vz) join the queue; W of them
// enter the pipeline as soon as there are.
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
        colors_turn(c, words, depth, W);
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

// The colours of the hits still queued or in the pipeline (at the end of a
// work-item's rays).
static inline void flush_colors(Colors *c, global const uint *restrict words, const int depth) {
    colors_turn(c, words, depth, c->queue.count);
    c->queue.count = 0;
    for (int k = 0; k < COLOR_STAGES; ++k) {
        colors_turn(c, words, depth, 0);
    }
}
#endif
