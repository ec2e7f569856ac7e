// sample_ray_queries on CUDA: the same three table passes and per-row math as the CPU kernel
// (sample_ray_queries.h), one block per chunk of rays and one thread per output row. See the
// header for the contract. Differences that make it fast, none of which changes a result:
//  - no synchronization before the sampling (up to kUnsizedRays rays): the tables are sized for
//    every ray and the kernels read the table sizes on the device; the sizes reach the host (for
//    the empty-set error) by an asynchronous copy that is waited for only after the sampling has
//    been queued. Larger inputs wait for the sizes and get tables of just those sizes;
//  - pass 3 also writes each table entry's ray as one 32-byte record (origin, time, return, mask
//    bits; 64 bytes for float64), so a row reads one aligned record instead of five arrays;
//  - a guide table over the prefix sums: guide[g] = the slot the search gives for u = g / G (G a
//    power of two), so a row with u in [g / G, (g + 1) / G) searches only between guide[g] and
//    guide[g + 1], which is exact because u * total rounds monotonically in u.
#include "sample_ray_queries.h"

#include <ATen/cuda/CUDAContext.h>
#include <ATen/cuda/CUDAEvent.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cub/block/block_scan.cuh>

#include <vector>

namespace uno {
namespace sampler {
namespace {

constexpr int kScanThreads = 256;     // a block walks its chunk of kCudaChunk rays 256 at a time
constexpr int kOffsetThreads = 512;  // the one block that scans the chunk totals
constexpr int kSampleThreads = 256;
constexpr int64_t kCudaChunk = 2 * kScanThreads;  // 977 blocks for 500k rays (2048: 245)
static_assert(kCudaChunk % kScanThreads == 0, "a chunk is a whole number of block steps");
constexpr int kGuideThreads = 256;
constexpr int64_t kUnsizedRays = int64_t(1) << 22;  // 4.2M rays: tables of <= 400 MB unsized

// One table entry's ray, as the sampling reads it.
template <typename T>
struct alignas(8 * sizeof(T)) RayRecord {
  T origin[3];
  T time;
  T point[3];
  T masks;  // 1 = pos_mask, 2 = neg_mask, summed
};

template <typename T>
struct Records {
  RayRecord<T>* table[2];
};

template <typename T>
__device__ __forceinline__ RayRecord<T> record_of(const RayInputs<T>& in, int64_t r) {
  RayRecord<T> rec;
  for (int c = 0; c < 3; ++c) {
    rec.origin[c] = in.origins[3 * r + c];
    rec.point[c] = in.points[3 * r + c];
  }
  rec.time = in.times[r];
  rec.masks = T((in.pos_mask[r] ? 1 : 0) + (in.neg_mask[r] ? 2 : 0));
  return rec;
}

template <typename T>
__device__ __forceinline__ Segments record_segments(const RayRecord<T>& rec, double delta) {
  const int m = static_cast<int>(rec.masks);
  return segments_of(rec.origin, rec.point, rec.time, m & 1, m & 2, delta);
}

// Pass 1 (kWrite = false) stores each chunk's weighted-ray count and weight sum per table in
// count / weight [tables, num_chunks + 1]. Pass 3 (kWrite = true) reads the chunk offsets pass 2
// left there and writes the compacted tables. Both passes sum a chunk in the same order, each step
// adds exactly the last lane's inclusive sum, and pass 3 clamps to the next chunk's offset (which
// pass 2's tree scan may round below this chunk's end), so the prefix sums never fall and are the
// same on every run.
template <typename scalar_t, bool kWrite>
__global__ void __launch_bounds__(kScanThreads)
    chunk_kernel(RayInputs<scalar_t> in, bool balanced, double delta, int64_t num_chunks,
                 int64_t* count, double* weight, TableOut out, Records<scalar_t> records) {
  using CountScan = cub::BlockScan<int64_t, kScanThreads>;
  using WeightScan = cub::BlockScan<double, kScanThreads>;
  __shared__ typename CountScan::TempStorage count_temp;
  __shared__ typename WeightScan::TempStorage weight_temp;
  __shared__ double step_total;
  const int64_t b = blockIdx.x;
  const int tables = num_tables(balanced);
  const int64_t end = (b + 1) * kCudaChunk < in.num_rays ? (b + 1) * kCudaChunk : in.num_rays;
  int64_t run_count[2] = {0, 0};
  double run_weight[2] = {0.0, 0.0};
  for (int64_t first = b * kCudaChunk; first < end; first += kScanThreads) {
    const int64_t r = first + threadIdx.x;
    const Segments seg = r < end ? ray_segments(in, r, delta) : Segments{0.0, 0.0, 0.0};
#pragma unroll  // keeps the per-table running sums in registers
    for (int t = 0; t < 2; ++t) {
      if (t == tables) break;  // the same for the whole block
      const double w = table_weight(seg, balanced, t);
      const int64_t c = w > 0.0 ? 1 : 0;
      int64_t c_before, c_step;
      CountScan(count_temp).ExclusiveSum(c, c_before, c_step);
      double w_upto;
      WeightScan(weight_temp).InclusiveSum(w, w_upto);
      if (threadIdx.x == kScanThreads - 1) step_total = w_upto;
      __syncthreads();
      if (kWrite && c) {
        const int64_t at = t * (num_chunks + 1) + b;
        const int64_t k = count[at] + run_count[t] + c_before;
        out.ray[t][k] = r;
        records.table[t][k] = record_of(in, r);
        if (out.cum[t] != nullptr) {
          const double upto = weight[at] + (run_weight[t] + w_upto);
          out.cum[t][k] = upto < weight[at + 1] ? upto : weight[at + 1];
        }
      }
      run_count[t] += c_step;
      run_weight[t] += step_total;
      __syncthreads();  // the scans' storage and step_total are reused
    }
  }
  if (!kWrite && threadIdx.x == 0) {
#pragma unroll
    for (int t = 0; t < 2; ++t) {
      if (t == tables) break;
      count[t * (num_chunks + 1) + b] = run_count[t];
      weight[t * (num_chunks + 1) + b] = run_weight[t];
    }
  }
}

// Pass 2: exclusive scans of the chunk totals in place, by one block; entry num_chunks (not read)
// receives the table's size and total weight.
__global__ void __launch_bounds__(kOffsetThreads)
    offsets_kernel(int64_t* count, double* weight, int64_t num_chunks, int tables) {
  using CountScan = cub::BlockScan<int64_t, kOffsetThreads>;
  using WeightScan = cub::BlockScan<double, kOffsetThreads>;
  __shared__ typename CountScan::TempStorage count_temp;
  __shared__ typename WeightScan::TempStorage weight_temp;
  for (int t = 0; t < tables; ++t) {
    int64_t* c = count + t * (num_chunks + 1);
    double* w = weight + t * (num_chunks + 1);
    int64_t run_count = 0;
    double run_weight = 0.0;
    for (int64_t first = 0; first <= num_chunks; first += kOffsetThreads) {
      const int64_t b = first + threadIdx.x;
      const int64_t c_own = b < num_chunks ? c[b] : 0;
      const double w_own = b < num_chunks ? w[b] : 0.0;
      int64_t c_before, c_step;
      double w_before, w_step;
      CountScan(count_temp).ExclusiveSum(c_own, c_before, c_step);
      WeightScan(weight_temp).ExclusiveSum(w_own, w_before, w_step);
      if (b <= num_chunks) {
        c[b] = run_count + c_before;
        w[b] = run_weight + w_before;
      }
      run_count += c_step;
      run_weight += w_step;
      __syncthreads();
    }
  }
}

__device__ __forceinline__ void store_query(float* q, const double* xyz, float t) {
  *reinterpret_cast<float4*>(q) = make_float4(static_cast<float>(xyz[0]),
                                              static_cast<float>(xyz[1]),
                                              static_cast<float>(xyz[2]), t);
}

__device__ __forceinline__ void store_query(double* q, const double* xyz, double t) {
  reinterpret_cast<double2*>(q)[0] = make_double2(xyz[0], xyz[1]);
  reinterpret_cast<double2*>(q)[1] = make_double2(xyz[2], t);
}

// guide[g] = upper_bound(cum, size, (g / bins) * total) for g in [0, bins], bins a power of two.
__global__ void __launch_bounds__(kGuideThreads)
    guide_kernel(const double* cum, const int64_t* size, int64_t bins, int64_t* guide) {
  const int64_t g = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (g > bins) return;
  const int64_t n = *size;
  guide[g] = n == 0 ? 0 : upper_bound(cum, n, (static_cast<double>(g) / bins) * cum[n - 1]);
}

// The slot table_slot(t, u) gives, searching only the guide's interval of u.
__device__ __forceinline__ int64_t guided_slot(const Table& t, const int64_t* guide, int64_t bins,
                                               double u) {
  if (t.cum == nullptr) return table_slot(t, u);
  const int64_t g = static_cast<int64_t>(u * bins);  // exact: bins is a power of two
  const int64_t lo = guide[g], hi = guide[g + 1];
  const int64_t k = hi > lo ? lo + upper_bound(t.cum + lo, hi - lo, table_target(t, u)) : lo;
  return clamp_slot(t, k);
}

// One thread per output row. sizes[k * stride] is table k's size (zero: the op raises afterwards
// and the rows of that table are left unwritten).
template <typename scalar_t>
__global__ void __launch_bounds__(kSampleThreads)
    sample_kernel(Plan plan, Records<scalar_t> records, const int64_t* sizes, int64_t stride,
                  const int64_t* guide, int64_t bins, int64_t n, scalar_t* queries, bool* labels,
                  int64_t* ray_index) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= n) return;
  const int k = row_table(plan, i);
  Table t = plan.table[k];
  t.size = sizes[k * stride];
  if (t.size == 0) return;
  const Draw d = draw(plan, i);
  const int64_t slot = guided_slot(t, guide, bins, d.u_ray);
  const RayRecord<scalar_t> rec = records.table[k][slot];
  const Sample s = place_on(record_segments(rec, plan.delta), rec.origin, rec.point, plan, d);
  store_query(queries + 4 * i, s.xyz, rec.time);
  labels[i] = s.positive;
  ray_index[i] = t.ray[slot];
}

template <typename scalar_t>
std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_cuda(
    const at::Tensor& origins, const at::Tensor& points, const at::Tensor& times,
    const at::Tensor& pos_mask, const at::Tensor& neg_mask, int64_t n_pos, int64_t n_neg,
    double delta, int64_t seed, bool balanced) {
  const auto in = ray_inputs<scalar_t>(origins, points, times, pos_mask, neg_mask);
  const int tables = num_tables(balanced);
  const int64_t num_chunks = chunks(in.num_rays, kCudaChunk), stride = num_chunks + 1;
  const at::cuda::CUDAStream stream = at::cuda::getCurrentCUDAStream();
  const auto long_opts = origins.options().dtype(at::kLong);
  at::Tensor count = at::empty({tables, stride}, long_opts);
  at::Tensor weight = at::empty({tables, stride}, origins.options().dtype(at::kDouble));
  int64_t* c = count.data_ptr<int64_t>();
  double* w = weight.data_ptr<double>();
  if (num_chunks > 0) {
    chunk_kernel<scalar_t, false><<<num_chunks, kScanThreads, 0, stream>>>(
        in, balanced, delta, num_chunks, c, w, TableOut{{nullptr, nullptr}, {nullptr, nullptr}},
        Records<scalar_t>{{nullptr, nullptr}});
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  offsets_kernel<<<1, kOffsetThreads, 0, stream>>>(c, w, num_chunks, tables);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  // The table sizes and totals start for the host now; they are waited for after the sampling
  // is queued.
  at::Tensor sizes = at::empty({tables}, long_opts.device(at::kCPU).pinned_memory(true));
  at::Tensor totals = at::zeros({2}, at::TensorOptions().dtype(at::kDouble).pinned_memory(true));
  for (int t = 0; t < tables; ++t) {
    C10_CUDA_CHECK(cudaMemcpyAsync(sizes.data_ptr<int64_t>() + t, c + t * stride + num_chunks,
                                   sizeof(int64_t), cudaMemcpyDeviceToHost, stream));
    C10_CUDA_CHECK(cudaMemcpyAsync(totals.data_ptr<double>() + t, w + t * stride + num_chunks,
                                   sizeof(double), cudaMemcpyDeviceToHost, stream));
  }
  at::cuda::CUDAEvent sizes_ready;
  sizes_ready.record(stream);
  const auto check_sizes = [&] {
    sizes_ready.synchronize();
    check_tables(sizes.data_ptr<int64_t>(), totals.data_ptr<double>(), balanced, n_pos, n_neg);
  };

  // Tables (and records) with room for every ray, or, for more than kUnsizedRays rays (whose
  // tables would take too much memory), of their sizes after a synchronization.
  const bool sized = in.num_rays > kUnsizedRays;
  if (sized) check_sizes();
  int64_t capacity[2] = {in.num_rays, in.num_rays};
  for (int t = 0; sized && t < tables; ++t) capacity[t] = sizes.data_ptr<int64_t>()[t];
  const Tables tab = make_tables(capacity, balanced, n_pos, delta, seed, origins.options());
  std::vector<at::Tensor> record_storage;
  Records<scalar_t> records{{nullptr, nullptr}};
  for (int t = 0; t < tables; ++t) {
    record_storage.push_back(at::empty({capacity[t], int64_t(sizeof(RayRecord<scalar_t>))},
                                       origins.options().dtype(at::kByte)));
    records.table[t] = reinterpret_cast<RayRecord<scalar_t>*>(record_storage[t].data_ptr());
  }
  if (num_chunks > 0) {
    chunk_kernel<scalar_t, true><<<num_chunks, kScanThreads, 0, stream>>>(
        in, balanced, delta, num_chunks, c, w, tab.out, records);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  // The guide of the table with prefix sums (balanced negatives, or the one unbalanced table).
  const int weighted = balanced ? 1 : 0;
  int64_t bins = 1;
  while (bins < capacity[weighted]) bins *= 2;
  at::Tensor guide = at::empty({bins + 1}, long_opts);
  guide_kernel<<<(bins + kGuideThreads) / kGuideThreads, kGuideThreads, 0, stream>>>(
      tab.out.cum[weighted], c + weighted * stride + num_chunks, bins,
      guide.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  const int64_t n = n_pos + n_neg;
  auto outputs = empty_outputs(origins, n);
  if (n > 0) {
    const int64_t blocks = (n + kSampleThreads - 1) / kSampleThreads;
    sample_kernel<scalar_t><<<blocks, kSampleThreads, 0, stream>>>(
        tab.plan, records, c + num_chunks, stride, guide.data_ptr<int64_t>(), bins, n,
        std::get<0>(outputs).data_ptr<scalar_t>(), std::get<1>(outputs).data_ptr<bool>(),
        std::get<2>(outputs).data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (!sized) check_sizes();
  return outputs;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_ray_queries_cuda(
    const at::Tensor& origins_in, const at::Tensor& points_in, const at::Tensor& times_in,
    const at::Tensor& pos_mask_in, const at::Tensor& neg_mask_in, int64_t n_pos, int64_t n_neg,
    double delta, int64_t seed, c10::string_view mode) {
  const at::Tensor origins = dense(origins_in), points = dense(points_in), times = dense(times_in),
                   pos_mask = dense(pos_mask_in), neg_mask = dense(neg_mask_in);
  const bool balanced = check_args(origins, points, times, pos_mask, neg_mask, n_pos, n_neg,
                                   delta, mode, c10::DeviceType::CUDA);
  const c10::cuda::CUDAGuard guard(origins.device());
  return AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "sample_ray_queries", [&] {
    return sample_cuda<scalar_t>(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta,
                                 seed, balanced);
  });
}

}  // namespace
}  // namespace sampler
}  // namespace uno

TORCH_LIBRARY_IMPL(uno, CUDA, m) {
  m.impl("sample_ray_queries", &uno::sampler::sample_ray_queries_cuda);
}
