#version 300 es
// The viewer's fragment shader: one camera ray per pixel traced through the DAG as it
// is stored (docs/format.md), the traversal of opencl/svdag_opencl/trace_scalar.h with
// -DTRACE_UNPACKED, step for step (box entry, mirroring, the at most four children of a
// node found without a loop, ESVO's one-step pop, leaves as two more levels), then the
// shading of render.h's render_shade with ao = 0 (and its shadow ray).
//
// Grid coordinates: the grid is [0, N]^3, N = 2^depth. The payload lives in the
// integer texture u_words (R32UI), word i at texel (i & (row - 1), i >> u_row_shift).
//
// Streaming: while only the file levels 0 .. k are loaded, u_hit_level = k and an
// occupied child of a node of level k counts as a hit (a cube of 2^(depth - 1 - k)
// voxels a side); with every level loaded u_hit_level = depth - 1 and the hits are
// voxels, as in the OpenCL tracer.
//
// Colours (u_colours, with every level loaded): the hit voxel's colour index by the
// index walk, its 8-bit sRGB colour decoded from the SVCC stream (colors.h's
// voxel_index and svcc_color; colours.js has the data), and that colour, made linear,
// as the albedo in place of the face's tint.
precision highp float;
precision highp int;
precision highp usampler2D;

uniform usampler2D u_words;
uniform int u_row_shift;  // log2 of the texture's width
uniform int u_depth;
uniform int u_hit_level;
uniform ivec3 u_box_lo;  // the set voxels' box: lo <= (i, j, k) < hi
uniform ivec3 u_box_hi;
uniform vec3 u_eye;  // the camera (camera.js; svdag_service/tracer/camera.py)
uniform vec3 u_forward;
uniform vec3 u_right;
uniform vec3 u_up;
uniform vec3 u_light;
uniform vec2 u_size;  // the canvas, pixels
uniform bool u_shadows;
uniform bool u_colours;
uniform usampler2D u_prefix;  // the sibling prefix of the pointer at each payload word
uniform usampler2D u_svcc;  // the SVCC stream's words, then two zero words
uniform int u_svcc_shift;  // log2 of u_svcc's width
uniform uint u_svcc_k;  // the chunk size's log2
uniform uint u_svcc_base_at;  // the word of weight_base[0]
uniform uint u_svcc_records_bit;  // the bit of block record 0
uniform uint u_svcc_weights_bit;  // the bit of the weight section

out vec4 colour;

#define MAX_LEVELS 23  // TRACE_MAX_DEPTH - 1 (svdag_opencl/constants.py)
#define MAX_STEPS 8192  // at most 3 N advances; a ray past this is drawn as a miss
#define TINY_DIRECTION 1e-20
#define FAR 3.0e38  // t_max of a ray without an end
#define LEAF_BLOCK2 0x330033u

uint word(uint i) {
    uint row_mask = (1u << uint(u_row_shift)) - 1u;
    return texelFetch(u_words, ivec2(int(i & row_mask), int(i >> uint(u_row_shift))), 0).r;
}

// dag.h's leaf_blocks: bit c set when the leaf's 2x2x2 block c holds a set voxel.
uint leaf_blocks(uint lo, uint hi) {
    uint m = 0u;
    for (int c = 0; c < 8; ++c) {
        uint w = (c & 4) != 0 ? hi : lo;
        uint s = uint(2 * (c & 1) + 8 * ((c >> 1) & 1));
        m |= uint(((w >> s) & LEAF_BLOCK2) != 0u) << uint(c);
    }
    return m;
}

// dag.h's block_voxels: the voxel mask of the leaf's block c, from the leaf word w.
uint block_voxels(uint w, uint c) {
    uint s = w >> (((c & 1u) << 1) | ((c & 2u) << 2));
    return (s & 3u) | ((s >> 2) & 0xcu) | ((s >> 12) & 0x30u) | ((s >> 14) & 0xc0u);
}

// GLSL ES 3.00 has neither bitCount nor findMSB (ES 3.10 has).
uint popcount8(uint x) {  // the bits of an 8-bit mask
    x = x - ((x >> 1) & 0x55u);
    x = (x & 0x33u) + ((x >> 2) & 0x33u);
    return (x + (x >> 4)) & 0x0fu;
}

int highest_bit(uint x) {  // of x > 0: 31 - clz(x)
    int r = 0;
    if (x >= 0x10000u) { x >>= 16; r += 16; }
    if (x >= 0x100u) { x >>= 8; r += 8; }
    if (x >= 0x10u) { x >>= 4; r += 4; }
    if (x >= 0x4u) { x >>= 2; r += 2; }
    if (x >= 0x2u) { r += 1; }
    return r;
}

