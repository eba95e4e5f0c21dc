// ssvdag.h's descent, lane by lane, for trace_rays_simd (trace_simd.h with
// -DTRACE_SSVDAG): every load a masked gather of the lanes that descend.

// The private stack's entries are (node, mask word) pairs of ints, lane l's of
// row index_l at p[2 index_l], p[2 index_l + 1]: a push or a pop of the lanes of
// m writes or reads both as one 64-bit access, with AVX-512 two 8-lane qword
// scatters or gathers (as many elements as one 16-lane word scatter or gather).
#if SIMD_AVX512
typedef long v8l __attribute__((vector_size(64)));
typedef int v8i __attribute__((vector_size(32)));
#define LOW8(v) __builtin_shufflevector((v16i)(v), (v16i)(v), 0, 1, 2, 3, 4, 5, 6, 7)
#define HIGH8(v) __builtin_shufflevector((v16i)(v), (v16i)(v), 8, 9, 10, 11, 12, 13, 14, 15)
// (a_l, b_l) pairs of lanes 0-7 and of lanes 8-15, as qwords (low word first).
#define PAIRS_LOW(a, b) \
    (v8l) __builtin_shufflevector((v16i)(a), (v16i)(b), 0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, \
                                  21, 6, 22, 7, 23)
#define PAIRS_HIGH(a, b) \
    (v8l) __builtin_shufflevector((v16i)(a), (v16i)(b), 8, 24, 9, 25, 10, 26, 11, 27, 12, 28, \
                                  13, 29, 14, 30, 15, 31)
static inline void unpair(v8l x, v8l y, intw *lo, intw *hi) {
    *lo = as_int16(__builtin_shufflevector((v16i)x, (v16i)y, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18,
                                           20, 22, 24, 26, 28, 30));
    *hi = as_int16(__builtin_shufflevector((v16i)x, (v16i)y, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19,
                                           21, 23, 25, 27, 29, 31));
}
static inline void scatter_pairs(int *base, intw index, intw m, intw lo, intw hi) {
    const uint bits = lane_bits(m);
    __builtin_ia32_scattersiv8di(base, (uchar)bits, LOW8(index), PAIRS_LOW(lo, hi), 8);
    __builtin_ia32_scattersiv8di(base, (uchar)(bits >> 8), HIGH8(index), PAIRS_HIGH(lo, hi), 8);
}
static inline void gather_private_pairs(const int *base, intw index, intw m, intw *lo,
                                        intw *hi) {
    const uint bits = lane_bits(m);
    const v8l x = __builtin_ia32_gathersiv8di(PAIRS_LOW(*lo, *hi), base, LOW8(index),
                                              (uchar)bits, 8);
    const v8l y = __builtin_ia32_gathersiv8di(PAIRS_HIGH(*lo, *hi), base, HIGH8(index),
                                              (uchar)(bits >> 8), 8);
    unpair(x, y, lo, hi);
}
#undef LOW8
#undef HIGH8
#undef PAIRS_LOW
#undef PAIRS_HIGH
#else
static inline void scatter_pairs(int *base, intw index, intw m, intw lo, intw hi) {
    scatter_private(base, 2 * index, m, lo);
    scatter_private(base, 2 * index + 1, m, hi);
}
static inline void gather_private_pairs(const int *base, intw index, intw m, intw *lo,
                                        intw *hi) {
    *lo = gather_private(base, 2 * index, m, *lo);
    *hi = gather_private(base, 2 * index + 1, m, *hi);
}
#endif

