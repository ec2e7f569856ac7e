// CUDA kernels of deformable_gather (contract in deformable_gather.h).
//
// A group of L lanes (L a power of two <= 32, enough for one 16-byte vector of channels per lane
// when C allows) owns one query, sample or map cell, so a C = 128 float32 row is one coalesced
// 512-byte access per warp and small C (multi-scale attention heads of 16 channels) packs several
// groups into a warp. The forward sums a query's K samples in float32 registers and writes its
// output row once. Two orders of work:
//  - cell order, for wide rows (>= kCellOrderBytes: the decoder's 128 channels), whose queries
//    come in random order: each sample's key is the cell of its top-left corner and a CUB radix
//    sort orders the queries (forward, by their first sample) and the samples (backward), so
//    neighbouring warps reuse map rows from L2. The backward is then a segmented reduction with
//    no atomics: each cell's group visits the samples of the four keys whose corners include it
//    (contiguous after the sort), sums their weighted grad_out rows in registers and writes its
//    grad_value row once, in the value dtype (deterministic); the same pass stores each (sample,
//    corner) dot product <grad_out row, value row>, which a per-sample kernel turns into grad_loc
//    and grad_weight.
//  - input order, for narrow rows (attention heads, whose queries come in raster order already,
//    so sorting costs more than it saves): one group per sample, grad_value by vector atomics into
//    a float32 (float64) buffer, grad_loc and grad_weight from four dot products reduced across
//    the group with shuffles.
#include "cuda_sort.cuh"
#include "cuda_vector.cuh"
#include "deformable_gather.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <algorithm>

namespace uno {
namespace {

using gather::Bilinear;
using gather::bilinear_at;
using gather::corner_offset;

using gather::kBackward;
using gather::kForward;
constexpr int kThreads = 256;
constexpr int64_t kMaxBlocks = int64_t(1) << 20;  // grid-stride loops cover the rest
constexpr int64_t kCellOrderBytes = 256;          // rows at least this wide take the cell order

// p[i] += a[i] for i < V; float4 atomics on sm_90 and later, where V and the row stride allow.
template <int V>
__device__ __forceinline__ void atomic_add_pack(float* p, const float (&a)[V]) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  constexpr bool kFloat4 = V % 4 == 0;
#else
  constexpr bool kFloat4 = false;
#endif
  if constexpr (kFloat4) {
#pragma unroll
    for (int i = 0; i < V; i += 4)
      atomicAdd(reinterpret_cast<float4*>(p + i), make_float4(a[i], a[i + 1], a[i + 2], a[i + 3]));
  } else {
#pragma unroll
    for (int i = 0; i < V; ++i) atomicAdd(p + i, a[i]);
  }
}

template <int V>
__device__ __forceinline__ void atomic_add_pack(double* p, const double (&a)[V]) {
#pragma unroll
  for (int i = 0; i < V; ++i) atomicAdd(p + i, a[i]);
}

struct Dims {
  int64_t B, H, W, C, Q, K;
  // Keys: the top-left corner (x0, y0) of a sample lies in [-1, W - 1] x [-1, H - 1].
  UNO_HD int64_t num_keys() const { return B * (H + 1) * (W + 1); }
  UNO_HD int64_t key(int64_t b, int64_t y0, int64_t x0) const {
    return (b * (H + 1) + y0 + 1) * (W + 1) + x0 + 1;
  }
};

// keys[i], index[i] = i for the sample s = i * step (step K: a query's first sample); samples
// with no corner on the map get num_keys, so they sort last.
template <typename loc_t>
__global__ void keys_kernel(Dims n, int64_t count, int64_t step, const loc_t* __restrict__ loc,
                            int64_t* __restrict__ keys, int64_t* __restrict__ index) {
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; i < count; i += stride) {
    const int64_t s = i * step;
    const Bilinear<loc_t> bl = bilinear_at<loc_t>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
    keys[i] = bl.any ? n.key(s / (n.Q * n.K), bl.y0, bl.x0) : n.num_keys();
    index[i] = i;
  }
}

