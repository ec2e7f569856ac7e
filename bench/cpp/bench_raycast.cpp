// CPU microbenchmarks of grid_raycast_first_hit and grid_raycast_visibility through the dispatcher:
// LiDAR-like rays (as tests/test_raycast.py::make_inputs(lidar=True) builds them) through
// 400 x 400 x 16 cells of 0.2 x 0.2 x 0.25 m. Args: rays, torch intra-op threads.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <benchmark/benchmark.h>

#include <cmath>
#include <limits>
#include <vector>

namespace {

const std::vector<double> kLower{-40.0, -40.0, -1.0};
const std::vector<double> kVoxel{0.2, 0.2, 0.25};
const std::vector<int64_t> kShape{400, 400, 16};

struct Rays {
  at::Tensor origins, ends;  // [R, 3] float32, metres
};

// A sensor 1.8 m above the ground; azimuth uniform, elevation in [-25, 10] degrees; each ray
// ends at the ground or at a return 2-70 m away, whichever is nearer.
Rays lidar_rays(int64_t n) {
  at::manual_seed(0);
  const auto f64 = at::TensorOptions().dtype(at::kDouble);
  at::Tensor origins = at::tensor({0.0, 0.0, 1.8}, f64) + 0.05 * at::randn({n, 3}, f64);
  at::Tensor azimuth = 2 * M_PI * at::rand({n}, f64);
  at::Tensor elevation = (-25.0 + 35.0 * at::rand({n}, f64)) * (M_PI / 180.0);
  at::Tensor direction = at::stack(
      {elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin()}, 1);
  at::Tensor to_ground = at::where(elevation < 0, origins.select(1, 2) / -elevation.sin(),
                                   std::numeric_limits<double>::infinity());
  at::Tensor distance = at::minimum(to_ground, 2.0 + 68.0 * at::rand({n}, f64));
  at::Tensor ends = origins + distance.unsqueeze(1) * direction;
  return {origins.to(at::kFloat).contiguous(), ends.to(at::kFloat).contiguous()};
}

void BM_grid_raycast_first_hit(benchmark::State& state) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("uno::grid_raycast_first_hit", "")
                       .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                         c10::ArrayRef<double>, c10::ArrayRef<double>)>();
  at::set_num_threads(static_cast<int>(state.range(1)));
  const Rays rays = lidar_rays(state.range(0));
  at::Tensor occupancy = at::rand({kShape[2], kShape[1], kShape[0]}) < 0.001;
  occupancy.select(0, 4).fill_(true);  // the ground: the layer holding z = 0
  for (auto _ : state) {
    benchmark::DoNotOptimize(op.call(rays.origins, rays.ends, occupancy, kLower, kVoxel));
  }
  state.SetItemsProcessed(state.iterations() * state.range(0));  // rays/s
}

void BM_grid_raycast_visibility(benchmark::State& state) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("uno::grid_raycast_visibility", "")
                       .typed<at::Tensor(const at::Tensor&, const at::Tensor&,
                                         c10::ArrayRef<double>, c10::ArrayRef<double>,
                                         c10::ArrayRef<int64_t>)>();
  at::set_num_threads(static_cast<int>(state.range(1)));
  const Rays rays = lidar_rays(state.range(0));
  for (auto _ : state) {
    benchmark::DoNotOptimize(op.call(rays.origins, rays.ends, kLower, kVoxel, kShape));
  }
  state.SetItemsProcessed(state.iterations() * state.range(0));  // rays/s
}

}  // namespace

BENCHMARK(BM_grid_raycast_first_hit)
    ->Args({100000, 1})
    ->Args({100000, 2})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
BENCHMARK(BM_grid_raycast_visibility)
    ->Args({100000, 1})
    ->Args({100000, 2})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();
