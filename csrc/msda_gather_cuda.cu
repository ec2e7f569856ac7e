// CUDA kernels of msda_gather (contract in msda_gather.h).
//
// A group of `lanes` threads (a power of two) owns one (b, q, h) row, each lane kVectors 16-byte
// vectors of the head's D channels (one thread for 16 bfloat16 channels, two for float32), so a
// warp covers several neighbouring queries' heads, each sample's location and weight are read and
// its corners computed once per group, and a lane has two independent loads per corner in flight.
//  - Forward: the group walks its L * P samples, adds the four weighted corner rows in float32
//    registers and writes its output row once.
//  - Backward, loc and weight: the same walk with the group's grad_out row: four corner dot
//    products per sample, summed across the group with shuffles, give grad_loc and grad_weight,
//    written directly. The same pass writes each sample's key (batch, level corner cell, head)
//    when the map's gradient is wanted.
//  - Backward, map: the samples are sorted by key (stable CUB radix sort on 32-bit keys and
//    indices where they fit), key ranges are found by a binary search, and a group owns a segment
//    of up to kSegment cells of one map row and head. It walks the segment left to right, keeping two
//    float32 accumulators (this cell and the next): the samples of the keys at column x (the row's
//    own, then the row above) add their corners 0 and 2 to cell x and corners 1 and 3 to cell x + 1,
//    so every key range is read about twice (not four times) and each cell sums its sources in the
//    order of msda::cell_sources. Each map row is written once in the value dtype: no atomics, no
//    zero-fill, deterministic.
#include "cuda_sort.cuh"
#include "cuda_vector.cuh"
#include "msda_gather.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>

namespace uno {
namespace {

using gather::Bilinear;
using msda::Geometry;
using msda::kBackward;
using msda::kForward;

constexpr int kThreads = 256;
constexpr int64_t kSegment = 8;                   // most map cells per group (map-gradient pass)
constexpr int64_t kSegmentWork = 128;             // samples a segment's group aims to visit
constexpr int kVectors = 2;                       // 16-byte vectors per lane

// Lanes per group for rows of `vectors` vectors, kVectors a lane (a row wider than 32 lanes'
// worth is walked in chunks of lanes * kVectors vectors).
int lanes_of(int64_t vectors) { return lanes_for((vectors + kVectors - 1) / kVectors); }

template <typename value_t, int V>
__device__ __forceinline__ void add_scaled(at::opmath_type<value_t> (&acc)[V],
                                           at::opmath_type<value_t> a, const Pack<value_t, V>& p) {
#pragma unroll
  for (int e = 0; e < V; ++e) acc[e] += a * static_cast<at::opmath_type<value_t>>(p.v[e]);
}

template <typename value_t, int V>
__device__ __forceinline__ void store_row(value_t* p, const at::opmath_type<value_t> (&acc)[V]) {
  Pack<value_t, V> o;
#pragma unroll
  for (int e = 0; e < V; ++e) o.v[e] = static_cast<value_t>(acc[e]);
  store_pack<value_t, V>(p, o);
}

// The vectors of one lane in the chunk of a row that starts at vector c0: c0 + u * lanes + sub for
// u < kVectors (lanes of a group read neighbouring vectors), those below `vectors` active.
struct LaneVectors {
  int64_t first, stride, vectors;
  __device__ __forceinline__ int64_t at(int u) const { return first + u * stride; }
  __device__ __forceinline__ bool active(int u) const { return at(u) < vectors; }
};

// One group per (b, q, h) row i.
template <typename value_t, typename loc_t, int V>
__global__ void __launch_bounds__(kThreads)
    forward_kernel(Geometry g, int lanes, const value_t* __restrict__ value,
                   const loc_t* __restrict__ loc, const loc_t* __restrict__ weight,
                   value_t* __restrict__ out) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t rows = g.B * g.Q * g.heads, vectors = g.D / V, per = g.samples_per_row();
  const int sub = threadIdx.x % lanes;
  const int64_t groups = int64_t(gridDim.x) * blockDim.x / lanes;
  for (int64_t i = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) / lanes; i < rows;
       i += groups) {
    const int64_t b = i / (g.Q * g.heads), h = i % g.heads;
    for (int64_t c0 = 0; c0 < vectors; c0 += int64_t(lanes) * kVectors) {
      const LaneVectors lv{c0 + sub, lanes, vectors};
      acc_t acc[kVectors][V];
#pragma unroll
      for (int u = 0; u < kVectors; ++u)
#pragma unroll
        for (int e = 0; e < V; ++e) acc[u][e] = acc_t(0);
      for (int l = 0; l < g.L; ++l) {
#pragma unroll 2
        for (int64_t p = 0; p < g.P; ++p) {
          const int64_t s = i * per + l * g.P + p;
          const Bilinear<acc_t> bl = msda::sample_bilinear<acc_t>(g, l, loc, s);
          if (!bl.any) continue;
          const acc_t ws = static_cast<acc_t>(weight[s]);
#pragma unroll
          for (int j = 0; j < 4; ++j) {
            if (!bl.in[j]) continue;
            const value_t* row = value + g.row(b, h, l, bl.y0 + (j >> 1), bl.x0 + (j & 1));
#pragma unroll
            for (int u = 0; u < kVectors; ++u)
              if (lv.active(u))
                add_scaled<value_t, V>(acc[u], ws * bl.w[j],
                                       load_pack<value_t, V>(row + lv.at(u) * V));
          }
        }
      }
#pragma unroll
      for (int u = 0; u < kVectors; ++u)
        if (lv.active(u)) store_row<value_t, V>(out + i * g.D + lv.at(u) * V, acc[u]);
    }
  }
}

