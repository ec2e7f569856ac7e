// Google Benchmark of the deformable_gather CPU kernels through torch's dispatcher, without Python:
// the implicit decoder's gather (Q queries x 128 channels from a 320 x 400 map, K = 1, float32;
// Q = 1.8M at paper scale) and one level of multi-scale deformable attention
// (8 heads x 16 channels on 320 x 400, 4 weighted points, 168k queries).
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <benchmark/benchmark.h>

#include <array>
#include <optional>
#include <tuple>

namespace {

using Forward = at::Tensor(const at::Tensor&, const at::Tensor&, const std::optional<at::Tensor>&);
using Backward = std::tuple<at::Tensor, at::Tensor, at::Tensor>(
    const at::Tensor&, const at::Tensor&, const at::Tensor&, const std::optional<at::Tensor>&,
    std::array<bool, 3>);

struct Inputs {
  at::Tensor value, loc, grad_out;
  std::optional<at::Tensor> weight;
};

// value ~ N(0, 1) [B, H, W, C]; loc uniform over the map [B, Q, K, 2]; weight uniform or none.
Inputs make_inputs(int64_t B, int64_t H, int64_t W, int64_t C, int64_t Q, int64_t K,
                   bool weighted) {
  at::manual_seed(0);
  Inputs in;
  in.value = at::randn({B, H, W, C});
  in.loc = at::rand({B, Q, K, 2}) * at::tensor({double(W), double(H)}).to(at::kFloat);
  if (weighted) in.weight = at::rand({B, Q, K});
  in.grad_out = at::randn({B, Q, C});
  return in;
}

auto forward_op() {
  return c10::Dispatcher::singleton()
      .findSchemaOrThrow("uno::deformable_gather", "")
      .typed<Forward>();
}

auto backward_op() {
  return c10::Dispatcher::singleton()
      .findSchemaOrThrow("uno::deformable_gather_backward", "")
      .typed<Backward>();
}

Inputs inputs_for(const benchmark::State& state) {
  if (state.range(1) == 0) return make_inputs(1, 320, 400, 128, state.range(0), 1, false);
  return make_inputs(8, 320, 400, 16, state.range(0), 4, true);
}

void BM_deformable_gather_forward(benchmark::State& state) {
  const Inputs in = inputs_for(state);
  auto op = forward_op();
  for (auto _ : state) benchmark::DoNotOptimize(op.call(in.value, in.loc, in.weight));
}

void BM_deformable_gather_backward(benchmark::State& state) {
  const Inputs in = inputs_for(state);
  auto op = backward_op();
  const std::array<bool, 3> all{true, true, in.weight.has_value()};
  for (auto _ : state)
    benchmark::DoNotOptimize(op.call(in.grad_out, in.value, in.loc, in.weight, all));
}

// Args: (queries, shape) with shape 0 = decoder, 1 = one attention level.
void sizes(benchmark::internal::Benchmark* b) {
  b->Args({180000, 0})->Args({1800000, 0})->Args({168000, 1});
  b->ArgNames({"queries", "msda"})->Unit(benchmark::kMillisecond)->UseRealTime();
}

BENCHMARK(BM_deformable_gather_forward)->Apply(sizes);
BENCHMARK(BM_deformable_gather_backward)->Apply(sizes);

}  // namespace
