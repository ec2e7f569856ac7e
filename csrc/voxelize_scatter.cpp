// voxelize_scatter on the CPU: argument checks shared with the CUDA file, and a counting sort of
// the points by cell that makes the parallel loop over cells race-free and deterministic: each
// cell sums its points in point order and writes its row once (zeros for empty cells).
#include "voxelize_scatter.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cstring>
#include <limits>

namespace uno {
namespace {

constexpr const char* kOp = "voxelize_scatter";
constexpr const char* kBackwardOp = "voxelize_scatter_backward";

void check_feature_dtype(at::ScalarType s, const char* op, const char* name) {
  const bool ok = s == at::kFloat || s == at::kDouble || s == at::kBFloat16 || s == at::kHalf;
  UNO_CHECK_ARG(ok, op, name, "must be float32, float64, bfloat16 or float16, got ", s);
}

}  // namespace

VoxelGrid voxelize_scatter_check(const at::Tensor& coords, const at::Tensor& feats,
                                 const at::Tensor& batch, c10::ArrayRef<double> lower,
                                 c10::ArrayRef<double> voxel_size, c10::ArrayRef<int64_t> shape,
                                 int64_t batch_size, at::ScalarType out_dtype,
                                 c10::DeviceType device_type) {
  const int64_t dims = static_cast<int64_t>(shape.size());
  UNO_CHECK_ARG(dims == 2 || dims == 3, kOp, "shape", "must have 2 or 3 entries, got ", shape);
  check_positive_list(shape, kOp, "shape", dims);
  check_finite_list(lower, kOp, "lower", dims);
  check_positive_list(voxel_size, kOp, "voxel_size", dims);
  UNO_CHECK_ARG(batch_size > 0, kOp, "batch_size", "must be positive, got ", batch_size);

  check_device(coords, kOp, "coords", device_type);
  check_dim(coords, kOp, "coords", 2);
  check_size(coords, kOp, "coords", 1, dims);
  check_dtype(coords, kOp, "coords", {at::kFloat, at::kDouble});
  const int64_t n = coords.size(0);

  check_same_device(feats, coords, kOp, "feats", "coords");
  check_dim(feats, kOp, "feats", 2);
  check_size(feats, kOp, "feats", 0, n);
  UNO_CHECK_ARG(feats.size(1) > 0, kOp, "feats", "must have at least one channel, got shape ",
                feats.sizes());
  check_feature_dtype(feats.scalar_type(), kOp, "feats");

  check_same_device(batch, coords, kOp, "batch", "coords");
  check_dim(batch, kOp, "batch", 1);
  check_size(batch, kOp, "batch", 0, n);
  check_dtype(batch, kOp, "batch", {at::kLong});

  check_feature_dtype(out_dtype, kOp, "out_dtype");

  VoxelGrid g{};
  g.dims = static_cast<int>(dims);
  g.batch_size = batch_size;
  // Products in double first: a grid whose element count overflows int64 is refused, not wrapped.
  double elements = static_cast<double>(batch_size) * static_cast<double>(feats.size(1));
  for (int64_t d = 0; d < dims; ++d) {
    g.lower[d] = lower[d];
    g.voxel[d] = voxel_size[d];
    g.shape[d] = shape[d];
    elements *= static_cast<double>(shape[d]);
  }
  UNO_CHECK_ARG(elements < 0x1p62, kOp, "shape", "gives a grid too large to index, got ", shape,
                " with batch_size ", batch_size, " and ", feats.size(1), " channels");
  g.num_cells = batch_size;
  for (int64_t d = 0; d < dims; ++d) g.num_cells *= shape[d];
  return g;
}

void voxelize_scatter_backward_check(const at::Tensor& grad_grid, const at::Tensor& cell,
                                     at::ScalarType feats_dtype, c10::DeviceType device_type) {
  check_device(grad_grid, kBackwardOp, "grad_grid", device_type);
  UNO_CHECK_ARG(grad_grid.dim() == 4 || grad_grid.dim() == 5, kBackwardOp, "grad_grid",
                "must have 4 or 5 dimensions [B, (nz,) ny, nx, C], got shape ", grad_grid.sizes());
  check_feature_dtype(grad_grid.scalar_type(), kBackwardOp, "grad_grid");
  check_same_device(cell, grad_grid, kBackwardOp, "cell", "grad_grid");
  check_dim(cell, kBackwardOp, "cell", 1);
  check_dtype(cell, kBackwardOp, "cell", {at::kLong});
  check_feature_dtype(feats_dtype, kBackwardOp, "feats_dtype");
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> voxelize_scatter_outputs(
    const VoxelGrid& g, const at::Tensor& feats, at::ScalarType out_dtype) {
  std::vector<int64_t> sizes{g.batch_size};
  for (int d = g.dims - 1; d >= 0; --d) sizes.push_back(g.shape[d]);
  at::Tensor count = at::empty(sizes, feats.options().dtype(at::kInt));
  sizes.push_back(feats.size(1));
  return {at::empty(sizes, feats.options().dtype(out_dtype)), count,
          at::empty({feats.size(0)}, feats.options().dtype(at::kLong))};
}

namespace {

// Points per parallel task for the cheap per-point passes.
constexpr int64_t kPointGrain = 4096;

template <typename coord_t>
void compute_cells(const coord_t* coords, const int64_t* batch, int64_t n, const VoxelGrid& g,
                   int64_t* cell) {
  at::parallel_for(0, n, kPointGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) cell[i] = voxel_cell(coords + i * g.dims, batch[i], g);
  });
}

// Counting sort of the kept points by cell. Fills count [M] and returns the point order [kept]
// and seg_end [M], the end of each cell's run in that order (its run starts at seg_end - count).
// The passes are serial: each touches N or M small entries, little next to the grid pass, and
// serial placement keeps each cell's points in increasing index order whatever the thread count.
std::pair<at::Tensor, at::Tensor> sort_points_by_cell(const int64_t* cell, int64_t n,
                                                      int64_t num_cells, int32_t* count) {
  std::memset(count, 0, sizeof(int32_t) * num_cells);
  int64_t kept = 0;
  for (int64_t i = 0; i < n; ++i) {
    if (cell[i] >= 0) {
      ++count[cell[i]];
      ++kept;
    }
  }
  at::Tensor seg_end = at::empty({num_cells}, at::kLong);
  int64_t* next = seg_end.data_ptr<int64_t>();
  int64_t running = 0;
  for (int64_t m = 0; m < num_cells; ++m) {
    next[m] = running;
    running += count[m];
  }
  at::Tensor order = at::empty({kept}, at::kLong);
  int64_t* order_p = order.data_ptr<int64_t>();
  for (int64_t i = 0; i < n; ++i) {
    if (cell[i] >= 0) order_p[next[cell[i]]++] = i;
  }
  return {order, seg_end};
}

template <typename in_t, typename out_t>
void sum_cells(const in_t* feats, int64_t channels, const int64_t* order, const int64_t* seg_end,
               const int32_t* count, int64_t num_cells, out_t* grid) {
  using acc_t = acc_type<in_t>;
  const int64_t grain = std::max<int64_t>(1, 16384 / channels);
  at::parallel_for(0, num_cells, grain, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc(channels);
    for (int64_t m = begin; m < end; ++m) {
      out_t* row = grid + m * channels;
      const int64_t k = count[m];
      if (k == 0) {
        std::memset(static_cast<void*>(row), 0, sizeof(out_t) * channels);  // 0.0 is all-zero bits
        continue;
      }
      const int64_t* points = order + seg_end[m] - k;
      const in_t* first = feats + points[0] * channels;
      for (int64_t c = 0; c < channels; ++c) acc[c] = static_cast<acc_t>(first[c]);
      for (int64_t j = 1; j < k; ++j) {
        const in_t* f = feats + points[j] * channels;
        for (int64_t c = 0; c < channels; ++c) acc[c] += static_cast<acc_t>(f[c]);
      }
      for (int64_t c = 0; c < channels; ++c) row[c] = convert_value<out_t>(acc[c]);
    }
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> voxelize_scatter_cpu(
    const at::Tensor& coords_in, const at::Tensor& feats_in, const at::Tensor& batch_in,
    c10::ArrayRef<double> lower, c10::ArrayRef<double> voxel_size, c10::ArrayRef<int64_t> shape,
    int64_t batch_size, std::optional<at::ScalarType> out_dtype) {
  const at::Tensor coords = dense(coords_in), feats = dense(feats_in), batch = dense(batch_in);
  const at::ScalarType out_type = out_dtype.value_or(feats.scalar_type());
  const VoxelGrid g = voxelize_scatter_check(coords, feats, batch, lower, voxel_size, shape,
                                             batch_size, out_type, c10::DeviceType::CPU);
  const int64_t n = coords.size(0);
  const int64_t channels = feats.size(1);
  at::Tensor grid, count, cell;
  std::tie(grid, count, cell) = voxelize_scatter_outputs(g, feats, out_type);

  AT_DISPATCH_FLOATING_TYPES(coords.scalar_type(), "voxelize_scatter_cells", [&] {
    compute_cells(coords.data_ptr<scalar_t>(), batch.data_ptr<int64_t>(), n, g,
                  cell.data_ptr<int64_t>());
  });
  at::Tensor order, seg_end;
  std::tie(order, seg_end) =
      sort_points_by_cell(cell.data_ptr<int64_t>(), n, g.num_cells, count.data_ptr<int32_t>());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, feats.scalar_type(),
                                  "voxelize_scatter_feats", [&] {
    using in_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, out_type, "voxelize_scatter_out",
                                    [&] {
      sum_cells<in_t, scalar_t>(feats.data_ptr<in_t>(), channels, order.data_ptr<int64_t>(),
                                seg_end.data_ptr<int64_t>(), count.data_ptr<int32_t>(),
                                g.num_cells, grid.data_ptr<scalar_t>());
    });
  });
  return {grid, count, cell};
}

at::Tensor voxelize_scatter_backward_cpu(const at::Tensor& grad_grid_in,
                                         const at::Tensor& cell_in, at::ScalarType feats_dtype) {
  const at::Tensor grad_grid = dense(grad_grid_in), cell = dense(cell_in);
  voxelize_scatter_backward_check(grad_grid, cell, feats_dtype, c10::DeviceType::CPU);
  const int64_t n = cell.size(0);
  const int64_t channels = grad_grid.size(-1);
  const int64_t num_cells = channels > 0 ? grad_grid.numel() / channels : 0;
  at::Tensor grad_feats = at::empty({n, channels}, grad_grid.options().dtype(feats_dtype));
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, grad_grid.scalar_type(),
                                  "voxelize_scatter_backward_grad", [&] {
    using grad_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, feats_dtype,
                                    "voxelize_scatter_backward_feats", [&] {
      const grad_t* src = grad_grid.data_ptr<grad_t>();
      const int64_t* cell_p = cell.data_ptr<int64_t>();
      scalar_t* dst = grad_feats.data_ptr<scalar_t>();
      const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(channels, 1));
      at::parallel_for(0, n, grain, [&](int64_t begin, int64_t end) {
        for (int64_t i = begin; i < end; ++i) {
          const int64_t m = cell_p[i];
          scalar_t* row = dst + i * channels;
          if (m < 0 || m >= num_cells) {
            std::memset(static_cast<void*>(row), 0, sizeof(scalar_t) * channels);
            continue;
          }
          const grad_t* g = src + m * channels;
          for (int64_t c = 0; c < channels; ++c) row[c] = convert_value<scalar_t>(g[c]);
        }
      });
    });
  });
  return grad_feats;
}

}  // namespace

TORCH_LIBRARY_IMPL(uno, CPU, m) {
  m.impl("voxelize_scatter", &voxelize_scatter_cpu);
  m.impl("voxelize_scatter_backward", &voxelize_scatter_backward_cpu);
}

}  // namespace uno
