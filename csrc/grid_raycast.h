// grid_raycast: Amanatides-Woo traversal of line segments through a 3D voxel grid.
//
// Grid: `lower` [3] and `voxel_size` [3] in metres, (x, y, z) order. Plane k of axis a is the float64
// value lower[a] + k * voxel_size[a] (each operation rounded); cell (ix, iy, iz) covers
// [plane(i), plane(i + 1)) on each axis. Dense grids are laid out [nz, ny, nx] with flat index
// (iz * ny + iy) * nx + ix (int64). The grid's upper corner lower + n * voxel_size must be finite.
//
// A segment o -> e is p(t) = o + t (e - o), t in [0, 1]. It passes through a cell when it spends a
// positive range of t inside it: touching a face, edge or corner is not entering. Which cells a
// segment passes through along each axis, and its first and last cell, are exact (see traverse);
// only the order of crossings on different axes uses rounded float64 parameters (measured from
// where the segment enters the grid's box when it starts far away, so that a segment from -1e300
// to 1e300 resolves metre-sized cells). All arithmetic is float64, rounded to nearest with no
// fused multiply-add, whatever the input dtype, so the CPU loop, the CUDA kernel and
// uno_ext/reference/raycast.py agree bit for bit. No step divides by a difference that can be zero
// or multiplies by an infinite reciprocal, so subnormal directions and voxel sizes give no NaN, and
// lengths use a scaled norm (no overflow below 1.8e308 m).
//
// Rays of any strides (common.h's dense): a non-contiguous one is read through a copy. The
// occupancy grid is read in place with its own strides (an expanded or sliced grid is never
// copied: a [1, 1, 2^31] expansion of one cell costs no 2 GiB).
//
// grid_raycast_first_hit(origins [R, 3], ends [R, 3] (float32 | float64), occupancy [nz, ny, nx]
//                        bool, lower [3], voxel_size [3]) -> depth [R] (origins' dtype, metres)
//   Distance from the origin to where the segment first enters an occupied cell (0 when it starts
//   in one); +inf when it enters none or a coordinate of the ray is not finite.
//
// grid_raycast_visibility(origins [R, 3], points [R, 3] (float32 | float64), lower [3],
//                         voxel_size [3], shape [3] = (nx, ny, nz)) -> codes [nz, ny, nx] uint8
//   kUnknown (0), kFree (1): some segment passes through the cell, kOccupied (2): some point lies in
//   it. Codes combine by max over rays, so the result does not depend on the order rays run in.
//   Rays with a non-finite coordinate are skipped; a zero-length ray marks only its point's cell.
#pragma once

#include "common.h"

namespace uno {
namespace raycast {

constexpr uint8_t kUnknown = 0;
constexpr uint8_t kFree = 1;
constexpr uint8_t kOccupied = 2;

// The grid spec in float64; n = cells along (x, y, z).
struct GridSpec {
  double lower[3];
  double voxel[3];
  int64_t n[3];
};

// IEEE round-to-nearest arithmetic that nvcc may not contract into FMAs (it does so even for
// float64 under --use_fast_math), keeping device results identical to the host's.
UNO_HD double mul_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dmul_rn(a, b);
#else
  return a * b;
#endif
}

UNO_HD double add_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dadd_rn(a, b);
#else
  return a + b;
#endif
}

UNO_HD double sub_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __dsub_rn(a, b);
#else
  return a - b;
#endif
}

UNO_HD double div_rn(double a, double b) {
#if defined(__CUDA_ARCH__)
  return __ddiv_rn(a, b);
#else
  return a / b;
#endif
}

UNO_HD double sqrt_rn(double a) {
#if defined(__CUDA_ARCH__)
  return __dsqrt_rn(a);
#else
  return std::sqrt(a);
#endif
}

UNO_HD bool all_finite(const double p[3]) {
  return is_finite(p[0]) && is_finite(p[1]) && is_finite(p[2]);
}