float nonzero(float d) {
    return (d > -TINY_DIRECTION && d < TINY_DIRECTION) ? (d < 0.0 ? -TINY_DIRECTION
                                                                  : TINY_DIRECTION)
                                                        : d;
}

// What a ray hits: t, the axis of the face entered (-1: the origin's cell), and the cube
// (low corner, edge in voxels).
struct Hit {
    bool hit;
    float t;
    int axis;
    ivec3 lo;
    int edge;
};

// The state of one ray's descent (trace_scalar.h's Trace, per axis as vectors).
vec3 g_o, g_inv;
ivec3 g_b, g_s;  // mirrored plane xm is the plane b + s xm of the file's frame
int g_mirror;

// PLANE_T of all three axes: the t at which the ray crosses mirrored planes xm.
vec3 planes(ivec3 xm) {
    return (vec3(g_b + g_s * xm) - g_o) * g_inv;
}

int child_at(vec3 mid, float tau) {
    bvec3 past = lessThanEqual(mid, vec3(tau));
    return (int(past.x) | (int(past.y) << 1) | (int(past.z) << 2)) ^ g_mirror;
}

bool ahead(vec3 mid, float tau, float t, float t_exit, float t_max, uint mask) {
    return tau > t && tau < t_exit && tau <= t_max && ((mask >> uint(child_at(mid, tau))) & 1u) != 0u;
}

Hit trace(vec3 o, vec3 d, float t_max) {
    Hit none = Hit(false, FAR, -1, ivec3(0), 0);
    int depth = u_depth;
    int n = 1 << depth;
    int leaf_level = depth - 2;
    vec3 dd = vec3(nonzero(d.x), nonzero(d.y), nonzero(d.z));
    g_o = o;
    g_inv = 1.0 / dd;
    ivec3 m = ivec3(lessThan(dd, vec3(0.0)));
    g_mirror = m.x | (m.y << 1) | (m.z << 2);
    g_b = m * n;
    g_s = 1 - 2 * m;

    // Ray / box slabs (trace_start): enter at the last entry plane, leave at the first
    // exit plane moved out by one voxel (within the grid).
    ivec3 lo_m = u_box_lo + m * (n - u_box_hi - u_box_lo);  // mirrored: n - hi
    ivec3 hi_m = u_box_hi + m * (n - u_box_lo - u_box_hi);  // mirrored: n - lo
    vec3 e = planes(lo_m);
    vec3 l = planes(min(hi_m + 1, ivec3(n)));
    float t_enter = max(max(e.x, e.y), e.z);
    float t_leave = min(min(l.x, l.y), l.z);
    float t = max(t_enter, 0.0);
    t_max = min(t_max, t_leave);
    int axis = t_enter >= 0.0 ? (e.x == t_enter ? 0 : e.y == t_enter ? 1 : 2) : -1;
    if (!(t <= t_max && t < t_leave)) {
        return none;
    }
    int level = 0;
    ivec3 p = ivec3(0);
    uint node = 0u;
    uint mask = depth == 2 ? leaf_blocks(word(0u), word(1u)) : word(0u);
    uint stack[MAX_LEVELS];

    for (int step = 0; step < MAX_STEPS; ++step) {
        int shift_edge = depth - 1 - level;
        int edge = 1 << shift_edge;  // of a child, voxels
        vec3 mid = planes(p + edge);
        vec3 far = planes(p + 2 * edge);
        float t_exit = min(min(far.x, far.y), far.z);

        // The first occupied child along the ray (trace_step).
        bool found = false;
        float tc = FAR;
        int ax = axis;
        if (((mask >> uint(child_at(mid, t))) & 1u) != 0u) {
            found = true;
            tc = t;
        } else {
            if (ahead(mid, mid.x, t, t_exit, t_max, mask)) { tc = mid.x; found = true; }
            if (ahead(mid, mid.y, t, t_exit, t_max, mask)) { tc = min(tc, mid.y); found = true; }
            if (ahead(mid, mid.z, t, t_exit, t_max, mask)) { tc = min(tc, mid.z); found = true; }
            ax = mid.x == tc ? 0 : mid.y == tc ? 1 : 2;
        }
        if (found) {
            ivec3 side = ivec3(lessThanEqual(mid, vec3(tc)));
            ivec3 c = p + (side << shift_edge);  // its mirrored corner
            int child = (side.x | (side.y << 1) | (side.z << 2)) ^ g_mirror;
            t = tc;
            axis = ax;
            if (level == u_hit_level) {
                ivec3 lo = c + m * (n - 2 * c - edge);  // unmirrored: n - c - edge
                return Hit(true, t, axis, lo, edge);
            }
            stack[level] = node;
            if (level < leaf_level) {
                uint ptr = word(node + 1u + popcount8(mask & ((1u << uint(child)) - 1u)));
                node = ptr;
                mask = level + 1 < leaf_level ? word(ptr) : leaf_blocks(word(ptr), word(ptr + 1u));
            } else {
                mask = block_voxels(word(node + uint(child >> 2)), uint(child));
            }
            level += 1;
            p = c;
            continue;
        }

        // Out of the node at t_exit, into the next cell; pop to the deepest node that
        // holds both.
        if (!(t_exit <= t_max)) {
            return none;
        }
        bool later = t < t_exit;
        bool sx = far.x == t_exit || (later && mid.x == t_exit);
        bool sy = far.y == t_exit || (later && mid.y == t_exit);
        ivec3 last = p + (ivec3(lessThanEqual(mid, vec3(t_exit))) << shift_edge);
        ivec3 next = last + (ivec3(equal(far, vec3(t_exit))) << shift_edge);
        ivec3 diff = last ^ next;
        int high = highest_bit(uint(diff.x | diff.y | diff.z));
        int up = depth - 1 - high;
        if (up < 0) {
            return none;
        }
        node = stack[up];
        mask = up == leaf_level ? leaf_blocks(word(node), word(node + 1u)) : word(node);
        axis = sx ? 0 : sy ? 1 : 2;
        t = t_exit;
        level = up;
        p = next & ivec3(-(2 << high));
    }
    return none;
}

