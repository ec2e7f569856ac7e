// CPU kernels of deformable_gather (contract in deformable_gather.h).
//
// Both passes visit work in the order of a stable counting sort by the top cell row, so that
// consecutive items touch the same few map rows (random order is 3x slower, bound by cache and TLB
// misses on the map). Forward: at::parallel_for over queries in that order, each accumulating its
// C channels in float32/float64 and writing its output row once. Backward: the gradient of the map
// is a scatter, made race-free and deterministic by bands of kRowsPerBand cell rows: a band writes
// only pixel rows inside it and the first row of the next band, so all even bands run in
// parallel, then all odd bands. The bands do not depend on the thread count, so the result is
// bitwise the same for any number of threads.
#include "deformable_gather.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

namespace uno {
namespace {

using gather::Bilinear;
using gather::bilinear_at;
using gather::corner_offset;

using gather::kBackward;
using gather::kForward;
constexpr int64_t kRowsPerBand = 4;

// acc[c] += a * row[c]
template <typename acc_t, typename value_t>
inline void axpy(acc_t* acc, acc_t a, const value_t* row, int64_t n) {
  for (int64_t c = 0; c < n; ++c) acc[c] += a * static_cast<acc_t>(row[c]);
}

// <a, b> with a fixed lane split, so the compiler vectorizes it without reassociating.
template <typename acc_t, typename value_t>
inline acc_t dot(const value_t* a, const value_t* b, int64_t n) {
  constexpr int kLanes = 8;
  acc_t part[kLanes] = {};
  int64_t c = 0;
  for (; c + kLanes <= n; c += kLanes)
    for (int l = 0; l < kLanes; ++l)
      part[l] += static_cast<acc_t>(a[c + l]) * static_cast<acc_t>(b[c + l]);
  acc_t sum = 0;
  for (; c < n; ++c) sum += static_cast<acc_t>(a[c]) * static_cast<acc_t>(b[c]);
  for (int l = 0; l < kLanes; ++l) sum += part[l];
  return sum;
}

// Work visited in row order reads loc (and grad_out) and writes out at random places: the cache
// lines of the item kPrefetchAhead items ahead are fetched early, so that the misses overlap.
constexpr int64_t kPrefetchAhead = 8;

template <int kForWrite>
inline void prefetch_bytes(const void* p, int64_t bytes) {
  constexpr int64_t kLine = 64;
  for (int64_t byte = 0; byte < bytes; byte += kLine)
    __builtin_prefetch(static_cast<const char*>(p) + byte, kForWrite);
}

struct Shape {
  int64_t B, H, W, C, Q, K;
  Shape(const at::Tensor& value, const at::Tensor& loc)
      : B(value.size(0)), H(value.size(1)), W(value.size(2)), C(value.size(3)),
        Q(loc.size(1)), K(loc.size(2)) {}
  int64_t samples() const { return B * Q * K; }
};

// Pointers of one backward call; a null output pointer means that gradient is not wanted.
template <typename value_t, typename loc_t>
struct BackwardArgs {
  using acc_t = at::opmath_type<value_t>;
  Shape n;
  const value_t* grad_out;
  const value_t* value;
  const loc_t* loc;
  const loc_t* weight;
  acc_t* grad_value;  // [B, H, W, C] accumulator
  loc_t* grad_loc;
  loc_t* grad_weight;

  void prefetch(int64_t s) const {
    prefetch_bytes<0>(loc + 2 * s, 2 * sizeof(loc_t));
    prefetch_bytes<0>(grad_out + s / n.K * n.C, n.C * sizeof(value_t));
  }

