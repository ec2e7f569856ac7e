// CPU kernels of msda_gather (contract in msda_gather.h).
//
// Forward and the gradients of loc and weight: at::parallel_for over the (b, q, h) rows, each
// visiting its L * P samples and writing its own outputs. Gradient of the map: the samples in key
// order by a stable counting sort (serial, so the order is the input order within a key), then
// at::parallel_for over the map rows (b, n, h), each summing its four source keys' samples in the
// order of msda::cell_sources and writing its row once: race-free, and bitwise the same for any
// thread count.
#include "msda_gather.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

namespace uno {
namespace {

using gather::Bilinear;
using msda::Geometry;
using msda::kBackward;
using msda::kForward;

template <typename value_t, typename loc_t>
void forward_kernel(const Geometry& g, const value_t* value, const loc_t* loc, const loc_t* weight,
                    value_t* out) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t per = g.samples_per_row();
  at::parallel_for(0, g.B * g.Q * g.heads, grain_for(4 * per * g.D), [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc(g.D);
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = i / (g.Q * g.heads), h = i % g.heads;
      std::fill(acc.begin(), acc.end(), acc_t(0));
      for (int64_t s = i * per; s < (i + 1) * per; ++s) {
        const int l = g.level_of(s);
        const Bilinear<acc_t> bl = msda::sample_bilinear<acc_t>(g, l, loc, s);
        if (!bl.any) continue;
        const acc_t ws = static_cast<acc_t>(weight[s]);
        for (int j = 0; j < 4; ++j) {
          if (!bl.in[j]) continue;
          const value_t* row = value + g.row(b, h, l, bl.y0 + (j >> 1), bl.x0 + (j & 1));
          const acc_t a = ws * bl.w[j];
          for (int64_t c = 0; c < g.D; ++c) acc[c] += a * static_cast<acc_t>(row[c]);
        }
      }
      value_t* o = out + i * g.D;
      for (int64_t c = 0; c < g.D; ++c) o[c] = static_cast<value_t>(acc[c]);
    }
  });
}

// grad_loc and grad_weight (either may be null) from the four corner dot products of each sample.
template <typename value_t, typename loc_t>
void sample_grads(const Geometry& g, const value_t* grad_out, const value_t* value,
                  const loc_t* loc, const loc_t* weight, loc_t* grad_loc, loc_t* grad_weight) {
  using acc_t = at::opmath_type<value_t>;
  const int64_t per = g.samples_per_row();
  at::parallel_for(0, g.B * g.Q * g.heads, grain_for(4 * per * g.D), [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = i / (g.Q * g.heads), h = i % g.heads;
      const value_t* go = grad_out + i * g.D;
      for (int64_t s = i * per; s < (i + 1) * per; ++s) {
        const int l = g.level_of(s);
        const Bilinear<acc_t> bl = msda::sample_bilinear<acc_t>(g, l, loc, s);
        acc_t d[4] = {0, 0, 0, 0};
        for (int j = 0; j < 4; ++j) {
          if (!bl.in[j]) continue;
          const value_t* row = value + g.row(b, h, l, bl.y0 + (j >> 1), bl.x0 + (j & 1));
          for (int64_t c = 0; c < g.D; ++c)
            d[j] += static_cast<acc_t>(go[c]) * static_cast<acc_t>(row[c]);
        }
        gather::store_sample_grad(bl, d, static_cast<acc_t>(weight[s]), s, grad_loc, grad_weight);
      }
    }
  });
}

// Samples in key order: start[k] .. start[k + 1] are the positions in `order` of key k's samples,
// in input order (samples with no corner on the map, key num_keys, are left out).
struct KeyOrder {
  std::vector<int64_t> start, order;
};

template <typename loc_t>
KeyOrder sort_by_key(const Geometry& g, const loc_t* loc) {
  const int64_t S = g.samples(), K = g.num_keys();
  std::vector<int64_t> key(S);
  at::parallel_for(0, S, grain_for(16), [&](int64_t begin, int64_t end) {
    for (int64_t s = begin; s < end; ++s) key[s] = msda::sample_key(g, loc, s);
  });
  KeyOrder r;
  r.start.assign(K + 2, 0);
  for (int64_t s = 0; s < S; ++s) ++r.start[key[s] + 1];
  for (int64_t k = 1; k <= K + 1; ++k) r.start[k] += r.start[k - 1];
  r.order.resize(S);
  std::vector<int64_t> next(r.start.begin(), r.start.end() - 1);
  for (int64_t s = 0; s < S; ++s) r.order[next[key[s]]++] = s;
  return r;
}

