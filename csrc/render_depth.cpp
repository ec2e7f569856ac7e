// render_depth on the CPU: argument checks shared with the CUDA kernels, and loops parallel over
// rays (each ray is one sequential scan, so results do not depend on the thread count).
#include "render_depth.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>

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
  check_contiguous(occ, op, "occ");
  UNO_CHECK_ARG(occ.size(1) > 0, op, "occ", "must have at least one sample per ray, got shape ",
                occ.sizes());
}

void check_step(double step, const char* op) {
  check_finite_scalar(step, op, "step");
  UNO_CHECK_ARG(step > 0, op, "step", "must be positive, got ", step);
}

// Rays per task: enough samples to amortise scheduling, never fewer than one ray.
int64_t grain_rays(int64_t samples) { return std::max<int64_t>(1, 16384 / samples); }

template <typename T>
void threshold_forward(const T* occ, T* out, int64_t rays, int64_t samples, T step, T tau) {
  at::parallel_for(0, rays, grain_rays(samples), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const T* row = occ + r * samples;
      int64_t first = samples - 1;
      for (int64_t i = 0; i < samples; ++i) {
        if (row[i] > tau) {
          first = i;
          break;
        }
      }
      out[r] = sample_depth(step, first);
    }
  });
}

template <typename T>
void expected_forward(const T* occ, T* out, int64_t rays, int64_t samples, T step) {
  at::parallel_for(0, rays, grain_rays(samples), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const T* row = occ + r * samples;
      T transmittance = 1, depth = 0;
      for (int64_t i = 0; i < samples; ++i) {
        depth += sample_depth(step, i) * transmittance * row[i];
        transmittance *= T(1) - row[i];
      }
      out[r] = depth;
    }
  });
}

template <typename T>
void free_space_forward(const T* occ, T* out, int64_t rays, int64_t samples) {
  at::parallel_for(0, rays, grain_rays(samples), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const T* row = occ + r * samples;
      T* out_row = out + r * samples;
      T running = -std::numeric_limits<T>::infinity();
      for (int64_t i = 0; i < samples; ++i) {
        running = cummax_combine(running, row[i]);
        out_row[i] = T(1) - running;
      }
    }
  });
}

// Forward pass stores T_i in grad_occ, the reverse pass replaces it with the gradient.
template <typename T>
void expected_backward(const T* grad, const T* occ, T* grad_occ, int64_t rays, int64_t samples,
                       T step) {
  at::parallel_for(0, rays, grain_rays(samples), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const T* row = occ + r * samples;
      T* out_row = grad_occ + r * samples;
      T transmittance = 1;
      for (int64_t i = 0; i < samples; ++i) {
        out_row[i] = transmittance;
        transmittance *= T(1) - row[i];
      }
      T a_next = 0;  // A_{S-1}
      for (int64_t i = samples - 1; i >= 0; --i) {
        const T depth = sample_depth(step, i);
        out_row[i] = expected_grad(grad[r], out_row[i], depth, a_next);
        a_next = expected_map(row[i], depth)(a_next);
      }
    }
  });
}

// Forward pass marks the records (1 where the sample takes over the running maximum) in grad_occ,
// the reverse pass replaces the marks with the gradient.
template <typename T>
void free_space_backward(const T* grad, const T* occ, T* grad_occ, int64_t rays, int64_t samples) {
  at::parallel_for(0, rays, grain_rays(samples), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const T* row = occ + r * samples;
      const T* grad_row = grad + r * samples;
      T* out_row = grad_occ + r * samples;
      T running = -std::numeric_limits<T>::infinity();
      for (int64_t i = 0; i < samples; ++i) {
        out_row[i] = cummax_takes(row[i], running) ? T(1) : T(0);
        running = cummax_combine(running, row[i]);
      }
      T carried = 0;
      for (int64_t i = samples - 1; i >= 0; --i) {
        const bool record = out_row[i] != T(0);
        out_row[i] = free_space_grad(record, grad_row[i], carried);
        carried = free_space_map(record, grad_row[i])(carried);
      }
    }
  });
}

}  // namespace

RenderMode check_render_depth_args(const at::Tensor& occ, double step, c10::string_view mode,
                                   double tau, c10::DeviceType device) {
  const RenderMode m = parse_mode(mode, kOp);
  check_occ(occ, kOp, device);
  check_step(step, kOp);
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
  check_step(step, kBackwardOp);
  check_same_device(grad, occ, kBackwardOp, "grad", "occ");
  check_same_dtype(grad, occ, kBackwardOp, "grad", "occ");
  if (m == RenderMode::kExpected) {
    check_dim(grad, kBackwardOp, "grad", 1);
  } else {
    check_dim(grad, kBackwardOp, "grad", 2);
    check_size(grad, kBackwardOp, "grad", 1, occ.size(1));
  }
  check_size(grad, kBackwardOp, "grad", 0, occ.size(0));
  check_contiguous(grad, kBackwardOp, "grad");
  return m;
}

at::Tensor render_depth_cpu(const at::Tensor& occ, double step, c10::string_view mode, double tau) {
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

at::Tensor render_depth_backward_cpu(const at::Tensor& grad, const at::Tensor& occ, double step,
                                     c10::string_view mode) {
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