template <typename scalar_t>
UNO_HD void load_point(const scalar_t* xyz, int64_t r, double p[3]) {
  for (int a = 0; a < 3; ++a) p[a] = static_cast<double>(xyz[3 * r + a]);
}

// Coordinate of plane k (0..n) of axis a: the float64 value lower + k * voxel, each step rounded.
// These values are the grid's planes: every test below compares coordinates with them exactly.
UNO_HD double plane(const GridSpec& g, int a, int64_t k) {
  return add_rn(g.lower[a], mul_rn(static_cast<double>(k), g.voxel[a]));
}

// The cell k in [-1, n] along axis a with plane(k) <= x < plane(k + 1) (-1 below plane 0, n at or
// above plane n). With closed_above, plane(k) < x <= plane(k + 1) instead: a point on a plane counts
// into the cell below. Exact: the rounded division only gives a first guess that the planes correct
// (by a step or two; more only where planes coincide in float64). Never NaN: x - lower may
// overflow to +-inf, which clamps to -1 or n.
UNO_HD int64_t axis_cell(const GridSpec& g, int a, double x, bool closed_above) {
  const int64_t n = g.n[a];
  const double guess = floor(div_rn(sub_rn(x, g.lower[a]), g.voxel[a]));
  int64_t k = static_cast<int64_t>(fmin(fmax(guess, -1.0), static_cast<double>(n)));
  auto reached = [&](int64_t j) {  // x is past plane j (on it counts unless closed_above)
    const double p = plane(g, a, j);
    return closed_above ? p < x : p <= x;
  };
  while (k >= 0 && !reached(k)) --k;
  while (k < n && reached(k + 1)) ++k;
  return k;
}

// Flat index of the cell holding point p (half-open cells), or -1 when p is outside the grid.
UNO_HD int64_t point_cell(const GridSpec& g, const double p[3]) {
  int64_t c[3];
  for (int a = 0; a < 3; ++a) {
    c[a] = axis_cell(g, a, p[a], false);
    if (c[a] < 0 || c[a] >= g.n[a]) return -1;
  }
  return (c[2] * g.n[1] + c[1]) * g.n[0] + c[0];
}

// One axis of a segment o -> e: the difference d = e - o and the parameter at which the segment
// crosses the coordinate P, (P - r) / d, measured from a reference point r on the segment (o, or
// where the segment enters the grid's box: see traverse). When e - o overflows (coordinates near
// +-1.8e308), both differences are taken at half scale (exact for numbers that large), so d and
// every crossing stay finite.
struct AxisLine {
  double o, d, scale, r;
  UNO_HD AxisLine(double o_, double e) : o(o_), d(sub_rn(e, o_)), scale(1.0), r(o_) {
    if (!is_finite(d)) {
      scale = 0.5;
      d = sub_rn(mul_rn(e, 0.5), mul_rn(o_, 0.5));
    }
  }
  UNO_HD double half_d() const { return scale == 1.0 ? mul_rn(d, 0.5) : d; }
  UNO_HD double crossing(double p) const {
    return div_rn(sub_rn(mul_rn(p, scale), mul_rn(r, scale)), d);
  }
  // The coordinate at parameter t (from o), o + t d.
  UNO_HD double at(double t) const {
    return scale == 1.0 ? add_rn(o, mul_rn(t, d))
                        : mul_rn(add_rn(mul_rn(o, 0.5), mul_rn(t, d)), 2.0);
  }
};

// Where a segment that starts far outside the grid's box enters it: the largest parameter t0 at
// which it crosses the box's near face on an axis. Crossings are then measured from the entry
// point r = p(t0) instead of from o, so that a segment from -1e300 to 1e300 still tells the
// crossings of metre-sized cells apart (from o they would all round to t = 0.5). On the entry axis
// r is the face itself; on the others it is rounded relative to the distance from o. Only a start
// that travels more than kFar box extents along some axis before entering is "far": nearer starts
// keep t0 = 0 and r = o, where crossings lose less than about 2^-32 of the box to rounding and
// ties at edges and corners of dyadic inputs stay exact.
constexpr double kFar = 0x1p20;

