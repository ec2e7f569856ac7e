// render_depth: reductions of occupancy probabilities along rays (the rendering baselines of UnO).
//
// render_depth(occ, step, mode, tau=0.5) -> Tensor
//   occ   [R, S] float32 | float64, any strides, S >= 1: occupancy probability of sample i of ray r;
//         sample i lies at depth d_i = step * i (metres) from the ray's origin.
//   step  finite, > 0: spacing of the samples along the ray (metres), a normal number of occ's
//         dtype (the kernels' type) whose last depth step * (S - 1) is finite in it.
//   mode  "threshold":  [R] depth d_i of the first sample with occ > tau, d_{S-1} when none is.
//                       Not differentiable (the Python autograd marks it so; the backward op raises).
//         "expected":   [R] E = sum_i d_i T_i o_i with T_i = prod_{j<i} (1 - o_j) (metres).
//         "free_space": [R, S] 1 - cummax(o) along S.
//   tau   finite: the threshold of "threshold" (ignored by the other modes).
//
// render_depth_backward(grad, occ, step, mode) -> grad_occ [R, S]
//   grad  [R] for "expected", [R, S] for "free_space", same dtype and device as occ.
//   A non-contiguous occ or grad is read through a contiguous copy (common.h's dense).
//   expected:   dE/do_i = T_i (d_i - A_i), A_i = d_{i+1} o_{i+1} + (1 - o_{i+1}) A_{i+1}, A_{S-1} = 0,
//               so no division (exact for o = 1) and one reverse scan.
//   free_space: each output's gradient goes (negated) to the index holding its running maximum,
//               with torch.cummax's tie rule (a later equal value takes over; NaN takes over).
//
// Both backward modes are written as a reverse scan of affine maps x -> a + b x: the value carried
// right-to-left into sample i is f_i(value carried into sample i + 1). The CPU loops apply the maps
// one by one; the CUDA kernels compose them across a warp.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>

#include "common.h"

namespace uno {

enum class RenderMode { kThreshold, kExpected, kFreeSpace };

// Checks the forward arguments (errors name 'occ', 'step', 'mode' or 'tau') and parses mode.
RenderMode check_render_depth_args(const at::Tensor& occ, double step, c10::string_view mode,
                                   double tau, c10::DeviceType device);
// Checks the backward arguments (errors name 'grad', 'occ', 'step' or 'mode') and parses mode.
RenderMode check_render_depth_backward_args(const at::Tensor& grad, const at::Tensor& occ,
                                            double step, c10::string_view mode,
                                            c10::DeviceType device);

// CPU kernels, also called by bench/cpp through the dispatcher.
at::Tensor render_depth_cpu(const at::Tensor& occ, double step, c10::string_view mode, double tau);
at::Tensor render_depth_backward_cpu(const at::Tensor& grad, const at::Tensor& occ, double step,
                                     c10::string_view mode);

// ---- per-sample math shared by the CPU loops and the CUDA kernels ----

template <typename T>
UNO_HD T sample_depth(T step, int64_t i) {
  return static_cast<T>(i) * step;
}

template <typename T>
UNO_HD bool is_nan(T x) {
  return x != x;
}

// torch.cummax's update rule, isnan(x) || (!isnan(m) && x >= m): does value x replace the running
// maximum m? (x >= m is false for a NaN m, so the middle test is implied.)
template <typename T>
UNO_HD bool cummax_takes(T x, T m) {
  return is_nan(x) || x >= m;
}

// The running maximum after seeing `left` then `right` (associative, so warps can scan it).
template <typename T>
UNO_HD T cummax_combine(T left, T right) {
  return cummax_takes(right, left) ? right : left;
}

// The affine map x -> a + b x carried right-to-left by the backward scans.
template <typename T>
struct Affine {
  T a;
  T b;
  UNO_HD T operator()(T x) const { return a + b * x; }
};

// f o g: apply g (the maps of later samples) first, then f.
template <typename T>
UNO_HD Affine<T> compose(Affine<T> f, Affine<T> g) {
  return {f.a + f.b * g.a, f.b * g.b};
}

// expected: A_{i-1} = d_i o_i + (1 - o_i) A_i.
template <typename T>
UNO_HD Affine<T> expected_map(T o, T depth) {
  return {depth * o, T(1) - o};
}

// expected: dE/do_i times the incoming gradient g, given T_i and A_i.
template <typename T>
UNO_HD T expected_grad(T g, T transmittance, T depth, T a_next) {
  return g * transmittance * (depth - a_next);
}

// free_space: the gradient summed right-to-left since the last running-maximum index; a sample that
// takes over the maximum (a "record") collects it and passes nothing further left.
template <typename T>
UNO_HD Affine<T> free_space_map(bool record, T g) {
  return record ? Affine<T>{T(0), T(0)} : Affine<T>{g, T(1)};
}

template <typename T>
UNO_HD T free_space_grad(bool record, T g, T carried) {
  return record ? -(g + carried) : T(0);
}

}  // namespace uno
