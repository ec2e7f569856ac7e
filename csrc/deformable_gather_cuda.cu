// CUDA kernels of deformable_gather (contract in deformable_gather.h).
//
// A group of L lanes (L a power of two <= 32, enough for one 16-byte vector of channels per lane
// when C allows) owns one query (forward) or one sample (backward), so a C = 128 float32 row is
// one coalesced 512-byte read per warp and small C (multi-scale attention heads of 16 channels)
// packs several queries into a warp. Forward: the K samples of a query accumulate in float32
// registers and the output row is written once. Backward: grad_value by vector atomic adds into a
// float32 (float64) buffer, cast to the value dtype after; grad_loc and grad_weight from four dot
// products reduced across the group with shuffles, one write per sample.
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

constexpr const char* kForward = "deformable_gather";
constexpr const char* kBackward = "deformable_gather_backward";
constexpr int kThreads = 256;
constexpr int64_t kMaxBlocks = int64_t(1) << 20;  // grid-stride loops cover the rest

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
};

template <typename value_t, typename loc_t, int V>
__global__ void forward_kernel(Dims n, int lanes, const value_t* __restrict__ value,
                               const loc_t* __restrict__ loc, const loc_t* __restrict__ weight,
                               value_t* __restrict__ out) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t queries = n.B * n.Q, vectors = n.C / V;
  const int64_t thread = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const int64_t stride = int64_t(gridDim.x) * blockDim.x / lanes;
  const int sub = threadIdx.x % lanes;
  for (int64_t bq = thread / lanes; bq < queries; bq += stride) {
    const int64_t b = bq / n.Q;
    for (int64_t cv = sub; cv < vectors; cv += lanes) {
      acc_t acc[V];
#pragma unroll
      for (int i = 0; i < V; ++i) acc[i] = acc_t(0);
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
          for (int i = 0; i < V; ++i) acc[i] += a * static_cast<acc_t>(p.v[i]);
        }
      }
      Pack<value_t, V> o;
#pragma unroll
      for (int i = 0; i < V; ++i) o.v[i] = static_cast<value_t>(acc[i]);
      store_pack<value_t, V>(out + bq * n.C + cv * V, o);
    }
  }
}

// One group per sample (b, q, k). grad_value is the accumulator (null: not wanted); grad_loc and
// grad_weight may be null too. The loop bound is uniform per warp so every lane reaches the
// shuffles.
template <typename value_t, typename loc_t, int V>
__global__ void backward_kernel(Dims n, int lanes, const value_t* __restrict__ grad_out,
                                const value_t* __restrict__ value, const loc_t* __restrict__ loc,
                                const loc_t* __restrict__ weight,
                                at::opmath_type<value_t>* __restrict__ grad_value,
                                loc_t* __restrict__ grad_loc, loc_t* __restrict__ grad_weight) {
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
            for (int i = 0; i < V; ++i) d[j] += static_cast<acc_t>(g.v[i]) * static_cast<acc_t>(v.v[i]);
          }
          if (grad_value) {
            const acc_t a = ws * bl.w[j];
            acc_t add[V];
#pragma unroll
            for (int i = 0; i < V; ++i) add[i] = a * static_cast<acc_t>(g.v[i]);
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
    if (bl.any && sub == 0) {
      const gather::SampleGrad<acc_t> sg = gather::sample_grad(bl, d, ws);
      if (grad_loc) {
        grad_loc[2 * s] = static_cast<loc_t>(sg.x);
        grad_loc[2 * s + 1] = static_cast<loc_t>(sg.y);
      }
      if (grad_weight) grad_weight[s] = static_cast<loc_t>(sg.weight);
    }
  }
}

