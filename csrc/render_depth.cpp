// render_depth on the CPU: argument checks shared with the CUDA kernels, and loops parallel over
// rays (each ray is one sequential scan, so results do not depend on the thread count).
#include "render_depth.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <string>
#include <type_traits>

#if defined(__SSE__)
#include <xmmintrin.h>
#endif

namespace uno {
namespace {

constexpr const char* kOp = "render_depth";
constexpr const char* kBackwardOp = "render_depth_backward";

RenderMode parse_mode(c10::string_view mode, const char* op) {
  if (mode == "threshold") return RenderMode::kThreshold;
  if (mode == "expected") return RenderMode::kExpected;
  if (mode == "free_space") return RenderMode::kFreeSpace;
  UNO_CHECK_ARG(false, op, "mode", "must be \"threshold\", \"expected\" or \"free_space\", got \"",
                std::string(mode), "\"");
  return RenderMode::kThreshold;  // unreachable
}

void check_occ(const at::Tensor& occ, const char* op, c10::DeviceType device) {
  check_device(occ, op, "occ", device);
  check_dim(occ, op, "occ", 2);
  check_dtype(occ, op, "occ", {at::kFloat, at::kDouble});
  UNO_CHECK_ARG(occ.size(1) > 0, op, "occ", "must have at least one sample per ray, got shape ",
                occ.sizes());
}

// step must be a normal number of occ's dtype, the type the kernels compute depths in, and the
// deepest sample's depth step * (S - 1) finite in it: a float32 cast of 1e39 is inf (and the expected depth NaN),
// and a subnormal step is flushed to zero.
template <typename T>
void check_step_in(double step, int64_t samples, const char* op, at::ScalarType dtype) {
  using limits = std::numeric_limits<T>;
  UNO_CHECK_ARG(step >= static_cast<double>(limits::min()) &&
                    step <= static_cast<double>(limits::max()),
                op, "step", "must lie in the normal range of occ's dtype ", dtype, " ([",
                limits::min(), ", ", limits::max(), "]), got ", step);
  UNO_CHECK_ARG(is_finite(static_cast<double>(sample_depth(static_cast<T>(step), samples - 1))),
                op, "step", "puts the last sample at depth step * (S - 1) beyond the range of "
                "occ's dtype ", dtype, " (", limits::max(), "), got ", step, " with S = ", samples);
}

void check_step(double step, const at::Tensor& occ, const char* op) {
  check_finite_scalar(step, op, "step");
  UNO_CHECK_ARG(step > 0, op, "step", "must be positive, got ", step);
  if (occ.scalar_type() == at::kFloat) {
    check_step_in<float>(step, occ.size(1), op, occ.scalar_type());
  } else {
    check_step_in<double>(step, occ.size(1), op, occ.scalar_type());
  }
}

// Transmittance decays through the subnormal range after a surface, where x86 arithmetic is ~100x
// slower; flushing subnormals to zero (as the CUDA build's --use_fast_math does for float32) moves
// a value by at most the smallest normal number (1.2e-38 in float32). Scoped to one task of a
// parallel loop, so the caller's floating-point mode is left as it was.
class FlushSubnormals {
 public:
#if defined(__SSE__)
  FlushSubnormals() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | kFlushToZero | kDenormalsAreZero); }
  ~FlushSubnormals() { _mm_setcsr(saved_); }

 private:
  static constexpr unsigned kFlushToZero = 0x8000, kDenormalsAreZero = 0x0040;
  unsigned saved_;
#endif
};

// Rays per task: enough samples to amortise scheduling, never fewer than one ray.
int64_t grain_rays(int64_t samples) { return std::max<int64_t>(1, 16384 / samples); }

// One ray's scan is a chain of dependent operations, so the scans below run kInterleave rays at a
// time for their chains to overlap in the pipeline. Each ray's arithmetic is unchanged, so results
// do not depend on the grouping or the thread count.
constexpr int kInterleave = 8;

// Calls body(std::integral_constant<int, N>{}, first_ray) for groups of N = kInterleave rays, then
// for the single rays left over, in parallel over tasks of rays.
template <typename Body>
void for_ray_groups(int64_t rays, int64_t samples, const Body& body) {
  at::parallel_for(0, rays, grain_rays(samples), [&](int64_t begin, int64_t end) {
    const FlushSubnormals flush;
    int64_t r = begin;
    for (; r + kInterleave <= end; r += kInterleave) {
      body(std::integral_constant<int, kInterleave>{}, r);
    }
    for (; r < end; ++r) body(std::integral_constant<int, 1>{}, r);
  });
}

