// render_depth on the GPU: one warp per ray. A ray's samples stream through in chunks of 32 lanes x V
// consecutive samples (one 16-byte load per lane); warp scans carry transmittance products, running
// maxima and the backward's affine maps across lanes, and a per-ray carry links the chunks.
// Products, not sums of log(1 - o), so o = 1 stays exact.
//
// The backward needs values from both ends of the ray (T_i or the running maximum from the left,
// the affine carry from the right): a first pass walks the chunks left to right and stores what the
// second, right-to-left pass needs in a small scratch buffer: for "expected" the transmittance at
// every chunk's start ([R, chunks]; pass 2 re-reads occ, partly from L2), for "free_space" one bit
// per sample marking the records ([R, chunks, V] words; pass 2 reads grad only).
#include "render_depth.h"

#include <ATen/Dispatch.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cstdint>
#include <limits>
#include <type_traits>

namespace uno {
namespace {

constexpr int kWarp = 32;
constexpr int kWarpsPerBlock = 8;
constexpr unsigned kFullMask = 0xffffffffu;

// Samples per lane: one 16-byte vector (4 floats or 2 doubles).
template <typename T>
constexpr int kVec = 16 / sizeof(T);
template <typename T>
constexpr int64_t kChunk = int64_t(kWarp) * kVec<T>;

template <typename T>
struct alignas(16) Pack {
  T v[kVec<T>];
};

// Samples [first, first + V) of a row; `fill` past its end. kAligned: rows are 16-byte aligned and
// S is a multiple of V, so a lane's samples are all inside the row or all outside.
template <typename T, bool kAligned>
__device__ __forceinline__ Pack<T> load_pack(const T* __restrict__ row, int64_t first,
                                             int64_t samples, T fill) {
  Pack<T> p;
  if constexpr (kAligned) {
    if (first < samples) return *reinterpret_cast<const Pack<T>*>(row + first);
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) p.v[v] = fill;
  } else {
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) p.v[v] = first + v < samples ? row[first + v] : fill;
  }
  return p;
}

template <typename T, bool kAligned>
__device__ __forceinline__ void store_pack(T* __restrict__ row, int64_t first, int64_t samples,
                                           const Pack<T>& p) {
  if constexpr (kAligned) {
    if (first < samples) *reinterpret_cast<Pack<T>*>(row + first) = p;
  } else {
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) {
      if (first + v < samples) row[first + v] = p.v[v];
    }
  }
}

// ---- the two left-to-right scans: transmittance and running maximum ----

template <typename T>
struct TransmittanceScan {
  __device__ T operator()(T left, T right) const { return left * right; }
  __device__ T identity() const { return T(1); }
  __device__ T fill() const { return T(0); }  // o = 0 past the row: transmits everything
  __device__ T lane_total(const Pack<T>& o) const {
    T p = 1;
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) p *= T(1) - o.v[v];
    return p;
  }
};

template <typename T>
struct CummaxScan {
  __device__ T operator()(T left, T right) const { return cummax_combine(left, right); }
  __device__ T identity() const { return -std::numeric_limits<T>::infinity(); }
  __device__ T fill() const { return identity(); }
  __device__ T lane_total(const Pack<T>& o) const {
    T m = identity();
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) m = cummax_combine(m, o.v[v]);
    return m;
  }
};

template <typename T, typename Op>
__device__ __forceinline__ T warp_inclusive_scan(T x, int lane, Op op) {
#pragma unroll
  for (int offset = 1; offset < kWarp; offset *= 2) {
    const T left = __shfl_up_sync(kFullMask, x, offset);
    if (lane >= offset) x = op(left, x);
  }
  return x;
}

// The scan's value before this lane's first sample; advances `carry` past the whole chunk.
template <typename T, typename Scan>
__device__ __forceinline__ T chunk_prefix(T lane_total, T& carry, int lane, Scan scan) {
  const T inclusive = warp_inclusive_scan(lane_total, lane, scan);
  const T left = __shfl_up_sync(kFullMask, inclusive, 1);
  const T before = scan(carry, lane == 0 ? scan.identity() : left);
  carry = scan(carry, __shfl_sync(kFullMask, inclusive, kWarp - 1));
  return before;
}

