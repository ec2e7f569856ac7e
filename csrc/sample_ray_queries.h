// sample_ray_queries: UnO's occupancy pseudo-labels (paper §3.1) drawn from LiDAR rays.
//
// Args:
//   origins  [R, 3] float32|float64  sensor position at each ray's emission time (m, ego frame)
//   points   [R, 3] same dtype       the ray's return (m)
//   times    [R]    same dtype       emission time (s, relative to the reference time t')
//   pos_mask [R]    bool             rays eligible for positives (future rays)
//   neg_mask [R]    bool             rays eligible for negatives (current and future rays)
//   n_pos, n_neg >= 0                number of positive / negative queries (N = n_pos + n_neg,
//                                    at most kMaxQueries so that the outputs' bytes fit int64)
//   delta > 0 (m)                    length of the occupied buffer behind each return, at most
//                                    the largest value of the points' dtype
//   seed                             key of the counter-based RNG (csrc/philox.h)
//   mode  "balanced" | "unbalanced"
//   Tensors of any strides (common.h's dense): a non-contiguous one is read through a copy.
// Returns:
//   queries   [N, 4] dtype of points  (x, y, z, t): a point on a segment, t = the ray's time
//   labels    [N]    bool             true = occupied (the point lies on an R+ segment)
//   ray_index [N]    int64            the ray each query was drawn from
//
// Segments of ray r with origin s and return p: R- = open segment (s, p) of length |p - s|;
// R+ = [p, p + delta * unit(p - s)] of length delta. A ray whose length is zero or not finite, or
// whose time is not finite, is eligible for neither set; lengths are computed without squaring
// out of range (ray_length), so a ray of finite non-zero length is never dropped. A ray whose
// return lies within delta of the range of the points' dtype (|p_c| + delta above its largest
// value) is not eligible for positives, whose queries could not be represented.
//   balanced:   rows [0, n_pos) uniform on the union of R+ (ray uniform among positive-eligible
//               rays, offset u * delta behind p); rows [n_pos, N) uniform on the union of R- (ray
//               picked with probability proportional to its length, point s + u (p - s)).
//   unbalanced: all N rows uniform on the union of R- (negative-eligible rays) and R+
//               (positive-eligible rays), labelled by the segment they fall in.
// An empty set with a count > 0 to draw from it is an error naming the mask; a total length of
// the eligible segments beyond float64 is an error naming 'points'.
//
// Algorithm (same on CPU and CUDA): rays are split into chunks (kChunk rays on the CPU, fewer on
// CUDA, so that more blocks run at once); pass 1 sums each chunk's weights in float64 and counts
// its weighted rays, pass 2 scans the chunk sums, pass 3
// writes a compacted table per weight set: the rays of positive weight and the inclusive prefix
// sums of their weights (a table of unit weights, the balanced positives, needs no sums). On the
// CPU the table sizes size the tables; CUDA sizes them for every ray (up to 4.2M rays; beyond, it
// waits for the sizes), its kernels read the sizes on the device, and the sizes reach the host
// (for the empty-set error) while the sampling runs.
// Row j of stream
// (0 balanced positives, 1 balanced negatives, 2 unbalanced) draws Philox4x32-10 with counter
// (j mod 2^32, j / 2^32, stream, 0) and key (seed mod 2^32, seed / 2^32): words 0-1 give u_ray
// (53 bits), word 2 u_label, word 3 u_along in (0, 1). Its ray is the first table entry whose
// prefix sum exceeds u_ray * total (upper-bound binary search). Every sum has a fixed order, so
// the output depends only on the inputs and the seed, never on threads or runs; CPU and CUDA
// differ only in the order of the prefix sums, so they choose other rays only where u_ray * total
// falls within rounding of a boundary.
#pragma once

#include <ATen/ATen.h>

#include <cstdint>
#include <limits>
#include <tuple>
#include <vector>

#include "common.h"
#include "philox.h"

