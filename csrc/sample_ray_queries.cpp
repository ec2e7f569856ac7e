// sample_ray_queries on the CPU: argument checks (shared with CUDA), the three passes that build
// the weight tables, and the sampling loop, threaded with at::parallel_for. See
// sample_ray_queries.h for the contract.
#include "sample_ray_queries.h"

#include <ATen/Parallel.h>
#include <torch/library.h>

#include <limits>
#include <vector>

namespace uno {
namespace sampler {
namespace {

constexpr const char* kOp = "sample_ray_queries";

void check_rays(const at::Tensor& t, const at::Tensor& origins, const char* name, int64_t dim,
                int64_t num_rays) {
  check_same_device(t, origins, kOp, name, "origins");
  check_dim(t, kOp, name, dim);
  check_size(t, kOp, name, 0, num_rays);
  if (dim == 2) check_size(t, kOp, name, 1, 3);
}

// Visits the rays of chunk b in ray order, calling visit(table, ray, weight) for every ray of
// positive weight in each table.
template <typename scalar_t, typename Visit>
void visit_chunk(const RayInputs<scalar_t>& in, int64_t b, bool balanced, double delta,
                 Visit&& visit) {
  const int64_t end = std::min(in.num_rays, (b + 1) * kChunk);
  for (int64_t r = b * kChunk; r < end; ++r) {
    const Segments seg = ray_segments(in, r, delta);
    if (seg.length == 0.0) continue;
    for (int t = 0; t < num_tables(balanced); ++t) {
      const double w = table_weight(seg, balanced, t);
      if (w > 0.0) visit(t, r, w);
    }
  }
}

// Rows drawn together: their table searches run in lockstep and their ray reads are prefetched.
constexpr int64_t kBatch = 64;

// Output rows [i0, i1), all drawn from one table, the same values sample by sample code would give.
template <typename scalar_t>
void sample_batch(const RayInputs<scalar_t>& in, const Plan& plan, int64_t i0, int64_t i1,
                  scalar_t* queries, bool* labels, int64_t* ray_index) {
  const int64_t m = i1 - i0;
  Draw d[kBatch];
  int64_t k[kBatch];
  for (int64_t j = 0; j < m; ++j) d[j] = draw(plan, i0 + j);
  const Table& t = plan.table[row_table(plan, i0)];
  if (t.cum == nullptr) {
    for (int64_t j = 0; j < m; ++j) k[j] = table_slot(t, d[j].u_ray);
  } else {
    double target[kBatch];
    for (int64_t j = 0; j < m; ++j) {
      target[j] = table_target(t, d[j].u_ray);
      k[j] = 0;
    }
    for (int64_t size = t.size; size > 1; size -= size / 2) {
      for (int64_t j = 0; j < m; ++j) k[j] = search_step(t.cum, k[j], size / 2, target[j]);
    }
    for (int64_t j = 0; j < m; ++j) k[j] = clamp_slot(t, search_last(t.cum, k[j], target[j]));
  }
  for (int64_t j = 0; j < m; ++j) {
    const int64_t r = t.ray[k[j]];
    ray_index[i0 + j] = r;
    __builtin_prefetch(in.origins + 3 * r);
    __builtin_prefetch(in.points + 3 * r);
    __builtin_prefetch(in.times + r);
    __builtin_prefetch(in.pos_mask + r);
    __builtin_prefetch(in.neg_mask + r);
  }
  for (int64_t j = 0; j < m; ++j) {
    const int64_t r = ray_index[i0 + j];
    const Sample s = place(in, plan, d[j], r);
    scalar_t* q = queries + 4 * (i0 + j);
    for (int c = 0; c < 3; ++c) q[c] = static_cast<scalar_t>(s.xyz[c]);
    q[3] = in.times[r];
    labels[i0 + j] = s.positive;
  }
}

template <typename scalar_t>
std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_cpu(
    const at::Tensor& origins, const at::Tensor& points, const at::Tensor& times,
    const at::Tensor& pos_mask, const at::Tensor& neg_mask, int64_t n_pos, int64_t n_neg,
    double delta, int64_t seed, bool balanced) {
  const auto in = ray_inputs<scalar_t>(origins, points, times, pos_mask, neg_mask);
  const int tables = num_tables(balanced);
  const int64_t num_chunks = chunks(in.num_rays);

  // Pass 1: per table and chunk, the number of weighted rays and their weight sum.
  std::vector<int64_t> count(tables * (num_chunks + 1), 0);
  std::vector<double> weight(tables * (num_chunks + 1), 0.0);
  at::parallel_for(0, num_chunks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      int64_t chunk_count[2] = {0, 0};
      double chunk_weight[2] = {0.0, 0.0};
      visit_chunk(in, b, balanced, delta, [&](int t, int64_t, double w) {
        chunk_count[t] += 1;
        chunk_weight[t] += w;
      });
      for (int t = 0; t < tables; ++t) {
        count[t * (num_chunks + 1) + b] = chunk_count[t];
        weight[t * (num_chunks + 1) + b] = chunk_weight[t];
      }
    }
  });

