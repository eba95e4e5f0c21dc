// The depth-first index of a hit voxel in an SSVDAG (trace_ssvdag.cl, -DTRACE_COLORS):
// colors.h's voxel_index, through the mirrors met on the voxel's path.
//
// The colours are in the grid's depth-first order (docs/format.md, "Header (ssvdag)"),
// whatever mirrors the nodes are stored under. A node seen under mirror M holds its
// world child c in stored slot c ^ M, so the children before c in the world order sit
// in the stored slots {c' ^ M : c' < c}: the world mask (1 << c) - 1 with each bit s
// moved to s ^ M (mirror_slots). That set is no run of the stored order once M != 0,
// so the device holds no sibling prefix but, for each pointer, the voxel count of the
// node it points to (ssvdag_layout.py's pointer_counts), and the walk adds the counts
// of the pointers in those slots. In the leaf, seen under M, the voxels before the
// hit are the set bits below its world bit in the world leaf, mirror_leaf(leaf, M).
//
// Device data: colors.h's `prefixes` layout, indexed by the name (device halfword) of a
// pointer's first halfword instead of a slot's word: per interior level its first
// pointer name and its data's word | log2(bytes) << 30, each field the count of the
// pointer's child; `prefix64` a ulong per pointer name for the top `wide_levels`
// levels (a child of 2^32 voxels or more). No top table (its level count is 0).

// The depth-first index of the set voxel (vx, vy, vz): a descent from the root along
// its path, adding at each interior level the counts of the world children before the
// one it goes to, and in its (mirrored) leaf the set bits before its bit.
static inline ulong voxel_index(global const uint *restrict words,
                                global const uint *restrict prefixes,
                                global const ulong *restrict prefix64, const int wide_levels,
                                const int depth, const int vx, const int vy, const int vz) {
    const int leaf_level = depth - LEAF_DEPTH;
    uint node = words[SSVDAG_ROOT];
    int mirror = (int)words[SSVDAG_ROOT_MIRROR];
    ulong index = 0;
    for (int level = 0; level < leaf_level; ++level) {
        const int s = depth - 1 - level;  // the level's bit of the voxel's coordinates
        const uint c = ((vx >> s) & 1) | (((vy >> s) & 1) << 1) | (((vz >> s) & 1) << 2);
        const uint header = ssvdag_half(words, node);
        for (uint b = mirror_slots((1u << c) - 1u, mirror) & header; b; b &= b - 1u) {
            const uint below = (1u << __builtin_ctz(b)) - 1u;
            const uint p = node + 1 + __builtin_popcount(header & (below | (below << 8)));
            index += level < wide_levels ? prefix64[p] : (ulong)slot_prefix(prefixes, level, p);
        }
        uint child, child_mask;
        ssvdag_down(words, level, depth, node, header, (int)c ^ mirror, &child, &child_mask,
                    &mirror);
        node = child;
    }
    const ulong bits = mirror_leaf((ulong)words[node] | ((ulong)words[node + 1] << 32), mirror);
    const uint b = LEAF_BIT(vx & 3, vy & 3, vz & 3);
    return index + (ulong)__builtin_popcountl(bits & ((1ul << b) - 1ul));
}
