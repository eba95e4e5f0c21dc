// Ray tracing through a sparse voxel DAG, read from the `.svdag` payload
// (docs/format.md) as the host uploads it (dag.h).
//
// Rays are given in grid coordinates: the grid is the box [0, N]^3, N = 2^depth,
// voxel (i, j, k) is the closed box [i, i+1] x [j, j+1] x [k, k+1]. A ray is
// o + t d, t >= 0. The result is the smallest t >= 0 at which the ray is inside a
// set voxel (0 when the origin is inside one), the voxel, and the axis of the
// voxel face it entered through.
//
// Kernels: trace_rays (one ray per work-item: trace_start + trace_step),
// trace_rays_simd (the same arithmetic on 16 rays per work-item in vector lanes,
// the fast one, bit-identical results) and the three passes of a picture
// (render_primary, render_secondary, render_shade: their rays go through
// trace_rays_simd).
//
// Build options: -DTRACE_UNPACKED for a payload uploaded as it is (dag.h);
// -DTRACE_COLORS for the tracers that also return the hit voxel's colour
// (colors.h: more kernel parameters);
// -DTRACE_NO_GATHER for the portable lane operations of trace_rays_simd on AVX-512
// machines too (simd_lanes.h).
//
// The files, in the order they build on each other:
//   common.h        helpers of every program
//   dag.h           the payload's device layout, and the helpers of a descent
//   colors.h        a hit's colour: the index walk and the SVCC stream's decoder
//   trace_scalar.h  the traversal, one ray at a time: trace_rays
//   render.h        the passes of a picture
//   simd_lanes.h    16-lane vectors: lane operations, gathers, loads and stores
//   colors_simd.h   the colours of the SIMD tracer's hits, 16 at a time
//   trace_simd.h    the traversal, 16 rays a work-item: trace_rays_simd

#include "common.h"
#include "dag.h"
#include "colors.h"
#include "trace_scalar.h"
#include "render.h"
#include "simd_lanes.h"
#include "colors_simd.h"
#include "trace_simd.h"