// --- colours ------------------------------------------------------------------------

uint texel(usampler2D t, int shift, uint i) {
    uint row_mask = (1u << uint(shift)) - 1u;
    return texelFetch(t, ivec2(int(i & row_mask), int(i >> uint(shift))), 0).r;
}

uint popcount32(uint x) {
    x = x - ((x >> 1) & 0x55555555u);
    x = (x & 0x33333333u) + ((x >> 2) & 0x33333333u);
    return (((x + (x >> 4)) & 0x0f0f0f0fu) * 0x01010101u) >> 24;
}

// colors.h's voxel_index: the depth-first index of the set voxel v. A descent from the
// root along v's path adding each pointer's sibling prefix, then in its leaf the set
// bits before v's bit x + 4 y + 16 z.
uint voxel_index(ivec3 v) {
    int leaf_level = u_depth - 2;
    uint node = 0u;
    uint mask = word(0u);
    uint index = 0u;
    for (int level = 0; level < MAX_LEVELS; ++level) {
        if (level >= leaf_level) {
            break;
        }
        int s = u_depth - 1 - level;  // the level's bit of the voxel's coordinates
        ivec3 b = (v >> s) & 1;
        uint c = uint(b.x | (b.y << 1) | (b.z << 2));
        uint slot = node + 1u + popcount8(mask & ((1u << c) - 1u));
        index += texel(u_prefix, u_row_shift, slot);
        node = word(slot);
        mask = word(node);
    }
    uint bit = uint((v.x & 3) + 4 * (v.y & 3) + 16 * (v.z & 3));
    uint lo = word(node), hi = word(node + 1u);
    return index + (bit < 32u ? popcount32(lo & ((1u << bit) - 1u))
                              : popcount32(lo) + popcount32(hi & ((1u << (bit - 32u)) - 1u)));
}

uint svcc_word(uint i) {
    return texel(u_svcc, u_svcc_shift, i);
}

// The stream's field of `width` (1 .. 31) bits at bit p, the first the least significant.
uint svcc_bits(uint p, uint width) {
    uint w = p >> 5, s = p & 31u;
    uint lo = svcc_word(w) >> s;
    uint v = s == 0u ? lo : lo | (svcc_word(w + 1u) << (32u - s));
    return v & ((1u << width) - 1u);
}