// grad_value [B, N, heads, D]: every row the sum over its source samples, written once.
template <typename value_t, typename loc_t>
void map_grad(const Geometry& g, const value_t* grad_out, const loc_t* loc, const loc_t* weight,
              value_t* grad_value) {
  using acc_t = at::opmath_type<value_t>;
  const KeyOrder sorted = sort_by_key(g, loc);
  const int64_t per = g.samples_per_row();
  const int64_t avg = 1 + 4 * g.samples() / std::max<int64_t>(1, g.num_keys());
  at::parallel_for(0, g.B * g.N * g.heads, grain_for(avg * g.D), [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc(g.D);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t h = r % g.heads, n = (r / g.heads) % g.N, b = r / (g.heads * g.N);
      int l = 0;
      while (l + 1 < g.L && n >= g.start[l + 1]) ++l;
      const int64_t y = (n - g.start[l]) / g.cols[l], x = (n - g.start[l]) % g.cols[l];
      const msda::CellSources src = msda::cell_sources(g, b, h, l, y, x);
      std::fill(acc.begin(), acc.end(), acc_t(0));
      for (int t = 0; t < 4; ++t) {
        const int64_t k = src.key[t], j = src.corner[t];
        for (int64_t i = sorted.start[k]; i < sorted.start[k + 1]; ++i) {
          const int64_t s = sorted.order[i];
          const Bilinear<acc_t> bl = msda::sample_bilinear<acc_t>(g, l, loc, s);
          const acc_t a = static_cast<acc_t>(weight[s]) * bl.w[j];
          const value_t* go = grad_out + (s / per) * g.D;
          for (int64_t c = 0; c < g.D; ++c) acc[c] += a * static_cast<acc_t>(go[c]);
        }
      }
      value_t* o = grad_value + r * g.D;
      for (int64_t c = 0; c < g.D; ++c) o[c] = static_cast<value_t>(acc[c]);
    }
  });
}

}  // namespace

at::Tensor msda_gather_cpu(const at::Tensor& value_in, c10::IntArrayRef shapes,
                           const at::Tensor& loc_in, const at::Tensor& weight_in) {
  const at::Tensor value = dense(value_in), loc = dense(loc_in), weight = dense(weight_in);
  const Geometry g = msda::check_inputs(kForward, value, shapes, loc, weight);
  check_device(value, kForward, "value", c10::DeviceType::CPU);
  at::Tensor out = at::empty({g.B, g.Q, g.heads, g.D}, value.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kForward, [&] {
    using value_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kForward, [&] {
      forward_kernel<value_t, scalar_t>(g, value.const_data_ptr<value_t>(),
                                        loc.const_data_ptr<scalar_t>(),
                                        weight.const_data_ptr<scalar_t>(),
                                        out.mutable_data_ptr<value_t>());
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> msda_gather_backward_cpu(
    const at::Tensor& grad_out_in, const at::Tensor& value_in, c10::IntArrayRef shapes,
    const at::Tensor& loc_in, const at::Tensor& weight_in, std::array<bool, 3> output_mask) {
  const at::Tensor grad_out = dense(grad_out_in), value = dense(value_in), loc = dense(loc_in),
                   weight = dense(weight_in);
  const Geometry g = msda::check_inputs(kBackward, value, shapes, loc, weight);
  check_device(value, kBackward, "value", c10::DeviceType::CPU);
  msda::check_grad_out(kBackward, grad_out, value, loc);
  // Every wanted gradient is written in full; an unwanted one is returned empty.
  auto wanted = [](bool want, const at::Tensor& like) {
    return want ? at::empty(like.sizes(), like.options()) : at::empty({0}, like.options());
  };
  at::Tensor grad_value = wanted(output_mask[0], value);
  at::Tensor grad_loc = wanted(output_mask[1], loc);
  at::Tensor grad_weight = wanted(output_mask[2], weight);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kBackward, [&] {
    using value_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kBackward, [&] {
      const value_t* go = grad_out.const_data_ptr<value_t>();
      const scalar_t* l = loc.const_data_ptr<scalar_t>();
      const scalar_t* w = weight.const_data_ptr<scalar_t>();
      if (output_mask[1] || output_mask[2])
        sample_grads<value_t, scalar_t>(
            g, go, value.const_data_ptr<value_t>(), l, w,
            output_mask[1] ? grad_loc.mutable_data_ptr<scalar_t>() : nullptr,
            output_mask[2] ? grad_weight.mutable_data_ptr<scalar_t>() : nullptr);
      if (output_mask[0])
        map_grad<value_t, scalar_t>(g, go, l, w, grad_value.mutable_data_ptr<value_t>());
    });
  });
  return {grad_value, grad_loc, grad_weight};
}

TORCH_LIBRARY_IMPL(uno, CPU, m) {
  m.impl("msda_gather", &msda_gather_cpu);
  m.impl("msda_gather_backward", &msda_gather_backward_cpu);
}

}  // namespace uno