// starts[k] = the first position whose sorted key is >= k, for k in [0, num_keys].
__global__ void starts_kernel(const int64_t* __restrict__ keys, int64_t count, int64_t num_keys,
                              int64_t* __restrict__ starts) {
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t k = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; k <= num_keys; k += stride) {
    int64_t lo = 0, hi = count;
    while (lo < hi) {
      const int64_t mid = lo + (hi - lo) / 2;
      if (keys[mid] < k) lo = mid + 1; else hi = mid;
    }
    starts[k] = lo;
  }
}

template <typename value_t, typename loc_t, int V>
__global__ void forward_kernel(Dims n, int lanes, const value_t* __restrict__ value,
                               const loc_t* __restrict__ loc, const loc_t* __restrict__ weight,
                               const int64_t* __restrict__ order, value_t* __restrict__ out) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t queries = n.B * n.Q, vectors = n.C / V;
  const int64_t thread = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const int64_t stride = int64_t(gridDim.x) * blockDim.x / lanes;
  const int sub = threadIdx.x % lanes;
  for (int64_t i = thread / lanes; i < queries; i += stride) {
    const int64_t bq = order ? order[i] : i, b = bq / n.Q;
    for (int64_t cv = sub; cv < vectors; cv += lanes) {
      acc_t acc[V];
#pragma unroll
      for (int e = 0; e < V; ++e) acc[e] = acc_t(0);
      for (int64_t k = 0; k < n.K; ++k) {
        const int64_t s = bq * n.K + k;
        const Bilinear<acc_t> bl = bilinear_at<acc_t>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
        if (!bl.any) continue;
        const acc_t ws = weight ? static_cast<acc_t>(weight[s]) : acc_t(1);
#pragma unroll
        for (int j = 0; j < 4; ++j) {
          if (!bl.in[j]) continue;
          const Pack<value_t, V> p =
              load_pack<value_t, V>(value + corner_offset(bl, j, b, n.H, n.W, n.C) + cv * V);
          const acc_t a = ws * bl.w[j];
#pragma unroll
          for (int e = 0; e < V; ++e) acc[e] += a * static_cast<acc_t>(p.v[e]);
        }
      }
      Pack<value_t, V> o;
#pragma unroll
      for (int e = 0; e < V; ++e) o.v[e] = static_cast<value_t>(acc[e]);
      store_pack<value_t, V>(out + bq * n.C + cv * V, o);
    }
  }
}

// The lanes of this lane's group of `lanes` (aligned within the warp).
__device__ __forceinline__ unsigned group_mask(int lanes) {
  const int lane = threadIdx.x & 31;
  return lanes == 32 ? 0xffffffffu : ((1u << lanes) - 1u) << (lane & ~(lanes - 1));
}

// Sum of v over the group; every lane of the group calls it.
template <typename acc_t>
__device__ __forceinline__ acc_t group_sum(acc_t v, int lanes) {
  const unsigned mask = group_mask(lanes);
  for (int offset = lanes / 2; offset > 0; offset /= 2) v += __shfl_xor_sync(mask, v, offset);
  return v;
}