// A row of the private stack (a level's W (node, mask word) pairs, 2 W ints at row)
// takes the queue's entries in the lanes of m, as expand_load_i: nodes from
// q_nodes, mask words from q_masks.
static inline void ssvdag_refill_row(int *row, const int *q_nodes, const int *q_masks, uint m) {
    intw a, b;
    __builtin_memcpy(&a, row, sizeof(a));
    __builtin_memcpy(&b, row + W, sizeof(b));
    intw nodes = __builtin_shufflevector(a, b, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24,
                                         26, 28, 30);
    intw masks = __builtin_shufflevector(a, b, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25,
                                         27, 29, 31);
    nodes = expand_load_i(q_nodes, m, nodes);
    masks = expand_load_i(q_masks, m, masks);
    a = __builtin_shufflevector(nodes, masks, 0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22,
                                7, 23);
    b = __builtin_shufflevector(nodes, masks, 8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14,
                                30, 15, 31);
    __builtin_memcpy(row, &a, sizeof(a));
    __builtin_memcpy(row + W, &b, sizeof(b));
}

// Halfwords p of the device words in the lanes of m (the others 0): the low or
// the high half of word p >> 1.
static inline intw ssvdag_halfw(global const uint *restrict words, intw p, intw m) {
    const intw w = gather_global(words, p >> 1, m, 0);
    return (w >> ((p & 1) << 4)) & 0xffff;
}

// ssvdag_down in the lanes of m: the child in stored slot `slot` of the interior
// node `node` (level `level`, header `header`) becomes *child, *child_mask, and
// its pointer's mirror is XORed into *mirror; the other lanes keep theirs. Loads:
// the pointer's word (and the next, for a long pointer that straddles two) beside
// the pointer's child header, then the child's name (which only the child's own
// descent needs): a short pointer's to an interior node from the level's short
// table, a long one's the level's base plus its value, a leaf's the leaf level's
// base plus twice its number. The lanes of `block` (descending into a leaf's 2x2x2
// block) read the word at block_at into *block_word with the pointer's load.
static inline void ssvdag_downw(global const uint *restrict words, const intw m,
                                const intw level, const int depth, const intw node,
                                const intw header, const intw slot, intw *child,
                                intw *child_mask, intw *mirror, const intw block,
                                const intw block_at, intw *block_word) {
    const intw below = ((intw)(1) << slot) - 1;
    const intw p = node + 1 + popcount16w(header & (below | (below << 8)));
    const intw w0 = gather_global(words, m ? p >> 1 : block_at, m | block, 0);
    *block_word = w0;
    const intw child_header = ssvdag_halfw(words, (int)words[SSVDAG_MASKS] + p, m);
    const intw odd = (p & 1) != 0;  // (a vector ?: selects by each lane's sign bit)
    const intw is_long = m & (((header >> (slot + 8)) & 1) != 0);
    const intw straddles = is_long & odd;  // (its high half in the next word)
    const intw w1 = lane_bits(straddles) ? gather_global(words, (p >> 1) + 1, straddles, 0) : 0;
    const intw v = odd ? ((w0 >> 16) & 0xffff) | (w1 << 16) : w0;  // (a long value)
    const intw lo = v & 0xffff;
    const intw next = level + 1;
    const intw to_leaf = m & (next == depth - LEAF_DEPTH);
    const intw pair = m & ~is_long & ~to_leaf;  // (names from the short table)
    const intw based = is_long & ~to_leaf;  // (a leaf's base is the leaf level's)
    const intw number =
        is_long ? v & ((1 << SSVDAG_LONG_BITS) - 1) : lo & ((1 << SSVDAG_SHORT_BITS) - 1);
    intw name = *child;
    if (lane_bits(pair)) {
        name = gather_global(words, SSVDAG_SHORT_NAME(next, number), pair, name);
    }
    if (lane_bits(based)) {
        const intw base = gather_global(words, SSVDAG_BASE(next), based, 0);
        name = based ? base + number : name;
    }
    const int leaves = (int)words[SSVDAG_BASE(depth - LEAF_DEPTH)];
    name = to_leaf ? leaves + 2 * number : name;
    const intw t = is_long ? (v >> SSVDAG_LONG_BITS) & 7 : lo >> SSVDAG_SHORT_BITS;
    *child = name;
    *child_mask = m ? child_header : *child_mask;
    *mirror = m ? *mirror ^ t : *mirror;
}