// Channels per vector: 16 bytes when C and every row pointer allow it, else 1.
template <typename value_t>
bool can_vectorize(int64_t C, std::initializer_list<const void*> ptrs) {
  constexpr int64_t V = 16 / sizeof(value_t);
  bool ok = C % V == 0;
  for (const void* p : ptrs) ok = ok && reinterpret_cast<uintptr_t>(p) % 16 == 0;
  return ok;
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

template <typename value_t, typename loc_t, int V>
void launch_forward(const Dims& n, const value_t* value, const loc_t* loc, const loc_t* weight,
                    value_t* out) {
  const int lanes = lanes_for(n.C / V);
  forward_kernel<value_t, loc_t, V>
      <<<blocks_for(n.B * n.Q * lanes), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
          n, lanes, value, loc, weight, out);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename value_t, typename loc_t, int V>
void launch_backward(const Dims& n, const value_t* grad_out, const value_t* value,
                     const loc_t* loc, const loc_t* weight, at::opmath_type<value_t>* grad_value,
                     loc_t* grad_loc, loc_t* grad_weight) {
  const int lanes = lanes_for(n.C / V);
  const int64_t warps = (n.B * n.Q * n.K + 32 / lanes - 1) / (32 / lanes);
  backward_kernel<value_t, loc_t, V>
      <<<blocks_for(warps * 32), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
          n, lanes, grad_out, value, loc, weight, grad_value, grad_loc, grad_weight);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

at::Tensor deformable_gather_cuda(const at::Tensor& value, const at::Tensor& loc,
                                  const std::optional<at::Tensor>& weight) {
  check_device(value, kForward, "value", c10::DeviceType::CUDA);
  gather::check_inputs(kForward, value, loc, weight);
  const c10::cuda::CUDAGuard guard(value.device());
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
      if (can_vectorize<value_t>(n.C, {v, o}))
        launch_forward<value_t, scalar_t, 16 / sizeof(value_t)>(n, v, l, w, o);
      else
        launch_forward<value_t, scalar_t, 1>(n, v, l, w, o);
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> deformable_gather_backward_cuda(
    const at::Tensor& grad_out, const at::Tensor& value, const at::Tensor& loc,
    const std::optional<at::Tensor>& weight, std::array<bool, 3> output_mask) {
  check_device(value, kBackward, "value", c10::DeviceType::CUDA);
  gather::check_inputs(kBackward, value, loc, weight);
  gather::check_grad_out(kBackward, grad_out, value, loc);
  const c10::cuda::CUDAGuard guard(value.device());
  const Dims n = dims_of(value, loc);
  const at::ScalarType acc_type = value.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  // Reduced-precision maps accumulate their gradient in a float32 buffer.
  at::Tensor grad_acc = output_mask[0]
                            ? at::zeros(value.sizes(), value.options().dtype(acc_type))
                            : at::empty({0}, value.options());
  at::Tensor grad_loc =
      output_mask[1] ? at::zeros(loc.sizes(), loc.options()) : at::empty({0}, loc.options());
  at::Tensor grad_weight = output_mask[2] ? at::zeros({n.B, n.Q, n.K}, loc.options())
                                          : at::empty({0}, loc.options());
  const bool any_wanted = output_mask[0] || output_mask[1] || output_mask[2];
  if (any_wanted && n.B * n.Q * n.K > 0 && n.C > 0) {
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kBackward, [&] {
      using value_t = scalar_t;
      using acc_t = at::opmath_type<value_t>;
      AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kBackward, [&] {
        const value_t* g = grad_out.const_data_ptr<value_t>();
        const value_t* v = value.const_data_ptr<value_t>();
        const scalar_t* l = loc.const_data_ptr<scalar_t>();
        const scalar_t* w = weight ? weight->const_data_ptr<scalar_t>() : nullptr;
        acc_t* gv = output_mask[0] ? grad_acc.mutable_data_ptr<acc_t>() : nullptr;
        scalar_t* gl = output_mask[1] ? grad_loc.mutable_data_ptr<scalar_t>() : nullptr;
        scalar_t* gw = output_mask[2] ? grad_weight.mutable_data_ptr<scalar_t>() : nullptr;
        if (can_vectorize<value_t>(n.C, {g, v, gv}))
          launch_backward<value_t, scalar_t, 16 / sizeof(value_t)>(n, g, v, l, w, gv, gl, gw);
        else
          launch_backward<value_t, scalar_t, 1>(n, g, v, l, w, gv, gl, gw);
      });
    });
  }
  return {grad_acc.to(value.scalar_type()), grad_loc, grad_weight};
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("deformable_gather", &deformable_gather_cuda);
  m.impl("deformable_gather_backward", &deformable_gather_backward_cuda);
}

}  // namespace uno