// One group per (b, q, h) row: grad_loc and grad_weight (either may be null) and, when keys is not
// null, every sample's key and index (the sort's input). The loop bound is uniform per warp so
// that every lane reaches the shuffles.
template <typename value_t, typename loc_t, typename idx_t, int V>
__global__ void __launch_bounds__(kThreads)
    sample_backward_kernel(Geometry g, int lanes, const value_t* __restrict__ grad_out,
                           const value_t* __restrict__ value, const loc_t* __restrict__ loc,
                           const loc_t* __restrict__ weight, loc_t* __restrict__ grad_loc,
                           loc_t* __restrict__ grad_weight, idx_t* __restrict__ keys,
                           idx_t* __restrict__ index) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t rows = g.B * g.Q * g.heads, vectors = g.D / V, per = g.samples_per_row();
  const int lane = threadIdx.x & 31, sub = lane % lanes, groups_per_warp = 32 / lanes;
  const int64_t warp = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) / 32;
  const int64_t warps = int64_t(gridDim.x) * blockDim.x / 32;
  const bool dots = grad_loc || grad_weight;
  for (int64_t i0 = warp * groups_per_warp; i0 < rows; i0 += warps * groups_per_warp) {
    const int64_t i = i0 + lane / lanes;
    const bool valid = i < rows;
    const int64_t b = i / (g.Q * g.heads), h = i % g.heads;
    for (int l = 0; l < g.L; ++l) {
      for (int64_t p = 0; p < g.P; ++p) {
        const int64_t s = i * per + l * g.P + p;
        Bilinear<acc_t> bl;
        acc_t ws = 0;
        if (valid) {
          bl = msda::sample_bilinear<acc_t>(g, l, loc, s);
          ws = static_cast<acc_t>(weight[s]);
          if (keys && sub == 0) {
            keys[s] = static_cast<idx_t>(msda::corner_key(g, b, h, l, bl));
            index[s] = static_cast<idx_t>(s);
          }
        }
        if (!dots) continue;
        acc_t d[4] = {0, 0, 0, 0};
        if (bl.any) {
          for (int64_t c0 = 0; c0 < vectors; c0 += int64_t(lanes) * kVectors) {
            const LaneVectors lv{c0 + sub, lanes, vectors};
#pragma unroll
            for (int u = 0; u < kVectors; ++u) {
              if (!lv.active(u)) continue;
              const Pack<value_t, V> go = load_pack<value_t, V>(grad_out + i * g.D + lv.at(u) * V);
#pragma unroll
              for (int j = 0; j < 4; ++j) {
                if (!bl.in[j]) continue;
                const Pack<value_t, V> v = load_pack<value_t, V>(
                    value + g.row(b, h, l, bl.y0 + (j >> 1), bl.x0 + (j & 1)) + lv.at(u) * V);
#pragma unroll
                for (int e = 0; e < V; ++e)
                  d[j] += static_cast<acc_t>(go.v[e]) * static_cast<acc_t>(v.v[e]);
              }
            }
          }
        }
#pragma unroll
        for (int j = 0; j < 4; ++j)
          for (int offset = lanes / 2; offset > 0; offset /= 2)
            d[j] += __shfl_xor_sync(0xffffffffu, d[j], offset);
        if (valid && sub == 0) gather::store_sample_grad(bl, d, ws, s, grad_loc, grad_weight);
      }
    }
  }
}