// colors.h's svcc_color: the colour r | g << 8 | b << 16 of voxel v. Its block is the
// last of its chunk (chunk = v >> k) whose start <= v's place in the chunk, by binary
// search over the chunk's records (R = 2 k + 57 bits: start k, offset k + 5, mode 4, e0
// and e1 24 each); then its b-bit weight w and the exact integer lerp per channel,
//   d = 2^b - 1,  c = (e0 (d - w) + e1 w + (d - 1) / 2) / d   (b >= 1),  e0 (b = 0),
// or, mode 9, the raw 24-bit colour.
uint svcc_color(uint v) {
    uint k = u_svcc_k, R = 2u * k + 57u;
    uint chunk = v >> k;
    uint place = v - (chunk << k);
    uint lo = svcc_word(8u + 2u * chunk), hi = svcc_word(10u + 2u * chunk);
    for (int i = 0; i < 40; ++i) {  // (at most 2^12 blocks a chunk: 13 halvings)
        if (hi - lo <= 1u) {
            break;
        }
        uint mid = (lo + hi) >> 1;
        bool before = svcc_bits(u_svcc_records_bit + mid * R, k) <= place;
        lo = before ? mid : lo;
        hi = before ? hi : mid;
    }
    uint r = u_svcc_records_bit + lo * R;
    uint head = svcc_bits(r, 2u * k + 5u);  // start | offset << k
    uint start = head & ((1u << k) - 1u), offset = head >> k;
    uint mode_e0 = svcc_bits(r + 2u * k + 5u, 28u);  // mode | e0 << 4
    uint mode = mode_e0 & 15u;
    uint bits = mode == 9u ? 24u : mode;
    uint at = u_svcc_weights_bit + svcc_word(u_svcc_base_at + 2u * chunk) + offset +
              (place - start) * bits;
    uint w = bits > 0u ? svcc_bits(at, bits) : 0u;
    if (mode == 9u) {
        return w;
    }
    uint e0 = mode_e0 >> 4;
    if (bits == 0u) {
        return e0;
    }
    uint e1 = svcc_bits(r + 2u * k + 33u, 24u);
    uint d = (1u << bits) - 1u, bias = (d - 1u) >> 1;
    uint rgb = 0u;
    for (uint ch = 0u; ch < 24u; ch += 8u) {
        uint a = (e0 >> ch) & 0xffu, b = (e1 >> ch) & 0xffu;
        rgb |= ((a * (d - w) + b * w + bias) / d) << ch;
    }
    return rgb;
}

// 8-bit sRGB to linear (materials.py's srgb8_to_linear).
vec3 srgb_to_linear(uint rgb) {
    vec3 s = vec3(uvec3(rgb, rgb >> 8, rgb >> 16) & 0xffu) / 255.0;
    vec3 low = vec3(lessThanEqual(s, vec3(0.04045)));
    return mix(pow((s + 0.055) / 1.055, vec3(2.4)), s / 12.92, low);
}

// render.h's direct_light: Lambert for a face entered along `axis`.
float direct_light(vec3 d, int axis) {
    if (axis < 0) {
        return 0.5;
    }
    float sign = d[axis] > 0.0 ? -1.0 : 1.0;
    return max(sign * u_light[axis], 0.0);
}

void main() {
    // gl_FragCoord is the pixel's centre, rows bottom to top: u, v as render.h's.
    float u = 2.0 * gl_FragCoord.x / u_size.x - 1.0;
    float v = 2.0 * gl_FragCoord.y / u_size.y - 1.0;
    vec3 d = u_forward + u * u_right + v * u_up;
    Hit h = trace(u_eye, d, FAR);
    vec3 rgb;
    if (!h.hit) {
        float s = 0.5 + 0.5 * v;  // the background's vertical gradient
        rgb = vec3(0.80 - 0.25 * s, 0.84 - 0.20 * s, 0.90 - 0.10 * s);
    } else {
        int a = h.axis;
        vec3 tint = a == 0 ? vec3(0.90, 0.62, 0.50)
                  : a == 1 ? vec3(0.85, 0.85, 0.80)
                  : a == 2 ? vec3(0.55, 0.68, 0.90) : vec3(0.75);
        if (u_colours && h.edge == 1) {
            tint = srgb_to_linear(svcc_color(voxel_index(h.lo)));
        }
        float direct = direct_light(d, a);
        if (u_shadows && direct > 0.0) {
            // From the face plane, just off it on the ray's side (render_secondary).
            vec3 p = u_eye + h.t * d;
            if (a >= 0) {
                float sign = d[a] > 0.0 ? -1.0 : 1.0;
                float eps = 1e-3 + float(1 << u_depth) * 4e-7;
                p[a] = float(h.lo[a] + (sign > 0.0 ? h.edge : 0)) + sign * eps;
            }
            if (trace(p, u_light, FAR).hit) {
                direct = 0.0;
            }
        }
        rgb = tint * (0.25 + 0.20 + 0.55 * direct);
    }
    colour = vec4(pow(clamp(rgb, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}
