// The SVCC colour encoder: one work-item a chunk of CHUNK = 2^CHUNK_LOG2 voxels.
//
// The stream's layout is client/svdag/colors.py's (its module docstring). A chunk's blocks
// depend on its own voxels only, so every chunk is encoded on its own: the work-item cuts
// its chunk into blocks and writes their records and weights bit-packed (LSB-first) from
// bit 0 of its own output rows; the host joins the rows of all chunks at their bit offsets
// and writes the tables.
//
// A chunk's blocks are the shortest path of a graph of candidate blocks (see "the block
// graph" below): exact one-colour blocks, b-bit blocks from chains of fits (the principal
// axis of the colours, its line's ends moved inwards by 3/4 of the error, galloping
// searches over the length), and raw blocks. Every block is checked on every voxel
// before it is written, so each channel of each voxel decodes within max_error. All
// arithmetic is integer: the stream is the same on every device and every run.

#ifndef CHUNK_LOG2
#error "color_encode.cl is built with -DCHUNK_LOG2=k"
#endif
#if CHUNK_LOG2 < 1 || CHUNK_LOG2 > 12
#error "CHUNK_LOG2 must be 1..12"
#endif

#define CHUNK (1 << CHUNK_LOG2)
#define RECORD_BITS (2 * CHUNK_LOG2 + 57)
#define RECORD_WORDS ((CHUNK * RECORD_BITS + 31) / 32)
#define WEIGHT_WORDS ((CHUNK * 24 + 31) / 32)
#define RAW_MODE 9
#define RAW_BITS 24
#define MAX_LERP_BITS 8
#define AXIS_ITERATIONS 4
#define AXIS_BITS 15     // the principal axis is kept below 2^AXIS_BITS a component
#define FIT_CACHE 16     // endpoint candidates remembered per block start (by length)
#define SHORT_RUN 4      // a chain's run shorter than this is short: the next searches skip
#define MAX_SKIP 16      // ... over up to this many voxels
#define REFINE 2         // bisection steps after a chain's search doubled its length

typedef struct {
    int len;
    int mode;
    int e0[3];
    int e1[3];
} Block;

// Endpoint candidates of one block length: up to two pairs (e0, e1).
typedef struct {
    int len;
    int pairs;
    int e[2][2][3];
} Candidates;

// ---- bit writer: LSB-first fields into 32-bit words --------------------------------

typedef struct {
    ulong acc;  // bits not yet written, the first the least significant
    int held;   // how many
    int words;  // words written
} BitWriter;

static void put_bits(BitWriter *w, __global uint *out, uint value, int width) {
    // width <= 32; value < 2^width
    w->acc |= (ulong)value << w->held;
    w->held += width;
    if (w->held >= 32) {
        out[w->words++] = (uint)w->acc;
        w->acc >>= 32;
        w->held -= 32;
    }
}

static void flush_bits(BitWriter *w, __global uint *out) {
    if (w->held > 0) {
        out[w->words++] = (uint)w->acc;  // the bits above the last field are 0
        w->acc = 0;
        w->held = 0;
    }
}

// ---- integer helpers ---------------------------------------------------------------

static long floor_div(long a, long b) {  // b > 0
    long q = a / b;
    return (a % b != 0 && a < 0) ? q - 1 : q;
}