// ---- the right-to-left scan of affine maps ----

// Lane l gets f_l o f_{l+1} o ... o f_31.
template <typename T>
__device__ __forceinline__ Affine<T> warp_suffix_compose(Affine<T> f, int lane) {
#pragma unroll
  for (int offset = 1; offset < kWarp; offset *= 2) {
    const Affine<T> right{__shfl_down_sync(kFullMask, f.a, offset),
                          __shfl_down_sync(kFullMask, f.b, offset)};
    if (lane + offset < kWarp) f = compose(f, right);
  }
  return f;
}

// Given the lane's composed map, returns the value entering the lane from its right and advances
// `carry` (the value entering the chunk from its right) to the value leaving the chunk on its left.
template <typename T>
__device__ __forceinline__ T chunk_suffix(Affine<T> lane_map, T& carry, int lane) {
  const Affine<T> suffix = warp_suffix_compose(lane_map, lane);
  const Affine<T> right{__shfl_down_sync(kFullMask, suffix.a, 1),
                        __shfl_down_sync(kFullMask, suffix.b, 1)};
  const T entering = lane == kWarp - 1 ? carry : right(carry);
  const Affine<T> whole{__shfl_sync(kFullMask, suffix.a, 0), __shfl_sync(kFullMask, suffix.b, 0)};
  carry = whole(carry);
  return entering;
}

template <typename T>
__device__ __forceinline__ T warp_sum(T x) {
#pragma unroll
  for (int offset = kWarp / 2; offset > 0; offset /= 2) x += __shfl_xor_sync(kFullMask, x, offset);
  return x;
}

struct RayLane {
  int64_t ray;
  int lane;
};

__device__ __forceinline__ RayLane ray_and_lane() {
  return {int64_t(blockIdx.x) * kWarpsPerBlock + threadIdx.x / kWarp, int(threadIdx.x % kWarp)};
}

// ---- forward kernels ----

template <typename T, bool kAligned>
__global__ void __launch_bounds__(kWarp* kWarpsPerBlock)
    threshold_kernel(const T* __restrict__ occ, T* __restrict__ out, int64_t rays, int64_t samples,
                     T step, T tau) {
  const auto [ray, lane] = ray_and_lane();
  if (ray >= rays) return;  // the whole warp leaves together
  const T* row = occ + ray * samples;
  int64_t hit = samples - 1;
  for (int64_t chunk = 0; chunk < samples; chunk += kChunk<T>) {
    const int64_t first = chunk + int64_t(lane) * kVec<T>;
    const Pack<T> o = load_pack<T, kAligned>(row, first, samples, T(0));
    int local = -1;
#pragma unroll
    for (int v = kVec<T> - 1; v >= 0; --v) {
      if (first + v < samples && o.v[v] > tau) local = v;
    }
    const unsigned found = __ballot_sync(kFullMask, local >= 0);
    if (found) {
      const int src = __ffs(found) - 1;
      hit = chunk + int64_t(src) * kVec<T> + __shfl_sync(kFullMask, local, src);
      break;
    }
  }
  if (lane == 0) out[ray] = sample_depth(step, hit);
}

// Depth of sample i of a row of `samples`, 0 for the padding past the row's end (occupancy: the
// fill 0): there i * step may overflow to inf (a step near the float32 maximum), and inf * 0 is NaN.
template <typename T>
__device__ __forceinline__ T row_depth(T step, int64_t i, int64_t samples) {
  return i < samples ? sample_depth(step, i) : T(0);
}

template <typename T, bool kAligned>
__global__ void __launch_bounds__(kWarp* kWarpsPerBlock)
    expected_kernel(const T* __restrict__ occ, T* __restrict__ out, int64_t rays, int64_t samples,
                    T step) {
  const auto [ray, lane] = ray_and_lane();
  if (ray >= rays) return;
  const TransmittanceScan<T> scan;
  const T* row = occ + ray * samples;
  T carry = 1, depth = 0;
  for (int64_t chunk = 0; chunk < samples; chunk += kChunk<T>) {
    const int64_t first = chunk + int64_t(lane) * kVec<T>;
    const Pack<T> o = load_pack<T, kAligned>(row, first, samples, scan.fill());
    T local = 1, partial = 0;  // relative to the transmittance at the lane's first sample
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) {
      partial += row_depth(step, first + v, samples) * local * o.v[v];
      local *= T(1) - o.v[v];
    }
    depth += chunk_prefix(local, carry, lane, scan) * partial;
  }
  depth = warp_sum(depth);
  if (lane == 0) out[ray] = depth;
}