namespace uno {
namespace sampler {

// Rays per chunk of the deterministic prefix sum.
constexpr int64_t kChunk = 2048;

// The most queries one call returns: N * 4 float64 coordinates must fit int64 bytes.
constexpr int64_t kMaxQueries = INT64_MAX / 32;

UNO_HD int64_t chunks(int64_t num_rays, int64_t chunk = kChunk) { return (num_rays + chunk - 1) / chunk; }

// Philox sub-streams: each kind of row draws from its own stream, indexed by its row within it.
constexpr uint32_t kStreamPositive = 0;
constexpr uint32_t kStreamNegative = 1;
constexpr uint32_t kStreamUnion = 2;

template <typename scalar_t>
struct RayInputs {
  const scalar_t* origins;  // [R, 3]
  const scalar_t* points;   // [R, 3]
  const scalar_t* times;    // [R]
  const bool* pos_mask;     // [R]
  const bool* neg_mask;     // [R]
  int64_t num_rays;
};

// A compacted weight table: the rays of positive weight in ray order, with the inclusive prefix
// sums of their weights (float64), or cum == nullptr when every weight is 1.
struct Table {
  const int64_t* ray;
  const double* cum;
  int64_t size;
};

struct Plan {
  Table table[2];  // balanced: 0 = positives (weight 1), 1 = negatives (length); unbalanced: 0
  int64_t n_pos;
  double delta;
  uint32_t key[2];
  bool balanced;
};

// Lengths (m) of the segments a ray contributes; zero for a set it is not eligible for.
struct Segments {
  double neg;     // |p - s| when negative-eligible
  double pos;     // delta when positive-eligible
  double length;  // |p - s| when eligible for either set
};

// |d|^2 rounded the same on host and device (no fused multiply-add), so that CPU and CUDA weigh
// every ray identically and differ only in the order of the prefix sums.
UNO_HD double squared_norm(double dx, double dy, double dz) {
#if defined(__CUDA_ARCH__)
  return __dadd_rn(__dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy)), __dmul_rn(dz, dz));
#else
  return dx * dx + dy * dy + dz * dz;
#endif
}

// The power of two 2^e by which d is divided before squaring: 0 where |d|^2 is in range (the
// plain path, taken by finite |d| from about 1e-145 to 1e154, and by non-finite d), else the
// exponent of d's largest component, which scales the components exactly into range.
UNO_HD int norm_exponent(double dx, double dy, double dz) {
  const double sq = squared_norm(dx, dy, dz);
  if (sq >= 0x1p-968 && is_finite(sq)) return 0;  // components' squares lose < 2^-54
  if (!is_finite(dx) || !is_finite(dy) || !is_finite(dz)) return 0;  // NaN or inf
  const double m = fmax(fabs(dx), fmax(fabs(dy), fabs(dz)));
  return m == 0.0 ? 0 : ilogb(m);
}

// |d| 2^-e for e = norm_exponent(d): a normal number for every finite non-zero d.
UNO_HD double scaled_length(double dx, double dy, double dz, int e) {
  return sqrt(squared_norm(ldexp(dx, -e), ldexp(dy, -e), ldexp(dz, -e)));
}

// |d| without squaring out of range, so that a finite non-zero ray never gets length 0 or inf.
// Other rays take the plain path, and host and device round every step alike. A non-finite
// component gives a non-finite length.
UNO_HD double ray_length(double dx, double dy, double dz) {
  const int e = norm_exponent(dx, dy, dz);
  return ldexp(scaled_length(dx, dy, dz, e), e);
}

// The segments of a ray with origin s, return p and time `time` (pos / neg: its mask entries).
template <typename scalar_t>
UNO_HD Segments segments_of(const scalar_t* s, const scalar_t* p, scalar_t time, bool pos,
                            bool neg, double delta) {
  Segments seg{0.0, 0.0, 0.0};
  const double length = ray_length(static_cast<double>(p[0]) - s[0],
                                   static_cast<double>(p[1]) - s[1],
                                   static_cast<double>(p[2]) - s[2]);
  // A non-finite coordinate makes the length NaN or inf.
  if (!(length > 0.0) || !is_finite(length) || !is_finite(static_cast<double>(time))) return seg;
  seg.length = length;
  seg.neg = neg ? length : 0.0;
  // The buffer behind p must stay inside scalar_t's range, or its queries would be inf.
  const double top = static_cast<double>(std::numeric_limits<scalar_t>::max());
  const bool buffer_fits = fabs(static_cast<double>(p[0])) + delta <= top &&
                           fabs(static_cast<double>(p[1])) + delta <= top &&
                           fabs(static_cast<double>(p[2])) + delta <= top;
  seg.pos = pos && buffer_fits ? delta : 0.0;
  return seg;
}