  // Pass 2: exclusive scans over the chunks; entry num_chunks holds the table's size and total.
  int64_t sizes[2] = {0, 0};
  for (int t = 0; t < tables; ++t) {
    int64_t* c = count.data() + t * (num_chunks + 1);
    double* w = weight.data() + t * (num_chunks + 1);
    int64_t running_count = 0;
    double running_weight = 0.0;
    for (int64_t b = 0; b <= num_chunks; ++b) {
      const int64_t chunk_count = c[b];
      const double chunk_weight = w[b];
      c[b] = running_count;
      w[b] = running_weight;
      running_count += chunk_count;
      running_weight += chunk_weight;
    }
    sizes[t] = c[num_chunks];
  }

  // Pass 3: the compacted tables.
  const double totals[2] = {weight[num_chunks], tables > 1 ? weight[2 * num_chunks + 1] : 0.0};
  check_tables(sizes, totals, balanced, n_pos, n_neg);
  const Tables tab = make_tables(sizes, balanced, n_pos, delta, seed, origins.options());
  at::parallel_for(0, num_chunks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      int64_t next[2] = {count[b], tables > 1 ? count[num_chunks + 1 + b] : 0};
      const double base[2] = {weight[b], tables > 1 ? weight[num_chunks + 1 + b] : 0.0};
      double local[2] = {0.0, 0.0};
      visit_chunk(in, b, balanced, delta, [&](int t, int64_t r, double w) {
        local[t] += w;
        tab.out.ray[t][next[t]] = r;
        if (tab.out.cum[t] != nullptr) tab.out.cum[t][next[t]] = base[t] + local[t];
        ++next[t];
      });
    }
  });

  // Sampling: every row independent.
  const int64_t n = n_pos + n_neg;
  auto outputs = empty_outputs(origins, n);
  scalar_t* q = std::get<0>(outputs).data_ptr<scalar_t>();
  bool* lab = std::get<1>(outputs).data_ptr<bool>();
  int64_t* ray = std::get<2>(outputs).data_ptr<int64_t>();
  at::parallel_for(0, n, 4096, [&](int64_t i0, int64_t i1) {
    for (int64_t i = i0; i < i1;) {
      // A batch never mixes positive and negative rows, so it draws from one table.
      int64_t end = std::min(i1, i + kBatch);
      if (balanced && i < n_pos) end = std::min(end, n_pos);
      sample_batch(in, tab.plan, i, end, q, lab, ray);
      i = end;
    }
  });
  return outputs;
}

}  // namespace

bool check_args(const at::Tensor& origins, const at::Tensor& points, const at::Tensor& times,
                const at::Tensor& pos_mask, const at::Tensor& neg_mask, int64_t n_pos,
                int64_t n_neg, double delta, c10::string_view mode, c10::DeviceType device) {
  check_device(origins, kOp, "origins", device);
  check_dim(origins, kOp, "origins", 2);
  check_size(origins, kOp, "origins", 1, 3);
  check_dtype(origins, kOp, "origins", {at::kFloat, at::kDouble});
  const int64_t num_rays = origins.size(0);
  check_rays(points, origins, "points", 2, num_rays);
  check_same_dtype(points, origins, kOp, "points", "origins");
  check_rays(times, origins, "times", 1, num_rays);
  check_same_dtype(times, origins, kOp, "times", "origins");
  check_rays(pos_mask, origins, "pos_mask", 1, num_rays);
  check_dtype(pos_mask, kOp, "pos_mask", {at::kBool});
  check_rays(neg_mask, origins, "neg_mask", 1, num_rays);
  check_dtype(neg_mask, kOp, "neg_mask", {at::kBool});
  UNO_CHECK_ARG(n_pos >= 0, kOp, "n_pos", "must be >= 0, got ", n_pos);
  UNO_CHECK_ARG(n_neg >= 0, kOp, "n_neg", "must be >= 0, got ", n_neg);
  // Compared without forming the sum, which may overflow int64.
  TORCH_CHECK(n_pos <= kMaxQueries && n_neg <= kMaxQueries - n_pos, kOp,
              ": arguments 'n_pos' and 'n_neg' must sum to at most ", kMaxQueries,
              " (the queries' bytes must fit in int64), got n_pos = ", n_pos, ", n_neg = ", n_neg);
  check_finite_scalar(delta, kOp, "delta");
  UNO_CHECK_ARG(delta > 0, kOp, "delta", "must be positive, got ", delta);
  const double top = origins.scalar_type() == at::kFloat
                         ? static_cast<double>(std::numeric_limits<float>::max())
                         : std::numeric_limits<double>::max();
  UNO_CHECK_ARG(delta <= top, kOp, "delta", "must lie in the range of the points' dtype ",
                origins.scalar_type(), " (", top, "), got ", delta);
  UNO_CHECK_ARG(mode == "balanced" || mode == "unbalanced", kOp, "mode",
                "must be \"balanced\" or \"unbalanced\", got \"", std::string(mode), "\"");
  return mode == "balanced";
}