static int clamp_int(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

static int iabs(int v) { return v < 0 ? -v : v; }

static long labs_(long v) { return v < 0 ? -v : v; }

// floor(x / D) for 0 <= x < 2^16 and D = 2^b - 1 <= 255 is (x * ceil(2^24 / D)) >> 24: with
// e = ceil(2^24 / D) D - 2^24 < D, the product overshoots x / D by x e / (D 2^24) < 1 / D.
__constant uint RECIP24[MAX_LERP_BITS + 1] = {
    0, 16777216, 5592406, 2396746, 1118482, 541201, 266306, 132105, 65794};


// ---- fits --------------------------------------------------------------------------

// Prefix sums of a chunk's colours: row i holds the sums over voxels 0 .. i - 1 of r, g, b,
// rr, rg, rb, gg, gb, bb (at most 2^12 * 2^16 < 2^31 each).
#define SUMS 9

static void prefix_sums(__global const uchar *rgb, int len, __global int *sums) {
    int acc[SUMS] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    for (int i = 0; i <= len; ++i) {
        for (int k = 0; k < SUMS; ++k) sums[SUMS * i + k] = acc[k];
        if (i == len) break;
        int r = rgb[3 * i], g = rgb[3 * i + 1], b = rgb[3 * i + 2];
        acc[0] += r; acc[1] += g; acc[2] += b;
        acc[3] += r * r; acc[4] += r * g; acc[5] += r * b;
        acc[6] += g * g; acc[7] += g * b; acc[8] += b * b;
    }
}

// The principal axis of the colours of voxels lo .. lo + len - 1 (len >= 2), by power
// iteration on the scatter matrix len * sum(c c^T) - sum(c) sum(c)^T (exact integers,
// at most 2^12 * 2^12 * 2^14 = 2^38 an entry), the vector rescaled below 2^AXIS_BITS
// after each step. Returns 0 when all colours are equal (no axis). s: the colour sum.
static int principal_axis(__global const int *sums, int lo, int len, long s[3], long v[3]) {
    __global const int *a = sums + SUMS * lo, *b = sums + SUMS * (lo + len);
    long q[6];
    for (int k = 0; k < 3; ++k) s[k] = b[k] - a[k];
    for (int k = 0; k < 6; ++k) q[k] = b[3 + k] - a[3 + k];
    long c[3][3];
    c[0][0] = len * q[0] - s[0] * s[0];
    c[0][1] = c[1][0] = len * q[1] - s[0] * s[1];
    c[0][2] = c[2][0] = len * q[2] - s[0] * s[2];
    c[1][1] = len * q[3] - s[1] * s[1];
    c[1][2] = c[2][1] = len * q[4] - s[1] * s[2];
    c[2][2] = len * q[5] - s[2] * s[2];
    int k = 0;
    if (c[1][1] > c[k][k]) k = 1;
    if (c[2][2] > c[k][k]) k = 2;
    if (c[k][k] == 0) return 0;
    v[0] = c[0][k]; v[1] = c[1][k]; v[2] = c[2][k];
    long last[3] = {0, 0, 0};
    for (int it = 0; it <= AXIS_ITERATIONS; ++it) {
        long m = max(max(labs_(v[0]), labs_(v[1])), labs_(v[2]));
        int shift = max(0, 64 - (int)clz(m) - AXIS_BITS);  // m >> shift < 2^AXIS_BITS
        v[0] >>= shift; v[1] >>= shift; v[2] >>= shift;  // (arithmetic: rounds down)
        if (it == AXIS_ITERATIONS || (v[0] == last[0] && v[1] == last[1] && v[2] == last[2]))
            break;  // (the last step changed nothing)
        last[0] = v[0]; last[1] = v[1]; last[2] = v[2];
        long x = c[0][0] * v[0] + c[0][1] * v[1] + c[0][2] * v[2];
        long y = c[1][0] * v[0] + c[1][1] * v[1] + c[1][2] * v[2];
        long z = c[2][0] * v[0] + c[2][1] * v[1] + c[2][2] * v[2];
        if (x == 0 && y == 0 && z == 0) break;
        v[0] = x; v[1] = y; v[2] = z;
    }
    return (v[0] | v[1] | v[2]) != 0;
}

static void colour_at(__global const uchar *rgb, int i, int out[3]) {
    out[0] = rgb[3 * i];
    out[1] = rgb[3 * i + 1];
    out[2] = rgb[3 * i + 2];
}

// The point of the principal line through the mean at projection t (t = (len c - s) . v
// for a colour c, mean = s / len): round(mean + t v / (len |v|^2)), clamped to 0..255,
// i.e. (s |v|^2 + v t) / (len |v|^2) rounded half up (|s| |v|^2, |v t| < 2^52).
static void line_point(const long s[3], const long v[3], int len, long t, int out[3]) {
    long vv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    long den = len * vv;
    for (int ch = 0; ch < 3; ++ch)
        out[ch] = clamp_int((int)floor_div(2 * (s[ch] * vv + v[ch] * t) + den, 2 * den), 0, 255);
}

// The endpoint pairs to try for voxels lo .. lo + len - 1, the likelier to fit first:
// - lossless: the colours of the extreme projections on the principal axis (exact);
// - else the ends of the principal line through the mean at the extreme projections,
//   both moved inwards by INSET = 3 E / 4 in their largest channel (the extreme colours
//   stay within E of the end levels when they lie near the line, and the levels are
//   closer), then those ends themselves (svdag.colors.encode's second pair).
static void endpoint_candidates(__global const uchar *rgb, __global const int *sums, int lo,
                                int len, int error, Candidates *out) {
    long s[3], v[3];
    out->len = len;
    out->pairs = 1;
    if (len == 2) {  // the two colours
        colour_at(rgb, lo, out->e[0][0]);
        colour_at(rgb, lo + 1, out->e[0][1]);
        return;
    }
    if (len < 2 || !principal_axis(sums, lo, len, s, v)) {
        colour_at(rgb, lo, out->e[0][0]);
        colour_at(rgb, lo, out->e[0][1]);
        return;
    }
    int c0[3];
    colour_at(rgb, lo, c0);
    int t_min = 0, t_max = 0, i_min = lo, i_max = lo;  // t = (c - c0) . v, |t| < 2^25
    for (int i = lo + 1; i < lo + len; ++i) {
        int t = (rgb[3 * i] - c0[0]) * (int)v[0] + (rgb[3 * i + 1] - c0[1]) * (int)v[1] +
                (rgb[3 * i + 2] - c0[2]) * (int)v[2];
        if (t < t_min) { t_min = t; i_min = i; }
        if (t > t_max) { t_max = t; i_max = i; }
    }
    if (error == 0) {
        colour_at(rgb, i_min, out->e[0][0]);
        colour_at(rgb, i_max, out->e[0][1]);
        return;
    }
    // projections from the mean: (len c - s) . v = len t + (len c0 - s) . v
    long shift = (len * c0[0] - s[0]) * v[0] + (len * c0[1] - s[1]) * v[1] +
                 (len * c0[2] - s[2]) * v[2];
    int ends[2][3];
    line_point(s, v, len, len * (long)t_min + shift, ends[0]);
    line_point(s, v, len, len * (long)t_max + shift, ends[1]);
    int span[3], reach = 0, inset = 3 * error / 4;
    for (int ch = 0; ch < 3; ++ch) {
        span[ch] = ends[1][ch] - ends[0][ch];
        reach = max(reach, iabs(span[ch]));
    }
    int p = 0;
    if (reach > 0 && inset > 0) {
        for (int ch = 0; ch < 3; ++ch) {
            // each channel moves by span inset / reach, rounded, at most half the span
            int step = 2 * inset >= reach ? span[ch] / 2
                                          : (int)floor_div(2L * span[ch] * inset + reach, 2L * reach);
            out->e[p][0][ch] = ends[0][ch] + step;
            out->e[p][1][ch] = ends[1][ch] - step;
        }
        ++p;
    }
    for (int ch = 0; ch < 3; ++ch) {
        out->e[p][0][ch] = ends[0][ch];
        out->e[p][1][ch] = ends[1][ch];
    }
    out->pairs = p + 1;
}

// A bits-bit block's constants (bits >= 1): D = 2^bits - 1, each channel's
// e0 D + (D - 1) / 2 and span e1 - e0, the reciprocals of D and of 2 |span|^2.
typedef struct {
    int base[3], span[3], e0[3];
    int d, norm;
    uint recip;  // RECIP24[bits]
    long inv;    // floor(2^31 / |span|^2) = floor(2^32 / (2 |span|^2)); 0 for e0 = e1 or D = 1
} Lerp;

static Lerp make_lerp(const int e0[3], const int e1[3], int bits) {
    Lerp l;
    l.d = (1 << bits) - 1;
    l.recip = RECIP24[bits];
    l.norm = 0;
    for (int ch = 0; ch < 3; ++ch) {
        l.e0[ch] = e0[ch];
        l.span[ch] = e1[ch] - e0[ch];
        l.base[ch] = e0[ch] * l.d + (l.d - 1) / 2;
        l.norm += l.span[ch] * l.span[ch];
    }
    l.inv = l.norm > 0 && bits > 1 ? (long)((1u << 31) / (uint)l.norm) : 0;  // (D = 1: unused)
    return l;
}

// The error (largest channel) of weight w for colour c: the decoded channel is
// (e0 (D - w) + e1 w + (D - 1) / 2) / D = (base + span w) / D, rounded down.
static int weight_error(const int c[3], const Lerp *l, int w) {
    int e = 0;
    for (int ch = 0; ch < 3; ++ch) {
        uint x = (uint)(l->base[ch] + l->span[ch] * w);
        e = max(e, iabs(c[ch] - (int)(((ulong)x * l->recip) >> 24)));
    }
    return e;
}

// The weight nearest to colour c's projection on the block's line:
// round((c - e0) . span D / |span|^2) = floor((2 dot D + |span|^2) / (2 |span|^2)), here
// by the reciprocal (so at times one less), clamped to 0 .. D.
static int projected_weight(const int c[3], const Lerp *l) {
    int dot = (c[0] - l->e0[0]) * l->span[0] + (c[1] - l->e0[1]) * l->span[1] +
              (c[2] - l->e0[2]) * l->span[2];
    long x = 2L * dot * l->d + l->norm;
    return clamp_int((int)((x * l->inv) >> 32), 0, l->d);
}

// The larger channel difference of colour c from e0 + k span (k = 0, 1: a 1-bit block's
// two colours, its only levels).
static int end_error(const int c[3], const Lerp *l, int k) {
    int e = 0;
    for (int ch = 0; ch < 3; ++ch) e = max(e, iabs(c[ch] - l->e0[ch] - k * l->span[ch]));
    return e;
}

// A weight of colour c within the error, the projected one if it is, else the first
// of its neighbours q - 1, q + 1, q - 2, q + 2 that is; -1 if none is.
static int weight_within(const int c[3], const Lerp *l, int error) {
    if (l->d == 1) {
        if (end_error(c, l, 0) <= error) return 0;
        return end_error(c, l, 1) <= error ? 1 : -1;
    }
    int q = projected_weight(c, l);
    if (weight_error(c, l, q) <= error) return q;
    const int around[4] = {-1, 1, -2, 2};
    for (int k = 0; k < 4; ++k) {
        int w = q + around[k];
        if (w >= 0 && w <= l->d && weight_error(c, l, w) <= error) return w;
    }
    return -1;
}

// The weight of least error for colour c among q - 2 .. q + 2 (q: the projected
// weight), the first such; *err gets its error.
static int best_weight(const int c[3], const Lerp *l, int *err) {
    if (l->d == 1) {
        int e0 = end_error(c, l, 0), e1 = end_error(c, l, 1);
        *err = min(e0, e1);
        return e1 < e0;
    }
    int q = projected_weight(c, l);
    int best = q, best_err = weight_error(c, l, q);
    for (int w = max(q - 2, 0); w <= min(q + 2, l->d); ++w) {
        int e = weight_error(c, l, w);
        if (e < best_err) { best_err = e; best = w; }
    }
    *err = best_err;
    return best;
}

// Whether every voxel from .. to - 1 has a weight within the error.
static bool weights_fit(__global const uchar *rgb, int from, int to, const Lerp *l, int error) {
    for (int i = from; i < to; ++i) {
        int c[3];
        colour_at(rgb, i, c);
        if (weight_within(c, l, error) < 0) return false;
    }
    return true;
}

// The candidates of length len for the block start lo: from the cache, or computed.
static const Candidates *candidates_of(__global const uchar *rgb, __global const int *sums,
                                       int lo, int len, int error,
                                       Candidates cache[FIT_CACHE]) {
    Candidates *slot = &cache[len % FIT_CACHE];
    if (slot->len != len) endpoint_candidates(rgb, sums, lo, len, error, slot);
    return slot;
}

static void set_block(Block *out, int len, int bits, const int e0[3], const int e1[3]) {
    out->len = len;
    out->mode = bits;
    for (int ch = 0; ch < 3; ++ch) {
        out->e0[ch] = e0[ch];
        out->e1[ch] = e1[ch];
    }
}

// Whether voxels lo .. lo + len - 1 fit one bits-bit block (bits >= 1) with one of the
// candidate pairs (the first that does goes to *out); the voxels from split on are
// checked first (where a pair fails, when the voxels before split fit another pair).
static bool fit(__global const uchar *rgb, __global const int *sums, int lo, int len,
                int split, int bits, int error, Candidates cache[FIT_CACHE], Block *out) {
    const Candidates *cand = candidates_of(rgb, sums, lo, len, error, cache);
    for (int p = 0; p < cand->pairs; ++p) {
        Lerp l = make_lerp(cand->e[p][0], cand->e[p][1], bits);
        if (weights_fit(rgb, split, lo + len, &l, error) && weights_fit(rgb, lo, split, &l, error)) {
            set_block(out, len, bits, cand->e[p][0], cand->e[p][1]);
            return true;
        }
    }
    return false;
}

// ---- the block graph ----------------------------------------------------------------
//
// A chunk's blocks are a shortest path: from voxel p, a block of mode m may end at any q
// with p < q <= reach_m[p], costing RECORD_BITS + bits(m) (q - p); a raw block may end
// anywhere. reach_0 is exact for one-colour blocks (every channel's range within 2 E).
// For b-bit blocks, chains give it: a chain cuts the chunk greedily into long b-bit
// blocks that the fits find (grow below; where they stay short it searches at every few
// voxels only), and each chain block's endpoint pair holds within the error over all of
// its neighbouring voxels that the search and a backward scan reach (a *run*); any part of a run
// is a block with the run's endpoints, so reach_b[p] is the furthest run end over the
// runs of p (p itself when none), with the pair of that run. reach_m is non-decreasing
// in p, so the shortest path's minima over q are sliding-window minima (deques).

// The scratch of one chunk, in bytes: prefix sums, costs, choices, pairs, reaches, deques.
#define SUMS_AT 0
#define COST_AT (SUMS_AT + 4 * SUMS * (CHUNK + 1))
#define CHOICE_AT (COST_AT + 4 * (CHUNK + 1))
#define PAIR_AT (CHOICE_AT + 4 * CHUNK)
#define REACH_AT (PAIR_AT + 8 * MAX_LERP_BITS * CHUNK)
#define DEQUE_AT (REACH_AT + 2 * (MAX_LERP_BITS + 1) * CHUNK)
#define SCRATCH_BYTES ((DEQUE_AT + 2 * (MAX_LERP_BITS + 1) * (CHUNK + 1) + 63) / 64 * 64)

typedef struct {
    __global int *sums;      // SUMS (CHUNK + 1)
    __global int *cost;      // CHUNK + 1: bits of the cheapest blocks from voxel p to the end
    __global int *choice;    // CHUNK: their first block's end q | mode << 16
    __global uint *pairs;    // MAX_LERP_BITS CHUNK pairs: b-bit run endpoints at p, packed
    __global ushort *reach;  // (MAX_LERP_BITS + 1) CHUNK: reach_m[p]
    __global ushort *deque;  // (MAX_LERP_BITS + 1) (CHUNK + 1)
} Scratch;

static Scratch scratch_of(__global uchar *base) {
    Scratch s;
    s.sums = (__global int *)(base + SUMS_AT);
    s.cost = (__global int *)(base + COST_AT);
    s.choice = (__global int *)(base + CHOICE_AT);
    s.pairs = (__global uint *)(base + PAIR_AT);
    s.reach = (__global ushort *)(base + REACH_AT);
    s.deque = (__global ushort *)(base + DEQUE_AT);
    return s;
}

static uint pack_rgb(const int c[3]) { return (uint)(c[0] | c[1] << 8 | c[2] << 16); }

static void unpack_rgb(uint v, int c[3]) {
    c[0] = v & 0xFF;
    c[1] = v >> 8 & 0xFF;
    c[2] = v >> 16 & 0xFF;
}

// The end of the longest window from each voxel p whose channel ch spans at most 2 E
// (two pointers; deques of the window's maxima and minima, by index), min-ed into
// reach[p]: a one-colour block holds when each channel's range is within 2 E.
static void channel_reach(__global const uchar *rgb, int n, int ch, int error,
                          __global ushort *reach, __global ushort *dq_max,
                          __global ushort *dq_min) {
    int h_max = 0, t_max = 0, h_min = 0, t_min = 0, end = 0;
    for (int p = 0; p < n; ++p) {
        for (; end < n; ++end) {
            int v = rgb[3 * end + ch];
            int mx = h_max < t_max ? max(v, (int)rgb[3 * dq_max[h_max] + ch]) : v;
            int mn = h_min < t_min ? min(v, (int)rgb[3 * dq_min[h_min] + ch]) : v;
            if (mx - mn > 2 * error) break;
            while (t_max > h_max && rgb[3 * dq_max[t_max - 1] + ch] <= v) --t_max;
            dq_max[t_max++] = (ushort)end;
            while (t_min > h_min && rgb[3 * dq_min[t_min - 1] + ch] >= v) --t_min;
            dq_min[t_min++] = (ushort)end;
        }
        if (ch == 0 || end < reach[p]) reach[p] = (ushort)end;
        if (h_max < t_max && dq_max[h_max] == p) ++h_max;
        if (h_min < t_min && dq_min[h_min] == p) ++h_min;
    }
}

// reach_0: for each voxel p, the end of the longest one-colour block from p.
static void flat_reach(__global const uchar *rgb, int n, int error, Scratch *s) {
    for (int ch = 0; ch < 3; ++ch)
        channel_reach(rgb, n, ch, error, s->reach, s->deque, s->deque + (CHUNK + 1));
}

// Whether voxel i's colour has a weight within the error in the block l.
static bool holds(__global const uchar *rgb, int i, const Lerp *l, int error) {
    int c[3];
    colour_at(rgb, i, c);
    return weight_within(c, l, error) >= 0;
}

// A long bits-bit block from lo (not past hi): a fit at length start (halved while none
// is found), its pair extended over every next voxel that it holds; then fits at twice
// the length, each pair found extended in turn, until one fails, then REFINE bisection
// steps. Its length is where its pair stops holding.
static Block grow(__global const uchar *rgb, __global const int *sums, int lo, int hi,
                  int bits, int start, int error) {
    Candidates cache[FIT_CACHE];
    for (int i = 0; i < FIT_CACHE; ++i) cache[i].len = 0;
    int limit = hi - lo;
    Block good, trial;
    int c0[3];
    colour_at(rgb, lo, c0);
    set_block(&good, 1, bits, c0, c0);  // one voxel always fits
    if (limit == 1) return good;
    int len = clamp_int(start, 2, limit), bad = limit + 1, refine = REFINE;
    while (len > 1 && !fit(rgb, sums, lo, len, lo + 1, bits, error, cache, &trial)) {
        bad = len;
        len /= 2;
    }
    if (len > 1) good = trial;
    for (;;) {
        Lerp l = make_lerp(good.e0, good.e1, bits);
        int end = lo + good.len;
        while (end < hi && holds(rgb, end, &l, error)) ++end;
        good.len = end - lo;
        if (good.len == limit) break;
        if (bad <= good.len) bad = limit + 1;
        len = min(2 * good.len, limit);
        if (len >= bad) {
            if (refine-- <= 0) break;
            len = (good.len + bad) / 2;
            if (len <= good.len) break;
        }
        if (fit(rgb, sums, lo, len, lo + good.len, bits, error, cache, &trial)) {
            good = trial;
        } else {
            bad = len;
        }
    }
    return good;
}

// The chain of b-bit blocks: reach_b and its pairs (see the block graph above).
static void chain(__global const uchar *rgb, int n, int bits, int error, Scratch *s) {
    __global ushort *reach = s->reach + bits * CHUNK;
    __global uint *pairs = s->pairs + 2 * (bits - 1) * CHUNK;
    for (int p = 0; p < n; ++p) reach[p] = (ushort)p;
    int hint = 2, skip = 1;
    for (int pos = 0; pos < n;) {
        Block b = grow(rgb, s->sums, pos, n, bits, hint / 2, error);
        Lerp l = make_lerp(b.e0, b.e1, bits);
        int lo = pos, hi = pos + b.len;  // (grow extended the pair forwards)
        while (lo > 0 && holds(rgb, lo - 1, &l, error)) --lo;
        uint e0 = pack_rgb(b.e0), e1 = pack_rgb(b.e1);
        for (int p = lo; p < hi; ++p) {
            if (hi > reach[p]) {
                reach[p] = (ushort)hi;
                pairs[2 * p] = e0;
                pairs[2 * p + 1] = e1;
            }
        }
        hint = hi - pos;
        // where runs stay short (noise), search at every few voxels only
        skip = hint >= SHORT_RUN ? 1 : min(2 * skip, MAX_SKIP);
        pos = max(hi, pos + skip);
    }
}

// The cheapest blocks from each voxel to the chunk's end (right to left): cost and
// choice. modes: the b-bit modes with chains (bit b), besides one-colour and raw. For
// each mode m a deque holds the candidate ends q of the window p + 1 .. reach_m[p], front
// to back q increasing and m q + cost[q] strictly decreasing: its back is the best end.
static void shortest_path(int n, uint modes, Scratch *s) {
    int list[MAX_LERP_BITS + 1], count = 0;
    for (int m = 0; m <= MAX_LERP_BITS; ++m)
        if (m == 0 || (modes >> m & 1)) list[count++] = m;
    int head[MAX_LERP_BITS + 1], tail[MAX_LERP_BITS + 1];
    for (int k = 0; k < count; ++k) head[k] = tail[k] = n + 1;  // empty
    __global int *cost = s->cost;
    cost[n] = 0;
    int raw_best = RAW_BITS * n, raw_q = n;  // min over q > p of 24 q + cost[q], and q
    for (int p = n - 1; p >= 0; --p) {
        int q = p + 1, cq = cost[q];
        if (RAW_BITS * q + cq < raw_best) {
            raw_best = RAW_BITS * q + cq;
            raw_q = q;
        }
        int best = RECORD_BITS + raw_best - RAW_BITS * p;
        int choice = raw_q | RAW_MODE << 16;
        for (int k = 0; k < count; ++k) {
            int m = list[k];
            __global ushort *d = s->deque + k * (CHUNK + 1);
            int vq = m * q + cq;
            while (head[k] < tail[k] && m * d[head[k]] + cost[d[head[k]]] >= vq) ++head[k];
            d[--head[k]] = (ushort)q;  // (n pushes from n + 1 down: never below 0)
            int r = s->reach[m * CHUNK + p];
            while (d[tail[k] - 1] > r && --tail[k] > head[k]) {}  // drop ends past the reach
            if (tail[k] == head[k]) continue;
            int at = d[tail[k] - 1];
            int c = RECORD_BITS + m * (at - p) + cost[at];
            if (c < best) {
                best = c;
                choice = at | m << 16;
            }
        }
        cost[p] = best;
        s->choice[p] = choice;
    }
}

// ---- emission ----------------------------------------------------------------------

typedef struct {
    BitWriter records;
    BitWriter weights;
    int blocks;
    int weight_bits;
} ChunkOut;

static void put_record(ChunkOut *o, __global uint *rec, int start, int mode, const int e0[3],
                       const int e1[3]) {
    // start (k bits), weight offset (k + 5 bits), mode (4 bits), e0 and e1 (8 bits each)
    put_bits(&o->records, rec, (uint)start, CHUNK_LOG2);
    put_bits(&o->records, rec, (uint)o->weight_bits, CHUNK_LOG2 + 5);
    put_bits(&o->records, rec, (uint)mode, 4);
    put_bits(&o->records, rec, pack_rgb(e0), 24);
    put_bits(&o->records, rec, pack_rgb(e1), 24);
    o->blocks += 1;
}

static void emit_raw(ChunkOut *o, __global const uchar *rgb, int lo, int hi,
                     __global uint *rec, __global uint *wts) {
    const int zero[3] = {0, 0, 0};
    put_record(o, rec, lo, RAW_MODE, zero, zero);
    for (int i = lo; i < hi; ++i) {
        int c[3];
        colour_at(rgb, i, c);
        put_bits(&o->weights, wts, pack_rgb(c), RAW_BITS);
    }
    o->weight_bits += RAW_BITS * (hi - lo);
}

// The one-colour block lo .. hi - 1: the middle of each channel's range (within 2 E).
static bool emit_flat(ChunkOut *o, __global const uchar *rgb, int lo, int hi, int error,
                      __global uint *rec) {
    int mn[3] = {255, 255, 255}, mx[3] = {0, 0, 0};
    for (int i = lo; i < hi; ++i) {
        for (int ch = 0; ch < 3; ++ch) {
            mn[ch] = min(mn[ch], (int)rgb[3 * i + ch]);
            mx[ch] = max(mx[ch], (int)rgb[3 * i + ch]);
        }
    }
    int mid[3];
    for (int ch = 0; ch < 3; ++ch) {
        if (mx[ch] - mn[ch] > 2 * error) return false;
        mid[ch] = (mn[ch] + mx[ch]) / 2;
    }
    put_record(o, rec, lo, 0, mid, mid);
    return true;
}

// The bits-bit block lo .. hi - 1 of endpoints e0, e1, each voxel the weight of least
// error; false (and nothing written) if a voxel has none within the error.
static bool emit_lerp(ChunkOut *o, __global const uchar *rgb, int lo, int hi, int bits,
                      const int e0[3], const int e1[3], int error, __global uint *rec,
                      __global uint *wts) {
    Lerp l = make_lerp(e0, e1, bits);
    BitWriter before = o->weights;
    for (int i = lo; i < hi; ++i) {
        int c[3], err;
        colour_at(rgb, i, c);
        int w = best_weight(c, &l, &err);
        if (err > error) {
            o->weights = before;  // (the words it wrote are written over)
            return false;
        }
        put_bits(&o->weights, wts, (uint)w, bits);
    }
    put_record(o, rec, lo, bits, e0, e1);
    o->weight_bits += bits * (hi - lo);
    return true;
}

// The blocks of the shortest path, each checked on every voxel before it is written
// (a block that fails, which the graph's construction rules out, is written raw).
static void emit_path(ChunkOut *o, __global const uchar *rgb, int n, int error,
                      const Scratch *s, __global uint *rec, __global uint *wts) {
    for (int p = 0; p < n;) {
        int q = s->choice[p] & 0xFFFF, mode = s->choice[p] >> 16;
        bool done = false;
        if (mode == 0) {
            done = emit_flat(o, rgb, p, q, error, rec);
        } else if (mode != RAW_MODE) {
            int e0[3], e1[3];
            __global const uint *pair = s->pairs + 2 * ((mode - 1) * CHUNK + p);
            unpack_rgb(pair[0], e0);
            unpack_rgb(pair[1], e1);
            done = emit_lerp(o, rgb, p, q, mode, e0, e1, error, rec, wts);
        }
        if (!done) emit_raw(o, rgb, p, q, rec, wts);
        p = q;
    }
}

// Chunk c of the batch: voxels c CHUNK .. min((c + 1) CHUNK, count) - 1 of rgb ((count, 3)
// uchar). modes: bit b set for each b-bit chain (1..8). scratch: SCRATCH_BYTES a chunk.
// Writes its records to records[c RECORD_WORDS ..], its weights to
// weights[c WEIGHT_WORDS ..] (bit-packed from bit 0, the bits past the last field of the
// last word 0) and sizes[2 c] = its blocks, sizes[2 c + 1] = its weight bits.
__kernel void encode_chunks(__global const uchar *rgb, uint count, int error, uint modes,
                            __global uint *records, __global uint *weights,
                            __global uint *sizes, __global uchar *scratch) {
    int c = get_global_id(0);
    long first = (long)c * CHUNK;
    if (first >= count) return;
    int n = (int)min((long)CHUNK, (long)count - first);
    __global const uchar *own = rgb + 3 * first;
    __global uint *rec = records + (long)c * RECORD_WORDS;
    __global uint *wts = weights + (long)c * WEIGHT_WORDS;
    Scratch s = scratch_of(scratch + (long)c * SCRATCH_BYTES);
    ChunkOut o = {{0, 0, 0}, {0, 0, 0}, 0, 0};
    flat_reach(own, n, error, &s);
    // One one-colour block over the chunk costs RECORD_BITS, less than any other path:
    // the shortest path would be that block, so the chains are not needed.
    if (s.reach[0] < n || !emit_flat(&o, own, 0, n, error, rec)) {
        prefix_sums(own, n, s.sums);
        for (int bits = 1; bits <= MAX_LERP_BITS; ++bits)
            if (modes >> bits & 1) chain(own, n, bits, error, &s);
        shortest_path(n, modes, &s);
        emit_path(&o, own, n, error, &s, rec, wts);
    }
    flush_bits(&o.records, rec);
    flush_bits(&o.weights, wts);
    sizes[2 * c] = (uint)o.blocks;
    sizes[2 * c + 1] = (uint)o.weight_bits;
}

// The sizes the host allocates: a chunk's scratch bytes, record words and weight words.
__kernel void layout(__global ulong *out) {
    out[0] = SCRATCH_BYTES;
    out[1] = RECORD_WORDS;
    out[2] = WEIGHT_WORDS;
}