template <typename scalar_t>
UNO_HD Segments ray_segments(const RayInputs<scalar_t>& in, int64_t r, double delta) {
  const bool pos = in.pos_mask[r], neg = in.neg_mask[r];
  if (!pos && !neg) return Segments{0.0, 0.0, 0.0};  // never read the geometry of rays no mask selects
  return segments_of(in.origins + 3 * r, in.points + 3 * r, in.times[r], pos, neg, delta);
}

UNO_HD int num_tables(bool balanced) { return balanced ? 2 : 1; }

// Whether a table's weights are all 1 (its prefix sums are then not stored).
UNO_HD bool unit_weights(bool balanced, int table) { return balanced && table == 0; }

// The weight of a ray in a table (zero = not in it).
UNO_HD double table_weight(const Segments& seg, bool balanced, int table) {
  if (!balanced) return seg.neg + seg.pos;
  if (table == 0) return seg.pos > 0.0 ? 1.0 : 0.0;  // uniform among positive-eligible rays
  return seg.neg;
}

// The branch-free upper-bound search (first k with cum[k] > target) in two steps, so that the CPU
// can run a batch of searches in lockstep: their loads overlap, where one search is a chain of
// dependent loads. All searches of a table take the same steps, which depend only on its size.
UNO_HD int64_t search_step(const double* cum, int64_t base, int64_t half, double target) {
  return cum[base + half] <= target ? base + half : base;
}

UNO_HD int64_t search_last(const double* cum, int64_t base, double target) {
  return base + (cum[base] <= target ? 1 : 0);
}

// First k in [0, n) with cum[k] > target, or n when there is none (n >= 1).
UNO_HD int64_t upper_bound(const double* cum, int64_t n, double target) {
  int64_t base = 0;
  for (; n > 1; n -= n / 2) base = search_step(cum, base, n / 2, target);
  return search_last(cum, base, target);
}

// The slot of a table whose weight interval holds u * total, u in [0, 1); target = u * total.
UNO_HD double table_target(const Table& t, double u) { return u * t.cum[t.size - 1]; }

UNO_HD int64_t clamp_slot(const Table& t, int64_t k) {
  return k < t.size ? k : t.size - 1;  // u * total can round up to total
}

// A table of unit weights is indexed directly: the slot the search would find, without it.
UNO_HD int64_t table_slot(const Table& t, double u) {
  return clamp_slot(t, t.cum == nullptr ? static_cast<int64_t>(u * t.size)
                                        : upper_bound(t.cum, t.size, table_target(t, u)));
}

// The random numbers of output row i.
struct Draw {
  double u_ray;    // [0, 1): picks the ray
  double u_label;  // [0, 1): picks R- or R+ within the ray (unbalanced)
  double u_along;  // (0, 1): position along the segment
  bool positive_row;  // a row of the balanced positives
};

// The table row i draws its ray from.
UNO_HD int row_table(const Plan& plan, int64_t i) {
  return plan.balanced && i >= plan.n_pos ? 1 : 0;
}

UNO_HD Draw draw(const Plan& plan, int64_t i) {
  Draw d;
  uint32_t stream = kStreamUnion;
  int64_t j = i;
  d.positive_row = plan.balanced && i < plan.n_pos;
  if (plan.balanced) {
    stream = d.positive_row ? kStreamPositive : kStreamNegative;
    j = d.positive_row ? i : i - plan.n_pos;
  }
  const Philox4x32 x = philox4x32_10(static_cast<uint32_t>(j), static_cast<uint32_t>(j >> 32),
                                     stream, 0u, plan.key[0], plan.key[1]);
  d.u_ray = uniform53(x.v[0], x.v[1]);
  d.u_label = uniform32(x.v[2]);
  d.u_along = uniform32_open(x.v[3]);
  return d;
}

