// deformable_gather: bilinear samples of a channels-last map, weighted and summed over K samples.
//
// Args:
//   value  [B, H, W, C]  float32 | float64 | bfloat16 | float16 (channels-last map), H, W >= 1.
//   loc    [B, Q, K, 2]  float32 | float64, pixel units: loc[..., 0] = x along W
//                        (columns), loc[..., 1] = y along H (rows). Pixel (row i, column j) has its
//                        centre at (j + 0.5, i + 0.5); the map is zero outside [0, W) x [0, H).
//                        A non-finite entry makes its sample contribute zero (and get zero
//                        gradient).
//   weight [B, Q, K]     loc's dtype, or none (all ones).
//   Any strides (common.h's dense): a non-contiguous input is read through a contiguous copy.
// Returns:
//   out    [B, Q, C]     value's dtype, out[b, q] = sum_k weight[b, q, k] * bilinear(value[b],
//                        loc[b, q, k]), accumulated in float32 (float64 for a float64 value).
//   With K = 1 and no weight this is F.grid_sample(mode="bilinear", padding_mode="zeros",
//   align_corners=False) at grid = 2 * loc / [W, H] - 1.
//
// Backward: grad_out [B, Q, C] (value's dtype, any strides) and output_mask [3] give
//   grad_value  [B, H, W, C] value's dtype (accumulated in float32, float64 for float64),
//   grad_loc    [B, Q, K, 2] loc's dtype,
//   grad_weight [B, Q, K]    loc's dtype (for weight = ones when weight is none);
//   a gradient whose output_mask entry is false is returned empty (shape [0]) and not computed.
#pragma once

#include <array>
#include <optional>
#include <tuple>

#include "common.h"

