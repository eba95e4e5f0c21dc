// The colour of a hit voxel (built with -DTRACE_COLORS): its depth-first index by
// the index walk, then its colour from the SVCC stream.
//
// Depth-first order (client/svdag/voxel_order.py): the set voxels in the order a
// walk from the root meets them, children by increasing child index c = dx | dy
// << 1 | dz << 2, a leaf's voxels by increasing bit x + 4 y + 16 z. A voxel's index
// is the sum, over the interior nodes on its path, of the voxels of the node's
// children before the child it goes to (the pointer's *sibling prefix*), plus the
// set bits before its own bit in its leaf.
//
// Device data (layout.py's device_colors, in the words' own indexing, packed or
// unpacked):
//   prefixes   the sibling prefix of each child pointer (slot) of the levels from
//              `wide_levels` down (every node of them holds fewer than 2^32 voxels),
//              level by level in the narrowest of 1, 2 or 4 bytes that holds the
//              level's largest: words 2 L and 2 L + 1 (L < PREFIX_LEVELS) give level
//              L's first slot, and its data's first word | log2(bytes) << 30; the
//              prefix of slot s is the field of that width at byte (s - first) << log2
//              of the data (a surface's deepest levels take a byte or two: the walk's
//              loads hit the caches more often). Words 2 PREFIX_LEVELS and the next:
//              where the lane walk's table of the top levels is, and their number
//              (colors_simd.h);
//   prefix64   a ulong per slot, for the top `wide_levels` levels (their slots are the
//              lowest word indices: levels are stored root first);
//   svcc       the SVCC stream (client/svdag/colors.py) as little-endian uint
//              words, then two zero words (a field read takes two), then its block
//              table (a narrow stream's) or its group table (below).
//
// The index walk is a descent from the root along the hit voxel's path: the nodes
// the traversal has just visited, mostly still in the caches.

#ifndef SVCC_RAW_MODE
#define SVCC_RAW_MODE 9  // a block of 24-bit raw colours (colors.py's RAW_MODE)
#endif
#ifdef TRACE_COLORS
#if !defined(SVCC_GROUP_LOG2) || SVCC_GROUP_LOG2 < 1 || SVCC_GROUP_LOG2 > 12
#error "build with layout.py's COLOR_OPTIONS: -DSVCC_GROUP_LOG2=1..12"
#endif
#else
#define SVCC_GROUP_LOG2 12  // (unused without colours)
#endif

#define PREFIX_LEVELS (TRACE_MAX_DEPTH - LEAF_DEPTH)  // (interior levels at most)

// The sibling prefix of slot `slot` of level `level` (not a wide one).
static inline uint slot_prefix(global const uint *restrict prefixes, const int level,
                               const uint slot) {
    const uint first = prefixes[2 * level], info = prefixes[2 * level + 1];
    const uint width_log2 = info >> 30, pos = (slot - first) << width_log2;
    const uint word = prefixes[(info & 0x3fffffffu) + (pos >> 2)];
    return (word >> ((pos & 3) << 3)) & (0xffffffffu >> (32 - (8 << width_log2)));
}

#ifdef TRACE_SSVDAG
// An SSVDAG's index walk, through its mirrors: ssvdag_colors.h (included after this file).
static inline ulong voxel_index(global const uint *restrict words,
                                global const uint *restrict prefixes,
                                global const ulong *restrict prefix64, const int wide_levels,
                                const int depth, const int vx, const int vy, const int vz);
#else
// The depth-first index of the set voxel (vx, vy, vz): a descent from the root
// along its path, adding at each interior level the prefix of the pointer taken,
// and in its leaf the set bits before its bit.
static inline ulong voxel_index(global const uint *restrict words,
                                global const uint *restrict prefixes,
                                global const ulong *restrict prefix64, const int wide_levels,
                                const int depth, const int vx, const int vy, const int vz) {
    const int leaf_level = depth - LEAF_DEPTH;
    uint node = root_node(depth), mask = words[0];
    ulong index = 0;
    for (int level = 0; level < leaf_level; ++level) {
        const int s = depth - 1 - level;  // the level's bit of the voxel's coordinates
        const uint c = ((vx >> s) & 1) | (((vy >> s) & 1) << 1) | (((vz >> s) & 1) << 2);
        const uint slot = node + POINTERS_AT + __builtin_popcount(mask & ((1u << c) - 1u));
        index += level < wide_levels ? prefix64[slot] : (ulong)slot_prefix(prefixes, level, slot);
        const uint p = words[slot];
#ifdef TRACE_UNPACKED
        node = p;
        mask = words[p];  // (of a leaf: its first word, unused)
#else
        node = NODE_INDEX(p);
        mask = NODE_MASK(p);
#endif
    }
    const ulong bits = (ulong)words[node] | ((ulong)words[node + 1] << 32);
    const uint b = LEAF_BIT(vx & 3, vy & 3, vz & 3);
    return index + (ulong)__builtin_popcountl(bits & ((1ul << b) - 1ul));
}
#endif