// The groups of the map-gradient pass: a group owns `length[l]` cells of one row of level l and
// one head, so level l has B * rows_l * segments[l] * heads of them, the first at first[l]; within
// a level, h runs fastest, then the segment, the row and the batch. A coarse level receives as many
// samples as a fine one on fewer cells: its segments are shorter (down to one cell), so that a
// group visits about kSegmentWork samples at every level (each costs a few dependent loads) and
// the groups of the coarsest level do not trail the rest. The sums do not depend on the lengths.
struct Segments {
  int64_t first[msda::kMaxLevels + 1] = {};
  int64_t segments[msda::kMaxLevels] = {};
  int64_t length[msda::kMaxLevels] = {};
};

Segments segments_of(const Geometry& g) {
  Segments sg;
  for (int l = 0; l < g.L; ++l) {
    // Samples per key if the level's samples spread evenly; a cell reads two keys per column.
    const int64_t per_key = g.Q * g.P / ((g.rows[l] + 1) * (g.cols[l] + 1));
    int64_t length = kSegment;
    while (length > 1 && 2 * (length + 1) * per_key > kSegmentWork) length /= 2;
    sg.length[l] = length;
    sg.segments[l] = (g.cols[l] + length - 1) / length;
    sg.first[l + 1] = sg.first[l] + g.B * g.rows[l] * sg.segments[l] * g.heads;
  }
  return sg;
}

// Adds, for every sample of key k (in sorted order), its corner j_left times grad_out to `left`
// (when kLeft) and its corner j_right times grad_out to `right`, for this lane's vectors lv.
template <bool kLeft, typename value_t, typename loc_t, typename idx_t, int V>
__device__ __forceinline__ void add_key(const Geometry& g, int l, int64_t k, int j_left,
                                        int j_right, const LaneVectors& lv,
                                        const value_t* grad_out, const loc_t* loc,
                                        const loc_t* weight, const idx_t* starts,
                                        const idx_t* order,
                                        at::opmath_type<value_t> (&left)[kVectors][V],
                                        at::opmath_type<value_t> (&right)[kVectors][V]) {
  using acc_t = at::opmath_type<value_t>;
  const idx_t end = starts[k + 1];
  const idx_t per = static_cast<idx_t>(g.samples_per_row());
#pragma unroll 4
  for (idx_t p = starts[k]; p < end; ++p) {
    const idx_t s = order[p];
    const Bilinear<acc_t> bl = msda::sample_bilinear<acc_t>(g, l, loc, s);
    const acc_t ws = static_cast<acc_t>(weight[s]);
    const value_t* go = grad_out + int64_t(s / per) * g.D;
#pragma unroll
    for (int u = 0; u < kVectors; ++u) {
      if (!lv.active(u)) continue;
      const Pack<value_t, V> gp = load_pack<value_t, V>(go + lv.at(u) * V);
      if (kLeft) add_scaled<value_t, V>(left[u], ws * bl.w[j_left], gp);
      add_scaled<value_t, V>(right[u], ws * bl.w[j_right], gp);
    }
  }
}