template <typename T, bool kAligned>
__global__ void __launch_bounds__(kWarp* kWarpsPerBlock)
    free_space_kernel(const T* __restrict__ occ, T* __restrict__ out, int64_t rays,
                      int64_t samples) {
  const auto [ray, lane] = ray_and_lane();
  if (ray >= rays) return;
  const CummaxScan<T> scan;
  const T* row = occ + ray * samples;
  T* out_row = out + ray * samples;
  T carry = scan.identity();
  for (int64_t chunk = 0; chunk < samples; chunk += kChunk<T>) {
    const int64_t first = chunk + int64_t(lane) * kVec<T>;
    const Pack<T> o = load_pack<T, kAligned>(row, first, samples, scan.fill());
    T running = chunk_prefix(scan.lane_total(o), carry, lane, scan);
    Pack<T> free;
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) {
      running = cummax_combine(running, o.v[v]);
      free.v[v] = T(1) - running;
    }
    store_pack<T, kAligned>(out_row, first, samples, free);
  }
}

// ---- backward kernels ----

// Pass 1: the left scan's carry at every chunk's start. Lane k % 32 stores chunk k's carry and is
// the one that reads it back in pass 2, so no synchronisation is needed.
template <typename T, bool kAligned, typename Scan>
__device__ __forceinline__ void store_chunk_carries(const T* row, T* ray_carries, int64_t samples,
                                                    int64_t chunks, int lane, Scan scan) {
  T carry = scan.identity();
  for (int64_t k = 0; k < chunks; ++k) {
    if (lane == k % kWarp) ray_carries[k] = carry;
    const Pack<T> o =
        load_pack<T, kAligned>(row, k * kChunk<T> + int64_t(lane) * kVec<T>, samples, scan.fill());
    chunk_prefix(scan.lane_total(o), carry, lane, scan);
  }
}

template <typename T>
__device__ __forceinline__ T load_chunk_carry(const T* ray_carries, int64_t k, int lane) {
  const int owner = int(k % kWarp);
  return __shfl_sync(kFullMask, lane == owner ? ray_carries[k] : T(0), owner);
}

template <typename T, bool kAligned>
__global__ void __launch_bounds__(kWarp* kWarpsPerBlock)
    expected_backward_kernel(const T* __restrict__ grad, const T* __restrict__ occ,
                             T* __restrict__ grad_occ, T* __restrict__ carries, int64_t rays,
                             int64_t samples, int64_t chunks, T step) {
  const auto [ray, lane] = ray_and_lane();
  if (ray >= rays) return;
  const TransmittanceScan<T> scan;
  const T* row = occ + ray * samples;
  T* out_row = grad_occ + ray * samples;
  T* ray_carries = carries + ray * chunks;
  store_chunk_carries<T, kAligned>(row, ray_carries, samples, chunks, lane, scan);

  const T g = grad[ray];
  T a_carry = 0;  // A_{S-1}
  for (int64_t k = chunks - 1; k >= 0; --k) {
    const int64_t first = k * kChunk<T> + int64_t(lane) * kVec<T>;
    const Pack<T> o = load_pack<T, kAligned>(row, first, samples, scan.fill());
    T left_carry = load_chunk_carry(ray_carries, k, lane);
    T transmittance[kVec<T>];
    transmittance[0] = chunk_prefix(scan.lane_total(o), left_carry, lane, scan);
#pragma unroll
    for (int v = 1; v < kVec<T>; ++v) transmittance[v] = transmittance[v - 1] * (T(1) - o.v[v - 1]);
    Affine<T> lane_map{T(0), T(1)};
#pragma unroll
    for (int v = kVec<T> - 1; v >= 0; --v)
      lane_map = compose(expected_map(o.v[v], row_depth(step, first + v, samples)), lane_map);
    T a_next = chunk_suffix(lane_map, a_carry, lane);
    Pack<T> out;
#pragma unroll
    for (int v = kVec<T> - 1; v >= 0; --v) {
      const T depth = row_depth(step, first + v, samples);
      out.v[v] = expected_grad(g, transmittance[v], depth, a_next);
      a_next = expected_map(o.v[v], depth)(a_next);
    }
    store_pack<T, kAligned>(out_row, first, samples, out);
  }
}

