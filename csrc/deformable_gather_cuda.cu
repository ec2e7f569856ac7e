// CUDA kernels of deformable_gather (contract in deformable_gather.h).
//
// A group of L lanes (L a power of two <= 32, enough for one 16-byte vector of channels per lane
// when C allows) owns one query, sample or map cell, so a C = 128 float32 row is one coalesced
// 512-byte access per warp and small C (multi-scale attention heads of 16 channels) packs several
// groups into a warp. A block works on a contiguous range of queries (or sorted samples), so map
// rows that neighbouring queries share are read once into its SM's L1. The forward sums a query's
// K samples in float32 registers and writes its output row once. Two orders of work:
//  - cell order, for wide rows (>= kCellOrderBytes: the decoder's 128 channels), whose queries
//    come in random order: each sample's key is the cell of its top-left corner and a CUB radix
//    sort orders the queries (forward, by their first sample) and the samples (backward). The
//    backward cuts the sorted samples into chunks of kChunk; a group walks its chunk once, reading
//    each grad_out row once, and keeps in registers the four corner rows' weighted sums of the
//    current key's run (flushed as partial rows when the key changes) and the four corner dot
//    products of each sample (grad_loc and grad_weight, written directly). A second kernel sums,
//    for every map cell, the partial rows of the runs whose corners include it, in a fixed order,
//    and writes grad_value once in the value dtype: no atomics, deterministic.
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

#include <cub/device/device_scan.cuh>

