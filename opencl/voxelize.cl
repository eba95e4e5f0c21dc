// Conservative surface voxelization of triangles into one brick of the grid.
//
// A voxel is set exactly when a triangle intersects its closed box: the
// triangle/box separating-axis test (Akenine-Möller 2001) in the form of
// Schwarz & Seidel 2010: bounding box, the triangle's plane, and the three
// edge normals of each of the triangle's three axis-aligned 2-D projections.
//
// Each triangle has a dominant axis w (the largest component of its normal; for
// a degenerate triangle the longest side of its bounding box) and two others
// u = (w + 1) % 3, v = (w + 2) % 3. One work-item handles a segment of one row
// (fixed v) of the triangle's bounding box; for each column (u, v) it tests the
// column against the (u, v) projection, solves the plane test for the few voxels
// w of the column that the plane can touch (at most three, w being dominant),
// and tests those against the (v, w) and (w, u) projections.
//
// Coordinates are brick-local grid coordinates (voxel (i, j, k) is the box
// [i, i+1] x [j, j+1] x [k, k+1]), computed on the host in double precision; the
// kernels work in double as well, so a triangle much larger than a voxel, or far
// from the grid's origin, is tested as exactly as a small one near it.
//
// The brick is stored leaf by leaf: one 64-bit word per 4x4x4 leaf, indexed by
// the leaf's Morton code inside the brick; voxel (x, y, z) of a leaf is bit
// x + 4 y + 16 z. The first work-item that sets a bit of an empty leaf appends
// that leaf's index to `touched`, so the host reads back only occupied leaves.

#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL EXTENSION cl_khr_int64_extended_atomics : enable

// Per-triangle constants, TRI_DOUBLES doubles, written by setup_triangles:
//   0..3   plane: w_lo, w_hi, dw/du, dw/dv: the voxels w of column (u, v) that the
//          plane touches are ceil(w_lo + du u + dv v) .. floor(w_hi + du u + dv v)
//   4..39  nine edge axes, four doubles each: alpha, beta, lo, hi. A box whose
//          minimum corner projects to (a, b) overlaps the triangle along that axis
//          when lo <= alpha a + beta b <= hi. Axes 0-2 live in the (u, v) plane,
//          3-5 in the (v, w) plane, 6-8 in the (w, u) plane.
//   40..45 inner bounds of axes 0-2: a column whose square lies inside the
//          triangle's (u, v) projection (in_lo <= alpha u + beta v <= in_hi for
//          all three) meets the triangle in every voxel its plane range holds.
#define TRI_DOUBLES 46
// Per-triangle ints, TRI_INTS of them, from the host: u_min, v_min, w_min, u_max,
// v_max, w_max (voxel index ranges, clipped to the brick), w axis (0, 1, 2 = x, y,
// z), degenerate (1 when the triangle is too thin for a reliable plane: it is
// then voxelized as the segment it nearly is, by bounding box and edge axes).
#define TRI_INTS 8

typedef struct {
  double plane[4];
  double edge[9][4];
  double inner[3][2];
} Setup;

// --------------------------------------------------------------------- set-up

inline double3 permute(double3 p, int w) {
  // (u, v, w) components of p.
  if (w == 0) return (double3)(p.y, p.z, p.x);
  if (w == 1) return (double3)(p.z, p.x, p.y);
  return p;
}

