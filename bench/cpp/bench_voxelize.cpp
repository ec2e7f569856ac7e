// Microbenchmarks of the voxelize_scatter CPU kernels through torch's dispatcher, at the paper's
// size: 500k LiDAR-like points (range 100 m * u^2) x 128 channels into the 1600 x 1280 BEV grid.
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <benchmark/benchmark.h>

#include <cmath>
#include <optional>
#include <tuple>
#include <vector>

namespace {

constexpr int64_t kPoints = 500000;
constexpr int64_t kChannels = 128;
const std::vector<double> kLower{-100.0, -100.0};
const std::vector<double> kVoxel{0.15625, 0.15625};
const std::vector<int64_t> kShape{1600, 1280};

using ForwardFn = std::tuple<at::Tensor, at::Tensor, at::Tensor>(
    const at::Tensor&, const at::Tensor&, const at::Tensor&, c10::ArrayRef<double>,
    c10::ArrayRef<double>, c10::ArrayRef<int64_t>, int64_t, std::optional<at::ScalarType>);
using BackwardFn = at::Tensor(const at::Tensor&, const at::Tensor&, at::ScalarType);

struct Inputs {
  at::Tensor coords, feats, batch;
};

Inputs lidar_points(at::ScalarType feats_dtype) {
  at::manual_seed(0);
  const at::Tensor range = 100.0 * at::rand({kPoints}).pow(2);
  const at::Tensor azimuth = 2 * M_PI * at::rand({kPoints});
  return {at::stack({range * azimuth.cos(), range * azimuth.sin()}, 1).contiguous(),
          at::randn({kPoints, kChannels}).to(feats_dtype), at::zeros({kPoints}, at::kLong)};
}

auto forward_op() {
  return c10::Dispatcher::singleton()
      .findSchemaOrThrow("uno::voxelize_scatter", "")
      .typed<ForwardFn>();
}

// range(0): 0 = float32 feats and grid, 1 = bfloat16 feats and grid.
at::ScalarType dtype_of(const benchmark::State& state) {
  return state.range(0) == 0 ? at::kFloat : at::kBFloat16;
}

void BM_voxelize_scatter_forward(benchmark::State& state) {
  const Inputs in = lidar_points(dtype_of(state));
  const auto op = forward_op();
  for (auto _ : state) {
    auto out = op.call(in.coords, in.feats, in.batch, kLower, kVoxel, kShape, 1, std::nullopt);
    benchmark::DoNotOptimize(std::get<0>(out).data_ptr());
  }
}

void BM_voxelize_scatter_backward(benchmark::State& state) {
  const at::ScalarType dtype = dtype_of(state);
  const Inputs in = lidar_points(dtype);
  const auto forward = forward_op();
  const at::Tensor cell =
      std::get<2>(forward.call(in.coords, in.feats, in.batch, kLower, kVoxel, kShape, 1,
                               std::nullopt));
  const at::Tensor grad_grid = at::randn({1, kShape[1], kShape[0], kChannels}).to(dtype);
  const auto op = c10::Dispatcher::singleton()
                      .findSchemaOrThrow("uno::voxelize_scatter_backward", "")
                      .typed<BackwardFn>();
  for (auto _ : state) {
    at::Tensor grad = op.call(grad_grid, cell, dtype);
    benchmark::DoNotOptimize(grad.data_ptr());
  }
}

BENCHMARK(BM_voxelize_scatter_forward)->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK(BM_voxelize_scatter_backward)->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond)
    ->UseRealTime();

}  // namespace
