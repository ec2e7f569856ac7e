// msda_gather: multi-scale deformable attention's sampling, every level and head in one op.
//
// Args:
//   value  [B, N, heads, D]        float32 | float64 | bfloat16 | float16: the L levels' maps,
//                                  each row-major (rows x cols tokens), concatenated along N
//                                  (N = sum of rows_l * cols_l), each token holding `heads` rows
//                                  of D channels.
//   shapes [2 L]                   (rows_0, cols_0, rows_1, cols_1, ...), 1 <= L <= kMaxLevels,
//                                  every entry >= 1.
//   loc    [B, Q, heads, L, P, 2]  float32 | float64, in pixels of level l:
//                                  loc[..., 0] = x along cols, loc[..., 1] = y along rows, pixel
//                                  (i, j) centred at (j + 0.5, i + 0.5), zeros outside the level;
//                                  a non-finite entry makes its sample contribute zero (and get
//                                  zero gradient). Exactly deformable_gather's convention per level.
//   weight [B, Q, heads, L, P]     loc's dtype.
//   Any strides (common.h's dense): a non-contiguous input is read through a contiguous copy.
// Returns:
//   out    [B, Q, heads, D]        value's dtype, out[b, q, h] = sum over l, p of
//                                  weight[b, q, h, l, p] * bilinear(level l of value[b, :, h],
//                                  loc[b, q, h, l, p]), accumulated in float32 (float64 for a
//                                  float64 value) and rounded once.
//
// Backward: grad_out [B, Q, heads, D] (value's dtype, any strides) and output_mask [3] give
//   grad_value  [B, N, heads, D]       value's dtype (accumulated in float32 / float64),
//   grad_loc    [B, Q, heads, L, P, 2] loc's dtype,
//   grad_weight [B, Q, heads, L, P]    loc's dtype;
//   a gradient whose output_mask entry is false is returned empty (shape [0]) and not computed.
//
// The gradient of the map is a gather, not a scatter: every sample is keyed by (batch, level cell
// of its top-left corner, head) and the samples are put in key order (stable, so equal keys keep
// their input order); each map row (b, n, h) then sums, in that fixed order, the samples whose
// top-left corner is the cell itself or its left, upper and upper-left neighbour, and is written
// once. No atomics, the same result for any thread count or launch shape.
#pragma once

#include <array>
#include <tuple>

#include "common.h"
#include "deformable_gather.h"

namespace uno {
namespace msda {

constexpr const char* kForward = "msda_gather";
constexpr const char* kBackward = "msda_gather_backward";
constexpr int kMaxLevels = 8;

// Sizes of one call and, per level, its shape, its first token in value's N and its first key.
// Trivially copyable, passed by value to the CUDA kernels.
struct Geometry {
  int64_t B = 0, N = 0, Q = 0, heads = 0, D = 0, L = 0, P = 0;
  int64_t rows[kMaxLevels] = {}, cols[kMaxLevels] = {};
  int64_t start[kMaxLevels] = {};      // first token of level l
  int64_t key_start[kMaxLevels] = {};  // first corner cell of level l: sum of (rows + 1)(cols + 1)
  int64_t corner_cells = 0;            // corner cells of all levels (per batch and head)

  UNO_HD int64_t samples() const { return B * Q * heads * L * P; }
  UNO_HD int64_t samples_per_row() const { return L * P; }  // samples of one (b, q, h)
  // Keys in [0, num_keys); num_keys itself marks a sample with no corner on its level.
  UNO_HD int64_t num_keys() const { return B * corner_cells * heads; }

