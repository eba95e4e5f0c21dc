// The DAG as the tracers read it: the payload's layout on the device, and the
// small helpers of a descent that the scalar and the SIMD tracer share.
//
// The `.svdag` payload (docs/format.md): an interior node at word p is a child
// mask (bits 0-7) followed by one word index per present child, in increasing
// child index c = dx | dy << 1 | dz << 2; a leaf is a 4x4x4 block stored as a
// 64-bit mask in two words, voxel (x, y, z) of the block at bit LEAF_BIT(x, y, z)
// = x + 4 y + 16 z.
//
// Device copy ("packed words", made by layout.py's pack_words at upload): the
// child's 8-bit mask moves into the top byte of every child pointer, ptr | mask <<
// 24: for an interior child its child mask, for a leaf child its block mask (bit c
// set when the leaf's 2x2x2 block c, same child numbering, holds a set voxel). A
// descent then costs one dependent load instead of two (pointer, then mask),
// which is what the traversal waits on, and an interior node below the root is
// its child pointers alone (no mask word: a sixth fewer words to cache); ptr is
// the index of its first pointer (of a leaf, its first word). The root's mask
// stays at word 0, its pointers from word 1. It needs word indices below 2^24;
// larger payloads are uploaded unchanged and the kernels built with
// -DTRACE_UNPACKED, which loads the child's mask (or computes the leaf's block
// mask) instead.

// Levels on a traversal's stack: interior nodes and leaves, depth - 1 of them.
#define MAX_STACK_LEVELS (TRACE_MAX_DEPTH - 1)
#define TINY_DIRECTION 1e-20f  // what a zero direction component becomes

// A packed child pointer or stack entry: word index (bits 0-23, PACKED_INDEX_BITS)
// and mask (24-31).
#if PACKED_INDEX_BITS != 24
#error "a packed pointer's mask is its top byte (PACKED_INDEX_BITS 24)"
#endif
#define NODE_INDEX(e) ((e) & ((1 << PACKED_INDEX_BITS) - 1))
#define NODE_MASK(e) (((e) >> PACKED_INDEX_BITS) & 0xff)
#if defined(TRACE_UNPACKED) || defined(TRACE_SSVDAG)  // (ssvdag.h: the mask apart)
#define STACK_ENTRY(node, mask) (node)
#else
#define STACK_ENTRY(node, mask) ((node) | ((mask) << PACKED_INDEX_BITS))
#endif

// 2x2x2 block at the corner of a 4x4x4 leaf: bits x + 4y + 16z for x, y, z in {0, 1}.
#define LEAF_BLOCK2 0x330033u

// The block mask of a leaf (words lo, hi): bit c = bx | by << 1 | bz << 2 set when
// the 2x2x2 block at (2 bx, 2 by, 2 bz) holds a set voxel. Block c lies in word bz,
// at bit 2 bx + 8 by of the word.
static inline uint leaf_blocks(uint lo, uint hi) {
    uint m = 0;
    for (int c = 0; c < 8; ++c) {
        const uint w = (c & 4) ? hi : lo;
        m |= (uint)(((w >> (2 * (c & 1) + 8 * ((c >> 1) & 1))) & LEAF_BLOCK2) != 0) << c;
    }
    return m;
}

// The voxel mask of the leaf's 2x2x2 block c (bit v = vx | vy << 1 | vz << 2, the
// numbering of a node's children), from the leaf word w holding it (word c >> 2):
// its voxels are bits 0, 1, 4, 5, 16, 17, 20, 21 of w >> (2 bx + 8 by).
static inline uint block_voxels(uint w, uint c) {
    const uint s = w >> (((c & 1) << 1) | ((c & 2) << 2));
    return (s & 3) | ((s >> 2) & 0xc) | ((s >> 12) & 0x30) | ((s >> 14) & 0xc0);
}

// Where a node's child pointers start (from the word index that names it), and the
// root's index.
#ifdef TRACE_UNPACKED
#define POINTERS_AT 1  // after the mask word
#else
#define POINTERS_AT 0
#endif
static inline int root_node(const int depth) {
    return POINTERS_AT == 0 && depth > LEAF_DEPTH ? 1 : 0;
}

// The root's mask: its child mask, or the block mask when the root is a leaf.
static inline uint root_mask(global const uint *restrict words, const int depth) {
    return depth == LEAF_DEPTH ? leaf_blocks(words[0], words[1]) : words[0];
}

