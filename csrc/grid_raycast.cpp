// grid_raycast on the CPU: argument checks (shared with the CUDA kernels), the per-ray loops and
// their registration. The per-ray math lives in grid_raycast.h.
#include "grid_raycast.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

namespace uno {
namespace raycast {
namespace {

constexpr const char* kFirstHitOp = "grid_raycast_first_hit";
constexpr const char* kVisibilityOp = "grid_raycast_visibility";
// A ray costs up to nx + ny + nz cell steps: small chunks keep the threads balanced.
constexpr int64_t kRaysPerTask = 64;

void check_rays(const char* op, const at::Tensor& origins, const at::Tensor& ends,
                const char* ends_name, c10::DeviceType device) {
  check_dim(origins, op, "origins", 2);
  check_size(origins, op, "origins", 1, 3);
  check_dtype(origins, op, "origins", {at::kFloat, at::kDouble});
  check_device(origins, op, "origins", device);
  check_dim(ends, op, ends_name, 2);
  check_size(ends, op, ends_name, 0, origins.size(0));
  check_size(ends, op, ends_name, 1, 3);
  check_same_dtype(ends, origins, op, ends_name, "origins");
  check_same_device(ends, origins, op, ends_name, "origins");
}

GridSpec grid_spec(const char* op, c10::ArrayRef<double> lower, c10::ArrayRef<double> voxel_size,
                   const int64_t n[3]) {
  check_finite_list(lower, op, "lower", 3);
  check_positive_list(voxel_size, op, "voxel_size", 3);
  GridSpec g;
  for (int a = 0; a < 3; ++a) {
    g.lower[a] = lower[a];
    g.voxel[a] = voxel_size[a];
    g.n[a] = n[a];
  }
  for (int a = 0; a < 3; ++a) {
    UNO_CHECK_ARG(std::isfinite(plane(g, a, g.n[a])), op, "voxel_size",
                  "puts the grid's upper corner lower + shape * voxel_size past the float64 range");
  }
  return g;
}

}  // namespace

GridSpec check_first_hit_args(const at::Tensor& origins, const at::Tensor& ends,
                              const at::Tensor& occupancy, c10::ArrayRef<double> lower,
                              c10::ArrayRef<double> voxel_size, c10::DeviceType device) {
  check_rays(kFirstHitOp, origins, ends, "ends", device);
  check_dim(occupancy, kFirstHitOp, "occupancy", 3);
  check_dtype(occupancy, kFirstHitOp, "occupancy", {at::kBool});
  check_same_device(occupancy, origins, kFirstHitOp, "occupancy", "origins");
  const int64_t n[3] = {occupancy.size(2), occupancy.size(1), occupancy.size(0)};
  return grid_spec(kFirstHitOp, lower, voxel_size, n);
}

GridSpec check_visibility_args(const at::Tensor& origins, const at::Tensor& points,
                               c10::ArrayRef<double> lower, c10::ArrayRef<double> voxel_size,
                               c10::ArrayRef<int64_t> shape, c10::DeviceType device) {
  check_rays(kVisibilityOp, origins, points, "points", device);
  check_positive_list(shape, kVisibilityOp, "shape", 3);
  return grid_spec(kVisibilityOp, lower, voxel_size, shape.data());
}

}  // namespace raycast

namespace {

template <typename scalar_t, class PerRay>
void for_each_ray(const at::Tensor& origins, const at::Tensor& ends, const PerRay& f) {
  const scalar_t* o = origins.const_data_ptr<scalar_t>();
  const scalar_t* e = ends.const_data_ptr<scalar_t>();
  at::parallel_for(0, origins.size(0), raycast::kRaysPerTask, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) raycast::run_ray(o, e, r, f);
  });
}

}  // namespace

at::Tensor grid_raycast_first_hit_cpu(const at::Tensor& origins_in, const at::Tensor& ends_in,
                                      const at::Tensor& occupancy_in, c10::ArrayRef<double> lower,
                                      c10::ArrayRef<double> voxel_size) {
  // The occupancy grid is read with its strides, never copied (it may be an expanded view).
  const at::Tensor origins = dense(origins_in), ends = dense(ends_in), &occupancy = occupancy_in;
  const raycast::GridSpec g = raycast::check_first_hit_args(origins, ends, occupancy, lower,
                                                            voxel_size, c10::DeviceType::CPU);
  at::Tensor depth = at::empty({origins.size(0)}, origins.options());
  AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "grid_raycast_first_hit_cpu", [&] {
    for_each_ray<scalar_t>(origins, ends, raycast::FirstHitRay<scalar_t>{
        g, occupancy.const_data_ptr<bool>(),
        {occupancy.stride(2), occupancy.stride(1), occupancy.stride(0)},
        depth.mutable_data_ptr<scalar_t>()});
  });
  return depth;
}

at::Tensor grid_raycast_visibility_cpu(const at::Tensor& origins_in,
                                       const at::Tensor& points_in,
                                       c10::ArrayRef<double> lower,
                                       c10::ArrayRef<double> voxel_size,
                                       c10::ArrayRef<int64_t> shape) {
  const at::Tensor origins = dense(origins_in), points = dense(points_in);
  const raycast::GridSpec g = raycast::check_visibility_args(origins, points, lower, voxel_size,
                                                             shape, c10::DeviceType::CPU);
  at::Tensor codes = at::zeros({shape[2], shape[1], shape[0]}, origins.options().dtype(at::kByte));
  uint8_t* out = codes.mutable_data_ptr<uint8_t>();
  AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "grid_raycast_visibility_cpu", [&] {
    // Two passes (all free marks, then all occupied marks) make the max over rays race-free.
    for_each_ray<scalar_t>(origins, points, raycast::MarkFreeRay{g, out});
    for_each_ray<scalar_t>(origins, points, raycast::MarkPointRay{g, out});
  });
  return codes;
}

TORCH_LIBRARY_IMPL(uno, CPU, m) {
  m.impl("grid_raycast_first_hit", &grid_raycast_first_hit_cpu);
  m.impl("grid_raycast_visibility", &grid_raycast_visibility_cpu);
}

// Neither op has a gradient: autograd falls through to the backend, so outputs never require grad.
TORCH_LIBRARY_IMPL(uno, Autograd, m) {
  m.impl("grid_raycast_first_hit", torch::CppFunction::makeFallthrough());
  m.impl("grid_raycast_visibility", torch::CppFunction::makeFallthrough());
}

}  // namespace uno