struct Sample {
  double xyz[3];
  bool positive;
};

// The query for draw d on a ray with segments seg, origin s and return p (seg has positive weight
// in d's table).
template <typename scalar_t>
UNO_HD Sample place_on(const Segments& seg, const scalar_t* s, const scalar_t* p, const Plan& plan,
                       const Draw& d) {
  Sample out;
  out.positive = plan.balanced ? d.positive_row
                               : d.u_label * (seg.neg + seg.pos) >= seg.neg;
  // Positives step u * delta past p along the unit direction, negatives sit at s + u (p - s),
  // u in (0, 1). The unit direction is formed from the scaled components (norm_exponent): a
  // ray of subnormal length |p - s| has a length rounded to a few bits, and dividing by it would
  // step off the ray (or past p + delta).
  double dc[3];
  for (int c = 0; c < 3; ++c) dc[c] = static_cast<double>(p[c]) - s[c];
  const int e = norm_exponent(dc[0], dc[1], dc[2]);
  const double scaled = scaled_length(dc[0], dc[1], dc[2], e);
  const double past = d.u_along * plan.delta;
  for (int c = 0; c < 3; ++c) {
    const double unit = ldexp(dc[c], -e) / scaled;
    out.xyz[c] = out.positive ? p[c] + past * unit : s[c] + d.u_along * dc[c];
  }
  return out;
}

// The query on ray r for draw d (r has positive weight in d's table).
template <typename scalar_t>
UNO_HD Sample place(const RayInputs<scalar_t>& in, const Plan& plan, const Draw& d, int64_t r) {
  return place_on(ray_segments(in, r, plan.delta), in.origins + 3 * r, in.points + 3 * r, plan, d);
}

// --- Host code shared by the CPU and CUDA kernels (sample_ray_queries.cpp) ---

// Argument checks; errors name the argument. Returns whether the mode is balanced.
bool check_args(const at::Tensor& origins, const at::Tensor& points, const at::Tensor& times,
                const at::Tensor& pos_mask, const at::Tensor& neg_mask, int64_t n_pos,
                int64_t n_neg, double delta, c10::string_view mode, c10::DeviceType device);

template <typename scalar_t>
RayInputs<scalar_t> ray_inputs(const at::Tensor& origins, const at::Tensor& points,
                               const at::Tensor& times, const at::Tensor& pos_mask,
                               const at::Tensor& neg_mask) {
  return {origins.data_ptr<scalar_t>(), points.data_ptr<scalar_t>(), times.data_ptr<scalar_t>(),
          pos_mask.data_ptr<bool>(),    neg_mask.data_ptr<bool>(),   origins.size(0)};
}

// Where pass 3 writes the tables (cum == nullptr for a table of unit weights).
struct TableOut {
  int64_t* ray[2];
  double* cum[2];
};

struct Tables {
  std::vector<at::Tensor> storage;  // keeps the tables alive
  TableOut out;
  Plan plan;
};

// Raises, naming the mask, when a table that rows must be drawn from is empty, and naming
// 'points' when the total weight of a table of lengths overflows float64 (sizes, totals: one
// entry per table).
void check_tables(const int64_t* sizes, const double* totals, bool balanced, int64_t n_pos,
                  int64_t n_neg);

// Allocates tables of the given capacities (num_tables(balanced) entries) on the device of
// `options` and fills the plan with them (table sizes = capacities) and the op's scalars.
Tables make_tables(const int64_t* capacity, bool balanced, int64_t n_pos, double delta,
                   int64_t seed, const at::TensorOptions& options);

// Uninitialized (queries [n, 4] in origins' dtype, labels [n] bool, ray_index [n] int64).
std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_outputs(const at::Tensor& origins,
                                                             int64_t n);

std::tuple<at::Tensor, at::Tensor, at::Tensor> sample_ray_queries_cpu(
    const at::Tensor& origins, const at::Tensor& points, const at::Tensor& times,
    const at::Tensor& pos_mask, const at::Tensor& neg_mask, int64_t n_pos, int64_t n_neg,
    double delta, int64_t seed, c10::string_view mode);

}  // namespace sampler
}  // namespace uno