// Pass 1 finds the records (samples that take over the running maximum) and stores them as bits,
// one ballot word per lane sample slot v: bit l of word v of chunk k is sample k*32V + l*V + v.
// Pass 2 then reads only the bits and grad, so occ crosses memory once.
template <typename T, bool kAligned>
__global__ void __launch_bounds__(kWarp* kWarpsPerBlock)
    free_space_backward_kernel(const T* __restrict__ grad, const T* __restrict__ occ,
                               T* __restrict__ grad_occ, uint32_t* __restrict__ records,
                               int64_t rays, int64_t samples, int64_t chunks) {
  const auto [ray, lane] = ray_and_lane();
  if (ray >= rays) return;
  const CummaxScan<T> scan;
  const T* row = occ + ray * samples;
  const T* grad_row = grad + ray * samples;
  T* out_row = grad_occ + ray * samples;
  // Lane v < V writes word v of each chunk and is the one that reads it back in pass 2.
  uint32_t* ray_records = records + ray * chunks * kVec<T>;

  T carry = scan.identity();
  for (int64_t k = 0; k < chunks; ++k) {
    const int64_t first = k * kChunk<T> + int64_t(lane) * kVec<T>;
    const Pack<T> o = load_pack<T, kAligned>(row, first, samples, scan.fill());
    T running = chunk_prefix(scan.lane_total(o), carry, lane, scan);
    uint32_t word = 0;
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) {
      const uint32_t bits =
          __ballot_sync(kFullMask, first + v < samples && cummax_takes(o.v[v], running));
      if (lane == v) word = bits;
      running = cummax_combine(running, o.v[v]);
    }
    if (lane < kVec<T>) ray_records[k * kVec<T> + lane] = word;
  }

  T carried = 0;  // gradient passed left from beyond the last sample
  for (int64_t k = chunks - 1; k >= 0; --k) {
    const int64_t first = k * kChunk<T> + int64_t(lane) * kVec<T>;
    const Pack<T> g = load_pack<T, kAligned>(grad_row, first, samples, T(0));
    const uint32_t word = lane < kVec<T> ? ray_records[k * kVec<T> + lane] : 0u;
    bool record[kVec<T>];
#pragma unroll
    for (int v = 0; v < kVec<T>; ++v) record[v] = (__shfl_sync(kFullMask, word, v) >> lane) & 1u;
    Affine<T> lane_map{T(0), T(1)};
#pragma unroll
    for (int v = kVec<T> - 1; v >= 0; --v)
      lane_map = compose(free_space_map(record[v], g.v[v]), lane_map);
    T entering = chunk_suffix(lane_map, carried, lane);
    Pack<T> out;
#pragma unroll
    for (int v = kVec<T> - 1; v >= 0; --v) {
      out.v[v] = free_space_grad(record[v], g.v[v], entering);
      entering = free_space_map(record[v], g.v[v])(entering);
    }
    store_pack<T, kAligned>(out_row, first, samples, out);
  }
}

// ---- host side ----

template <typename T>
bool vector_aligned(int64_t samples, std::initializer_list<const void*> pointers) {
  if (samples % kVec<T> != 0) return false;
  for (const void* p : pointers) {
    if (reinterpret_cast<std::uintptr_t>(p) % 16 != 0) return false;
  }
  return true;
}

// Calls launch(std::integral_constant<bool, aligned>) so kernels get the alignment at compile time.
template <typename F>
void with_alignment(bool aligned, F&& launch) {
  if (aligned) {
    launch(std::true_type{});
  } else {
    launch(std::false_type{});
  }
}