// One work-item per triangle: tri is (n, 9) doubles, vertex-major.
__kernel void setup_triangles(__global const double *tri,
                              __global const int *tri_i,
                              __global double *tri_d,
                              uint n) {
  const uint t = get_global_id(0);
  if (t >= n) return;
  __global const double *p = tri + (size_t)t * 9;
  const int w_axis = tri_i[(size_t)t * TRI_INTS + 6];
  const bool degenerate = tri_i[(size_t)t * TRI_INTS + 7] != 0;
  // Vertices in (u, v, w) order: .x = u, .y = v, .z = w.
  double3 vert[3];
  for (int i = 0; i < 3; ++i)
    vert[i] = permute((double3)(p[3 * i], p[3 * i + 1], p[3 * i + 2]), w_axis);
  __global double *out = tri_d + (size_t)t * TRI_DOUBLES;

  // Plane n . x = d, oriented so that n_w > 0. A box at (u, v, w) touches it when
  // n_u u + n_v v + n_w w + min(n_u, 0) + min(n_v, 0) <= d and
  // n_u u + n_v v + n_w (w + 1) + max(n_u, 0) + max(n_v, 0) >= d.
  if (degenerate) {
    out[0] = out[1] = out[2] = out[3] = 0.0;
  } else {
    double3 n = normalize(cross(vert[1] - vert[0], vert[2] - vert[0]));
    if (n.z < 0) n = -n;
    const double d = dot(n, vert[0]);
    out[0] = (d - fmax(n.x, 0.0) - fmax(n.y, 0.0)) / n.z - 1.0;
    out[1] = (d - fmin(n.x, 0.0) - fmin(n.y, 0.0)) / n.z;
    out[2] = -n.x / n.z;
    out[3] = -n.y / n.z;
  }

  // Edge axes of the three projections. In the plane of coordinates (a, b) the
  // axis of edge e is its normal (-e_b, e_a) (unit length); the triangle spans
  // [t_min, t_max] along it (the edge's ends project alike, the third vertex
  // elsewhere), the unit square at (a, b) spans alpha a + beta b plus
  // [min(alpha, 0) + min(beta, 0), max(alpha, 0) + max(beta, 0)].
  for (int plane = 0; plane < 3; ++plane) {
    for (int e = 0; e < 3; ++e) {
      const double3 s = vert[e], q = vert[(e + 1) % 3], o = vert[(e + 2) % 3];
      double2 sa, qa, oa;  // the three points in the plane's (a, b) coordinates
      if (plane == 0) { sa = s.xy; qa = q.xy; oa = o.xy; }            // (u, v)
      else if (plane == 1) { sa = s.yz; qa = q.yz; oa = o.yz; }       // (v, w)
      else { sa = s.zx; qa = q.zx; oa = o.zx; }                       // (w, u)
      const double2 edge = qa - sa;
      double2 axis = (double2)(-edge.y, edge.x);
      const double len = length(axis);
      axis = len > 0 ? axis / len : (double2)(0.0, 0.0);
      const double pe = dot(axis, sa), po = dot(axis, oa);
      __global double *a = out + 4 + 4 * (3 * plane + e);
      a[0] = axis.x;
      a[1] = axis.y;
      a[2] = fmin(pe, po) - fmax(axis.x, 0.0) - fmax(axis.y, 0.0);
      a[3] = fmax(pe, po) - fmin(axis.x, 0.0) - fmin(axis.y, 0.0);
      if (plane == 0) {
        out[40 + 2 * e] = fmin(pe, po) - fmin(axis.x, 0.0) - fmin(axis.y, 0.0);
        out[41 + 2 * e] = fmax(pe, po) - fmax(axis.x, 0.0) - fmax(axis.y, 0.0);
      }
    }
  }
}

// ------------------------------------------------------------------ voxelize

// Spread the low 10 bits of x to every third bit.
inline uint spread3(uint x) {
  x &= 0x3ffu;
  x = (x | (x << 16)) & 0x030000ffu;
  x = (x | (x << 8)) & 0x0300f00fu;
  x = (x | (x << 4)) & 0x030c30c3u;
  x = (x | (x << 2)) & 0x09249249u;
  return x;
}