  // All gradient work of sample s: scatter into grad_value (when scatter is set) and the sample's
  // grad_loc / grad_weight.
  void sample(int64_t s, bool scatter) const {
    const int64_t bq = s / n.K, b = bq / n.Q;
    const Bilinear<acc_t> bl = bilinear_at<acc_t>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
    if (!bl.any) return;
    const acc_t ws = weight ? static_cast<acc_t>(weight[s]) : acc_t(1);
    const value_t* g = grad_out + bq * n.C;
    if (scatter) {
      for (int j = 0; j < 4; ++j)
        if (bl.in[j])
          axpy(grad_value + corner_offset(bl, j, b, n.H, n.W, n.C), ws * bl.w[j], g, n.C);
    }
    if (grad_loc || grad_weight) {
      acc_t d[4] = {0, 0, 0, 0};
      for (int j = 0; j < 4; ++j)
        if (bl.in[j]) d[j] = dot<acc_t>(g, value + corner_offset(bl, j, b, n.H, n.W, n.C), n.C);
      const gather::SampleGrad<acc_t> sg = gather::sample_grad(bl, d, ws);
      if (grad_loc) {
        grad_loc[2 * s] = static_cast<loc_t>(sg.x);
        grad_loc[2 * s + 1] = static_cast<loc_t>(sg.y);
      }
      if (grad_weight) grad_weight[s] = static_cast<loc_t>(sg.weight);
    }
  }
};

// Items (samples, or queries by their first sample) in a stable counting-sort order by the
// bucket b * (H + 1) + (y0 + 1) of their top cell row: neighbouring items then read and write
// neighbouring map rows, which keeps them in cache. start[i] is the first position of bucket i
// in order.
struct RowOrder {
  std::vector<int64_t> start, order;
};

// Items whose (first) sample is off the map go to their batch's first bucket when keep_off_map
// is set (a query's other samples may be on the map), else they are left out.
template <typename loc_t>
RowOrder sort_by_row(const Shape& n, const loc_t* loc, int64_t samples_per_item,
                     bool keep_off_map) {
  const int64_t items = n.samples() / samples_per_item;
  const int64_t rows = n.H + 1, per_batch = n.Q * n.K;
  std::vector<int64_t> key(items);
  at::parallel_for(0, items, grain_for(16), [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const int64_t s = i * samples_per_item;
      const Bilinear<float> bl = bilinear_at<float>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
      const int64_t first = (s / per_batch) * rows;
      key[i] = bl.any ? first + bl.y0 + 1 : (keep_off_map ? first : -1);
    }
  });
  RowOrder r;
  r.start.assign(n.B * rows + 1, 0);
  for (int64_t i = 0; i < items; ++i)
    if (key[i] >= 0) ++r.start[key[i] + 1];
  for (size_t i = 1; i < r.start.size(); ++i) r.start[i] += r.start[i - 1];
  r.order.resize(r.start.back());
  std::vector<int64_t> next(r.start.begin(), r.start.end() - 1);
  for (int64_t i = 0; i < items; ++i)
    if (key[i] >= 0) r.order[next[key[i]]++] = i;
  return r;
}

template <typename value_t, typename loc_t>
void forward_kernel(const Shape& n, const value_t* value, const loc_t* loc, const loc_t* weight,
                    value_t* out) {
  using acc_t = at::opmath_type<value_t>;
  if (n.K == 0) {
    std::fill(out, out + n.B * n.Q * n.C, value_t(0));
    return;
  }
  const RowOrder sorted = sort_by_row(n, loc, n.K, true);
  at::parallel_for(0, n.B * n.Q, grain_for(4 * n.K * n.C), [&](int64_t begin, int64_t end) {
    std::vector<acc_t> acc(n.C);
    for (int64_t i = begin; i < end; ++i) {
      const int64_t bq = sorted.order[i], b = bq / n.Q;
      if (i + kPrefetchAhead < end) {
        const int64_t ahead = sorted.order[i + kPrefetchAhead];
        prefetch_bytes<0>(loc + 2 * ahead * n.K, 2 * n.K * sizeof(loc_t));
        prefetch_bytes<1>(out + ahead * n.C, n.C * sizeof(value_t));
      }
      std::fill(acc.begin(), acc.end(), acc_t(0));
      for (int64_t k = 0; k < n.K; ++k) {
        const int64_t s = bq * n.K + k;
        const Bilinear<acc_t> bl = bilinear_at<acc_t>(loc[2 * s], loc[2 * s + 1], n.H, n.W);
        if (!bl.any) continue;
        const acc_t ws = weight ? static_cast<acc_t>(weight[s]) : acc_t(1);
        for (int j = 0; j < 4; ++j)
          if (bl.in[j])
            axpy(acc.data(), ws * bl.w[j], value + corner_offset(bl, j, b, n.H, n.W, n.C), n.C);
      }
      value_t* o = out + bq * n.C;
      for (int64_t c = 0; c < n.C; ++c) o[c] = static_cast<value_t>(acc[c]);
    }
  });
}

template <typename value_t, typename loc_t>
void backward_kernel(const BackwardArgs<value_t, loc_t>& a) {
  const Shape& n = a.n;
  const int64_t N = n.samples();
  if (!a.grad_value) {
    at::parallel_for(0, N, grain_for(4 * n.C), [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s) a.sample(s, false);
    });
    return;
  }
  const RowOrder sorted = sort_by_row(n, a.loc, 1, false);
  const std::vector<int64_t>& start = sorted.start;
  const std::vector<int64_t>& order = sorted.order;
  const int64_t rows = n.H + 1, bands = (rows + kRowsPerBand - 1) / kRowsPerBand;
  for (int64_t parity = 0; parity < 2; ++parity) {
    const int64_t bands_of_parity = (bands - parity + 1) / 2;
    at::parallel_for(0, n.B * bands_of_parity, 1, [&](int64_t begin, int64_t end) {
      for (int64_t t = begin; t < end; ++t) {
        const int64_t b = t / bands_of_parity, band = 2 * (t % bands_of_parity) + parity;
        const int64_t first = b * rows + band * kRowsPerBand;
        const int64_t last = b * rows + std::min(rows, (band + 1) * kRowsPerBand);
        for (int64_t i = start[first]; i < start[last]; ++i) {
          if (i + kPrefetchAhead < start[last]) a.prefetch(order[i + kPrefetchAhead]);
          a.sample(order[i], true);
        }
      }
    });
  }
}

}  // namespace

