// voxelize_scatter on CUDA. Two forward paths (KERNELS.md):
//  - atomic, when the grid's dtype is the accumulator's (float32 grid from float32/bf16/f16 feats,
//    float64 grid from float64 feats): memset, then `lanes` threads per point add its row into
//    its cell's row with (float4 on sm_90) atomics;
//  - sort, otherwise (e.g. a bfloat16 grid): histogram -> exclusive scan (CUB) -> stable point
//    order (CUB radix sort by cell), then one pass over all cells, each summing its points in
//    float32 in point order and writing its row once (zeros for empty cells): no atomics on the
//    grid, no separate zero-fill, deterministic and in the CPU kernel's summation order.
// The backward is a gather of each point's cell row of the grid gradient.
// Work items (points or cells) get `lanes` = 2^lanes_log2 adjacent threads of a warp, each
// handling every lanes-th group of VEC channels, so a row is read or written in coalesced vectors.
#include "cuda_sort.cuh"
#include "cuda_vector.cuh"
#include "voxelize_scatter.h"

#include <ATen/Dispatch.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cub/device/device_scan.cuh>
#include <cuda/std/functional>

#include <algorithm>

namespace uno {
namespace {

constexpr int kThreads = 256;
constexpr int kBatch = 8;  // rows in flight per thread in the per-cell sum

// float4 atomics into global memory exist from sm_90 on.
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
constexpr bool kVectorAtomics = true;
#else
constexpr bool kVectorAtomics = false;
#endif

template <typename acc_t, int VEC>
__device__ __forceinline__ void atomic_add_vec(acc_t* dst, const acc_t (&v)[VEC]) {
  if constexpr (kVectorAtomics && std::is_same_v<acc_t, float> && VEC == 4) {
    atomicAdd(reinterpret_cast<float4*>(dst), make_float4(v[0], v[1], v[2], v[3]));
  } else {
#pragma unroll
    for (int j = 0; j < VEC; ++j) atomicAdd(dst + j, v[j]);
  }
}

__device__ __forceinline__ int64_t global_thread() {
  return static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
}

__device__ __forceinline__ int64_t thread_stride() {
  return static_cast<int64_t>(gridDim.x) * blockDim.x;
}

// Each point's cell and the per-cell histogram; for the sort path also the radix-sort input
// (key = cell, num_cells for dropped points so they sort last; value = point index).
template <typename coord_t>
__global__ void cells_kernel(const coord_t* __restrict__ coords, const int64_t* __restrict__ batch,
                             int64_t n, VoxelGrid g, int64_t* __restrict__ cell,
                             int32_t* __restrict__ count, uint64_t* __restrict__ sort_keys,
                             int64_t* __restrict__ sort_values) {
  for (int64_t i = global_thread(); i < n; i += thread_stride()) {
    const int64_t m = voxel_cell(coords + i * g.dims, batch[i], g);
    cell[i] = m;
    if (m >= 0) atomicAdd(count + m, 1);
    if (sort_keys != nullptr) {
      sort_keys[i] = static_cast<uint64_t>(m >= 0 ? m : g.num_cells);
      sort_values[i] = i;
    }
  }
}

template <typename in_t, typename acc_t, int VEC>
__global__ void scatter_atomic_kernel(const in_t* __restrict__ feats,
                                      const int64_t* __restrict__ cell, int64_t n,
                                      int64_t channels, int lanes_log2, acc_t* __restrict__ grid) {
  const int64_t lanes = int64_t(1) << lanes_log2;
  for (int64_t t = global_thread(); t < (n << lanes_log2); t += thread_stride()) {
    const int64_t i = t >> lanes_log2;
    const int64_t m = cell[i];
    if (m < 0) continue;
    const in_t* src = feats + i * channels;
    acc_t* dst = grid + m * channels;
    for (int64_t c = (t & (lanes - 1)) * VEC; c < channels; c += lanes * VEC) {
      const Pack<in_t, VEC> f = load_pack<in_t, VEC>(src + c);
      acc_t v[VEC];
#pragma unroll
      for (int j = 0; j < VEC; ++j) v[j] = static_cast<acc_t>(f.v[j]);
      atomic_add_vec<acc_t, VEC>(dst + c, v);
    }
  }
}

template <typename in_t, typename out_t, int VEC>
__global__ void sum_cells_kernel(const in_t* __restrict__ feats, int64_t channels,
                                 const int64_t* __restrict__ order,
                                 const int64_t* __restrict__ seg_start,
                                 const int32_t* __restrict__ count, int64_t num_cells,
                                 int lanes_log2, out_t* __restrict__ grid) {
  using acc_t = acc_type<in_t>;
  const int64_t lanes = int64_t(1) << lanes_log2;
  for (int64_t t = global_thread(); t < (num_cells << lanes_log2); t += thread_stride()) {
    const int64_t m = t >> lanes_log2;
    const int64_t start = seg_start[m];
    const int32_t k = count[m];
    out_t* row = grid + m * channels;
    for (int64_t c = (t & (lanes - 1)) * VEC; c < channels; c += lanes * VEC) {
      acc_t acc[VEC];
#pragma unroll
      for (int j = 0; j < VEC; ++j) acc[j] = acc_t(0);
      // Cells near the sensor hold hundreds of points: issue kBatch rows' loads before adding
      // them (still in point order) so a long cell is not a chain of dependent memory latencies.
      int32_t p = 0;
      for (; p + kBatch <= k; p += kBatch) {
        Pack<in_t, VEC> f[kBatch];
#pragma unroll
        for (int b = 0; b < kBatch; ++b) {
          f[b] = load_pack<in_t, VEC>(feats + order[start + p + b] * channels + c);
        }
#pragma unroll
        for (int b = 0; b < kBatch; ++b) {
#pragma unroll
          for (int j = 0; j < VEC; ++j) acc[j] += static_cast<acc_t>(f[b].v[j]);
        }
      }
      for (; p < k; ++p) {
        const Pack<in_t, VEC> f = load_pack<in_t, VEC>(feats + order[start + p] * channels + c);
#pragma unroll
        for (int j = 0; j < VEC; ++j) acc[j] += static_cast<acc_t>(f.v[j]);
      }
      Pack<out_t, VEC> o;
#pragma unroll
      for (int j = 0; j < VEC; ++j) o.v[j] = convert_value<out_t>(acc[j]);
      store_pack<out_t, VEC>(row + c, o);
    }
  }
}

template <typename grad_t, typename feat_t, int VEC>
__global__ void gather_rows_kernel(const grad_t* __restrict__ grad_grid,
                                   const int64_t* __restrict__ cell, int64_t n, int64_t channels,
                                   int64_t num_cells, int lanes_log2,
                                   feat_t* __restrict__ grad_feats) {
  const int64_t lanes = int64_t(1) << lanes_log2;
  for (int64_t t = global_thread(); t < (n << lanes_log2); t += thread_stride()) {
    const int64_t i = t >> lanes_log2;
    const int64_t m = cell[i];
    const bool kept = m >= 0 && m < num_cells;
    feat_t* dst = grad_feats + i * channels;
    for (int64_t c = (t & (lanes - 1)) * VEC; c < channels; c += lanes * VEC) {
      Pack<feat_t, VEC> o;
      if (kept) {
        const Pack<grad_t, VEC> g = load_pack<grad_t, VEC>(grad_grid + m * channels + c);
#pragma unroll
        for (int j = 0; j < VEC; ++j) o.v[j] = convert_value<feat_t>(g.v[j]);
      } else {
#pragma unroll
        for (int j = 0; j < VEC; ++j) o.v[j] = feat_t(0);
      }
      store_pack<feat_t, VEC>(dst + c, o);
    }
  }
}

// Threads per work item: enough to cover the row's VEC-groups, at most a warp.
int lanes_log2_for(int64_t channels, int vec) {
  const int64_t groups = (channels + vec - 1) / vec;
  int l = 0;
  while (l < 5 && (int64_t(1) << l) < groups) ++l;
  return l;
}

unsigned blocks_for(int64_t threads) {
  // Grid-stride loops cover anything past the cap.
  return static_cast<unsigned>(std::min<int64_t>((threads + kThreads - 1) / kThreads, 1 << 30));
}

// 4-channel vectors when every row of every tensor starts on a vector boundary.
bool rows_align4(int64_t channels, std::initializer_list<const at::Tensor*> tensors) {
  if (channels % 4 != 0) return false;
  for (const at::Tensor* t : tensors) {
    if (reinterpret_cast<uintptr_t>(t->data_ptr()) % (4 * t->element_size()) != 0) return false;
  }
  return true;
}

// Dispatches f.template operator()<VEC>() for VEC = 4 or 1.
template <typename F>
void with_vec(bool vec4, F&& f) {
  if (vec4) {
    f(std::integral_constant<int, 4>{});
  } else {
    f(std::integral_constant<int, 1>{});
  }
}

void exclusive_scan(const int32_t* count, int64_t* seg_start, int64_t num_cells,
                    const at::TensorOptions& opts, cudaStream_t stream) {
  size_t bytes = 0;
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveScan(nullptr, bytes, count, seg_start,
                                                ::cuda::std::plus<int64_t>{}, int64_t(0),
                                                num_cells, stream));
  at::Tensor temp = at::empty({static_cast<int64_t>(bytes)}, opts.dtype(at::kByte));
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveScan(temp.data_ptr(), bytes, count, seg_start,
                                                ::cuda::std::plus<int64_t>{}, int64_t(0),
                                                num_cells, stream));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> voxelize_scatter_cuda(
    const at::Tensor& coords_in, const at::Tensor& feats_in, const at::Tensor& batch_in,
    c10::ArrayRef<double> lower, c10::ArrayRef<double> voxel_size, c10::ArrayRef<int64_t> shape,
    int64_t batch_size, std::optional<at::ScalarType> out_dtype) {
  const at::Tensor coords = dense(coords_in), feats = dense(feats_in), batch = dense(batch_in);
  const at::ScalarType out_type = out_dtype.value_or(feats.scalar_type());
  const VoxelGrid g = voxelize_scatter_check(coords, feats, batch, lower, voxel_size, shape,
                                             batch_size, out_type, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(coords.device());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t n = coords.size(0);
  const int64_t channels = feats.size(1);
  const at::TensorOptions opts = coords.options();
  at::Tensor grid, count, cell;
  std::tie(grid, count, cell) = voxelize_scatter_outputs(g, feats, out_type);

  const at::ScalarType acc_dtype = feats.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  const bool atomic_path = out_type == acc_dtype;
  at::Tensor sort_keys, sort_values;
  if (!atomic_path && n > 0) {
    sort_keys = at::empty({n}, opts.dtype(at::kLong));
    sort_values = at::empty({n}, opts.dtype(at::kLong));
  }

  C10_CUDA_CHECK(cudaMemsetAsync(count.data_ptr(), 0, count.nbytes(), stream));
  if (n > 0) {
    AT_DISPATCH_FLOATING_TYPES(coords.scalar_type(), "voxelize_scatter_cells", [&] {
      cells_kernel<scalar_t><<<blocks_for(n), kThreads, 0, stream>>>(
          coords.data_ptr<scalar_t>(), batch.data_ptr<int64_t>(), n, g, cell.data_ptr<int64_t>(),
          count.data_ptr<int32_t>(),
          sort_keys.defined() ? reinterpret_cast<uint64_t*>(sort_keys.data_ptr<int64_t>())
                              : nullptr,
          sort_values.defined() ? sort_values.data_ptr<int64_t>() : nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }

  const bool vec4 = rows_align4(channels, {&feats, &grid});
  if (atomic_path) {
    C10_CUDA_CHECK(cudaMemsetAsync(grid.data_ptr(), 0, grid.nbytes(), stream));
    if (n == 0) return {grid, count, cell};
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, feats.scalar_type(),
                                    "voxelize_scatter_atomic", [&] {
      using acc_t = acc_type<scalar_t>;
      with_vec(vec4, [&](auto vec) {
        constexpr int VEC = decltype(vec)::value;
        const int lanes_log2 = lanes_log2_for(channels, VEC);
        scatter_atomic_kernel<scalar_t, acc_t, VEC>
            <<<blocks_for(n << lanes_log2), kThreads, 0, stream>>>(
                feats.data_ptr<scalar_t>(), cell.data_ptr<int64_t>(), n, channels, lanes_log2,
                grid.data_ptr<acc_t>());
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    });
    return {grid, count, cell};
  }

  at::Tensor seg_start = at::empty({g.num_cells}, opts.dtype(at::kLong));
  exclusive_scan(count.data_ptr<int32_t>(), seg_start.data_ptr<int64_t>(), g.num_cells, opts,
                 stream);
  const at::Tensor order =
      n > 0 ? sort_pairs_by_key(sort_keys, sort_values, g.num_cells, stream).second : cell;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, feats.scalar_type(),
                                  "voxelize_scatter_feats", [&] {
    using in_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, out_type, "voxelize_scatter_out",
                                    [&] {
      with_vec(vec4, [&](auto vec) {
        constexpr int VEC = decltype(vec)::value;
        const int lanes_log2 = lanes_log2_for(channels, VEC);
        sum_cells_kernel<in_t, scalar_t, VEC>
            <<<blocks_for(g.num_cells << lanes_log2), kThreads, 0, stream>>>(
                feats.data_ptr<in_t>(), channels, order.data_ptr<int64_t>(),
                seg_start.data_ptr<int64_t>(), count.data_ptr<int32_t>(), g.num_cells,
                lanes_log2, grid.data_ptr<scalar_t>());
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    });
  });
  return {grid, count, cell};
}

at::Tensor voxelize_scatter_backward_cuda(const at::Tensor& grad_grid_in,
                                          const at::Tensor& cell_in, at::ScalarType feats_dtype) {
  const at::Tensor grad_grid = dense(grad_grid_in), cell = dense(cell_in);
  voxelize_scatter_backward_check(grad_grid, cell, feats_dtype, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(grad_grid.device());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t n = cell.size(0);
  const int64_t channels = grad_grid.size(-1);
  const int64_t num_cells = channels > 0 ? grad_grid.numel() / channels : 0;
  at::Tensor grad_feats = at::empty({n, channels}, grad_grid.options().dtype(feats_dtype));
  if (n == 0 || channels == 0) return grad_feats;
  const bool vec4 = rows_align4(channels, {&grad_grid, &grad_feats});
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, grad_grid.scalar_type(),
                                  "voxelize_scatter_backward_grad", [&] {
    using grad_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, feats_dtype,
                                    "voxelize_scatter_backward_feats", [&] {
      with_vec(vec4, [&](auto vec) {
        constexpr int VEC = decltype(vec)::value;
        const int lanes_log2 = lanes_log2_for(channels, VEC);
        gather_rows_kernel<grad_t, scalar_t, VEC>
            <<<blocks_for(n << lanes_log2), kThreads, 0, stream>>>(
                grad_grid.data_ptr<grad_t>(), cell.data_ptr<int64_t>(), n, channels, num_cells,
                lanes_log2, grad_feats.data_ptr<scalar_t>());
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    });
  });
  return grad_feats;
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("voxelize_scatter", &voxelize_scatter_cuda);
  m.impl("voxelize_scatter_backward", &voxelize_scatter_backward_cuda);
}

}  // namespace uno
