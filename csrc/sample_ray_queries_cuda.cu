// sample_ray_queries on CUDA: the same three table passes and per-row math as the CPU kernel
// (sample_ray_queries.h), one block per chunk of rays and one thread per output row. See the
// header for the contract.
#include "sample_ray_queries.h"

#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cub/block/block_scan.cuh>

namespace uno {
namespace sampler {
namespace {

constexpr int kScanThreads = 256;     // a block walks its chunk of kCudaChunk rays 256 at a time
constexpr int kOffsetThreads = 512;  // the one block that scans the chunk totals
constexpr int kSampleThreads = 256;
constexpr int64_t kCudaChunk = 2 * kScanThreads;  // 977 blocks for 500k rays (2048: 245)
static_assert(kCudaChunk % kScanThreads == 0, "a chunk is a whole number of block steps");

// Pass 1 (kWrite = false) stores each chunk's weighted-ray count and weight sum per table in
// count / weight [tables, num_chunks + 1]. Pass 3 (kWrite = true) reads the chunk offsets pass 2
// left there and writes the compacted tables. Both passes sum a chunk in the same order, each step
// adds exactly the last lane's inclusive sum, and pass 3 clamps to the next chunk's offset (which
// pass 2's tree scan may round below this chunk's end), so the prefix sums never fall and are the
// same on every run.
template <typename scalar_t, bool kWrite>
__global__ void __launch_bounds__(kScanThreads)
    chunk_kernel(RayInputs<scalar_t> in, bool balanced, double delta, int64_t num_chunks,
                 int64_t* count, double* weight, TableOut out) {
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

// Pass 2: exclusive scans of the chunk totals in place, by one block; entry num_chunks (zero on
// entry) receives the table's size and total weight.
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
      const int64_t c_own = b <= num_chunks ? c[b] : 0;
      const double w_own = b <= num_chunks ? w[b] : 0.0;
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

template <typename scalar_t>
__global__ void __launch_bounds__(kSampleThreads)
    sample_kernel(RayInputs<scalar_t> in, Plan plan, int64_t n, scalar_t* queries, bool* labels,
                  int64_t* ray_index) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= n) return;
  const Draw d = draw(plan, i);
  const Table t = row_table(plan, i) == 0 ? plan.table[0] : plan.table[1];
  const int64_t r = t.ray[table_slot(t, d.u_ray)];
  const Sample s = place(in, plan, d, r);
  store_query(queries + 4 * i, s.xyz, in.times[r]);
  labels[i] = s.positive;
  ray_index[i] = r;
}

template <typename scalar_t>
std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_cuda(
    const at::Tensor& origins, const at::Tensor& points, const at::Tensor& times,
    const at::Tensor& pos_mask, const at::Tensor& neg_mask, int64_t n_pos, int64_t n_neg,
    double delta, int64_t seed, bool balanced) {
  const auto in = ray_inputs<scalar_t>(origins, points, times, pos_mask, neg_mask);
  const int tables = num_tables(balanced);
  const int64_t num_chunks = chunks(in.num_rays, kCudaChunk);
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const auto long_opts = origins.options().dtype(at::kLong);
  const auto double_opts = origins.options().dtype(at::kDouble);
  at::Tensor count = at::zeros({tables, num_chunks + 1}, long_opts);
  at::Tensor weight = at::zeros({tables, num_chunks + 1}, double_opts);
  if (num_chunks > 0) {
    chunk_kernel<scalar_t, false><<<num_chunks, kScanThreads, 0, stream>>>(
        in, balanced, delta, num_chunks, count.data_ptr<int64_t>(), weight.data_ptr<double>(),
        TableOut{{nullptr, nullptr}, {nullptr, nullptr}});
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  offsets_kernel<<<1, kOffsetThreads, 0, stream>>>(count.data_ptr<int64_t>(),
                                                   weight.data_ptr<double>(), num_chunks, tables);
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  // The table sizes come to the host (a synchronization): they size the tables and decide
  // whether a mask selected no ray.
  const at::Tensor sizes = count.select(1, num_chunks).cpu().contiguous();
  const Tables tab = make_tables(sizes.data_ptr<int64_t>(), balanced, n_pos, n_neg, delta, seed,
                                 origins.options());
  if (num_chunks > 0) {
    chunk_kernel<scalar_t, true><<<num_chunks, kScanThreads, 0, stream>>>(
        in, balanced, delta, num_chunks, count.data_ptr<int64_t>(), weight.data_ptr<double>(),
        tab.out);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }

  const int64_t n = n_pos + n_neg;
  auto outputs = empty_outputs(origins, n);
  if (n > 0) {
    const int64_t blocks = (n + kSampleThreads - 1) / kSampleThreads;
    sample_kernel<scalar_t><<<blocks, kSampleThreads, 0, stream>>>(
        in, tab.plan, n, std::get<0>(outputs).data_ptr<scalar_t>(),
        std::get<1>(outputs).data_ptr<bool>(), std::get<2>(outputs).data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return outputs;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_ray_queries_cuda(
    const at::Tensor& origins, const at::Tensor& points, const at::Tensor& times,
    const at::Tensor& pos_mask, const at::Tensor& neg_mask, int64_t n_pos, int64_t n_neg,
    double delta, int64_t seed, c10::string_view mode) {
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
