// ssvdag_colors.h's index walk in the lanes (colors_simd.h's index_walk_w of an SSVDAG,
// -DTRACE_SSVDAG): a narrow stream's DAG, every count below 2^32, no top table. Each
// level: the node's header, one gather per world sibling before the voxel's child (a
// lane's siblings taken lowest slot first; the loop runs for the lane with the most),
// then ssvdag_downw's pointer decoding.

#ifdef TRACE_COLORS
// mirror_slots in the lanes.
static inline intw mirror_slots_w(intw bits, const intw m) {
    // (a vector ?: selects by each lane's sign bit: the conditions are comparisons)
    bits = (m & 1) != 0 ? ((bits & 0x55) << 1) | ((bits >> 1) & 0x55) : bits;
    bits = (m & 2) != 0 ? ((bits & 0x33) << 2) | ((bits >> 2) & 0x33) : bits;
    return (m & 4) != 0 ? ((bits & 0x0f) << 4) | ((bits >> 4) & 0x0f) : bits;
}

// mirror_leaf in the lanes, the leaf in two words (lo: bits 0-31, z = 0 and 1).
static inline void mirror_leaf_w(uintw *lo, uintw *hi, const intw m) {
    uintw a = *lo, b = *hi;
    const intw fx = (m & 1) != 0, fy = (m & 2) != 0, fz = (m & 4) != 0;
    uintw ra = ((a & 0x55555555u) << 1) | ((a >> 1) & 0x55555555u);
    uintw rb = ((b & 0x55555555u) << 1) | ((b >> 1) & 0x55555555u);
    ra = ((ra & 0x33333333u) << 2) | ((ra >> 2) & 0x33333333u);
    rb = ((rb & 0x33333333u) << 2) | ((rb >> 2) & 0x33333333u);
    a = fx ? ra : a;
    b = fx ? rb : b;
    ra = ((a & 0x0f0f0f0fu) << 4) | ((a >> 4) & 0x0f0f0f0fu);
    rb = ((b & 0x0f0f0f0fu) << 4) | ((b >> 4) & 0x0f0f0f0fu);
    ra = ((ra & 0x00ff00ffu) << 8) | ((ra >> 8) & 0x00ff00ffu);
    rb = ((rb & 0x00ff00ffu) << 8) | ((rb >> 8) & 0x00ff00ffu);
    a = fy ? ra : a;
    b = fy ? rb : b;
    ra = (b << 16) | (b >> 16);  // z: the planes reversed, two a word
    rb = (a << 16) | (a >> 16);
    *lo = fz ? ra : a;
    *hi = fz ? rb : b;
}

static inline uintw index_walk_w(global const uint *restrict words,
                                 global const uint *restrict prefixes, const int depth,
                                 const intw m, const intw vx, const intw vy, const intw vz) {
    const int leaf_level = depth - LEAF_DEPTH;
    intw node = (intw)((int)words[SSVDAG_ROOT]), mirror = (intw)((int)words[SSVDAG_ROOT_MIRROR]);
    uintw index = 0;
    for (int level = 0; level < leaf_level; ++level) {
        const int s = depth - 1 - level;
        const intw c = ((vx >> s) & 1) | (((vy >> s) & 1) << 1) | (((vz >> s) & 1) << 2);
        const intw header = ssvdag_halfw(words, node, m);
        intw before = m & mirror_slots_w(((intw)(1) << c) - 1, mirror) & header;
        const uint first = prefixes[2 * level], info = prefixes[2 * level + 1];
        const uint width_log2 = info >> 30;
        for (intw going = before != 0; lane_bits(going); going = before != 0) {
            const intw below = (before & -before) - 1;
            const intw p = node + 1 + popcount16w(header & (below | (below << 8)));
            const uintw pos = as_uint16(p - (int)first) << width_log2;
            const uintw word = as_uint16(
                gather_global(prefixes, (int)(info & 0x3fffffffu) + as_int16(pos >> 2), going, 0));
            const uintw count = (word >> ((pos & 3) << 3)) & (0xffffffffu >> (32 - (8 << width_log2)));
            index += count & as_uint16(going);
            before &= before - 1;
        }
        intw child = node, child_mask = 0, unused;
        ssvdag_downw(words, m, (intw)(level), depth, node, header, c ^ mirror, &child,
                     &child_mask, &mirror, (intw)(0), (intw)(0), &unused);
        node = child;
    }
    uintw w0 = as_uint16(gather_global(words, node, m, 0));
    uintw w1 = as_uint16(gather_global(words, node + 1, m, 0));
    mirror_leaf_w(&w0, &w1, mirror);
    return index + leaf_rank_w(w0, w1, vx, vy, vz);
}
#endif