void check_tables(const int64_t* sizes, const double* totals, bool balanced, int64_t n_pos,
                  int64_t n_neg) {
  // Each length is finite but their sum may not be, and u * inf would not pick rays fairly.
  if (balanced) {
    UNO_CHECK_ARG(n_pos == 0 || sizes[0] > 0, kOp, "pos_mask",
                  "selects no eligible ray (finite, of non-zero length) but n_pos = ", n_pos);
    UNO_CHECK_ARG(n_neg == 0 || sizes[1] > 0, kOp, "neg_mask",
                  "selects no eligible ray (finite, of non-zero length) but n_neg = ", n_neg);
    UNO_CHECK_ARG(n_neg == 0 || is_finite(totals[1]), kOp, "points",
                  "gives the negative-eligible rays a total length |points - origins| beyond "
                  "float64 (", totals[1], " m)");
  } else {
    TORCH_CHECK(n_pos + n_neg == 0 || sizes[0] > 0, kOp,
                ": arguments 'pos_mask' and 'neg_mask' select no eligible ray (finite, of "
                "non-zero length) but n_pos + n_neg = ",
                n_pos + n_neg);
    TORCH_CHECK(n_pos + n_neg == 0 || is_finite(totals[0]), kOp,
                ": arguments 'points' and 'delta' give the eligible segments a total length "
                "beyond float64 (", totals[0], " m)");
  }
}

Tables make_tables(const int64_t* capacity, bool balanced, int64_t n_pos, double delta,
                   int64_t seed, const at::TensorOptions& options) {
  Tables tab{{}, {{nullptr, nullptr}, {nullptr, nullptr}}, Plan{}};
  for (int t = 0; t < num_tables(balanced); ++t) {
    const bool unit = unit_weights(balanced, t);
    tab.storage.push_back(at::empty({capacity[t]}, options.dtype(at::kLong)));
    tab.storage.push_back(at::empty({unit ? 0 : capacity[t]}, options.dtype(at::kDouble)));
    tab.out.ray[t] = tab.storage[2 * t].data_ptr<int64_t>();
    tab.out.cum[t] = unit ? nullptr : tab.storage[2 * t + 1].data_ptr<double>();
    tab.plan.table[t] = Table{tab.out.ray[t], tab.out.cum[t], capacity[t]};
  }
  tab.plan.n_pos = n_pos;
  tab.plan.delta = delta;
  tab.plan.key[0] = static_cast<uint32_t>(static_cast<uint64_t>(seed));
  tab.plan.key[1] = static_cast<uint32_t>(static_cast<uint64_t>(seed) >> 32);
  tab.plan.balanced = balanced;
  return tab;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_outputs(const at::Tensor& origins,
                                                             int64_t n) {
  return {at::empty({n, 4}, origins.options()), at::empty({n}, origins.options().dtype(at::kBool)),
          at::empty({n}, origins.options().dtype(at::kLong))};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_ray_queries_cpu(
    const at::Tensor& origins_in, const at::Tensor& points_in, const at::Tensor& times_in,
    const at::Tensor& pos_mask_in, const at::Tensor& neg_mask_in, int64_t n_pos, int64_t n_neg,
    double delta, int64_t seed, c10::string_view mode) {
  const at::Tensor origins = dense(origins_in), points = dense(points_in), times = dense(times_in),
                   pos_mask = dense(pos_mask_in), neg_mask = dense(neg_mask_in);
  const bool balanced = check_args(origins, points, times, pos_mask, neg_mask, n_pos, n_neg,
                                   delta, mode, c10::DeviceType::CPU);
  return AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), kOp, [&] {
    return sample_cpu<scalar_t>(origins, points, times, pos_mask, neg_mask, n_pos, n_neg, delta,
                                seed, balanced);
  });
}

}  // namespace sampler
}  // namespace uno

TORCH_LIBRARY_IMPL(uno, CPU, m) {
  m.impl("sample_ray_queries", &uno::sampler::sample_ray_queries_cpu);
}
