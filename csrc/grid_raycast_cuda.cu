// grid_raycast on the GPU: one thread per ray running the shared traversal of grid_raycast.h.
#include "grid_raycast.h"

#include <ATen/Dispatch.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <limits>

namespace uno {
namespace {

constexpr int kThreads = 256;

dim3 blocks_for(int64_t rays) {
  const int64_t blocks = (rays + kThreads - 1) / kThreads;
  TORCH_CHECK(blocks <= std::numeric_limits<int32_t>::max(), "grid_raycast: too many rays (",
              rays, ")");
  return dim3(static_cast<unsigned int>(blocks));
}

template <typename scalar_t, class PerRay>
__global__ void ray_kernel(const scalar_t* __restrict__ origins, const scalar_t* __restrict__ ends,
                           int64_t rays, PerRay f) {
  const int64_t r = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (r < rays) raycast::run_ray(origins, ends, r, f);
}

// One thread per ray on the current stream; callers skip empty launches.
template <typename scalar_t, class PerRay>
void launch_rays(const at::Tensor& origins, const at::Tensor& ends, const PerRay& f) {
  const int64_t rays = origins.size(0);
  ray_kernel<scalar_t><<<blocks_for(rays), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
      origins.const_data_ptr<scalar_t>(), ends.const_data_ptr<scalar_t>(), rays, f);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

at::Tensor grid_raycast_first_hit_cuda(const at::Tensor& origins_in, const at::Tensor& ends_in,
                                       const at::Tensor& occupancy_in, c10::ArrayRef<double> lower,
                                       c10::ArrayRef<double> voxel_size) {
  // The occupancy grid is read with its strides, never copied (it may be an expanded view).
  const at::Tensor origins = dense(origins_in), ends = dense(ends_in), &occupancy = occupancy_in;
  const raycast::GridSpec g = raycast::check_first_hit_args(origins, ends, occupancy, lower,
                                                            voxel_size, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(origins.device());
  at::Tensor depth = at::empty({origins.size(0)}, origins.options());
  if (depth.numel() == 0) return depth;
  AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "grid_raycast_first_hit_cuda", [&] {
    launch_rays<scalar_t>(origins, ends, raycast::FirstHitRay<scalar_t>{
        g, occupancy.const_data_ptr<bool>(),
        {occupancy.stride(2), occupancy.stride(1), occupancy.stride(0)},
        depth.mutable_data_ptr<scalar_t>()});
  });
  return depth;
}

at::Tensor grid_raycast_visibility_cuda(const at::Tensor& origins_in,
                                        const at::Tensor& points_in,
                                        c10::ArrayRef<double> lower,
                                        c10::ArrayRef<double> voxel_size,
                                        c10::ArrayRef<int64_t> shape) {
  const at::Tensor origins = dense(origins_in), points = dense(points_in);
  const raycast::GridSpec g = raycast::check_visibility_args(origins, points, lower, voxel_size,
                                                             shape, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(origins.device());
  at::Tensor codes = at::zeros({shape[2], shape[1], shape[0]}, origins.options().dtype(at::kByte));
  if (origins.size(0) == 0) return codes;
  uint8_t* out = codes.mutable_data_ptr<uint8_t>();
  AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "grid_raycast_visibility_cuda", [&] {
    // Two launches on one stream: every free mark lands before any occupied mark, so plain byte
    // stores give the max over rays without atomics.
    launch_rays<scalar_t>(origins, points, raycast::MarkFreeRay{g, out});
    launch_rays<scalar_t>(origins, points, raycast::MarkPointRay{g, out});
  });
  return codes;
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("grid_raycast_first_hit", &grid_raycast_first_hit_cuda);
  m.impl("grid_raycast_visibility", &grid_raycast_visibility_cuda);
}

}  // namespace uno
