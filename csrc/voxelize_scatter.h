// voxelize_scatter: sum per-point features into a dense 2D (BEV) or 3D grid.
//
// Args:
//   coords      [N, D] float32|float64  point positions in metres, (x, y[, z]) order, D = 2 or 3
//   feats       [N, C] float32|float64|bfloat16|float16, C >= 1
//   batch       [N] int64               batch item of each point
//   lower       D floats                grid's lower corner in metres, (x, y[, z])
//   voxel_size  D floats > 0            cell edge lengths in metres, (x, y[, z])
//   shape       D ints > 0              cells per axis (nx, ny[, nz])
//   batch_size  B > 0
//   out_dtype   grid dtype (default: feats' dtype)
//   Tensors of any strides (common.h's dense): a non-contiguous one is read through a copy.
// Returns:
//   grid   [B, (nz,) ny, nx, C] out_dtype  sum of the features of the points in each cell,
//          accumulated in float32 (float64 when feats are float64) whatever out_dtype is
//   count  [B, (nz,) ny, nx] int32         points per cell
//   cell   [N] int64                       flat index of (b, [iz,] iy, ix) in the grid without C,
//                                          -1 for dropped points
// A point's cell is i_d = floor((double(coord_d) - lower_d) / voxel_d), in float64 so that the
// kernels and the reference agree on points exactly on a border. Cells are half-open: points with
// i_d outside [0, shape_d), non-finite coordinates or a batch outside [0, B) are dropped.
//
// voxelize_scatter_backward(grad_grid [B, (nz,) ny, nx, C], cell [N], feats_dtype) -> [N, C]:
// each point's gradient is its cell's row of grad_grid (zeros for cells outside [0, grid cells)).
#pragma once

#include <ATen/ATen.h>

#include <cmath>
#include <cstdint>
#include <type_traits>

#include "common.h"

namespace uno {

// The grid spec, passed by value to the CPU loop and the CUDA kernels.
struct VoxelGrid {
  int dims;           // D = 2 or 3
  double lower[3];    // metres, (x, y, z)
  double voxel[3];    // metres, (x, y, z)
  int64_t shape[3];   // cells, (x, y, z)
  int64_t batch_size;
  int64_t num_cells;  // B * prod(shape): rows of the grid viewed as [num_cells, C]
};

// Accumulator of a sum of feats of type T: float32 unless the feats are float64.
template <typename T>
using acc_type = std::conditional_t<std::is_same_v<T, double>, double, float>;

// The flat cell of one point (coordinates xyz[0..D)), or -1 when it is dropped. The comparisons
// are written so that NaN and +-inf fail them, which drops non-finite coordinates.
template <typename coord_t>
UNO_HD int64_t voxel_cell(const coord_t* xyz, int64_t b, const VoxelGrid& g) {
  if (!(b >= 0 && b < g.batch_size)) return -1;
  int64_t cell = b;
  for (int d = g.dims - 1; d >= 0; --d) {
    const double i = floor((static_cast<double>(xyz[d]) - g.lower[d]) / g.voxel[d]);
    if (!(i >= 0.0 && i < static_cast<double>(g.shape[d]))) return -1;
    cell = cell * g.shape[d] + static_cast<int64_t>(i);
  }
  return cell;
}

// Converts one value between feature dtypes through float, or double when either side is double.
template <typename To, typename From>
UNO_HD To convert_value(From x) {
  using wide_t = std::conditional_t<std::is_same_v<To, double> || std::is_same_v<From, double>,
                                    double, float>;
  return static_cast<To>(static_cast<wide_t>(x));
}

// Checks the forward op's arguments (errors name the argument; all tensors on a device of
// `device_type`) and returns the grid spec.
VoxelGrid voxelize_scatter_check(const at::Tensor& coords, const at::Tensor& feats,
                                 const at::Tensor& batch, c10::ArrayRef<double> lower,
                                 c10::ArrayRef<double> voxel_size, c10::ArrayRef<int64_t> shape,
                                 int64_t batch_size, at::ScalarType out_dtype,
                                 c10::DeviceType device_type);

// Checks the backward op's arguments the same way.
void voxelize_scatter_backward_check(const at::Tensor& grad_grid, const at::Tensor& cell,
                                     at::ScalarType feats_dtype, c10::DeviceType device_type);

// Uninitialized outputs (grid [B, (nz,) ny, nx, C] out_dtype, count int32, cell [N] int64) on
// feats' device.
std::tuple<at::Tensor, at::Tensor, at::Tensor> voxelize_scatter_outputs(
    const VoxelGrid& g, const at::Tensor& feats, at::ScalarType out_dtype);

}  // namespace uno