// One group per map cell (b, y, x). grad_value (null: not wanted) gets the cell's row; dots (null:
// not wanted) gets dots[4 s + j] = <grad_out row of s, value row of this cell> for each sample s
// whose corner j is this cell. The group's lanes first prepare one sample each (index, corner,
// bilinear weight times sample weight), then all of them use each sample in turn, so the grad_out
// row loads do not wait on one another's index loads. Loop bounds are uniform within a group, so
// its lanes reach the shuffles together.
template <typename value_t, typename loc_t, int V>
__global__ void cell_backward_kernel(Dims n, int lanes, const value_t* __restrict__ grad_out,
                                     const value_t* __restrict__ value,
                                     const loc_t* __restrict__ loc,
                                     const loc_t* __restrict__ weight,
                                     const int64_t* __restrict__ keys,
                                     const int64_t* __restrict__ samples,
                                     const int64_t* __restrict__ starts,
                                     value_t* __restrict__ grad_value,
                                     at::opmath_type<value_t>* __restrict__ dots) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t cells = n.B * n.H * n.W, vectors = n.C / V;
  const int64_t thread = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const int64_t stride = int64_t(gridDim.x) * blockDim.x / lanes;
  const int sub = threadIdx.x % lanes;
  const unsigned mask = group_mask(lanes);
  for (int64_t cell = thread / lanes; cell < cells; cell += stride) {
    const int64_t x = cell % n.W, y = (cell / n.W) % n.H, b = cell / (n.W * n.H);
    for (int64_t cv0 = 0; cv0 < vectors; cv0 += lanes) {
      const int64_t cv = cv0 + sub;
      const bool active = cv < vectors;
      acc_t acc[V], here[V];
#pragma unroll
      for (int e = 0; e < V; ++e) acc[e] = here[e] = acc_t(0);
      if (dots && active) {
        const Pack<value_t, V> p = load_pack<value_t, V>(value + cell * n.C + cv * V);
#pragma unroll
        for (int e = 0; e < V; ++e) here[e] = static_cast<acc_t>(p.v[e]);
      }
      for (int dy = 0; dy < 2; ++dy) {
        // Keys (y - dy, x - 1) and (y - dy, x) are adjacent: one contiguous run of samples.
        const int64_t k = n.key(b, y - dy, x - 1);
        const int64_t end = starts[k + 2];
        for (int64_t i0 = starts[k]; i0 < end; i0 += lanes) {
          int64_t my_s = 0;
          int my_j = 0;
          acc_t my_a = 0;
          if (i0 + sub < end) {
            my_s = samples[i0 + sub];
            my_j = 2 * dy + (keys[i0 + sub] == k ? 1 : 0);
            const Bilinear<acc_t> bl =
                bilinear_at<acc_t>(loc[2 * my_s], loc[2 * my_s + 1], n.H, n.W);
            my_a = (weight ? static_cast<acc_t>(weight[my_s]) : acc_t(1)) * bl.w[my_j];
          }
          const int count = static_cast<int>(min(int64_t(lanes), end - i0));
          acc_t my_dot = 0;  // <grad_out row, this cell's row> of this lane's sample
          for (int t = 0; t < count; ++t) {
            const int64_t s = __shfl_sync(mask, my_s, t, lanes);
            const acc_t a = __shfl_sync(mask, my_a, t, lanes);
            Pack<value_t, V> g;
            if (active) g = load_pack<value_t, V>(grad_out + (s / n.K) * n.C + cv * V);
            if (grad_value && active) {
#pragma unroll
              for (int e = 0; e < V; ++e) acc[e] += a * static_cast<acc_t>(g.v[e]);
            }
            if (dots) {
              acc_t d = 0;
              if (active) {
#pragma unroll
                for (int e = 0; e < V; ++e) d += static_cast<acc_t>(g.v[e]) * here[e];
              }
              d = group_sum(d, lanes);
              if (sub == t) my_dot = d;
            }
          }
          // One write per (sample, corner); later channel blocks add to the first's.
          if (dots && sub < count) {
            acc_t* slot = dots + 4 * my_s + my_j;
            *slot = cv0 == 0 ? my_dot : *slot + my_dot;
          }
        }
      }
      if (grad_value && active) {
        Pack<value_t, V> o;
#pragma unroll
        for (int e = 0; e < V; ++e) o.v[e] = static_cast<value_t>(acc[e]);
        store_pack<value_t, V>(grad_value + cell * n.C + cv * V, o);
      }
    }
  }
}

// Writes sample s's grad_loc and grad_weight (either pointer may be null; zeros off the map).
template <typename acc_t, typename loc_t>
__device__ __forceinline__ void store_sample_grad(const Bilinear<acc_t>& bl, const acc_t (&d)[4],
                                                  acc_t ws, int64_t s, loc_t* grad_loc,
                                                  loc_t* grad_weight) {
  gather::SampleGrad<acc_t> sg{0, 0, 0};
  if (bl.any) sg = gather::sample_grad(bl, d, ws);
  if (grad_loc) {
    grad_loc[2 * s] = static_cast<loc_t>(sg.x);
    grad_loc[2 * s + 1] = static_cast<loc_t>(sg.y);
  }
  if (grad_weight) grad_weight[s] = static_cast<loc_t>(sg.weight);
}