// --- the SVCC stream ---------------------------------------------------------------------
// Layout (colors.py's docstring): a 32-byte header (k at byte 5, n voxels at 8, m
// blocks at 16), first_block[C + 1] and weight_base[C] (u64, C = ceil(n / 2^k)),
// m bit-packed block records of R = 2k + 57 bits (start: k, offset: k + 5, mode: 4,
// e0 and e1: 3 x 8), then the bit-packed weights. Bit p of the stream is bit p & 31
// of word p >> 5.
//
// After a wide stream's words and two zero words, the host adds a *group table*
// (layout.py's group_table): for every group of 2^H voxels (H = min(k,
// SVCC_GROUP_LOG2); groups never cross a chunk) a word lo | hi << 16, the blocks
// lo .. hi - 1 that hold its voxels, counted from its chunk's first block: the
// binary search over the chunk's records becomes one over a block or two.
//
// A narrow stream (fewer than 2^32 voxels and bits: Svcc.narrow) has the *block
// table* there instead (layout.py's block_table), built at load time:
//   groups   for every group g of 2^H voxels (H = SVCC_GROUP_LOG2), and one more, the
//            block that holds voxel min(g 2^H, n - 1): voxel v's block is one of
//            groups[g] .. groups[g + 1], g = v >> H;
//   records  from the next multiple of 4 words, a uint4 (16 bytes) per block and a
//            zero one after the last: x its first voxel, y the stream bit of its
//            first weight, z e0 | bits << 24 (bits: weight bits a voxel, 24 for a raw
//            block), w e1.
// A colour is then a record read and a field read, the records' fields ready to use.

typedef struct {
    uint k;             // chunk_log2: 2^k voxels a chunk
    uint group_log2;    // H (the group table of a wide stream)
    uint record_bits;   // R
    ulong count;        // n
    ulong groups_at;    // word of the group table (narrow: of the block table's groups)
    ulong records_at;   // word of the block table's records (narrow only)
    ulong chunks;       // C
    ulong base_at;      // word of weight_base[0] (first_block[0] is word 8)
    ulong records_bit;  // bit of block record 0
    ulong weights_bit;  // bit of the weight section
    int narrow;         // fewer than 2^32 voxels and 2^32 - 64 bits: uint indices and bits
} Svcc;

static inline ulong svcc_u64(global const uint *restrict s, const ulong word) {
    return (ulong)s[word] | ((ulong)s[word + 1] << 32);
}

// The field of `width` (1 .. 32) bits at bit p, the first the least significant.
static inline uint svcc_bits(global const uint *restrict s, const ulong p, const uint width) {
    const ulong pair = svcc_u64(s, p >> 5);
    return (uint)((pair >> (p & 31)) & ((1ul << width) - 1ul));
}

// Where the stream's sections are (the host checked the stream: colors.ColorStream.parse).
static inline Svcc svcc_open(global const uint *restrict s) {
    Svcc h;
    h.k = (s[1] >> 8) & 0xff;
    h.record_bits = 2 * h.k + 57;
    h.group_log2 = h.k < SVCC_GROUP_LOG2 ? h.k : SVCC_GROUP_LOG2;
    const ulong count = svcc_u64(s, 2), blocks = svcc_u64(s, 4);
    h.count = count;
    h.chunks = (count + (1ul << h.k) - 1ul) >> h.k;
    h.base_at = 8 + 2 * (h.chunks + 1);
    const ulong records_byte = 32 + 8 * (2 * h.chunks + 1);
    h.records_bit = 8 * records_byte;
    h.weights_bit = 8 * (records_byte + (blocks * h.record_bits + 7) / 8);
    const ulong end = h.weights_bit + svcc_u64(s, 6);  // (the header's W: weight bits)
    h.groups_at = (end + 31) / 32 + 2;
    h.narrow = count < (1ul << 32) && end < (1ul << 32) - 64;
    const ulong groups = (count + (1ul << SVCC_GROUP_LOG2) - 1) >> SVCC_GROUP_LOG2;
    h.records_at = (h.groups_at + groups + 1 + 3) & ~3ul;  // (narrow: the block table's)
    return h;
}