namespace uno {
namespace {

using gather::Bilinear;
using gather::bilinear_at;
using gather::corner_offset;
using gather::store_sample_grad;

using gather::kBackward;
using gather::kForward;
constexpr int kThreads = 256;
constexpr int64_t kCellOrderBytes = 256;          // rows at least this wide take the cell order
constexpr int64_t kBlockQueries = 256;            // contiguous queries per block (forward)
constexpr int kChunk = 64;                        // sorted samples per group (cell-order backward)
constexpr int kLoads = 4;                         // grad_out rows in flight per group (same)
constexpr int kChunkThreads = 128;                // block size of the cell-order backward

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
  UNO_HD int64_t key_x0(int64_t k) const { return k % (W + 1) - 1; }
  UNO_HD int64_t key_y0(int64_t k) const { return (k / (W + 1)) % (H + 1) - 1; }
  UNO_HD int64_t key_b(int64_t k) const { return k / ((W + 1) * (H + 1)); }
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
  const int sub = threadIdx.x % lanes, groups = blockDim.x / lanes;
  for (int64_t first = int64_t(blockIdx.x) * kBlockQueries; first < queries;
       first += int64_t(gridDim.x) * kBlockQueries)
  for (int64_t i = first + threadIdx.x / lanes; i < min(first + kBlockQueries, queries);
       i += groups) {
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

// Slots of the partial rows of the cell-order backward: the run of one key inside a chunk that
// starts at sorted position p has slot rank[p] (the index of its key's run among all runs, < R)
// when p is inside a chunk, and R + p / kChunk when p starts the chunk.
struct Slots {
  const int64_t* rank;
  int64_t R;
  UNO_HD int64_t of(int64_t p) const { return p % kChunk == 0 ? R + p / kChunk : rank[p]; }
};

// a[r] for a runtime r < P, by selects (no local-memory array).
template <int P, typename T>
__device__ __forceinline__ T pick(const T (&a)[P], int r) {
  T v = a[0];
#pragma unroll
  for (int k = 1; k < P; ++k)
    if (r == k) v = a[k];
  return v;
}

// The group sums of p[0..3] over the L lanes of a group, returned to every lane: two halving
// exchanges leave each lane one corner's partial sum, a butterfly completes it and four shuffles
// broadcast the four sums.
template <int L, typename acc_t>
__device__ __forceinline__ void group_sum4(acc_t (&p)[4], unsigned mask) {
  static_assert(L >= 4, "two halving steps need four lanes");
  const int sub = threadIdx.x % L;
  const bool hi = sub & (L / 2), lo = sub & (L / 4);
  acc_t keep0 = hi ? p[2] : p[0], keep1 = hi ? p[3] : p[1];
  keep0 += __shfl_xor_sync(mask, hi ? p[0] : p[2], L / 2, L);
  keep1 += __shfl_xor_sync(mask, hi ? p[1] : p[3], L / 2, L);
  acc_t v = lo ? keep1 : keep0;
  v += __shfl_xor_sync(mask, lo ? keep0 : keep1, L / 4, L);
#pragma unroll
  for (int offset = L / 8; offset > 0; offset /= 2) v += __shfl_xor_sync(mask, v, offset, L);
#pragma unroll
  for (int j = 0; j < 4; ++j) p[j] = __shfl_sync(mask, v, (j >> 1) * (L / 2) + (j & 1) * (L / 4), L);
}

// Cell order, pass 1: one group of L lanes per chunk of kChunk sorted samples (keys sorted, samples
// their indices). Each lane first prepares kChunk / L samples (index, key, corner weights times the
// sample weight); the group then walks the chunk in order, kLoads grad_out rows requested at a
// time. partial (null: grad_value not wanted) gets, for each run of one key, the four corner rows'
// sums [slot, 4, C]; grad_loc and grad_weight (either may be null) get each sample's gradients
// from its four corner dot products. Loop bounds are uniform per group.
template <typename value_t, typename loc_t, int V, int L>
__global__ void __launch_bounds__(kChunkThreads)
    chunk_backward_kernel(Dims n, int64_t count, const value_t* __restrict__ grad_out,
                          const value_t* __restrict__ value,
                          const loc_t* __restrict__ loc,
                          const loc_t* __restrict__ weight,
                          const int64_t* __restrict__ keys,
                          const int64_t* __restrict__ samples, Slots slots,
                          at::opmath_type<value_t>* __restrict__ partial,
                          loc_t* __restrict__ grad_loc,
                          loc_t* __restrict__ grad_weight){
  using acc_t = at::opmath_type<value_t>;
  constexpr int P = kChunk / L;
  const int64_t num_keys = n.num_keys(), vectors = n.C / V;
  const int64_t chunks = (count + kChunk - 1) / kChunk;
  const int sub = threadIdx.x % L;
  const unsigned mask = group_mask(L);
  const bool dots = grad_loc || grad_weight;
  const int64_t groups = int64_t(gridDim.x) * blockDim.x / L;
  for (int64_t c = (int64_t(blockIdx.x) * blockDim.x + threadIdx.x) / L; c < chunks; c += groups) {
    const int64_t base = c * kChunk;
    const int size = static_cast<int>(min(int64_t(kChunk), count - base));
    int64_t my_s[P], my_key[P];
    acc_t my_a[4][P], my_d[4][P];
#pragma unroll
    for (int r = 0; r < P; ++r) {
      const int pos = r * L + sub;
      my_s[r] = 0;
      my_key[r] = num_keys;
#pragma unroll
      for (int j = 0; j < 4; ++j) my_a[j][r] = my_d[j][r] = acc_t(0);
      if (pos < size) {
        my_s[r] = samples[base + pos];
        my_key[r] = keys[base + pos];
        const Bilinear<acc_t> bl =
            bilinear_at<acc_t>(loc[2 * my_s[r]], loc[2 * my_s[r] + 1], n.H, n.W);
        const acc_t ws = weight ? static_cast<acc_t>(weight[my_s[r]]) : acc_t(1);
#pragma unroll
        for (int j = 0; j < 4; ++j) my_a[j][r] = ws * bl.w[j];
      }
    }
    // The sample at chunk position pos, as every lane of the group sees it.
    auto key_at = [&](int pos) { return __shfl_sync(mask, pick(my_key, pos / L), pos % L, L); };
    auto row_at = [&](int pos) {
      return (__shfl_sync(mask, pick(my_s, pos / L), pos % L, L) / n.K) * n.C;
    };
    for (int64_t cv0 = 0; cv0 < vectors; cv0 += L) {
      const int64_t cv = cv0 + sub;
      const bool active = cv < vectors;
      acc_t acc[4][V], here[4][V];
      int64_t run_key = -1, run_first = 0;
      // Writes the run's four partial rows (corners off the map are never read back).
      auto flush = [&]() {
        if (!partial || run_key < 0 || !active) return;
        acc_t* row = partial + slots.of(run_first) * 4 * n.C + cv * V;
#pragma unroll
        for (int j = 0; j < 4; ++j) {
          Pack<acc_t, V> o;
#pragma unroll
          for (int e = 0; e < V; ++e) o.v[e] = acc[j][e];
          store_pack<acc_t, V>(row + j * n.C, o);
        }
      };
      // kLoads grad_out rows are requested together, then used in turn.
      for (int pos0 = 0; pos0 < size; pos0 += kLoads) {
        Pack<value_t, V> g[kLoads];
#pragma unroll
        for (int u = 0; u < kLoads; ++u) {
          const int pos = pos0 + u;
          if (pos >= size) break;
          // Every lane of the group takes part in the shuffles; only active ones load.
          const bool on_map = key_at(pos) < num_keys;
          const int64_t row = row_at(pos);
          if (active && on_map) g[u] = load_pack<value_t, V>(grad_out + row + cv * V);
        }
#pragma unroll
        for (int u = 0; u < kLoads; ++u) {
          const int pos = pos0 + u;
          const int64_t key = pos < size ? key_at(pos) : num_keys;
          if (key >= num_keys) break;  // samples off the map sort last
          if (key != run_key) {
            flush();
            run_key = key;
            run_first = base + pos;
            const int64_t x0 = n.key_x0(key), y0 = n.key_y0(key), b = n.key_b(key);
#pragma unroll
            for (int j = 0; j < 4; ++j) {
              const int64_t x = x0 + (j & 1), y = y0 + (j >> 1);
              const bool in = x >= 0 && x < n.W && y >= 0 && y < n.H;
#pragma unroll
              for (int e = 0; e < V; ++e) acc[j][e] = here[j][e] = acc_t(0);
              if (dots && active && in) {
                const Pack<value_t, V> p =
                    load_pack<value_t, V>(value + ((b * n.H + y) * n.W + x) * n.C + cv * V);
#pragma unroll
                for (int e = 0; e < V; ++e) here[j][e] = static_cast<acc_t>(p.v[e]);
              }
            }
          }
          const int r = pos / L, t = pos % L;
          acc_t d[4];
#pragma unroll
          for (int j = 0; j < 4; ++j) {
            const acc_t a = __shfl_sync(mask, pick(my_a[j], r), t, L);
            d[j] = acc_t(0);
            if (active) {
#pragma unroll
              for (int e = 0; e < V; ++e) {
                const acc_t ge = static_cast<acc_t>(g[u].v[e]);
                acc[j][e] += a * ge;
                d[j] += ge * here[j][e];
              }
            }
          }
          if (dots) {
            group_sum4<L>(d, mask);
            if (sub == t) {
#pragma unroll
              for (int q = 0; q < P; ++q)
                if (q == r) {
#pragma unroll
                  for (int j = 0; j < 4; ++j) my_d[j][q] += d[j];
                }
            }
          }
        }
      }
      flush();
    }
    if (!dots) continue;
#pragma unroll
    for (int r = 0; r < P; ++r) {
      if (r * L + sub >= size) continue;
      const int64_t s = my_s[r];
      const Bilinear<acc_t> bl = bilinear_at<acc_t>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
      const acc_t ws = weight ? static_cast<acc_t>(weight[s]) : acc_t(1);
      const acc_t d[4] = {my_d[0][r], my_d[1][r], my_d[2][r], my_d[3][r]};
      store_sample_grad(bl, d, ws, s, grad_loc, grad_weight);
    }
  }
}

// Cell order, pass 2: one group per map cell (b, y, x) sums, for each corner j, the partial rows
// of the runs of key (y - j / 2, x - j % 2) (its first run, then one per later chunk it reaches)
// and writes the cell's grad_value row once, in the value dtype.
template <typename value_t, int V>
__global__ void combine_kernel(Dims n, int lanes,
                               const at::opmath_type<value_t>* __restrict__ partial,
                               const int64_t* __restrict__ starts, Slots slots,
                               value_t* __restrict__ grad_value) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t cells = n.B * n.H * n.W, vectors = n.C / V;
  const int64_t thread = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  const int64_t stride = int64_t(gridDim.x) * blockDim.x / lanes;
  const int sub = threadIdx.x % lanes;
  for (int64_t cell = thread / lanes; cell < cells; cell += stride) {
    const int64_t x = cell % n.W, y = (cell / n.W) % n.H, b = cell / (n.W * n.H);
    for (int64_t cv = sub; cv < vectors; cv += lanes) {
      acc_t sum[V];
#pragma unroll
      for (int e = 0; e < V; ++e) sum[e] = acc_t(0);
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int64_t k = n.key(b, y - (j >> 1), x - (j & 1));
        const int64_t begin = starts[k], end = starts[k + 1];
        if (begin == end) continue;
        auto add = [&](int64_t slot) {
          const Pack<acc_t, V> p = load_pack<acc_t, V>(partial + (slot * 4 + j) * n.C + cv * V);
#pragma unroll
          for (int e = 0; e < V; ++e) sum[e] += p.v[e];
        };
        add(slots.of(begin));
#pragma unroll 4
        for (int64_t c = begin / kChunk + 1; c * kChunk < end; ++c) add(slots.R + c);
      }
      Pack<value_t, V> o;
#pragma unroll
      for (int e = 0; e < V; ++e) o.v[e] = static_cast<value_t>(sum[e]);
      store_pack<value_t, V>(grad_value + cell * n.C + cv * V, o);
    }
  }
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
  keys_kernel<loc_t><<<blocks_for(count, kThreads), kThreads, 0, stream>>>(
      n, count, step, loc, keys.mutable_data_ptr<int64_t>(), index.mutable_data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return sort_pairs_by_key(keys, index, n.num_keys(), stream);
}

bool cell_ordered(const at::Tensor& value) {
  return value.size(3) * value.element_size() >= kCellOrderBytes;
}

at::Tensor deformable_gather_cuda(const at::Tensor& value_in, const at::Tensor& loc_in,
                                  const std::optional<at::Tensor>& weight_in) {
  const at::Tensor value = dense(value_in), loc = dense(loc_in);
  const std::optional<at::Tensor> weight = dense(weight_in);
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
            <<<blocks_for(n.B * n.Q, kBlockQueries), kThreads, 0, stream>>>(n, lanes, v, l, w,
                                                                            ord, o);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    });
  });
  return out;
}