// Input order: one group per sample (b, q, k). grad_value is the accumulator (null: not wanted);
// grad_loc and grad_weight may be null too. The loop bound is uniform per warp so every lane
// reaches the shuffles.
template <typename value_t, typename loc_t, int V>
__global__ void sample_backward_kernel(Dims n, int lanes, const value_t* __restrict__ grad_out,
                                       const value_t* __restrict__ value,
                                       const loc_t* __restrict__ loc,
                                       const loc_t* __restrict__ weight,
                                       at::opmath_type<value_t>* __restrict__ grad_value,
                                       loc_t* __restrict__ grad_loc,
                                       loc_t* __restrict__ grad_weight) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t samples = n.B * n.Q * n.K, vectors = n.C / V;
  const int groups_per_warp = 32 / lanes;
  const int lane = threadIdx.x & 31, sub = lane % lanes;
  const int64_t warp = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) / 32;
  const int64_t warps = int64_t(gridDim.x) * blockDim.x / 32;
  const bool dots = grad_loc || grad_weight;
  for (int64_t s0 = warp * groups_per_warp; s0 < samples; s0 += warps * groups_per_warp) {
    const int64_t s = s0 + lane / lanes;
    acc_t d[4] = {0, 0, 0, 0};
    Bilinear<acc_t> bl;
    acc_t ws = 0;
    if (s < samples) {
      bl = bilinear_at<acc_t>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
      ws = weight ? static_cast<acc_t>(weight[s]) : acc_t(1);
    }
    if (bl.any) {
      const int64_t bq = s / n.K, b = bq / n.Q;
      for (int64_t cv = sub; cv < vectors; cv += lanes) {
        const Pack<value_t, V> g = load_pack<value_t, V>(grad_out + bq * n.C + cv * V);
#pragma unroll
        for (int j = 0; j < 4; ++j) {
          if (!bl.in[j]) continue;
          const int64_t row = corner_offset(bl, j, b, n.H, n.W, n.C) + cv * V;
          if (dots) {
            const Pack<value_t, V> v = load_pack<value_t, V>(value + row);
#pragma unroll
            for (int e = 0; e < V; ++e) d[j] += static_cast<acc_t>(g.v[e]) * static_cast<acc_t>(v.v[e]);
          }
          if (grad_value) {
            const acc_t a = ws * bl.w[j];
            acc_t add[V];
#pragma unroll
            for (int e = 0; e < V; ++e) add[e] = a * static_cast<acc_t>(g.v[e]);
            atomic_add_pack<V>(grad_value + row, add);
          }
        }
      }
    }
    if (!dots) continue;
#pragma unroll
    for (int j = 0; j < 4; ++j)
      for (int offset = lanes / 2; offset > 0; offset /= 2)
        d[j] += __shfl_xor_sync(0xffffffffu, d[j], offset);
    if (s < samples && sub == 0) store_sample_grad(bl, d, ws, s, grad_loc, grad_weight);
  }
}

// grad_loc and grad_weight (either may be null) of each sample from its four corner dot products.
template <typename loc_t, typename acc_t>
__global__ void sample_grad_kernel(Dims n, const loc_t* __restrict__ loc,
                                   const loc_t* __restrict__ weight,
                                   const acc_t* __restrict__ dots, loc_t* __restrict__ grad_loc,
                                   loc_t* __restrict__ grad_weight) {
  const int64_t samples = n.B * n.Q * n.K, stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t s = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; s < samples; s += stride) {
    const Bilinear<acc_t> bl = bilinear_at<acc_t>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
    const acc_t d[4] = {dots[4 * s], dots[4 * s + 1], dots[4 * s + 2], dots[4 * s + 3]};
    const acc_t ws = weight ? static_cast<acc_t>(weight[s]) : acc_t(1);
    store_sample_grad(bl, d, ws, s, grad_loc, grad_weight);
  }
}

// Calls f(std::integral_constant<int, V>) with V channels per vector: 16 bytes when C and every row
// pointer allow it, else 1.
template <typename value_t, typename F>
void with_vector_width(int64_t C, std::initializer_list<const void*> ptrs, F&& f) {
  constexpr int V = 16 / sizeof(value_t);
  bool ok = C % V == 0;
  for (const void* p : ptrs) ok = ok && reinterpret_cast<uintptr_t>(p) % 16 == 0;
  if (ok)
    f(std::integral_constant<int, V>{});
  else
    f(std::integral_constant<int, 1>{});
}

int lanes_for(int64_t vectors) {
  int lanes = 1;
  while (lanes < 32 && lanes < vectors) lanes *= 2;
  return lanes;
}

unsigned int blocks_for(int64_t threads) {
  return static_cast<unsigned int>(
      std::min<int64_t>(kMaxBlocks, std::max<int64_t>(1, (threads + kThreads - 1) / kThreads)));
}