// The colour of voxel v of the block of record r (r.x <= v < the next block's first):
// its weight, and colors.py's exact integer lerp per channel,
//   D = 2^b - 1,  c = (e0 (D - w) + e1 w + (D - 1) / 2) / D  (b >= 1),  e0 (b = 0),
// or the raw 24-bit colour (b = 24).
static inline uint block_color(global const uint *restrict s, const uint4 r, const uint v) {
    const uint bits = r.z >> 24, e0 = r.z & 0xffffffu;
    if (bits == 0) {
        return e0;
    }
    const uint w = svcc_bits(s, r.y + (v - r.x) * bits, bits);
    if (bits == 24) {
        return w;
    }
    const uint d = (1u << bits) - 1u, bias = (d - 1u) >> 1;
    uint rgb = 0;
    for (int ch = 0; ch < 24; ch += 8) {
        const uint a = (e0 >> ch) & 0xff, b = (r.w >> ch) & 0xff;
        rgb |= ((a * (d - w) + b * w + bias) / d) << ch;
    }
    return rgb;
}

// Colour of voxel v (< n) of a narrow stream, from its block table: the last of its
// group's blocks whose first voxel is <= v (a binary search over a block or two).
static inline uint svcc_color_narrow(global const uint *restrict s, const Svcc *h,
                                     const uint v) {
    global const uint *groups = s + h->groups_at;
    global const uint4 *records = (global const uint4 *)(s + h->records_at);
    const uint g = v >> SVCC_GROUP_LOG2;
    uint lo = groups[g], hi = groups[g + 1] + 1;
    while (hi - lo > 1) {
        const uint mid = (lo + hi) >> 1;
        const int before = records[mid].x <= v;
        lo = before ? mid : lo;
        hi = before ? hi : mid;
    }
    return block_color(s, records[lo], v);
}

// Colour of voxel v (< n): r | g << 8 | b << 16 (a narrow stream's: svcc_color_narrow).
// Its block: the last of its chunk's whose start <= v's place in the chunk (a binary
// search over its group's blocks); then its weight, and the lerp of block_color, or
// the raw 24-bit colour.
static inline uint svcc_color(global const uint *restrict s, const Svcc *h, const ulong v) {
    if (h->narrow) {
        return svcc_color_narrow(s, h, (uint)v);
    }
    const uint k = h->k, R = h->record_bits;
    const ulong chunk = v >> k, g = v >> h->group_log2;
    const uint place = (uint)(v - (chunk << k));
    const ulong first = svcc_u64(s, 8 + 2 * chunk);
    const uint group = s[h->groups_at + g];
    ulong lo = first + (group & 0xffff), hi = first + (group >> 16);
    while (hi - lo > 1) {
        const ulong mid = (lo + hi) >> 1;
        const int before = svcc_bits(s, h->records_bit + mid * R, k) <= place;
        lo = before ? mid : lo;
        hi = before ? hi : mid;
    }
    const ulong r = h->records_bit + lo * R;
    const uint head = svcc_bits(s, r, 2 * k + 5);  // start | offset << k
    const uint start = head & ((1u << k) - 1u), offset = head >> k;
    const uint mode_e0 = svcc_bits(s, r + 2 * k + 5, 28);  // mode | e0 << 4
    const uint mode = mode_e0 & 15;
    const uint bits = mode == SVCC_RAW_MODE ? 24 : mode;
    const ulong at = h->weights_bit + svcc_u64(s, h->base_at + 2 * chunk) + offset +
                     (ulong)(place - start) * bits;
    const uint w = bits ? svcc_bits(s, at, bits) : 0;
    if (mode == SVCC_RAW_MODE) {
        return w;
    }
    const uint e0 = mode_e0 >> 4;
    if (bits == 0) {
        return e0;
    }
    const uint e1 = svcc_bits(s, r + 2 * k + 33, 24);
    const uint d = (1u << bits) - 1u, bias = (d - 1u) >> 1;
    uint rgb = 0;
    for (int ch = 0; ch < 24; ch += 8) {
        const uint a = (e0 >> ch) & 0xff, b = (e1 >> ch) & 0xff;
        rgb |= ((a * (d - w) + b * w + bias) / d) << ch;
    }
    return rgb;
}

