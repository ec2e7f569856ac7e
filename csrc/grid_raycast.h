// grid_raycast: Amanatides-Woo traversal of line segments through a 3D voxel grid.
//
// Grid: `lower` [3] and `voxel_size` [3] in metres, (x, y, z) order; cell (ix, iy, iz) covers
// [lower + i * voxel_size, lower + (i + 1) * voxel_size) on each axis. Dense grids are laid out
// [nz, ny, nx] with flat index (iz * ny + iy) * nx + ix (int64).
//
// A segment o -> e is p(t) = o + t (e - o), t in [0, 1], clipped to the grid's box. It passes through
// a cell when it spends a positive range of t inside it: touching a face, edge or corner is not
// entering. All arithmetic is float64, rounded to nearest with no fused multiply-add, whatever the
// input dtype, so the CPU loop, the CUDA kernel and uno_ext/reference/raycast.py compute the same
// plane-crossing parameters bit for bit and agree even on rays through cell corners.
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

// Coordinate of plane k (0..n) of axis a.
UNO_HD double plane(const GridSpec& g, int a, int64_t k) {
  return add_rn(g.lower[a], mul_rn(static_cast<double>(k), g.voxel[a]));
}

// Ray parameter t at which o + t d crosses plane k of axis a, with inv_d = 1 / d (d != 0).
UNO_HD double plane_crossing(const GridSpec& g, int a, int64_t k, double o, double inv_d) {
  return mul_rn(sub_rn(plane(g, a, k), o), inv_d);
}

// floor((x - lower) / voxel) along axis a, as a double (it may be far outside the grid).
UNO_HD double cell_coordinate(const GridSpec& g, int a, double x) {
  return floor(div_rn(sub_rn(x, g.lower[a]), g.voxel[a]));
}

// Flat index of the cell holding point p, or -1 when p is outside the grid.
UNO_HD int64_t point_cell(const GridSpec& g, const double p[3]) {
  int64_t c[3];
  for (int a = 0; a < 3; ++a) {
    const double f = cell_coordinate(g, a, p[a]);
    if (!(f >= 0.0 && f < static_cast<double>(g.n[a]))) return -1;
    c[a] = static_cast<int64_t>(f);
  }
  return (c[2] * g.n[1] + c[1]) * g.n[0] + c[0];
}

// Calls visit(flat_cell, t_enter) for each cell the segment o -> e passes through, in order, until
// visit returns true. t_enter is where the segment enters the cell (t in [0, 1]).
template <class Visit>
UNO_HD void traverse(const GridSpec& g, const double o[3], const double e[3], Visit& visit) {
  double d[3], inv_d[3];
  double t = 0.0, t_end = 1.0;  // the part of [0, 1] inside the grid's box (slab clipping)
  for (int a = 0; a < 3; ++a) {
    d[a] = sub_rn(e[a], o[a]);
    if (d[a] == 0.0) {
      inv_d[a] = 0.0;
      if (!(o[a] >= g.lower[a] && o[a] < plane(g, a, g.n[a]))) return;
    } else {
      inv_d[a] = div_rn(1.0, d[a]);
      const double t0 = plane_crossing(g, a, 0, o[a], inv_d[a]);
      const double t1 = plane_crossing(g, a, g.n[a], o[a], inv_d[a]);
      t = fmax(t, fmin(t0, t1));
      t_end = fmin(t_end, fmax(t0, t1));
    }
  }
  if (!(t < t_end)) return;

  int64_t c[3], step[3];
  double t_next[3];  // where the segment leaves the current cell along each axis
  for (int a = 0; a < 3; ++a) {
    const double last = static_cast<double>(g.n[a] - 1);
    c[a] = static_cast<int64_t>(
        fmin(fmax(cell_coordinate(g, a, add_rn(o[a], mul_rn(t, d[a]))), 0.0), last));
    if (d[a] == 0.0) {
      step[a] = 0;
      t_next[a] = INFINITY;
      continue;
    }
    step[a] = d[a] > 0.0 ? 1 : -1;
    // Rounding of the entry point may put it one cell ahead of the crossings; the crossings
    // decide. (A cell behind is harmless: the loop below leaves it with an empty interval.)
    while (c[a] != (step[a] > 0 ? 0 : g.n[a] - 1) &&
           plane_crossing(g, a, c[a] + (step[a] > 0 ? 0 : 1), o[a], inv_d[a]) > t) {
      c[a] -= step[a];
    }
    t_next[a] = plane_crossing(g, a, c[a] + (step[a] > 0 ? 1 : 0), o[a], inv_d[a]);
  }

  const int64_t stride[3] = {1, g.n[0], g.n[0] * g.n[1]};
  int64_t flat = c[0] * stride[0] + c[1] * stride[1] + c[2] * stride[2];
  // Leaves the current cell along axis a; false once the segment ends or leaves the grid. Called
  // with literal axes only, so the per-axis arrays stay in registers on the GPU.
  auto leave_along = [&](int a) -> bool {
    if (fmin(t_next[a], t_end) > t && visit(flat, t)) return false;
    if (!(t_next[a] < t_end)) return false;
    c[a] += step[a];
    if (c[a] < 0 || c[a] >= g.n[a]) return false;
    flat += step[a] * stride[a];
    t = fmax(t, t_next[a]);
    t_next[a] = plane_crossing(g, a, c[a] + (step[a] > 0 ? 1 : 0), o[a], inv_d[a]);
    return true;
  };
  // Each pass moves one axis one cell forward, so this ends within nx + ny + nz passes.
  while (true) {
    bool more;
    if (t_next[0] <= t_next[1] && t_next[0] <= t_next[2]) {
      more = leave_along(0);
    } else if (t_next[1] <= t_next[2]) {
      more = leave_along(1);
    } else {
      more = leave_along(2);
    }
    if (!more) return;
  }
}

struct FirstOccupied {
  const bool* occupancy;
  double t_hit;
  UNO_HD bool operator()(int64_t cell, double t) {
    if (!occupancy[cell]) return false;
    t_hit = t;
    return true;
  }
};

// Depth in metres from o to the first occupied cell along o -> e, +inf when none.
UNO_HD double first_hit_depth(const GridSpec& g, const double o[3], const double e[3],
                              const bool* occupancy) {
  if (!all_finite(o) || !all_finite(e)) return INFINITY;
  FirstOccupied probe{occupancy, INFINITY};
  traverse(g, o, e, probe);
  if (probe.t_hit == INFINITY) return INFINITY;
  const double dx = sub_rn(e[0], o[0]), dy = sub_rn(e[1], o[1]), dz = sub_rn(e[2], o[2]);
  const double length = sqrt_rn(add_rn(add_rn(mul_rn(dx, dx), mul_rn(dy, dy)), mul_rn(dz, dz)));
  return mul_rn(probe.t_hit, length);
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
  traverse(g, o, p, mark);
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
  scalar_t* depth;
  UNO_HD void operator()(int64_t r, const double o[3], const double e[3]) const {
    depth[r] = static_cast<scalar_t>(first_hit_depth(g, o, e, occupancy));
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
