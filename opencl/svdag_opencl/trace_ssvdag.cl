// Ray tracing through an SSVDAG (docs/format.md, "The ssvdag encoding") as stored, without
// decompressing it: the tracers of trace.cl (trace_rays, trace_rays_simd: same
// arguments, same results bit for bit as on the plain DAG of the same voxels), built
// with -DTRACE_SSVDAG, which reads the SSVDAG's nodes and carries the mirror each
// node is seen under down the traversal's stack (ssvdag.h explains the math). The
// DAG is the device words of service/svdag_service/tracer/ssvdag_layout.py: a small
// table, then the payload as it is.
//
// The files, in the order they build on each other (trace.cl's, and):
//   ssvdag.h            the device words, a descent through an SSVDAG pointer
//   mirrors.h           the mirrors on child slots and leaves
//   ssvdag_colors.h     a hit's depth-first index through the mirrors (colors.h's
//                       voxel_index)
//   ssvdag_simd.h       the descent, 16 lanes at a time
//   ssvdag_colors_simd.h the index walk, 16 lanes at a time (colors_simd.h's index_walk_w)
// The render passes (render.h) and the colour stream's decoders (colors.h,
// colors_simd.h) are trace.cl's; -DTRACE_COLORS builds the colour tracers.

#define TRACE_SSVDAG 1
#include "common.h"
#include "dag.h"
#include "ssvdag.h"
#include "mirrors.h"
#include "colors.h"
#include "ssvdag_colors.h"
#include "trace_scalar.h"
#include "render.h"
#include "simd_lanes.h"
#include "ssvdag_simd.h"
#include "colors_simd.h"
#include "ssvdag_colors_simd.h"
#include "trace_simd.h"