// Stops at the first hit, so rays go one at a time.
template <typename T>
void threshold_forward(const T* occ, T* out, int64_t rays, int64_t samples, T step, T tau) {
  at::parallel_for(0, rays, grain_rays(samples), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const T* row = occ + r * samples;
      const T* hit = std::find_if(row, row + samples, [tau](T o) { return o > tau; });
      out[r] = sample_depth(step, std::min<int64_t>(hit - row, samples - 1));
    }
  });
}

template <typename T>
void expected_forward(const T* occ, T* out, int64_t rays, int64_t samples, T step) {
  for_ray_groups(rays, samples, [&](auto group, int64_t first_ray) {
    constexpr int N = decltype(group)::value;
    const T* row = occ + first_ray * samples;
    T transmittance[N], depth[N];
    std::fill_n(transmittance, N, T(1));
    std::fill_n(depth, N, T(0));
    for (int64_t i = 0; i < samples; ++i) {
      const T d = sample_depth(step, i);
      for (int k = 0; k < N; ++k) {
        const T o = row[k * samples + i];
        depth[k] += d * transmittance[k] * o;
        transmittance[k] *= T(1) - o;
      }
    }
    std::copy_n(depth, N, out + first_ray);
  });
}

template <typename T>
void free_space_forward(const T* occ, T* out, int64_t rays, int64_t samples) {
  for_ray_groups(rays, samples, [&](auto group, int64_t first_ray) {
    constexpr int N = decltype(group)::value;
    const T* row = occ + first_ray * samples;
    T* out_row = out + first_ray * samples;
    T running[N];
    std::fill_n(running, N, -std::numeric_limits<T>::infinity());
    for (int64_t i = 0; i < samples; ++i) {
      for (int k = 0; k < N; ++k) {
        running[k] = cummax_combine(running[k], row[k * samples + i]);
        out_row[k * samples + i] = T(1) - running[k];
      }
    }
  });
}

// A forward pass stores T_i in grad_occ, the reverse pass replaces it with the gradient.
template <typename T>
void expected_backward(const T* grad, const T* occ, T* grad_occ, int64_t rays, int64_t samples,
                       T step) {
  for_ray_groups(rays, samples, [&](auto group, int64_t first_ray) {
    constexpr int N = decltype(group)::value;
    const T* row = occ + first_ray * samples;
    T* out_row = grad_occ + first_ray * samples;
    T transmittance[N], a_next[N];
    std::fill_n(transmittance, N, T(1));
    std::fill_n(a_next, N, T(0));  // A_{S-1}
    for (int64_t i = 0; i < samples; ++i) {
      for (int k = 0; k < N; ++k) {
        out_row[k * samples + i] = transmittance[k];
        transmittance[k] *= T(1) - row[k * samples + i];
      }
    }
    for (int64_t i = samples - 1; i >= 0; --i) {
      const T depth = sample_depth(step, i);
      for (int k = 0; k < N; ++k) {
        T& out = out_row[k * samples + i];
        out = expected_grad(grad[first_ray + k], out, depth, a_next[k]);
        a_next[k] = expected_map(row[k * samples + i], depth)(a_next[k]);
      }
    }
  });
}

// A forward pass marks the records (1 where the sample takes over the running maximum) in
// grad_occ, the reverse pass replaces the marks with the gradient.
template <typename T>
void free_space_backward(const T* grad, const T* occ, T* grad_occ, int64_t rays, int64_t samples) {
  for_ray_groups(rays, samples, [&](auto group, int64_t first_ray) {
    constexpr int N = decltype(group)::value;
    const T* row = occ + first_ray * samples;
    const T* grad_row = grad + first_ray * samples;
    T* out_row = grad_occ + first_ray * samples;
    T running[N], carried[N];
    std::fill_n(running, N, -std::numeric_limits<T>::infinity());
    std::fill_n(carried, N, T(0));
    for (int64_t i = 0; i < samples; ++i) {
      for (int k = 0; k < N; ++k) {
        const T o = row[k * samples + i];
        out_row[k * samples + i] = cummax_takes(o, running[k]) ? T(1) : T(0);
        running[k] = cummax_combine(running[k], o);
      }
    }
    for (int64_t i = samples - 1; i >= 0; --i) {
      for (int k = 0; k < N; ++k) {
        T& out = out_row[k * samples + i];
        const bool record = out != T(0);
        const T g = grad_row[k * samples + i];
        out = free_space_grad(record, g, carried[k]);
        carried[k] = free_space_map(record, g)(carried[k]);
      }
    }
  });
}

}  // namespace