UNO_HD double enter_box(const GridSpec& g, AxisLine line[3]) {
  double t0 = 0.0;
  int entry = -1;
  double face = 0.0;
  for (int a = 0; a < 3; ++a) {
    if (line[a].d == 0.0) continue;
    const bool forward = line[a].d > 0.0;
    const double f = plane(g, a, forward ? 0 : g.n[a]);
    if (forward ? line[a].o < f : line[a].o > f) {
      const double t = line[a].crossing(f);
      if (t > t0) {
        t0 = t;
        entry = a;
        face = f;
      }
    }
  }
  if (entry < 0) return 0.0;
  bool far = false;  // |t0 (e - o)| > kFar (upper - lower) on some axis, at half scale
  for (int a = 0; a < 3; ++a) {
    const double half_extent = sub_rn(mul_rn(plane(g, a, g.n[a]), 0.5), mul_rn(g.lower[a], 0.5));
    far = far || fabs(mul_rn(t0, line[a].half_d())) > mul_rn(kFar, half_extent);
  }
  if (!far) return 0.0;
  for (int a = 0; a < 3; ++a) line[a].r = a == entry ? face : line[a].at(t0);
  return t0;
}

// Calls visit(offset, t_enter) for each cell the segment o -> e passes through, in order, until
// visit returns true; offset = ix * stride[0] + iy * stride[1] + iz * stride[2] (element strides of
// the caller's grid tensor, any non-negative values: an expanded tensor is read in place) and
// t_enter in [0, 1] is where the segment enters the cell (0 for the cell it starts in).
//
// Along each axis the cells the segment passes through are decided exactly, by comparing o and e
// with the planes: it starts in the cell holding o (on a plane: the cell on the side it moves to),
// ends in the cell holding e (on a plane: the cell it comes from, so touching a face is not
// entering), and crosses every plane strictly between. Only the order of crossings on different
// axes uses the rounded parameters (measured from the grid's box, see enter_box): where two
// crossings round to the same value, the cell between them is skipped (exactly right when the
// segment passes through an edge or corner, and a miss of a cell spent less than an ulp in
// otherwise); where a true tie rounds apart, a cell next to the edge or corner is visited at a
// parameter interval of a few ulps. The start and end cells are always visited (they hold a
// positive length of the segment exactly). A segment lying in a plane of an axis it is parallel
// to belongs to the cell above that plane.
template <class Visit>
UNO_HD void traverse(const GridSpec& g, const double o[3], const double e[3],
                     const int64_t stride[3], Visit& visit) {
  AxisLine line[3] = {AxisLine(o[0], e[0]), AxisLine(o[1], e[1]), AxisLine(o[2], e[2])};
  int64_t c[3], last[3], step[3];
  for (int a = 0; a < 3; ++a) {
    const int64_t n = g.n[a];
    if (line[a].d == 0.0) {  // e == o along a (exact: rounding a nonzero difference is nonzero)
      c[a] = last[a] = axis_cell(g, a, o[a], false);
      if (c[a] < 0 || c[a] >= n) return;
      step[a] = 0;
      continue;
    }
    const bool forward = line[a].d > 0.0;
    step[a] = forward ? 1 : -1;
    c[a] = axis_cell(g, a, o[a], !forward);
    last[a] = axis_cell(g, a, e[a], forward);
    if (forward ? (last[a] < 0 || c[a] >= n) : (last[a] >= n || c[a] < 0)) return;
  }
  // Crossings below are parameters from the box entry t0: the reported t_enter is t0 + them,
  // clamped to [0, 1] (a crossing rounded from the entry point may fall an ulp outside).
  const double t0 = enter_box(g, line);
  auto t_enter = [&](double s) { return fmin(fmax(add_rn(t0, s), 0.0), 1.0); };
  double t_next[3];  // the next plane crossing along each axis, INFINITY if none
  for (int a = 0; a < 3; ++a) {
    t_next[a] = step[a] == 0 || c[a] == last[a]
                    ? INFINITY
                    : line[a].crossing(plane(g, a, c[a] + (step[a] > 0 ? 1 : 0)));
  }

  int64_t offset = c[0] * stride[0] + c[1] * stride[1] + c[2] * stride[2];  // meaningful inside
  double t = 0.0;
  bool first = true;
  // Each pass crosses one plane of the grid (c starts in [-1, n] per axis), so this ends within
  // nx + ny + nz + 3 passes.
  while (true) {
    const int a = (t_next[0] <= t_next[1] && t_next[0] <= t_next[2]) ? 0
                  : (t_next[1] <= t_next[2])                          ? 1
                                                                      : 2;
    const double s = t_next[a];
    const bool at_end = s == INFINITY;  // no plane left to cross: the end cell
    const bool inside = c[0] >= 0 && c[0] < g.n[0] && c[1] >= 0 && c[1] < g.n[1] && c[2] >= 0 &&
                        c[2] < g.n[2];
    if (inside && (first || at_end || s > t) && visit(offset, first ? 0.0 : t_enter(t))) return;
    if (at_end) return;
    c[a] += step[a];
    if (step[a] > 0 ? c[a] >= g.n[a] : c[a] < 0) return;  // left the grid for good
    offset += step[a] * stride[a];
    t = s;
    first = false;
    t_next[a] = c[a] == last[a] ? INFINITY
                                : line[a].crossing(plane(g, a, c[a] + (step[a] > 0 ? 1 : 0)));
  }
}

