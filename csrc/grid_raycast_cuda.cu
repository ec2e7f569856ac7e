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

__device__ __forceinline__ int64_t thread_ray() {
  return static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
}

template <typename scalar_t>
__global__ void first_hit_kernel(const scalar_t* __restrict__ origins,
                                 const scalar_t* __restrict__ ends,
                                 const bool* __restrict__ occupancy, raycast::GridSpec g,
                                 int64_t rays, scalar_t* __restrict__ depth) {
  const int64_t r = thread_ray();
  if (r >= rays) return;
  double o[3], e[3];
  raycast::load_point(origins, r, o);
  raycast::load_point(ends, r, e);
  depth[r] = static_cast<scalar_t>(raycast::first_hit_depth(g, o, e, occupancy));
}

template <typename scalar_t>
__global__ void mark_free_kernel(const scalar_t* __restrict__ origins,
                                 const scalar_t* __restrict__ points, raycast::GridSpec g,
                                 int64_t rays, uint8_t* __restrict__ codes) {
  const int64_t r = thread_ray();
  if (r >= rays) return;
  double o[3], p[3];
  raycast::load_point(origins, r, o);
  raycast::load_point(points, r, p);
  raycast::mark_free_cells(g, o, p, codes);
}

template <typename scalar_t>
__global__ void mark_point_kernel(const scalar_t* __restrict__ origins,
                                  const scalar_t* __restrict__ points, raycast::GridSpec g,
                                  int64_t rays, uint8_t* __restrict__ codes) {
  const int64_t r = thread_ray();
  if (r >= rays) return;
  double o[3], p[3];
  raycast::load_point(origins, r, o);
  raycast::load_point(points, r, p);
  raycast::mark_point_cell(g, o, p, codes);
}

at::Tensor grid_raycast_first_hit_cuda(const at::Tensor& origins, const at::Tensor& ends,
                                       const at::Tensor& occupancy, c10::ArrayRef<double> lower,
                                       c10::ArrayRef<double> voxel_size) {
  const raycast::GridSpec g = raycast::check_first_hit_args(origins, ends, occupancy, lower,
                                                            voxel_size, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(origins.device());
  const int64_t rays = origins.size(0);
  at::Tensor depth = at::empty({rays}, origins.options());
  if (rays == 0) return depth;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "grid_raycast_first_hit_cuda", [&] {
    first_hit_kernel<scalar_t><<<blocks_for(rays), kThreads, 0, stream>>>(
        origins.const_data_ptr<scalar_t>(), ends.const_data_ptr<scalar_t>(),
        occupancy.const_data_ptr<bool>(), g, rays, depth.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return depth;
}

at::Tensor grid_raycast_visibility_cuda(const at::Tensor& origins, const at::Tensor& points,
                                        c10::ArrayRef<double> lower,
                                        c10::ArrayRef<double> voxel_size,
                                        c10::ArrayRef<int64_t> shape) {
  const raycast::GridSpec g = raycast::check_visibility_args(origins, points, lower, voxel_size,
                                                             shape, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(origins.device());
  const int64_t rays = origins.size(0);
  at::Tensor codes = at::zeros({shape[2], shape[1], shape[0]}, origins.options().dtype(at::kByte));
  if (rays == 0) return codes;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  uint8_t* out = codes.mutable_data_ptr<uint8_t>();
  AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "grid_raycast_visibility_cuda", [&] {
    const scalar_t* o = origins.const_data_ptr<scalar_t>();
    const scalar_t* p = points.const_data_ptr<scalar_t>();
    // Two launches on one stream: every free mark lands before any occupied mark, so plain byte
    // stores give the max over rays without atomics.
    mark_free_kernel<scalar_t><<<blocks_for(rays), kThreads, 0, stream>>>(o, p, g, rays, out);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    mark_point_kernel<scalar_t><<<blocks_for(rays), kThreads, 0, stream>>>(o, p, g, rays, out);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return codes;
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("grid_raycast_first_hit", &grid_raycast_first_hit_cuda);
  m.impl("grid_raycast_visibility", &grid_raycast_visibility_cuda);
}

}  // namespace uno