RenderMode check_render_depth_args(const at::Tensor& occ, double step, c10::string_view mode,
                                   double tau, c10::DeviceType device) {
  const RenderMode m = parse_mode(mode, kOp);
  check_occ(occ, kOp, device);
  check_step(step, occ, kOp);
  check_finite_scalar(tau, kOp, "tau");
  return m;
}

RenderMode check_render_depth_backward_args(const at::Tensor& grad, const at::Tensor& occ,
                                            double step, c10::string_view mode,
                                            c10::DeviceType device) {
  const RenderMode m = parse_mode(mode, kBackwardOp);
  UNO_CHECK_ARG(m != RenderMode::kThreshold, kBackwardOp, "mode",
                "\"threshold\" has no gradient (its output is piecewise constant in occ)");
  check_occ(occ, kBackwardOp, device);
  check_step(step, occ, kBackwardOp);
  check_same_device(grad, occ, kBackwardOp, "grad", "occ");
  check_same_dtype(grad, occ, kBackwardOp, "grad", "occ");
  if (m == RenderMode::kExpected) {
    check_dim(grad, kBackwardOp, "grad", 1);
  } else {
    check_dim(grad, kBackwardOp, "grad", 2);
    check_size(grad, kBackwardOp, "grad", 1, occ.size(1));
  }
  check_size(grad, kBackwardOp, "grad", 0, occ.size(0));
  return m;
}

at::Tensor render_depth_cpu(const at::Tensor& occ_in, double step, c10::string_view mode,
                            double tau) {
  const at::Tensor occ = dense(occ_in);
  const RenderMode m = check_render_depth_args(occ, step, mode, tau, c10::DeviceType::CPU);
  const int64_t rays = occ.size(0), samples = occ.size(1);
  at::Tensor out = m == RenderMode::kFreeSpace ? at::empty_like(occ) : at::empty({rays}, occ.options());
  AT_DISPATCH_FLOATING_TYPES(occ.scalar_type(), kOp, [&] {
    const scalar_t* o = occ.const_data_ptr<scalar_t>();
    scalar_t* y = out.mutable_data_ptr<scalar_t>();
    const auto step_t = static_cast<scalar_t>(step);
    switch (m) {
      case RenderMode::kThreshold:
        threshold_forward(o, y, rays, samples, step_t, static_cast<scalar_t>(tau));
        break;
      case RenderMode::kExpected:
        expected_forward(o, y, rays, samples, step_t);
        break;
      case RenderMode::kFreeSpace:
        free_space_forward(o, y, rays, samples);
        break;
    }
  });
  return out;
}

at::Tensor render_depth_backward_cpu(const at::Tensor& grad_in, const at::Tensor& occ_in,
                                     double step, c10::string_view mode) {
  const at::Tensor grad = dense(grad_in), occ = dense(occ_in);
  const RenderMode m =
      check_render_depth_backward_args(grad, occ, step, mode, c10::DeviceType::CPU);
  const int64_t rays = occ.size(0), samples = occ.size(1);
  at::Tensor grad_occ = at::empty_like(occ);
  AT_DISPATCH_FLOATING_TYPES(occ.scalar_type(), kBackwardOp, [&] {
    const scalar_t* g = grad.const_data_ptr<scalar_t>();
    const scalar_t* o = occ.const_data_ptr<scalar_t>();
    scalar_t* out = grad_occ.mutable_data_ptr<scalar_t>();
    if (m == RenderMode::kExpected) {
      expected_backward(g, o, out, rays, samples, static_cast<scalar_t>(step));
    } else {
      free_space_backward(g, o, out, rays, samples);
    }
  });
  return grad_occ;
}

TORCH_LIBRARY_IMPL(uno, CPU, m) {
  m.impl("render_depth", &render_depth_cpu);
  m.impl("render_depth_backward", &render_depth_backward_cpu);
}

}  // namespace uno