// --- what a colour tracer takes --------------------------------------------------------

#ifdef TRACE_COLORS
// The kernel parameters a colour tracer adds after its own (color_out: 3 uchar a
// ray, written for hits only).
#define COLOR_PARAMS                                                                    \
    , global const uint *restrict prefixes, global const ulong *restrict prefix64,     \
        const int wide_levels, global const uint *restrict svcc,                        \
        global uchar *restrict color_out
#define COLOR_INIT(c) colors_init(&(c), prefixes, prefix64, wide_levels, svcc, color_out)
#else
#define COLOR_PARAMS
#define COLOR_INIT(c) ((c).wide_levels = 0)
#endif

// Hits waiting for their colour in the SIMD tracer (colors_simd.h): the ray and the
// voxel, W at a time.
#define DECODE_QUEUE (2 * SIMD_LANES)
typedef struct {
    int ray[DECODE_QUEUE];
    int vx[DECODE_QUEUE], vy[DECODE_QUEUE], vz[DECODE_QUEUE];
    int count;
} DecodeQueue;

// W hits on their way through the SIMD tracer's decode (colors_simd.h): n of them
// (0: none), their rays, and what the last stage found (f0 .. f2).
#define COLOR_STAGES 3
typedef struct {
    int n;
    int ray[SIMD_LANES];
    uint f0[SIMD_LANES], f1[SIMD_LANES], f2[SIMD_LANES];
} ColorBatch;

typedef struct {
#ifdef TRACE_COLORS
    global const uint *prefixes;
    global const ulong *prefix64;
    global const uint *svcc;
    global uchar *out;
    Svcc h;
    DecodeQueue queue;
    ColorBatch batch[COLOR_STAGES];
    int turn;
#endif
    int wide_levels;
} Colors;

#ifdef TRACE_COLORS
static inline void colors_init(Colors *c, global const uint *restrict prefixes,
                               global const ulong *restrict prefix64, const int wide_levels,
                               global const uint *restrict svcc, global uchar *restrict out) {
    c->prefixes = prefixes;
    c->prefix64 = prefix64;
    c->wide_levels = wide_levels;
    c->svcc = svcc;
    c->out = out;
    c->h = svcc_open(svcc);
    c->queue.count = 0;
    c->turn = 0;
    for (int k = 0; k < COLOR_STAGES; ++k) {
        c->batch[k].n = 0;
    }
}

// Writes the colour of ray i's hit voxel (vx, vy, vz).
static inline void write_color(const Colors *c, global const uint *restrict words,
                               const int depth, const int i, const int vx, const int vy,
                               const int vz) {
    const ulong index =
        voxel_index(words, c->prefixes, c->prefix64, c->wide_levels, depth, vx, vy, vz);
    const uint rgb = svcc_color(c->svcc, &c->h, index);
    c->out[3 * i] = (uchar)rgb;
    c->out[3 * i + 1] = (uchar)(rgb >> 8);
    c->out[3 * i + 2] = (uchar)(rgb >> 16);
}

// The depth-first index of each set voxel voxels[3 i ..] (i < count): the index walk
// alone, for the tests.
kernel void voxel_indices(global const uint *restrict words, const int depth,
                          global const uint *restrict prefixes,
                          global const ulong *restrict prefix64, const int wide_levels,
                          global const int *restrict voxels, const int count,
                          global ulong *restrict out) {
    const int i = get_global_id(0);
    if (i < count) {
        out[i] = voxel_index(words, prefixes, prefix64, wide_levels, depth, voxels[3 * i],
                             voxels[3 * i + 1], voxels[3 * i + 2]);
    }
}

// The colours of voxels index[0 .. count - 1] of the stream (3 uchar each): the
// decoder alone, for the tests.
kernel void decode_colors(global const uint *restrict svcc, global const ulong *restrict index,
                          const int count, global uchar *restrict out) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    const Svcc h = svcc_open(svcc);
    const uint rgb = svcc_color(svcc, &h, index[i]);
    out[3 * i] = (uchar)rgb;
    out[3 * i + 1] = (uchar)(rgb >> 8);
    out[3 * i + 2] = (uchar)(rgb >> 16);
}
#endif