// flags[p] = 1 where sorted position p starts a new run of equal keys (not at p = 0).
__global__ void run_start_kernel(const int64_t* __restrict__ keys, int64_t count,
                                 int64_t* __restrict__ flags) {
  const int64_t stride = int64_t(gridDim.x) * blockDim.x;
  for (int64_t p = int64_t(blockIdx.x) * blockDim.x + threadIdx.x; p < count; p += stride)
    flags[p] = p > 0 && keys[p] != keys[p - 1] ? 1 : 0;
}

// rank[p] = the index of the run of equal keys that sorted position p belongs to.
at::Tensor run_ranks(const at::Tensor& keys, cudaStream_t stream) {
  const int64_t count = keys.numel();
  at::Tensor flags = at::empty_like(keys), rank = at::empty_like(keys);
  run_start_kernel<<<blocks_for(count, kThreads), kThreads, 0, stream>>>(
      keys.const_data_ptr<int64_t>(), count, flags.mutable_data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  const int64_t* in = flags.const_data_ptr<int64_t>();
  int64_t* out = rank.mutable_data_ptr<int64_t>();
  size_t bytes = 0;
  C10_CUDA_CHECK(cub::DeviceScan::InclusiveSum(nullptr, bytes, in, out, count, stream));
  at::Tensor temp = at::empty({static_cast<int64_t>(bytes)}, keys.options().dtype(at::kByte));
  C10_CUDA_CHECK(cub::DeviceScan::InclusiveSum(temp.data_ptr(), bytes, in, out, count, stream));
  return rank;
}

// Calls f(std::integral_constant<int, L>) with the group size of a cell-ordered row of `vectors`
// vectors: 16 or 32 lanes (rows of >= kCellOrderBytes have at least 16 vectors).
template <typename F>
void with_cell_lanes(int64_t vectors, F&& f) {
  TORCH_INTERNAL_ASSERT(vectors >= 16, "cell order needs rows of at least 16 vectors");
  if (vectors >= 32)
    f(std::integral_constant<int, 32>{});
  else
    f(std::integral_constant<int, 16>{});
}

// Cell order: sort, key starts and run ranks, the chunk pass, then the per-cell sums.
template <typename value_t, typename loc_t>
void backward_by_cell(const Dims& n, const value_t* g, const value_t* v, const loc_t* l,
                      const loc_t* w, value_t* gv, loc_t* gl, loc_t* gw,
                      const at::TensorOptions& opts, cudaStream_t stream) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t samples = n.B * n.Q * n.K, chunks = (samples + kChunk - 1) / kChunk;
  at::Tensor keys, order;
  std::tie(keys, order) = sort_by_cell(n, l, samples, 1, opts, stream);
  at::Tensor rank = run_ranks(keys, stream);
  // Runs: at most one per key (and one for the samples off the map), at most one per sample.
  const Slots slots{rank.const_data_ptr<int64_t>(), std::min(n.num_keys() + 1, samples)};
  at::Tensor partial = at::empty({gv ? slots.R + chunks : 0, 4, n.C},
                                 opts.dtype(c10::CppTypeToScalarType<acc_t>::value));
  acc_t* part = gv ? partial.mutable_data_ptr<acc_t>() : nullptr;
  // Vectors of 16 bytes of accumulator (4 channels, 2 for float64): the kernel keeps eight of them
  // per lane in registers.
  constexpr int kBytes = 16 * sizeof(value_t) / sizeof(acc_t);
  with_vector_width<value_t, kBytes>(n.C, {g, v, gv}, [&](auto vec) {
    constexpr int V = decltype(vec)::value;
    with_cell_lanes(n.C / V, [&](auto lanes) {
      constexpr int L = decltype(lanes)::value;
      chunk_backward_kernel<value_t, loc_t, V, L>
          <<<blocks_for(chunks * L, kChunkThreads), kChunkThreads, 0, stream>>>(
          n, samples, g, v, l, w, keys.const_data_ptr<int64_t>(), order.const_data_ptr<int64_t>(),
          slots, part, gl, gw);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
    if (!gv) return;
    at::Tensor starts = at::empty({n.num_keys() + 1}, opts.dtype(at::kLong));
    starts_kernel<<<blocks_for(n.num_keys() + 1, kThreads), kThreads, 0, stream>>>(
        keys.const_data_ptr<int64_t>(), samples, n.num_keys(), starts.mutable_data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    const int lanes = lanes_for(n.C / V);
    const unsigned int blocks = blocks_for(n.B * n.H * n.W * lanes, kThreads);
    combine_kernel<value_t, V><<<blocks, kThreads, 0, stream>>>(
        n, lanes, part, starts.const_data_ptr<int64_t>(), slots, gv);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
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
    sample_backward_kernel<value_t, loc_t, V><<<blocks_for(warps * 32, kThreads), kThreads, 0,
                                                stream>>>(n, lanes, g, v, l, w, acc, gl, gw);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> deformable_gather_backward_cuda(
    const at::Tensor& grad_out_in, const at::Tensor& value_in, const at::Tensor& loc_in,
    const std::optional<at::Tensor>& weight_in, std::array<bool, 3> output_mask) {
  const at::Tensor grad_out = dense(grad_out_in), value = dense(value_in), loc = dense(loc_in);
  const std::optional<at::Tensor> weight = dense(weight_in);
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