at::Tensor deformable_gather_cpu(const at::Tensor& value_in, const at::Tensor& loc_in,
                                 const std::optional<at::Tensor>& weight_in) {
  const at::Tensor value = dense(value_in), loc = dense(loc_in);
  const std::optional<at::Tensor> weight = dense(weight_in);
  gather::check_inputs(kForward, value, loc, weight);
  check_device(value, kForward, "value", c10::DeviceType::CPU);
  const Shape n(value, loc);
  at::Tensor out = at::empty({n.B, n.Q, n.C}, value.options());
  // No output element: nothing to sort or sum (the row sort's buckets grow with B * H).
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kForward, [&] {
    using value_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kForward, [&] {
      forward_kernel<value_t, scalar_t>(
          n, value.const_data_ptr<value_t>(), loc.const_data_ptr<scalar_t>(),
          weight ? weight->const_data_ptr<scalar_t>() : nullptr, out.mutable_data_ptr<value_t>());
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> deformable_gather_backward_cpu(
    const at::Tensor& grad_out_in, const at::Tensor& value_in, const at::Tensor& loc_in,
    const std::optional<at::Tensor>& weight_in, std::array<bool, 3> output_mask) {
  const at::Tensor grad_out = dense(grad_out_in), value = dense(value_in), loc = dense(loc_in);
  const std::optional<at::Tensor> weight = dense(weight_in);
  gather::check_inputs(kBackward, value, loc, weight);
  check_device(value, kBackward, "value", c10::DeviceType::CPU);
  gather::check_grad_out(kBackward, grad_out, value, loc);
  const Shape n(value, loc);
  const at::ScalarType acc_type =
      value.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  // Reduced-precision maps accumulate their gradient in a float32 buffer.
  at::Tensor grad_acc = output_mask[0]
                            ? at::zeros(value.sizes(), value.options().dtype(acc_type))
                            : at::empty({0}, value.options());
  at::Tensor grad_loc =
      output_mask[1] ? at::zeros(loc.sizes(), loc.options()) : at::empty({0}, loc.options());
  at::Tensor grad_weight = output_mask[2] ? at::zeros({n.B, n.Q, n.K}, loc.options())
                                          : at::empty({0}, loc.options());
  // No sample, or no channel to take a gradient through: every gradient is the zero above (and
  // the row sort, whose buckets grow with B * H, is not needed).
  if (n.samples() == 0 || n.C == 0) {
    return {grad_acc.to(value.scalar_type()), grad_loc, grad_weight};
  }
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, value.scalar_type(), kBackward, [&] {
    using value_t = scalar_t;
    AT_DISPATCH_FLOATING_TYPES(loc.scalar_type(), kBackward, [&] {
      using acc_t = at::opmath_type<value_t>;
      BackwardArgs<value_t, scalar_t> a{
          n,
          grad_out.const_data_ptr<value_t>(),
          value.const_data_ptr<value_t>(),
          loc.const_data_ptr<scalar_t>(),
          weight ? weight->const_data_ptr<scalar_t>() : nullptr,
          output_mask[0] ? grad_acc.mutable_data_ptr<acc_t>() : nullptr,
          output_mask[1] ? grad_loc.mutable_data_ptr<scalar_t>() : nullptr,
          output_mask[2] ? grad_weight.mutable_data_ptr<scalar_t>() : nullptr};
      backward_kernel(a);
    });
  });
  return {grad_acc.to(value.scalar_type()), grad_loc, grad_weight};
}

TORCH_LIBRARY_IMPL(uno, CPU, m) {
  m.impl("deformable_gather", &deformable_gather_cpu);
  m.impl("deformable_gather_backward", &deformable_gather_backward_cpu);
}

}  // namespace uno
