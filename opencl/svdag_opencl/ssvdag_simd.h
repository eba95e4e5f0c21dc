// ssvdag.h's descent, lane by lane, for trace_rays_simd (trace_simd.h with
// -DTRACE_SSVDAG): every load a masked gather of the lanes that descend.

// Halfwords p of the device words in the lanes of m (the others 0): the low or
// the high half of word p >> 1.
static inline intw ssvdag_halfw(global const uint *restrict words, intw p, intw m) {
    const intw w = gather_global(words, p >> 1, m, 0);
    return (w >> ((p & 1) << 4)) & 0xffff;
}

// The block masks of leaves (ssvdag_leaf_blocks); the shifts of signed lanes are
// masked where their sign bits would come in.
static inline intw ssvdag_half_blocksw(intw w) {
    intw u = w | ((w >> 1) & 0x7fffffff);
    u |= u >> 4;
    u |= (u >> 16) & 0xffff;
    return (u & 1) | ((u >> 1) & 2) | ((u >> 6) & 4) | ((u >> 7) & 8);
}

// ssvdag_down in the lanes of m: the child in stored slot `slot` of the interior
// node `node` (level `level`, header `header`) becomes *child, *child_mask, and
// its pointer's mirror is XORed into *mirror; the other lanes keep theirs. A short
// pointer takes its child's name and mask from the level's pairs; a long one's
// child is at the level's base plus its value (a leaf: plus twice its number), its
// mask read there. Loads only for the lanes that need them, none when no lane does.
static inline void ssvdag_downw(global const uint *restrict words, const intw m,
                                const intw level, const int depth, const intw node,
                                const intw header, const intw slot, intw *child,
                                intw *child_mask, intw *mirror) {
    const intw below = ((intw)(1) << slot) - 1;
    const intw p = node + 1 + popcount16w(header & (below | (below << 8)));
    const intw lo = ssvdag_halfw(words, p, m);
    const intw is_long = m & (((header >> (slot + 8)) & 1) != 0);
    const intw next = level + 1;
    const intw pair = m & ~is_long;
    intw name = *child, mask = *child_mask;
    intw t = lo >> SSVDAG_SHORT_BITS;
    if (lane_bits(pair)) {
        const intw at = SSVDAG_PAIR(next, lo & ((1 << SSVDAG_SHORT_BITS) - 1));
        name = gather_global(words, at, pair, name);
        mask = gather_global(words, at + 1, pair, mask);
    }
    if (lane_bits(is_long)) {
        const intw v = lo | (ssvdag_halfw(words, p + 1, is_long) << 16);
        const intw number = v & ((1 << SSVDAG_LONG_BITS) - 1);
        t = is_long ? (v >> SSVDAG_LONG_BITS) & 7 : t;
        const intw to_leaf = is_long & (next == depth - LEAF_DEPTH);
        const intw inner = is_long & ~to_leaf;
        const intw base = gather_global(words, SSVDAG_BASE(next), is_long, 0);
        const intw at = to_leaf ? base + 2 * number : base + number;
        const intw w0 = gather_global(words, at, to_leaf, 0);
        const intw w1 = gather_global(words, at + 1, to_leaf, 0);
        const intw blocks = ssvdag_half_blocksw(w0) | (ssvdag_half_blocksw(w1) << 4);
        mask = to_leaf ? blocks : inner ? ssvdag_halfw(words, at, inner) : mask;
        name = is_long ? at : name;
    }
    *child = name;
    *child_mask = mask;
    *mirror = m ? *mirror ^ t : *mirror;
}
