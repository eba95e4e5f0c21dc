// The passes of a picture.
//
// A picture is traced in three passes over its pixels, the rays of each pass by
// trace_rays_simd (render.py runs them, a slice of pixels at a time):
//   render_primary   the camera ray of each pixel;
//   render_secondary from each first hit, a shadow ray towards a directional light
//                    and ao_samples cosine-distributed ambient-occlusion rays of
//                    length ao_radius (where there is nothing to cast, a zero
//                    direction: no ray, a miss);
//   render_shade     the colour: the face's albedo (its tint by its axis; with
//                    -DTRACE_COLORS the voxel's colour, traced with the camera ray),
//                    times Lambert lighting darkened by the shadow ray and the open
//                    AO rays.
// Pixel p of a slice is pixel first + p of the picture (rows top to bottom); its
// secondary rays are k p .. k p + k - 1, k = shadows + ao_samples, the shadow ray
// first.
//   camera: CAMERA_FLOATS floats, grid coordinates, at the offsets CAMERA_*
//           (svdag_opencl/constants.py): eye (3), forward (3), right (3) and up (3),
//           right and up scaled to the half-width and half-height of the image
//           plane at distance 1; light (3), unit, towards the light; ao_radius.

// A 32-bit integer hash (the finalizer of MurmurHash3): per-pixel random numbers.
static inline uint hash32(uint x) {
    x ^= x >> 16;
    x *= 0x85ebca6bu;
    x ^= x >> 13;
    x *= 0xc2b2ae35u;
    x ^= x >> 16;
    return x;
}

static inline float unit_random(uint *state) {  // uniform in [0, 1)
    *state = hash32(*state + 0x9e3779b9u);
    return (float)(*state >> 8) * (1.0f / 16777216.0f);
}

// The direction of pixel (px, py)'s camera ray.
static inline float3 pixel_direction(global const float *restrict camera, int width, int height,
                                     int px, int py) {
    const float u = 2.0f * ((float)px + 0.5f) / (float)width - 1.0f;
    const float v = 1.0f - 2.0f * ((float)py + 0.5f) / (float)height;
    global const float *f = camera + CAMERA_FORWARD, *r = camera + CAMERA_RIGHT,
                       *up = camera + CAMERA_UP;
    return (float3)(f[0] + u * r[0] + v * up[0], f[1] + u * r[1] + v * up[1],
                    f[2] + u * r[2] + v * up[2]);
}

// The light a hit face gets directly: Lambert for a face entered along `axis`
// (its normal points against the ray), 0.5 when the eye is inside a voxel (axis -1).
static inline float direct_light(global const float *restrict camera, float3 d, int axis) {
    if (axis < 0) {
        return 0.5f;
    }
    const float dir[3] = {d.x, d.y, d.z};
    const float sign = dir[axis] > 0.0f ? -1.0f : 1.0f;
    return fmax(sign * camera[CAMERA_LIGHT + axis], 0.0f);
}

kernel void render_primary(const int width, const int height, const int first, const int count,
                           global const float *restrict camera, global float *restrict origins,
                           global float *restrict directions) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    const int pixel = first + i;
    const float3 d = pixel_direction(camera, width, height, pixel % width, pixel / width);
    origins[3 * i] = camera[CAMERA_EYE];
    origins[3 * i + 1] = camera[CAMERA_EYE + 1];
    origins[3 * i + 2] = camera[CAMERA_EYE + 2];
    directions[3 * i] = d.x;
    directions[3 * i + 1] = d.y;
    directions[3 * i + 2] = d.z;
}

// One secondary ray: slot r of the slice, from p along w up to t_max.
static inline void put_ray(global float *restrict origins, global float *restrict directions,
                           global float *restrict t_maxs, int r, const float *p, const float *w,
                           float t_max) {
    origins[3 * r] = p[0];
    origins[3 * r + 1] = p[1];
    origins[3 * r + 2] = p[2];
    directions[3 * r] = w[0];
    directions[3 * r + 1] = w[1];
    directions[3 * r + 2] = w[2];
    t_maxs[r] = t_max;
}