// Morton code of the leaf at leaf coordinates (x, y, z) inside the brick.
inline uint leaf_code(int x, int y, int z) {
  return spread3((uint)x) | (spread3((uint)y) << 1) | (spread3((uint)z) << 2);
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

inline Setup load_setup(__global const double *d) {
  Setup s;
  for (int i = 0; i < 4; ++i) s.plane[i] = d[i];
  for (int e = 0; e < 9; ++e)
    for (int i = 0; i < 4; ++i) s.edge[e][i] = d[4 + 4 * e + i];
  for (int e = 0; e < 3; ++e) {
    s.inner[e][0] = d[40 + 2 * e];
    s.inner[e][1] = d[41 + 2 * e];
  }
  return s;
}

inline bool axis_ok(const double *axis, double a, double b) {
  const double p = axis[0] * a + axis[1] * b;
  return p >= axis[2] && p <= axis[3];
}

inline bool inside_ok(const double *axis, const double *inner, double a, double b) {
  const double p = axis[0] * a + axis[1] * b;
  return p >= inner[0] && p <= inner[1];
}

// One work-item per row segment. Triangle t owns the work-items
// first[t] .. first[t + 1] - 1: per row of its clipped bounding box, `per_row[t]`
// segments of at most `segment` columns. Bits are gathered per leaf across the
// segment's columns and written with one atomic OR each time the leaf changes.
__kernel void voxelize_rows(__global const double *tri_d,
                            __global const int *tri_i,
                            __global const uint *first,
                            uint n_tri,
                            int segment,
                            __global ulong *leaves,
                            __global uint *touched,
                            __global uint *touched_count,
                            uint touched_capacity) {
  const uint item = get_global_id(0);
  if (item >= first[n_tri]) return;
  // The triangle: the last t with first[t] <= item.
  uint lo = 0, hi = n_tri;
  while (hi - lo > 1) {
    const uint mid = (lo + hi) / 2;
    if (first[mid] <= item) lo = mid; else hi = mid;
  }
  const uint t = lo;
  __global const int *k = tri_i + (size_t)t * TRI_INTS;
  const int per_row = (k[3] - k[0] + segment) / segment;
  const int j = (int)(item - first[t]);
  const int v = k[1] + j / per_row;
  const int u_first = k[0] + (j % per_row) * segment;
  const int u_last = min(u_first + segment - 1, k[3]);

  const Setup s = load_setup(tri_d + (size_t)t * TRI_DOUBLES);
  const int axis = k[6];
  const bool degenerate = k[7] != 0;

  int3 leaf_xyz = (int3)(-1, -1, -1);
  ulong bits = 0;
  for (int u = u_first; u <= u_last; ++u) {
    // The column's square against the triangle's (u, v) projection.
    if (!axis_ok(s.edge[0], u, v) || !axis_ok(s.edge[1], u, v) || !axis_ok(s.edge[2], u, v))
      continue;
    // A square inside the projection needs no per-voxel test.
    const bool inside = !degenerate && inside_ok(s.edge[0], s.inner[0], u, v) &&
                        inside_ok(s.edge[1], s.inner[1], u, v) &&
                        inside_ok(s.edge[2], s.inner[2], u, v);
    // Voxels of the column that the plane touches, within the bounding box.
    int w0 = k[2], w1 = k[5];
    if (!degenerate) {
      const double shift = s.plane[2] * u + s.plane[3] * v;
      w0 = max(w0, convert_int_sat_rtp(s.plane[0] + shift));
      w1 = min(w1, convert_int_sat_rtn(s.plane[1] + shift));
    }
    for (int w = w0; w <= w1; ++w) {
      if (!inside &&
          (!axis_ok(s.edge[3], v, w) || !axis_ok(s.edge[4], v, w) || !axis_ok(s.edge[5], v, w) ||
           !axis_ok(s.edge[6], w, u) || !axis_ok(s.edge[7], w, u) || !axis_ok(s.edge[8], w, u)))
        continue;
      int3 p;
      if (axis == 0) p = (int3)(w, u, v);
      else if (axis == 1) p = (int3)(v, w, u);
      else p = (int3)(u, v, w);
      const int3 here = p >> 2;
      if (any(here != leaf_xyz)) {
        if (bits)
          flush_leaf(leaves, touched, touched_count, touched_capacity,
                     leaf_code(leaf_xyz.x, leaf_xyz.y, leaf_xyz.z), bits);
        leaf_xyz = here;
        bits = 0;
      }
      const int3 q = p & 3;
      bits |= (ulong)1 << (q.x + 4 * q.y + 16 * q.z);
    }
  }
  if (bits)
    flush_leaf(leaves, touched, touched_count, touched_capacity,
               leaf_code(leaf_xyz.x, leaf_xyz.y, leaf_xyz.z), bits);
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