Dims dims_of(const at::Tensor& value, const at::Tensor& loc) {
  return {value.size(0), value.size(1), value.size(2), value.size(3), loc.size(1), loc.size(2)};
}

// {sorted keys, indices 0..count-1} of the samples s = i * step, in the order of their keys.
template <typename loc_t>
std::pair<at::Tensor, at::Tensor> sort_by_cell(const Dims& n, const loc_t* loc, int64_t count,
                                               int64_t step, const at::TensorOptions& opts,
                                               cudaStream_t stream) {
  at::Tensor keys = at::empty({count}, opts.dtype(at::kLong));
  at::Tensor index = at::empty({count}, opts.dtype(at::kLong));
  keys_kernel<loc_t><<<blocks_for(count), kThreads, 0, stream>>>(
      n, count, step, loc, keys.mutable_data_ptr<int64_t>(), index.mutable_data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return sort_pairs_by_key(keys, index, n.num_keys(), stream);
}

bool cell_ordered(const at::Tensor& value) {
  return value.size(3) * value.element_size() >= kCellOrderBytes;
}

at::Tensor deformable_gather_cuda(const at::Tensor& value, const at::Tensor& loc,
                                  const std::optional<at::Tensor>& weight) {
  check_device(value, kForward, "value", c10::DeviceType::CUDA);
  gather::check_inputs(kForward, value, loc, weight);
  const c10::cuda::CUDAGuard guard(value.device());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const Dims n = dims_of(value, loc);
  at::Tensor out = at::empty({n.B, n.Q, n.C}, value.options());
  if (out.numel() == 0) return out;
  if (n.K == 0) return out.zero_();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kForward, [&] {
    using value_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kForward, [&] {
      const value_t* v = value.const_data_ptr<value_t>();
      const scalar_t* l = loc.const_data_ptr<scalar_t>();
      const scalar_t* w = weight ? weight->const_data_ptr<scalar_t>() : nullptr;
      value_t* o = out.mutable_data_ptr<value_t>();
      // Cell order: queries by their first sample's cell.
      at::Tensor order;
      if (cell_ordered(value))
        order = sort_by_cell(n, l, n.B * n.Q, n.K, loc.options(), stream).second;
      const int64_t* ord = order.defined() ? order.const_data_ptr<int64_t>() : nullptr;
      with_vector_width<value_t>(n.C, {v, o}, [&](auto vec) {
        constexpr int V = decltype(vec)::value;
        const int lanes = lanes_for(n.C / V);
        forward_kernel<value_t, scalar_t, V>
            <<<blocks_for(n.B * n.Q * lanes), kThreads, 0, stream>>>(n, lanes, v, l, w, ord, o);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    });
  });
  return out;
}

// Cell order: sort, key starts, the per-cell reduction, then grad_loc / grad_weight per sample.
template <typename value_t, typename loc_t>
void backward_by_cell(const Dims& n, const value_t* g, const value_t* v, const loc_t* l,
                      const loc_t* w, value_t* gv, loc_t* gl, loc_t* gw,
                      const at::TensorOptions& opts, cudaStream_t stream) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t samples = n.B * n.Q * n.K;
  const bool want_dots = gl || gw;
  at::Tensor dots = at::zeros({want_dots ? samples : 0, 4},
                              opts.dtype(c10::CppTypeToScalarType<acc_t>::value));
  acc_t* d = want_dots ? dots.mutable_data_ptr<acc_t>() : nullptr;
  at::Tensor keys, order;
  std::tie(keys, order) = sort_by_cell(n, l, samples, 1, opts, stream);
  at::Tensor starts = at::empty({n.num_keys() + 1}, opts.dtype(at::kLong));
  starts_kernel<<<blocks_for(n.num_keys() + 1), kThreads, 0, stream>>>(
      keys.const_data_ptr<int64_t>(), samples, n.num_keys(), starts.mutable_data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  with_vector_width<value_t>(n.C, {g, v, gv}, [&](auto vec) {
    constexpr int V = decltype(vec)::value;
    const int lanes = lanes_for(n.C / V);
    cell_backward_kernel<value_t, loc_t, V>
        <<<blocks_for(n.B * n.H * n.W * lanes), kThreads, 0, stream>>>(
            n, lanes, g, v, l, w, keys.const_data_ptr<int64_t>(), order.const_data_ptr<int64_t>(),
            starts.const_data_ptr<int64_t>(), gv, d);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  if (want_dots) {
    sample_grad_kernel<loc_t, acc_t><<<blocks_for(samples), kThreads, 0, stream>>>(n, l, w, d, gl, gw);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
}

// Input order: one pass over the samples, grad_value accumulated by atomics in `acc`.
template <typename value_t, typename loc_t>
void backward_by_sample(const Dims& n, const value_t* g, const value_t* v, const loc_t* l,
                        const loc_t* w, at::opmath_type<value_t>* acc, loc_t* gl, loc_t* gw,
                        cudaStream_t stream) {
  with_vector_width<value_t>(n.C, {g, v, acc}, [&](auto vec) {
    constexpr int V = decltype(vec)::value;
    const int lanes = lanes_for(n.C / V);
    const int64_t warps = (n.B * n.Q * n.K + 32 / lanes - 1) / (32 / lanes);
    sample_backward_kernel<value_t, loc_t, V><<<blocks_for(warps * 32), kThreads, 0, stream>>>(
        n, lanes, g, v, l, w, acc, gl, gw);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> deformable_gather_backward_cuda(
    const at::Tensor& grad_out, const at::Tensor& value, const at::Tensor& loc,
    const std::optional<at::Tensor>& weight, std::array<bool, 3> output_mask) {
  check_device(value, kBackward, "value", c10::DeviceType::CUDA);
  gather::check_inputs(kBackward, value, loc, weight);
  gather::check_grad_out(kBackward, grad_out, value, loc);
  const c10::cuda::CUDAGuard guard(value.device());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const Dims n = dims_of(value, loc);
  const bool by_cell = cell_ordered(value);
  const at::ScalarType acc_type = value.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  // The cell order writes every grad_value row once; the input order accumulates into zeros, in
  // float32 for reduced-precision maps.
  at::Tensor grad_value =
      !output_mask[0] ? at::empty({0}, value.options())
      : by_cell       ? at::empty(value.sizes(), value.options())
                      : at::zeros(value.sizes(), value.options().dtype(acc_type));
  at::Tensor grad_loc =
      output_mask[1] ? at::empty(loc.sizes(), loc.options()) : at::empty({0}, loc.options());
  at::Tensor grad_weight = output_mask[2] ? at::empty({n.B, n.Q, n.K}, loc.options())
                                          : at::empty({0}, loc.options());
  if (n.B * n.Q * n.K == 0 || n.C == 0) {
    // No sample (or no channel) reaches the map: every gradient is zero.
    grad_value.zero_();
    grad_loc.zero_();
    grad_weight.zero_();
  } else if (output_mask[0] || output_mask[1] || output_mask[2]) {
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kBackward, [&] {
      using value_t = scalar_t;
      using acc_t = at::opmath_type<value_t>;
      AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kBackward, [&] {
        const value_t* g = grad_out.const_data_ptr<value_t>();
        const value_t* v = value.const_data_ptr<value_t>();
        const scalar_t* l = loc.const_data_ptr<scalar_t>();
        const scalar_t* w = weight ? weight->const_data_ptr<scalar_t>() : nullptr;
        scalar_t* gl = output_mask[1] ? grad_loc.mutable_data_ptr<scalar_t>() : nullptr;
        scalar_t* gw = output_mask[2] ? grad_weight.mutable_data_ptr<scalar_t>() : nullptr;
        if (by_cell) {
          value_t* gv = output_mask[0] ? grad_value.mutable_data_ptr<value_t>() : nullptr;
          backward_by_cell<value_t, scalar_t>(n, g, v, l, w, gv, gl, gw, loc.options(), stream);
        } else {
          acc_t* acc = output_mask[0] ? grad_value.mutable_data_ptr<acc_t>() : nullptr;
          backward_by_sample<value_t, scalar_t>(n, g, v, l, w, acc, gl, gw, stream);
        }
      });
    });
  }
  return {grad_value.to(value.scalar_type()), grad_loc, grad_weight};
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("deformable_gather", &deformable_gather_cuda);
  m.impl("deformable_gather_backward", &deformable_gather_backward_cuda);
}

}  // namespace uno
