// Conservative surface voxelization of triangles into one brick of the grid.
//
// A voxel is set exactly when a triangle intersects its closed box: the
// triangle/box separating-axis test (Akenine-Möller 2001) in the form of
// Schwarz & Seidel 2010: bounding box, the triangle's plane, and the three
// edge normals of each of the triangle's three axis-aligned 2-D projections.
//
// Each triangle has a dominant axis w (the largest component of its normal) and
// two others u = (w + 1) % 3, v = (w + 2) % 3. One work-item handles one column
// (u, v) of the triangle's bounding box: it tests the column against the (u, v)
// projection, solves the plane test for the few voxels w of the column that the
// plane can touch, and tests those against the (v, w) and (w, u) projections.
// A work-group is a run of consecutive columns of one triangle, so that its
// work-items share their triangle and follow the same control flow (the host
// picks the work-group size, a power of two, from the triangles' typical size).
//
// All set-up (brick-local grid coordinates, normals, edge axes) is done on the
// host in double precision; the kernel works in double as well, so that a
// triangle far from the grid's origin or much larger than a voxel is tested as
// exactly as one near it.
//
// The brick is stored leaf by leaf: one 64-bit word per 4x4x4 leaf, indexed by
// the leaf's Morton code inside the brick; voxel (x, y, z) of a leaf is bit
// x + 4 y + 16 z. The first work-item that sets a bit of an empty leaf appends
// that leaf's index to `touched`, so the host reads back only occupied leaves.

#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable

// Per-triangle record, TRI_DOUBLES doubles (see voxelize.py, `triangle_setup`):
//   0..3   plane: w_lo, w_hi, dw/du, dw/dv  (voxels w of column (u, v) that the
//          plane can touch: ceil(w_lo + du u + dv v) .. floor(w_hi + du u + dv v))
//   4..39  nine edge axes, four doubles each: alpha, beta, lo, hi; a box whose
//          minimum corner projects to (a, b) overlaps the triangle along that axis
//          when lo <= alpha a + beta b <= hi. Axes 0-2 live in the (u, v) plane,
//          3-5 in the (v, w) plane, 6-8 in the (w, u) plane.
#define TRI_DOUBLES 40
// Per-triangle ints, TRI_INTS of them: u_min, v_min, w_min, u_max, v_max, w_max
// (voxel index ranges, clipped to the brick), w axis (0, 1, 2 = x, y, z),
// degenerate (1 when the triangle has no usable plane: then every w of the
// bounding box is tested).
#define TRI_INTS 8

inline bool edge_ok(__global const double *axis, double a, double b) {
  double p = axis[0] * a + axis[1] * b;
  return p >= axis[2] && p <= axis[3];
}

// Spread the low 10 bits of x to every third bit.
inline uint spread3(uint x) {
  x &= 0x3ffu;
  x = (x | (x << 16)) & 0x030000ffu;
  x = (x | (x << 8)) & 0x0300f00fu;
  x = (x | (x << 4)) & 0x030c30c3u;
  x = (x | (x << 2)) & 0x09249249u;
  return x;
}

inline uint leaf_code(int x, int y, int z) {
  return spread3((uint)x >> 2) | (spread3((uint)y >> 2) << 1) | (spread3((uint)z >> 2) << 2);
}

inline void flush_leaf(__global ulong *leaves, __global uint *touched,
                       __global uint *touched_count, uint touched_capacity,
                       uint leaf, ulong bits) {
  ulong old = atom_or(&leaves[leaf], bits);
  if (old == 0) {
    uint slot = atomic_inc(touched_count);
    if (slot < touched_capacity) touched[slot] = leaf;
  }
}

// One work-group per chunk, one work-item per column: chunk c covers columns
// chunk_first[c] .. chunk_first[c] + get_local_size(0) - 1 of triangle
// chunk_tri[c], counted row-major over the triangle's clipped (u, v) bounding box.
__kernel void voxelize_columns(__global const double *tri_d,
                      __global const int *tri_i,
                      __global const uint *chunk_tri,
                      __global const uint *chunk_first,
                      __global ulong *leaves,
                      __global uint *touched,
                      __global uint *touched_count,
                      uint touched_capacity) {
  const uint chunk = get_group_id(0);
  const uint t = chunk_tri[chunk];
  __global const double *d = tri_d + (size_t)t * TRI_DOUBLES;
  __global const int *k = tri_i + (size_t)t * TRI_INTS;

  const int nu = k[3] - k[0] + 1;
  const int nv = k[4] - k[1] + 1;
  const uint column = chunk_first[chunk] + get_local_id(0);
  if (column >= (uint)(nu * nv)) return;
  const int u = k[0] + (int)(column % (uint)nu);
  const int v = k[1] + (int)(column / (uint)nu);

  // The column's square against the triangle's (u, v) projection.
  if (!edge_ok(d + 4, u, v) || !edge_ok(d + 8, u, v) || !edge_ok(d + 12, u, v)) return;

  // Voxels of the column that the plane touches, within the bounding box.
  int w0 = k[2], w1 = k[5];
  if (!k[7]) {
    const double base_u = d[2] * u + d[3] * v;
    w0 = max(w0, (int)ceil(d[0] + base_u));
    w1 = min(w1, (int)floor(d[1] + base_u));
  }

  const int axis = k[6];
  uint leaf = 0xffffffffu;
  ulong bits = 0;
  for (int w = w0; w <= w1; ++w) {
    if (!edge_ok(d + 16, v, w) || !edge_ok(d + 20, v, w) || !edge_ok(d + 24, v, w)) continue;
    if (!edge_ok(d + 28, w, u) || !edge_ok(d + 32, w, u) || !edge_ok(d + 36, w, u)) continue;
    int x, y, z;
    if (axis == 0) { x = w; y = u; z = v; }
    else if (axis == 1) { x = v; y = w; z = u; }
    else { x = u; y = v; z = w; }
    const uint here = leaf_code(x, y, z);
    if (here != leaf) {
      if (bits) flush_leaf(leaves, touched, touched_count, touched_capacity, leaf, bits);
      leaf = here;
      bits = 0;
    }
    bits |= (ulong)1 << ((x & 3) + 4 * (y & 3) + 16 * (z & 3));
  }
  if (bits) flush_leaf(leaves, touched, touched_count, touched_capacity, leaf, bits);
}

// Read back the occupied leaves and clear them for the next brick:
// masks[i] = leaves[touched[i]], then leaves[touched[i]] = 0.
__kernel void collect_leaves(__global ulong *leaves,
                             __global const uint *touched,
                             __global ulong *masks,
                             uint count) {
  const uint i = get_global_id(0);
  if (i >= count) return;
  const uint leaf = touched[i];
  masks[i] = leaves[leaf];
  leaves[leaf] = 0;
}