// One group per segment of sg.length[l] cells of one map row (b, level l, row y) and head h.
template <typename value_t, typename loc_t, typename idx_t, int V>
__global__ void __launch_bounds__(kThreads)
    map_backward_kernel(Geometry g, Segments sg, int lanes, const value_t* __restrict__ grad_out,
                        const loc_t* __restrict__ loc, const loc_t* __restrict__ weight,
                        const idx_t* __restrict__ starts, const idx_t* __restrict__ order,
                        value_t* __restrict__ grad_value) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t vectors = g.D / V, total = sg.first[g.L];
  const int sub = threadIdx.x % lanes;
  const int64_t groups = int64_t(gridDim.x) * blockDim.x / lanes;
  for (int64_t item = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) / lanes; item < total;
       item += groups) {
    int l = 0;
    while (l + 1 < g.L && item >= sg.first[l + 1]) ++l;
    int64_t r = item - sg.first[l];
    const int64_t h = r % g.heads;
    r /= g.heads;
    const int64_t segment = r % sg.segments[l];
    r /= sg.segments[l];
    const int64_t y = r % g.rows[l], b = r / g.rows[l];
    const int64_t x_begin = segment * sg.length[l];
    const int64_t x_end = min(g.cols[l], x_begin + sg.length[l]);
    for (int64_t c0 = 0; c0 < vectors; c0 += int64_t(lanes) * kVectors) {
      const LaneVectors lv{c0 + sub, lanes, vectors};
      acc_t here[kVectors][V], next[kVectors][V];
#pragma unroll
      for (int u = 0; u < kVectors; ++u)
#pragma unroll
        for (int e = 0; e < V; ++e) here[u][e] = acc_t(0);
      // The column left of the segment reaches its first cell through corners 1 and 3.
      add_key<false, value_t, loc_t, idx_t, V>(g, l, g.key(b, h, l, y, x_begin - 1), 0, 1, lv,
                                               grad_out, loc, weight, starts, order, next, here);
      add_key<false, value_t, loc_t, idx_t, V>(g, l, g.key(b, h, l, y - 1, x_begin - 1), 0, 3, lv,
                                               grad_out, loc, weight, starts, order, next, here);
      for (int64_t x = x_begin; x < x_end; ++x) {
#pragma unroll
        for (int u = 0; u < kVectors; ++u)
#pragma unroll
          for (int e = 0; e < V; ++e) next[u][e] = acc_t(0);
        add_key<true, value_t, loc_t, idx_t, V>(g, l, g.key(b, h, l, y, x), 0, 1, lv, grad_out,
                                                loc, weight, starts, order, here, next);
        add_key<true, value_t, loc_t, idx_t, V>(g, l, g.key(b, h, l, y - 1, x), 2, 3, lv,
                                                grad_out, loc, weight, starts, order, here, next);
        value_t* row = grad_value + g.row(b, h, l, y, x);
#pragma unroll
        for (int u = 0; u < kVectors; ++u) {
          if (lv.active(u)) store_row<value_t, V>(row + lv.at(u) * V, here[u]);
#pragma unroll
          for (int e = 0; e < V; ++e) here[u][e] = next[u][e];
        }
      }
    }
  }
}

Geometry checked(const char* op, const at::Tensor& value, c10::IntArrayRef shapes,
                 const at::Tensor& loc, const at::Tensor& weight) {
  check_device(value, op, "value", c10::DeviceType::CUDA);
  return msda::check_inputs(op, value, shapes, loc, weight);
}

at::Tensor msda_gather_cuda(const at::Tensor& value_in, c10::IntArrayRef shapes,
                            const at::Tensor& loc_in, const at::Tensor& weight_in) {
  const at::Tensor value = dense(value_in), loc = dense(loc_in), weight = dense(weight_in);
  const Geometry g = checked(kForward, value, shapes, loc, weight);
  const c10::cuda::CUDAGuard guard(value.device());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  at::Tensor out = at::empty({g.B, g.Q, g.heads, g.D}, value.options());
  if (out.numel() == 0) return out;
  if (g.P == 0) return out.zero_();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kForward, [&] {
    using value_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kForward, [&] {
      const value_t* v = value.const_data_ptr<value_t>();
      value_t* o = out.mutable_data_ptr<value_t>();
      with_vector_width<value_t>(g.D, {v, o}, [&](auto vec) {
        constexpr int V = decltype(vec)::value;
        const int lanes = lanes_of(g.D / V);
        const unsigned int blocks = blocks_for(g.B * g.Q * g.heads * lanes, kThreads);
        forward_kernel<value_t, scalar_t, V><<<blocks, kThreads, 0, stream>>>(
            g, lanes, v, loc.const_data_ptr<scalar_t>(), weight.const_data_ptr<scalar_t>(), o);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    });
  });
  return out;
}