  // Element offset of the D channels of head h at cell (y, x) of level l in value[b].
  UNO_HD int64_t row(int64_t b, int64_t h, int l, int64_t y, int64_t x) const {
    return ((b * N + start[l] + y * cols[l] + x) * heads + h) * D;
  }
  // The key of a sample of (b, h) on level l whose top-left corner is (x0, y0), both >= -1.
  UNO_HD int64_t key(int64_t b, int64_t h, int l, int64_t y0, int64_t x0) const {
    return (b * corner_cells + key_start[l] + (y0 + 1) * (cols[l] + 1) + x0 + 1) * heads + h;
  }
  UNO_HD int level_of(int64_t s) const { return static_cast<int>((s / P) % L); }
};

// Flat sample index s = (((b * Q + q) * heads + h) * L + l) * P + p; its (b, q, h) row is s / (L P).
struct Sample {
  int64_t b, h;
  int l;
};

UNO_HD Sample sample_of(const Geometry& g, int64_t s) {
  const int64_t bqh = s / g.samples_per_row();
  return {bqh / (g.Q * g.heads), bqh % g.heads, g.level_of(s)};
}

// The sample's corners on its level (deformable_gather's bilinear_at, level l's shape).
template <typename acc_t, typename loc_t>
UNO_HD gather::Bilinear<acc_t> sample_bilinear(const Geometry& g, int l, const loc_t* loc,
                                               int64_t s) {
  return gather::bilinear_at<acc_t>(loc[2 * s], loc[2 * s + 1], g.rows[l], g.cols[l]);
}

// Key of a sample of (b, h) on level l with corners bl (num_keys when no corner is on the level).
// Depends on loc only through the corner (x0, y0), which bilinear_at computes in loc's dtype
// whatever acc_t is, so every backend and accumulator type keys a sample alike.
template <typename acc_t>
UNO_HD int64_t corner_key(const Geometry& g, int64_t b, int64_t h, int l,
                          const gather::Bilinear<acc_t>& bl) {
  return bl.any ? g.key(b, h, l, bl.y0, bl.x0) : g.num_keys();
}

template <typename loc_t>
UNO_HD int64_t sample_key(const Geometry& g, const loc_t* loc, int64_t s) {
  const Sample sm = sample_of(g, s);
  return corner_key(g, sm.b, sm.h, sm.l, sample_bilinear<loc_t>(g, sm.l, loc, s));
}

// The four keys whose samples reach cell (y, x) of level l for (b, h), with the corner of the cell
// in each, in the order every backend sums them: the left column first (keys at x - 1: corner 1
// of the row's own key, then corner 3 of the row above), then the cell's column (corner 0, then
// corner 2 of the row above).
struct CellSources {
  int64_t key[4];
  int corner[4];
};

UNO_HD CellSources cell_sources(const Geometry& g, int64_t b, int64_t h, int l, int64_t y,
                                int64_t x) {
  return {{g.key(b, h, l, y, x - 1), g.key(b, h, l, y - 1, x - 1), g.key(b, h, l, y, x),
           g.key(b, h, l, y - 1, x)},
          {1, 3, 0, 2}};
}

// Builds the geometry from value [B, N, heads, D], the flat shapes list and loc; checks the shapes
// list (errors name 'shapes').
inline Geometry make_geometry(const char* op, const at::Tensor& value, c10::IntArrayRef shapes,
                              const at::Tensor& loc) {
  UNO_CHECK_ARG(shapes.size() % 2 == 0 && shapes.size() >= 2 &&
                    shapes.size() <= size_t(2 * kMaxLevels),
                op, "shapes",
                "must list (rows, cols) of 1 to ", kMaxLevels, " levels (2 L entries), got ",
                shapes);
  Geometry g;
  g.B = value.size(0);
  g.N = value.size(1);
  g.heads = value.size(2);
  g.D = value.size(3);
  g.L = static_cast<int64_t>(shapes.size() / 2);
  g.Q = loc.size(1);
  g.P = loc.size(4);
  int64_t tokens = 0, corners = 0;
  for (int64_t l = 0; l < g.L; ++l) {
    g.rows[l] = shapes[2 * l];
    g.cols[l] = shapes[2 * l + 1];
    UNO_CHECK_ARG(g.rows[l] >= 1 && g.cols[l] >= 1, op, "shapes",
                  "must have every rows and cols >= 1, got ", shapes);
    g.start[l] = tokens;
    g.key_start[l] = corners;
    tokens += g.rows[l] * g.cols[l];
    corners += (g.rows[l] + 1) * (g.cols[l] + 1);
  }
  g.corner_cells = corners;
  UNO_CHECK_ARG(tokens == g.N, op, "value",
                "must have N = sum of rows * cols over the levels (", tokens,
                ") in dimension 1, got shape ", value.sizes());
  return g;
}

// Argument checks shared by the CPU and CUDA entry points; errors name the argument.
inline Geometry check_inputs(const char* op, const at::Tensor& value, c10::IntArrayRef shapes,
                             const at::Tensor& loc, const at::Tensor& weight) {
  check_dim(value, op, "value", 4);
  check_dtype(value, op, "value", {at::kFloat, at::kDouble, at::kBFloat16, at::kHalf});
  check_dim(loc, op, "loc", 6);
  check_dtype(loc, op, "loc", {at::kFloat, at::kDouble});
  check_size(loc, op, "loc", 0, value.size(0));
  check_size(loc, op, "loc", 2, value.size(2));
  check_size(loc, op, "loc", 5, 2);
  check_same_device(loc, value, op, "loc", "value");
  const Geometry g = make_geometry(op, value, shapes, loc);
  check_size(loc, op, "loc", 3, g.L);
  check_dim(weight, op, "weight", 5);
  check_same_dtype(weight, loc, op, "weight", "loc");
  for (int64_t d = 0; d < 5; ++d) check_size(weight, op, "weight", d, loc.size(d));
  check_same_device(weight, value, op, "weight", "value");
  return g;
}

inline void check_grad_out(const char* op, const at::Tensor& grad_out, const at::Tensor& value,
                           const at::Tensor& loc) {
  check_dim(grad_out, op, "grad_out", 4);
  check_same_dtype(grad_out, value, op, "grad_out", "value");
  check_size(grad_out, op, "grad_out", 0, value.size(0));
  check_size(grad_out, op, "grad_out", 1, loc.size(1));
  check_size(grad_out, op, "grad_out", 2, value.size(2));
  check_size(grad_out, op, "grad_out", 3, value.size(3));
  check_same_device(grad_out, value, op, "grad_out", "value");
}

}  // namespace msda

at::Tensor msda_gather_cpu(const at::Tensor& value, c10::IntArrayRef shapes, const at::Tensor& loc,
                           const at::Tensor& weight);
std::tuple<at::Tensor, at::Tensor, at::Tensor> msda_gather_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& value, c10::IntArrayRef shapes,
    const at::Tensor& loc, const at::Tensor& weight, std::array<bool, 3> output_mask);

}  // namespace uno
