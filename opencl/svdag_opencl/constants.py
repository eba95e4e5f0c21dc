"""The numbers that the host code and the kernels must agree on, in one place.

Every program is built with :data:`KERNEL_DEFINES` as ``-D`` options
(:meth:`svdag_opencl.device.Device.program` adds them), and the host code imports
the same names, so that neither side spells a number of the other's. The kernels
stop with ``#error`` when built without them (common.h), or with a value their
bit tricks are not written for.
"""

from __future__ import annotations

# Leaves. A leaf is a cube of 2^LEAF_DEPTH = 4 voxels a side, one 64-bit mask
# (voxel (x, y, z) at bit x + 4 y + 16 z): two words of a payload, the lowest two
# levels of a DAG.
LEAF_DEPTH = 2
# Bits per axis of a leaf's coordinates in a brick's leaf Morton codes (3 x 10 bits
# of a uint32): a brick is at most 2^(LEAF_DEPTH + LEAF_CODE_BITS) voxels a side.
LEAF_CODE_BITS = 10

# Tracer. The deepest DAG it traces: integer plane coordinates up to 2^24 are exact
# in float32, and the traversal's stack holds TRACE_MAX_DEPTH - 1 levels.
TRACE_MAX_DEPTH = 24
# A packed child pointer (dag.h): the child's word index in bits 0 .. 23, its 8-bit
# mask above; payloads of 2^24 words and more are traced unpacked.
PACKED_INDEX_BITS = 24
# Rays per vector of trace_rays_simd (int16 / float16 lanes).
SIMD_LANES = 16
# The SSVDAG tracer's device words (ssvdag.h, tracer/ssvdag_layout.py): a header of
# TRACE_MAX_DEPTH level bases, the root's mirror and name, the child headers' place,
# then from word SSVDAG_TABLE_AT per interior level 2^13 names, the short nodes'.
SSVDAG_TABLE_AT = 32

# The render kernels' camera: CAMERA_FLOATS float32, grid coordinates; each name
# the offset of its part: eye (3), forward (3, unit), right (3) and up (3) scaled to
# the half-width and half-height of the image plane at distance 1, light (3, unit,
# towards the light), the ambient-occlusion rays' length (1, voxels).
CAMERA_EYE = 0
CAMERA_FORWARD = 3
CAMERA_RIGHT = 6
CAMERA_UP = 9
CAMERA_LIGHT = 12
CAMERA_AO_RADIUS = 15
CAMERA_FLOATS = 16

# Voxelizer: per-triangle constants, doubles and ints (layouts in voxelize.cl).
TRI_DOUBLES = 46
TRI_INTS = 8

# Node table: the value of an empty hash slot.
EMPTY_SLOT = -1

# Colour sampling (color_sample.cl): a texture sampler's wrap modes, along u and v
# (OpenGL's REPEAT, CLAMP_TO_EDGE and MIRRORED_REPEAT); ints per texture record (first
# texel, width, height, wrap u, wrap v); which per-triangle attributes a mesh has.
COLOR_WRAP_REPEAT = 0
COLOR_WRAP_CLAMP = 1
COLOR_WRAP_MIRROR = 2
TEX_INFO_INTS = 5
COLOR_HAS_UV = 1
COLOR_HAS_RGB = 2
# Bins of the table that starts the encoding of linear values to 8-bit sRGB codes.
SRGB_START_BINS = 4096

KERNEL_DEFINES: dict[str, int] = {
    "LEAF_DEPTH": LEAF_DEPTH,
    "LEAF_CODE_BITS": LEAF_CODE_BITS,
    "TRACE_MAX_DEPTH": TRACE_MAX_DEPTH,
    "PACKED_INDEX_BITS": PACKED_INDEX_BITS,
    "SIMD_LANES": SIMD_LANES,
    "SSVDAG_TABLE_AT": SSVDAG_TABLE_AT,
    "CAMERA_EYE": CAMERA_EYE,
    "CAMERA_FORWARD": CAMERA_FORWARD,
    "CAMERA_RIGHT": CAMERA_RIGHT,
    "CAMERA_UP": CAMERA_UP,
    "CAMERA_LIGHT": CAMERA_LIGHT,
    "CAMERA_AO_RADIUS": CAMERA_AO_RADIUS,
    "CAMERA_FLOATS": CAMERA_FLOATS,
    "TRI_DOUBLES": TRI_DOUBLES,
    "TRI_INTS": TRI_INTS,
    "EMPTY_SLOT": EMPTY_SLOT,
    "COLOR_WRAP_REPEAT": COLOR_WRAP_REPEAT,
    "COLOR_WRAP_CLAMP": COLOR_WRAP_CLAMP,
    "COLOR_WRAP_MIRROR": COLOR_WRAP_MIRROR,
    "TEX_INFO_INTS": TEX_INFO_INTS,
    "COLOR_HAS_UV": COLOR_HAS_UV,
    "COLOR_HAS_RGB": COLOR_HAS_RGB,
    "SRGB_START_BINS": SRGB_START_BINS,
}


def define_options() -> tuple[str, ...]:
    """:data:`KERNEL_DEFINES` as OpenCL build options: ``("-DLEAF_DEPTH=2", ...)``
    (negative values in parentheses, so that a macro expands as one operand)."""
    return tuple(
        f"-D{name}={value}" if value >= 0 else f"-D{name}=({value})"
        for name, value in KERNEL_DEFINES.items()
    )