// The whole backward for sort indices of type idx_t (int32_t where samples and keys fit).
template <typename value_t, typename loc_t, typename idx_t>
void backward(const Geometry& g, const at::Tensor& grad_out, const at::Tensor& value,
              const at::Tensor& loc, const at::Tensor& weight, at::Tensor& grad_value,
              at::Tensor& grad_loc, at::Tensor& grad_weight, std::array<bool, 3> mask,
              cudaStream_t stream) {
  const value_t* go = grad_out.const_data_ptr<value_t>();
  const value_t* v = value.const_data_ptr<value_t>();
  const loc_t* l = loc.const_data_ptr<loc_t>();
  const loc_t* w = weight.const_data_ptr<loc_t>();
  loc_t* gl = mask[1] ? grad_loc.mutable_data_ptr<loc_t>() : nullptr;
  loc_t* gw = mask[2] ? grad_weight.mutable_data_ptr<loc_t>() : nullptr;
  value_t* gv = mask[0] ? grad_value.mutable_data_ptr<value_t>() : nullptr;
  const int64_t samples = g.samples();
  const at::TensorOptions idx_options =
      loc.options().dtype(c10::CppTypeToScalarType<idx_t>::value);
  at::Tensor keys, index;
  if (gv) {
    keys = at::empty({samples}, idx_options);
    index = at::empty({samples}, idx_options);
  }
  with_vector_width<value_t>(g.D, {go, v, gv}, [&](auto vec) {
    constexpr int V = decltype(vec)::value;
    const int lanes = lanes_of(g.D / V);
    const int64_t rows = g.B * g.Q * g.heads;
    if (samples > 0 && (gl || gw || gv)) {
      const int64_t warps = (rows + 32 / lanes - 1) / (32 / lanes);
      const unsigned int blocks = blocks_for(warps * 32, kThreads);
      sample_backward_kernel<value_t, loc_t, idx_t, V><<<blocks, kThreads, 0, stream>>>(
          g, lanes, go, v, l, w, gl, gw, gv ? keys.mutable_data_ptr<idx_t>() : nullptr,
          gv ? index.mutable_data_ptr<idx_t>() : nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (!gv) return;
    at::Tensor sorted_keys, order;
    std::tie(sorted_keys, order) =
        sort_pairs_by_key_in_place<idx_t>(keys, index, g.num_keys(), stream);
    keys.reset();
    index.reset();
    // starts[k] = the first sorted position whose key is >= k, k in [0, num_keys].
    const at::Tensor starts = at::searchsorted(
        sorted_keys, at::arange(g.num_keys() + 1, idx_options),
        /*out_int32=*/std::is_same_v<idx_t, int32_t>);
    sorted_keys.reset();
    const Segments sg = segments_of(g);
    if (sg.first[g.L] == 0) return;
    const unsigned int blocks = blocks_for(sg.first[g.L] * lanes, kThreads);
    map_backward_kernel<value_t, loc_t, idx_t, V><<<blocks, kThreads, 0, stream>>>(
        g, sg, lanes, go, l, w, starts.const_data_ptr<idx_t>(), order.const_data_ptr<idx_t>(),
        gv);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> msda_gather_backward_cuda(
    const at::Tensor& grad_out_in, const at::Tensor& value_in, c10::IntArrayRef shapes,
    const at::Tensor& loc_in, const at::Tensor& weight_in, std::array<bool, 3> output_mask) {
  const at::Tensor grad_out = dense(grad_out_in), value = dense(value_in), loc = dense(loc_in),
                   weight = dense(weight_in);
  const Geometry g = checked(kBackward, value, shapes, loc, weight);
  msda::check_grad_out(kBackward, grad_out, value, loc);
  const c10::cuda::CUDAGuard guard(value.device());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  // Every wanted gradient is written in full; an unwanted one is returned empty.
  auto wanted = [](bool want, const at::Tensor& like) {
    return want ? at::empty(like.sizes(), like.options()) : at::empty({0}, like.options());
  };
  at::Tensor grad_value = wanted(output_mask[0], value);
  at::Tensor grad_loc = wanted(output_mask[1], loc);
  at::Tensor grad_weight = wanted(output_mask[2], weight);
  if (g.D == 0 || g.B == 0) {
    // No channel (or no batch): the output is empty or zero, and so is every gradient.
    grad_loc.zero_();
    grad_weight.zero_();
    return {grad_value, grad_loc, grad_weight};
  }
  // 32-bit sort keys and indices (half the sort's memory and traffic) when every sample and key
  // fits, with room for the off-map key num_keys.
  constexpr int64_t kInt32 = std::numeric_limits<int32_t>::max();
  const bool narrow = g.samples() < kInt32 && g.num_keys() < kInt32;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kBackward, [&] {
    using value_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kBackward, [&] {
      if (narrow)
        backward<value_t, scalar_t, int32_t>(g, grad_out, value, loc, weight, grad_value,
                                             grad_loc, grad_weight, output_mask, stream);
      else
        backward<value_t, scalar_t, int64_t>(g, grad_out, value, loc, weight, grad_value,
                                             grad_loc, grad_weight, output_mask, stream);
    });
  });
  return {grad_value, grad_loc, grad_weight};
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("msda_gather", &msda_gather_cuda);
  m.impl("msda_gather_backward", &msda_gather_backward_cuda);
}

}  // namespace uno
