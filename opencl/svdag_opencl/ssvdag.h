// The SSVDAG encoding as the tracers read it (trace_ssvdag.cl, -DTRACE_SSVDAG):
// the payload of docs/format.md, "The ssvdag encoding" uploaded as it is, and a small table
// (service/svdag_service/tracer/ssvdag_layout.py) that turns a pointer into the
// place of its node.
//
// Payload. An interior level is a run of 16-bit halfwords; a node at halfword h
// is its header (bits 0-7 the child mask, bits 8-15 the long flags: bit 8 + c set
// when child c's pointer is 32 bits), then one pointer per present child in
// increasing child index: short (1 halfword, t << 13 | n: the child's number n
// among the first 8192 nodes of its level) or long (2 halfwords, low first,
// t << 29 | x: the halfword x of its level where the child starts, or below the
// leaf level the leaf's number x); t is the mirror to apply to the child. A leaf
// is two words, the 64-bit mask, as in the plain layout.
//
// Device words (ssvdag_layout.py): a table, the payload, two zero words, then the
// child headers, in one buffer, so that the traversal's functions take the same
// `words` as the plain ones. Node names are indices into that buffer: an interior
// node is the index of its header among its halfwords, a leaf the index of its
// first word (both below 2^30: ssvdag_layout.py checks). The child headers hold,
// for the first halfword of each pointer, its child's mask as stored (an interior
// child's header, a leaf's block mask): a descent reads its child's mask beside
// the pointer, and the child only when the ray goes on into it, as the plain
// tracer's packed pointers carry their child's mask (dag.h). The table:
//   word L < TRACE_MAX_DEPTH, SSVDAG_BASE(L): the name of level L's start (a
//       halfword index for an interior level, a word index for the leaf level);
//   word SSVDAG_ROOT_MIRROR, SSVDAG_ROOT: the root's mirror and name;
//   word SSVDAG_MASKS: the halfword index, in the words, of the child headers
//       less the payload's first halfword name: the child header of pointer
//       halfword p is halfword words[SSVDAG_MASKS] + p (ssvdag_child_mask);
//   from word SSVDAG_TABLE_AT, each interior level's short table: 2^13 words a
//       level, SSVDAG_SHORT_NAME(L, n) the name of node n of level L, for the
//       first min(8192, nodes) nodes (the targets of short pointers). A leaf's
//       name is its level's base plus twice its number, short or long.
#if defined(TRACE_UNPACKED)
#error "an SSVDAG payload is uploaded as it is: no -DTRACE_UNPACKED"
#endif

#ifndef SSVDAG_TABLE_AT
#error "build with the -D options of svdag_opencl.constants"
#endif
#define SSVDAG_BASE(level) (level)
#define SSVDAG_ROOT_MIRROR TRACE_MAX_DEPTH
#define SSVDAG_ROOT (TRACE_MAX_DEPTH + 1)
#define SSVDAG_MASKS (TRACE_MAX_DEPTH + 2)
#define SSVDAG_SHORT_BITS 13  // a short pointer: mirror << 13 | node number
#define SSVDAG_LONG_BITS 29   // a long one: mirror << 29 | halfword (or leaf number)
#define SSVDAG_SHORT_NAME(level, n) (SSVDAG_TABLE_AT + ((level) << SSVDAG_SHORT_BITS) + (n))

// A stack entry's second word: the node's mask (its header, or a leaf's block
// mask) and the mirror it is seen under.
#define SSVDAG_MASK_WORD(mask, mirror) ((mask) | ((mirror) << 16))
#define SSVDAG_WORD_MASK(e) ((e) & 0xffff)
#define SSVDAG_WORD_MIRROR(e) (((e) >> 16) & 7)

// The block mask of a leaf (dag.h's leaf_blocks, without the loop): in each z half
// (one word) block (bx, by) holds the bits 2 bx + 8 by + {0, 1, 4, 5, 16, 17, 20,
// 21}; OR-ing the word with itself shifted by 1 (x), 4 (y) and 16 (z) gathers each
// block's 8 bits at its first, bits 0, 2, 8, 10.
static inline uint ssvdag_half_blocks(uint w) {
    uint u = w | (w >> 1);
    u |= u >> 4;
    u |= u >> 16;
    return (u & 1) | ((u >> 1) & 2) | ((u >> 6) & 4) | ((u >> 7) & 8);
}
static inline uint ssvdag_leaf_blocks(uint lo, uint hi) {
    return ssvdag_half_blocks(lo) | (ssvdag_half_blocks(hi) << 4);
}

// Halfword p of the payload (little-endian words: halfword 2 i is word i's low half).
static inline uint ssvdag_half(global const uint *restrict words, uint p) {
    return ((global const ushort *)words)[p];
}

// The root's mask: its child mask, or at depth 2 (the root a leaf) its block mask.
static inline uint ssvdag_root_mask(global const uint *restrict words, const int depth) {
    const uint r = words[SSVDAG_ROOT];
    return depth == LEAF_DEPTH ? ssvdag_leaf_blocks(words[r], words[r + 1]) : ssvdag_half(words, r);
}

// The mask of the child a pointer points to (an interior child's header, a leaf's
// block mask, in its stored frame), the child headers' halfword of the pointer's
// first halfword p: halfword words[SSVDAG_MASKS] + p.
static inline uint ssvdag_child_mask(global const uint *restrict words, uint p) {
    return ssvdag_half(words, words[SSVDAG_MASKS] + p);
}

// The child in stored slot `slot` of the interior node `node` of level `level`
// (header `header`): its name, its mask, and the mirror it adds. The pointer
// follows the header after one halfword per present child before it and one more
// per long one: popcount(header & (b | b << 8)), b the slots below. The child's
// mask (its header) is the pointer's child header, so that the child itself is
// read only when the ray goes on into it (as the plain tracer's packed pointers
// carry their child's mask).
static inline void ssvdag_down(global const uint *restrict words, const int level,
                               const int depth, const uint node, const uint header,
                               const int slot, uint *child, uint *child_mask, int *mirror) {
    const uint below = (1u << slot) - 1u;
    const uint p = node + 1 + __builtin_popcount(header & (below | (below << 8)));
    const uint lo = ssvdag_half(words, p);
    const int next = level + 1;
    uint number, t;
    const int is_long = (header >> (8 + slot)) & 1;
    if (is_long) {
        const uint v = lo | (ssvdag_half(words, p + 1) << 16);
        t = v >> SSVDAG_LONG_BITS;
        number = v & ((1u << SSVDAG_LONG_BITS) - 1u);  // halfword in its level, or a leaf
    } else {
        t = lo >> SSVDAG_SHORT_BITS;
        number = lo & ((1u << SSVDAG_SHORT_BITS) - 1u);  // node number
    }
    *mirror ^= (int)t;
    *child_mask = ssvdag_child_mask(words, p);
    if (next == depth - LEAF_DEPTH) {  // a leaf: two words
        *child = words[SSVDAG_BASE(next)] + 2 * number;
    } else if (is_long) {
        *child = words[SSVDAG_BASE(next)] + number;
    } else {  // the level's short node n
        *child = words[SSVDAG_SHORT_NAME(next, number)];
    }
}