namespace uno {
namespace gather {

// Op names, for error messages and dispatch labels (CPU and CUDA).
constexpr const char* kForward = "deformable_gather";
constexpr const char* kBackward = "deformable_gather_backward";

// The four corners of a sample in the order (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1):
// bit 0 of the corner index steps x, bit 1 steps y.
template <typename acc_t>
struct Bilinear {
  int64_t x0 = 0, y0 = 0;  // top-left corner pixel (column, row); may be -1
  acc_t fx = 0, fy = 0;    // position inside the cell, in [0, 1)
  bool any = false;        // some corner is on the map (false for non-finite loc)
  bool in[4] = {false, false, false, false};
  acc_t w[4] = {0, 0, 0, 0};  // bilinear weights
};

UNO_HD float floor_of(float x) { return floorf(x); }
UNO_HD double floor_of(double x) { return ::floor(x); }

// Bilinear corners and weights of the sample at pixel-unit location (lx, ly) on an H x W map.
template <typename acc_t, typename loc_t>
UNO_HD Bilinear<acc_t> bilinear_at(loc_t lx, loc_t ly, int64_t H, int64_t W) {
  Bilinear<acc_t> s;
  // Corner-index coordinates: pixel centres at integers.
  const loc_t x = lx - loc_t(0.5), y = ly - loc_t(0.5);
  // These comparisons are false for NaN and +-inf, and keep floor() inside int64 range. At x = -1
  // the weight of column 0 is zero but its gradient is not, as in F.grid_sample.
  s.any = x >= loc_t(-1) && x < loc_t(W) && y >= loc_t(-1) && y < loc_t(H);
  if (!s.any) return s;
  const loc_t xf = floor_of(x), yf = floor_of(y);
  s.x0 = static_cast<int64_t>(xf);
  s.y0 = static_cast<int64_t>(yf);
  s.fx = static_cast<acc_t>(x - xf);
  s.fy = static_cast<acc_t>(y - yf);
  const bool col_in[2] = {s.x0 >= 0, s.x0 + 1 < W};
  const bool row_in[2] = {s.y0 >= 0, s.y0 + 1 < H};
  const acc_t wx[2] = {acc_t(1) - s.fx, s.fx};
  const acc_t wy[2] = {acc_t(1) - s.fy, s.fy};
  for (int j = 0; j < 4; ++j) {
    s.in[j] = col_in[j & 1] && row_in[j >> 1];
    s.w[j] = s.in[j] ? wx[j & 1] * wy[j >> 1] : acc_t(0);
  }
  return s;
}

// Flat element offset of corner j's channel row in value[B, H, W, C] (64-bit).
template <typename acc_t>
UNO_HD int64_t corner_offset(const Bilinear<acc_t>& s, int j, int64_t b, int64_t H, int64_t W,
                             int64_t C) {
  return ((b * H + s.y0 + (j >> 1)) * W + s.x0 + (j & 1)) * C;
}

template <typename acc_t>
struct SampleGrad {
  acc_t weight, x, y;
};

// Gradients of one sample from d[j] = <grad_out row, value row at corner j> (0 off the map) and
// the sample's weight w: d/dweight = sum_j w_j d_j, d/dloc = w * d(sum_j w_j d_j)/d(x, y).
template <typename acc_t>
UNO_HD SampleGrad<acc_t> sample_grad(const Bilinear<acc_t>& s, const acc_t (&d)[4], acc_t w) {
  SampleGrad<acc_t> g;
  g.weight = s.w[0] * d[0] + s.w[1] * d[1] + s.w[2] * d[2] + s.w[3] * d[3];
  g.x = w * ((acc_t(1) - s.fy) * (d[1] - d[0]) + s.fy * (d[3] - d[2]));
  g.y = w * ((acc_t(1) - s.fx) * (d[2] - d[0]) + s.fx * (d[3] - d[1]));
  return g;
}

// Writes sample s's grad_loc and grad_weight (either pointer may be null; zeros off the map).
template <typename acc_t, typename loc_t>
UNO_HD void store_sample_grad(const Bilinear<acc_t>& bl, const acc_t (&d)[4], acc_t ws, int64_t s,
                              loc_t* grad_loc, loc_t* grad_weight) {
  SampleGrad<acc_t> sg{0, 0, 0};
  if (bl.any) sg = sample_grad(bl, d, ws);
  if (grad_loc) {
    grad_loc[2 * s] = static_cast<loc_t>(sg.x);
    grad_loc[2 * s + 1] = static_cast<loc_t>(sg.y);
  }
  if (grad_weight) grad_weight[s] = static_cast<loc_t>(sg.weight);
}

// Argument checks shared by the CPU and CUDA entry points; errors name the argument.
inline void check_inputs(const char* op, const at::Tensor& value, const at::Tensor& loc,
                         const std::optional<at::Tensor>& weight) {
  check_dim(value, op, "value", 4);
  check_dtype(value, op, "value", {at::kFloat, at::kDouble, at::kBFloat16, at::kHalf});
  UNO_CHECK_ARG(value.size(1) > 0 && value.size(2) > 0, op, "value",
                "must have a non-empty map (H, W >= 1), got shape ", value.sizes());
  check_dim(loc, op, "loc", 4);
  check_dtype(loc, op, "loc", {at::kFloat, at::kDouble});
  check_size(loc, op, "loc", 0, value.size(0));
  check_size(loc, op, "loc", 3, 2);
  check_same_device(loc, value, op, "loc", "value");
  if (weight.has_value()) {
    const at::Tensor& w = *weight;
    check_dim(w, op, "weight", 3);
    check_same_dtype(w, loc, op, "weight", "loc");
    for (int64_t d = 0; d < 3; ++d) check_size(w, op, "weight", d, loc.size(d));
    check_same_device(w, value, op, "weight", "value");
  }
}

inline void check_grad_out(const char* op, const at::Tensor& grad_out, const at::Tensor& value,
                           const at::Tensor& loc) {
  check_dim(grad_out, op, "grad_out", 3);
  check_same_dtype(grad_out, value, op, "grad_out", "value");
  check_size(grad_out, op, "grad_out", 0, value.size(0));
  check_size(grad_out, op, "grad_out", 1, loc.size(1));
  check_size(grad_out, op, "grad_out", 2, value.size(3));
  check_same_device(grad_out, value, op, "grad_out", "value");
}

}  // namespace gather

// Host entry points (CPU kernels), also reachable through torch.ops.uno.
at::Tensor deformable_gather_cpu(const at::Tensor& value, const at::Tensor& loc,
                                 const std::optional<at::Tensor>& weight);
std::tuple<at::Tensor, at::Tensor, at::Tensor> deformable_gather_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& value, const at::Tensor& loc,
    const std::optional<at::Tensor>& weight, std::array<bool, 3> output_mask);

}  // namespace uno