// Element strides of a dense [nz, ny, nx] grid.
struct DenseStrides {
  int64_t s[3];
  UNO_HD explicit DenseStrides(const GridSpec& g) : s{1, g.n[0], g.n[0] * g.n[1]} {}
};

// Euclidean length of d (3 components, finite) without overflow or underflow in the squares.
UNO_HD double scaled_norm(double dx, double dy, double dz) {
  const double m = fmax(fmax(fabs(dx), fabs(dy)), fabs(dz));
  if (m == 0.0) return 0.0;
  const double x = div_rn(dx, m), y = div_rn(dy, m), z = div_rn(dz, m);
  return mul_rn(m, sqrt_rn(add_rn(add_rn(mul_rn(x, x), mul_rn(y, y)), mul_rn(z, z))));
}

struct FirstOccupied {
  const bool* occupancy;  // read at offset ix * stride[0] + iy * stride[1] + iz * stride[2]
  double t_hit;
  UNO_HD bool operator()(int64_t cell, double t) {
    if (!occupancy[cell]) return false;
    t_hit = t;
    return true;
  }
};

// Depth in metres from o to the first occupied cell along o -> e, +inf when none; the occupancy
// grid is read with element strides `stride` (x, y, z).
UNO_HD double first_hit_depth(const GridSpec& g, const double o[3], const double e[3],
                              const bool* occupancy, const int64_t stride[3]) {
  if (!all_finite(o) || !all_finite(e)) return INFINITY;
  FirstOccupied probe{occupancy, INFINITY};
  traverse(g, o, e, stride, probe);
  if (probe.t_hit == INFINITY) return INFINITY;
  if (probe.t_hit == 0.0) return 0.0;
  const AxisLine x(o[0], e[0]), y(o[1], e[1]), z(o[2], e[2]);
  if (x.scale == 1.0 && y.scale == 1.0 && z.scale == 1.0) {
    return mul_rn(probe.t_hit, scaled_norm(x.d, y.d, z.d));
  }
  // Some difference overflowed: the length at half scale, doubled (inf past 1.8e308 m).
  const double half = scaled_norm(x.half_d(), y.half_d(), z.half_d());
  return mul_rn(mul_rn(probe.t_hit, half), 2.0);
}