unsigned int blocks_for(int64_t rays, const char* op) {
  const int64_t blocks = (rays + kWarpsPerBlock - 1) / kWarpsPerBlock;
  UNO_CHECK_ARG(blocks <= std::numeric_limits<int32_t>::max(), op, "occ",
                "has too many rays for one launch, got ", rays);
  return static_cast<unsigned int>(blocks);
}

at::Tensor render_depth_cuda(const at::Tensor& occ_in, double step, c10::string_view mode,
                             double tau) {
  const at::Tensor occ = dense(occ_in);
  const RenderMode m = check_render_depth_args(occ, step, mode, tau, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(occ.device());
  const int64_t rays = occ.size(0), samples = occ.size(1);
  at::Tensor out =
      m == RenderMode::kFreeSpace ? at::empty_like(occ) : at::empty({rays}, occ.options());
  if (rays == 0) return out;
  const unsigned int blocks = blocks_for(rays, "render_depth");
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(occ.scalar_type(), "render_depth", [&] {
    const scalar_t* o = occ.const_data_ptr<scalar_t>();
    scalar_t* y = out.mutable_data_ptr<scalar_t>();
    const auto step_t = static_cast<scalar_t>(step);
    with_alignment(vector_aligned<scalar_t>(samples, {o, y}), [&](auto aligned) {
      constexpr bool kAligned = decltype(aligned)::value;
      const dim3 block(kWarp * kWarpsPerBlock);
      switch (m) {
        case RenderMode::kThreshold:
          threshold_kernel<scalar_t, kAligned><<<blocks, block, 0, stream>>>(
              o, y, rays, samples, step_t, static_cast<scalar_t>(tau));
          break;
        case RenderMode::kExpected:
          expected_kernel<scalar_t, kAligned><<<blocks, block, 0, stream>>>(o, y, rays, samples,
                                                                            step_t);
          break;
        case RenderMode::kFreeSpace:
          free_space_kernel<scalar_t, kAligned><<<blocks, block, 0, stream>>>(o, y, rays, samples);
          break;
      }
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}

at::Tensor render_depth_backward_cuda(const at::Tensor& grad_in, const at::Tensor& occ_in,
                                      double step, c10::string_view mode) {
  const at::Tensor grad = dense(grad_in), occ = dense(occ_in);
  const RenderMode m =
      check_render_depth_backward_args(grad, occ, step, mode, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(occ.device());
  const int64_t rays = occ.size(0), samples = occ.size(1);
  at::Tensor grad_occ = at::empty_like(occ);
  if (rays == 0) return grad_occ;
  const unsigned int blocks = blocks_for(rays, "render_depth_backward");
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(occ.scalar_type(), "render_depth_backward", [&] {
    const int64_t chunks = (samples + kChunk<scalar_t> - 1) / kChunk<scalar_t>;
    const scalar_t* g = grad.const_data_ptr<scalar_t>();
    const scalar_t* o = occ.const_data_ptr<scalar_t>();
    scalar_t* out = grad_occ.mutable_data_ptr<scalar_t>();
    const dim3 block(kWarp * kWarpsPerBlock);
    if (m == RenderMode::kExpected) {
      at::Tensor carries = at::empty({rays * chunks}, occ.options());
      with_alignment(vector_aligned<scalar_t>(samples, {o, out}), [&](auto tag) {
        expected_backward_kernel<scalar_t, decltype(tag)::value><<<blocks, block, 0, stream>>>(
            g, o, out, carries.mutable_data_ptr<scalar_t>(), rays, samples, chunks,
            static_cast<scalar_t>(step));
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    } else {
      at::Tensor records = at::empty({rays * chunks * kVec<scalar_t>}, occ.options().dtype(at::kInt));
      uint32_t* bits = reinterpret_cast<uint32_t*>(records.mutable_data_ptr<int32_t>());
      with_alignment(vector_aligned<scalar_t>(samples, {g, o, out}), [&](auto tag) {
        free_space_backward_kernel<scalar_t, decltype(tag)::value><<<blocks, block, 0, stream>>>(
            g, o, out, bits, rays, samples, chunks);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
    }
  });
  return grad_occ;
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("render_depth", &render_depth_cuda);
  m.impl("render_depth_backward", &render_depth_backward_cuda);
}

}  // namespace uno
