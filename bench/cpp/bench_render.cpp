// Google Benchmark of the render_depth CPU kernels through torch's dispatcher (no Python), at the
// paper's 2000 samples per ray. Arguments: rays, intra-op threads.
// Run: build/dev/bench/bench_render --benchmark_min_time=0.01
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <benchmark/benchmark.h>

namespace {

constexpr int64_t kSamples = 2000;
constexpr double kStep = 0.1;

using RenderFn = at::Tensor(const at::Tensor&, double, c10::string_view, double);
using BackwardFn = at::Tensor(const at::Tensor&, const at::Tensor&, double, c10::string_view);

// Like tests/test_render.py's render_inputs: mostly free space, one surface bump per ray.
at::Tensor occupancy(int64_t rays) {
  at::manual_seed(0);
  const at::Tensor i = at::arange(kSamples, at::kFloat);
  const at::Tensor surface = at::rand({rays, 1}) * kSamples;
  const at::Tensor width = 1 + 4 * at::rand({rays, 1});
  at::Tensor logits = at::randn({rays, kSamples}).mul_(1.5).sub_(4);
  logits.add_((i - surface).div_(width).square_().neg_().exp_().mul_(10));
  return logits.sigmoid_();
}

void forward(benchmark::State& state, const char* mode) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("uno::render_depth", "")
                       .typed<RenderFn>();
  at::set_num_threads(static_cast<int>(state.range(1)));
  const at::Tensor occ = occupancy(state.range(0));
  for (auto _ : state) benchmark::DoNotOptimize(op.call(occ, kStep, mode, 0.5));
  state.SetBytesProcessed(state.iterations() * occ.nbytes());
}

void backward(benchmark::State& state, const char* mode) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("uno::render_depth_backward", "")
                       .typed<BackwardFn>();
  at::set_num_threads(static_cast<int>(state.range(1)));
  const at::Tensor occ = occupancy(state.range(0));
  const at::Tensor grad = std::string(mode) == "expected" ? at::randn({occ.size(0)})
                                                          : at::randn_like(occ);
  for (auto _ : state) benchmark::DoNotOptimize(op.call(grad, occ, kStep, mode));
  state.SetBytesProcessed(state.iterations() * (2 * occ.nbytes() + grad.nbytes()));
}

void BM_threshold(benchmark::State& state) { forward(state, "threshold"); }
void BM_expected(benchmark::State& state) { forward(state, "expected"); }
void BM_expected_backward(benchmark::State& state) { backward(state, "expected"); }
void BM_free_space(benchmark::State& state) { forward(state, "free_space"); }
void BM_free_space_backward(benchmark::State& state) { backward(state, "free_space"); }

void sizes(benchmark::internal::Benchmark* b) {
  b->ArgNames({"rays", "threads"})->Unit(benchmark::kMillisecond)->UseRealTime();
  for (int64_t rays : {10000, 100000}) b->Args({rays, 1})->Args({rays, 2});
}

}  // namespace

BENCHMARK(BM_threshold)->Apply(sizes);
BENCHMARK(BM_expected)->Apply(sizes);
BENCHMARK(BM_expected_backward)->Apply(sizes);
BENCHMARK(BM_free_space)->Apply(sizes);
BENCHMARK(BM_free_space_backward)->Apply(sizes);