// t, voxel (3 ints) and axis: the first hits of the slice's camera rays.
kernel void render_secondary(const int depth, const int width, const int height, const int first,
                             const int count, global const float *restrict camera,
                             const int shadows, const int ao_samples,
                             global const float *restrict t, global const int *restrict voxel,
                             global const char *restrict axis, global float *restrict origins,
                             global float *restrict directions, global float *restrict t_maxs) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    const int pixel = first + i, px = pixel % width, py = pixel / width;
    const int hit = t[i] < INFINITY, a = hit ? axis[i] : -1;
    const float3 d = pixel_direction(camera, width, height, px, py);
    const float dir[3] = {d.x, d.y, d.z};
    const float ti = hit ? t[i] : 0.0f;
    global const float *eye = camera + CAMERA_EYE;
    float p[3] = {eye[0] + ti * d.x, eye[1] + ti * d.y, eye[2] + ti * d.z};
    float nrm[3] = {0.0f, 0.0f, 0.0f};
    if (a >= 0) {
        // The hit point, put exactly on the face plane, then just off it (on the
        // ray's side) so that secondary rays start outside the voxel.
        const float sign = dir[a] > 0.0f ? -1.0f : 1.0f;
        const float eps = 1e-3f + (float)(1 << depth) * 4e-7f;
        nrm[a] = sign;
        p[a] = (float)(voxel[3 * i + a] + (sign > 0.0f ? 1 : 0)) + sign * eps;
    }
    const float none[3] = {0.0f, 0.0f, 0.0f};  // a zero direction: no ray
    int r = (shadows + ao_samples) * i;
    if (shadows) {
        global const float *l = camera + CAMERA_LIGHT;
        const float light[3] = {l[0], l[1], l[2]};
        const int lit = hit && direct_light(camera, d, a) > 0.0f;
        put_ray(origins, directions, t_maxs, r++, lit ? p : none, lit ? light : none,
                INFINITY);
    }
    // Cosine-weighted directions about the normal.
    const int t1 = a == 0 ? 1 : 0, t2 = a == 2 ? 1 : 2;  // the face's axes
    uint state = hash32((uint)(py * width + px) * 0x27d4eb2du + 0x165667b1u);
    for (int s = 0; s < ao_samples; ++s, ++r) {
        float w[3] = {0.0f, 0.0f, 0.0f};
        if (a >= 0) {
            const float u1 = unit_random(&state), u2 = unit_random(&state);
            const float rad = sqrt(u1), phi = 6.2831853f * u2;
            w[a] = nrm[a] * sqrt(fmax(1.0f - u1, 0.0f));
            w[t1] = rad * cos(phi);
            w[t2] = rad * sin(phi);
        }
        put_ray(origins, directions, t_maxs, r, a >= 0 ? p : none, w, camera[CAMERA_AO_RADIUS]);
    }
}

// sRGB (8 bits) to linear light.
static inline float srgb_to_linear(uchar c) {
    const float v = (float)c * (1.0f / 255.0f);
    return v <= 0.04045f ? v * (1.0f / 12.92f) : exp2(2.4f * log2((v + 0.055f) * (1.0f / 1.055f)));
}

// rgb: width * height * 3 bytes of the whole picture; t and axis of the camera
// rays; t2 of the secondary rays; with -DTRACE_COLORS, albedo: the camera rays' hit
// colours (3 uchar each, sRGB).
kernel void render_shade(const int width, const int height, const int first, const int count,
                         global const float *restrict camera, const int shadows,
                         const int ao_samples, global const float *restrict t,
                         global const char *restrict axis, global const float *restrict t2,
                         global uchar *restrict rgb
#ifdef TRACE_COLORS
                         , global const uchar *restrict albedo
#endif
                         ) {
    const int i = get_global_id(0);
    if (i >= count) {
        return;
    }
    const int pixel = first + i, py = pixel / width;
    const float v = 1.0f - 2.0f * ((float)py + 0.5f) / (float)height;
    float r, g, b;
    if (!(t[i] < INFINITY)) {
        // Background: a soft vertical gradient.
        const float s = 0.5f + 0.5f * v;
        r = 0.80f - 0.25f * s;
        g = 0.84f - 0.20f * s;
        b = 0.90f - 0.10f * s;
    } else {
        const int a = axis[i];
        const int k = shadows + ao_samples;
        // Tint by the normal: x faces warm, y faces neutral, z faces cool.
        const float tints[3][3] = {{0.90f, 0.62f, 0.50f}, {0.85f, 0.85f, 0.80f},
                                   {0.55f, 0.68f, 0.90f}};
#ifdef TRACE_COLORS
        const float tr = srgb_to_linear(albedo[3 * i]), tg = srgb_to_linear(albedo[3 * i + 1]),
                    tb = srgb_to_linear(albedo[3 * i + 2]);
        (void)tints;
#else
        const float tr = a >= 0 ? tints[a][0] : 0.75f, tg = a >= 0 ? tints[a][1] : 0.75f,
                    tb = a >= 0 ? tints[a][2] : 0.75f;
#endif
        const float3 d = pixel_direction(camera, width, height, pixel % width, py);
        float direct = direct_light(camera, d, a);
        if (shadows && direct > 0.0f && t2[k * i] < INFINITY) {
            direct = 0.0f;
        }
        float ambient = 1.0f;
        if (ao_samples > 0 && a >= 0) {
            int open = 0;
            for (int s = 0; s < ao_samples; ++s) {
                open += !(t2[k * i + shadows + s] < INFINITY);
            }
            ambient = (float)open / (float)ao_samples;
        }
        const float light = 0.25f + 0.20f * ambient + 0.55f * direct;
        r = tr * light;
        g = tg * light;
        b = tb * light;
    }
    // Gamma 2.2 encoding (exp2 and log2: PoCL's pow is several times slower).
    const int o = 3 * pixel;
    rgb[o] = (uchar)(255.0f * exp2(log2(clamp(r, 0.0f, 1.0f)) * (1.0f / 2.2f)) + 0.5f);
    rgb[o + 1] = (uchar)(255.0f * exp2(log2(clamp(g, 0.0f, 1.0f)) * (1.0f / 2.2f)) + 0.5f);
    rgb[o + 2] = (uchar)(255.0f * exp2(log2(clamp(b, 0.0f, 1.0f)) * (1.0f / 2.2f)) + 0.5f);
}