// Raises a visibility code to at least `code`. Within one pass every writer stores the same code,
// so the unsynchronized read-then-store cannot lose a higher code (passes are ordered).
UNO_HD void raise_code(uint8_t* cell, uint8_t code) {
#if defined(__CUDA_ARCH__)
  if (*cell < code) *cell = code;
#else
  if (__atomic_load_n(cell, __ATOMIC_RELAXED) < code) __atomic_store_n(cell, code, __ATOMIC_RELAXED);
#endif
}

struct MarkFree {
  uint8_t* codes;
  UNO_HD bool operator()(int64_t cell, double) {
    raise_code(codes + cell, kFree);
    return false;
  }
};

// Pass 1 of visibility: every cell the segment o -> p passes through becomes at least free.
UNO_HD void mark_free_cells(const GridSpec& g, const double o[3], const double p[3],
                            uint8_t* codes) {
  if (!all_finite(o) || !all_finite(p)) return;
  MarkFree mark{codes};
  const DenseStrides dense_strides(g);
  traverse(g, o, p, dense_strides.s, mark);
}

// Pass 2 of visibility (after every pass-1 mark): the point's cell becomes occupied.
UNO_HD void mark_point_cell(const GridSpec& g, const double o[3], const double p[3],
                            uint8_t* codes) {
  if (!all_finite(o) || !all_finite(p)) return;
  const int64_t cell = point_cell(g, p);
  if (cell >= 0) raise_code(codes + cell, kOccupied);
}

// Per-ray work, f(r, o, e) with ray r's endpoints in float64: the CPU loop and the CUDA kernel both
// run these through run_ray, so the two backends share everything but the loop over rays.
template <typename scalar_t>
struct FirstHitRay {
  GridSpec g;
  const bool* occupancy;
  int64_t stride[3];  // occupancy's element strides along x, y, z
  scalar_t* depth;
  UNO_HD void operator()(int64_t r, const double o[3], const double e[3]) const {
    depth[r] = static_cast<scalar_t>(first_hit_depth(g, o, e, occupancy, stride));
  }
};

struct MarkFreeRay {
  GridSpec g;
  uint8_t* codes;
  UNO_HD void operator()(int64_t, const double o[3], const double p[3]) const {
    mark_free_cells(g, o, p, codes);
  }
};

struct MarkPointRay {
  GridSpec g;
  uint8_t* codes;
  UNO_HD void operator()(int64_t, const double o[3], const double p[3]) const {
    mark_point_cell(g, o, p, codes);
  }
};

template <typename scalar_t, class PerRay>
UNO_HD void run_ray(const scalar_t* origins, const scalar_t* ends, int64_t r, const PerRay& f) {
  double o[3], e[3];
  load_point(origins, r, o);
  load_point(ends, r, e);
  f(r, o, e);
}

// Host side (csrc/grid_raycast.cpp): argument checks shared by the CPU and CUDA kernels, which
// also build the GridSpec, and the CPU kernels (called by bench/cpp through the dispatcher).
GridSpec check_first_hit_args(const at::Tensor& origins, const at::Tensor& ends,
                              const at::Tensor& occupancy, c10::ArrayRef<double> lower,
                              c10::ArrayRef<double> voxel_size, c10::DeviceType device);
GridSpec check_visibility_args(const at::Tensor& origins, const at::Tensor& points,
                               c10::ArrayRef<double> lower, c10::ArrayRef<double> voxel_size,
                               c10::ArrayRef<int64_t> shape, c10::DeviceType device);

}  // namespace raycast

at::Tensor grid_raycast_first_hit_cpu(const at::Tensor& origins, const at::Tensor& ends,
                                      const at::Tensor& occupancy, c10::ArrayRef<double> lower,
                                      c10::ArrayRef<double> voxel_size);
at::Tensor grid_raycast_visibility_cpu(const at::Tensor& origins, const at::Tensor& points,
                                       c10::ArrayRef<double> lower,
                                       c10::ArrayRef<double> voxel_size,
                                       c10::ArrayRef<int64_t> shape);

}  // namespace uno
