// What every program of svdag_opencl shares: the numbers the host passes with -D
// (svdag_opencl/constants.py, one place for host and kernels), and small helpers.
//
// PoCL's CPU driver does not inline the OpenCL builtins (min, fmin, select,
// popcount, atomic_add, ...) into kernels: each is a real call. The hot paths of
// the kernels therefore use plain operators, clang's __builtin_* and __atomic_*
// builtins, and the helpers below.

#ifndef LEAF_DEPTH
#error "build with the -D options of svdag_opencl.constants (svdag_opencl.device does)"
#endif
// A leaf is a 4x4x4 block of voxels stored as one 64-bit mask: the bit tricks of the
// kernels (block masks, 4-bit runs, 2x2x2 blocks) are written for that size.
#if LEAF_DEPTH != 2
#error "the kernels are written for 4x4x4 leaves (LEAF_DEPTH 2)"
#endif


// The bit of voxel (x, y, z), 0 <= x, y, z < 4, in its leaf's 64-bit mask.
#define LEAF_BIT(x, y, z) ((x) + 4 * (y) + 16 * (z))

static inline float min_f(float a, float b) { return a < b ? a : b; }
static inline float max_f(float a, float b) { return a > b ? a : b; }
static inline int min_i(int a, int b) { return a < b ? a : b; }
static inline int max_i(int a, int b) { return a > b ? a : b; }
static inline double min_d(double a, double b) { return a < b ? a : b; }

// The value of *counter before adding 1 to it, atomically: the next free slot of a
// list that many work-items append to (the order among them is arbitrary).
static inline uint counter_next(global uint *counter) {
    return __atomic_fetch_add(counter, 1u, __ATOMIC_RELAXED);
}
