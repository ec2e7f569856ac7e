// Google Benchmark of the sample_ray_queries CPU kernel, called through torch's dispatcher:
// N queries (half positives, half negatives) from R LiDAR-like rays (lengths 2-80 m, half future).
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <benchmark/benchmark.h>

#include <string>

namespace {

using Signature = std::tuple<at::Tensor, at::Tensor, at::Tensor>(
    const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
    int64_t, int64_t, double, int64_t, c10::string_view);

void BM_sample_ray_queries(benchmark::State& state, const std::string& mode) {
  const int64_t num_rays = state.range(0), n = state.range(1);
  at::manual_seed(0);
  const at::Tensor origins = 0.1 * at::randn({num_rays, 3});
  const at::Tensor direction = at::randn({num_rays, 3});
  const at::Tensor length = 2.0 + 78.0 * at::rand({num_rays, 1});
  const at::Tensor points = origins + direction / direction.norm(2, {1}, true) * length;
  const at::Tensor times = 6.0 * at::rand({num_rays}) - 3.0;
  const at::Tensor pos_mask = times > 0;
  const at::Tensor neg_mask = at::ones({num_rays}, at::kBool);
  const auto op = c10::Dispatcher::singleton()
                      .findSchemaOrThrow("uno::sample_ray_queries", "")
                      .typed<Signature>();
  for (auto _ : state) {
    auto out = op.call(origins, points, times, pos_mask, neg_mask, n / 2, n - n / 2, 0.1, 1,
                       mode);
    benchmark::DoNotOptimize(out);
  }
  state.SetItemsProcessed(state.iterations() * n);
}

}  // namespace

BENCHMARK_CAPTURE(BM_sample_ray_queries, balanced, std::string("balanced"))
    ->Args({50'000, 180'000})
    ->Args({500'000, 1'800'000})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK_CAPTURE(BM_sample_ray_queries, unbalanced, std::string("unbalanced"))
    ->Args({500'000, 1'800'000})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
