// Shared by every op: the host/device qualifier, argument checks whose errors name the argument,
// the contiguous view of an input and the CPU kernels' chunk size.
//
// Every check raises c10::Error (a Python RuntimeError) of the form
//   "<op>: argument '<name>' <what is wrong>, got <what was given>"
// so a user can tell which input to fix without reading the kernel.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <optional>
#include <vector>

#if defined(__CUDACC__)
#define UNO_HD __host__ __device__ __forceinline__
#else
#define UNO_HD inline
#endif

namespace uno {

// std::isfinite is host-only; device code has the CUDA builtin.
UNO_HD bool is_finite(double x) {
#if defined(__CUDA_ARCH__)
  return isfinite(x);
#else
  return std::isfinite(x);
#endif
}

#define UNO_CHECK_ARG(cond, op, name, ...) \
  TORCH_CHECK((cond), op, ": argument '", name, "' ", __VA_ARGS__)

// None passed for a Tensor argument arrives as an undefined tensor; the checks below that may see
// an argument first name it instead of failing on its missing device or shape.
inline void check_defined(const at::Tensor& t, const char* op, const char* name) {
  UNO_CHECK_ARG(t.defined(), op, name, "must be a tensor, got None");
}

inline void check_dim(const at::Tensor& t, const char* op, const char* name, int64_t dim) {
  check_defined(t, op, name);
  UNO_CHECK_ARG(t.dim() == dim, op, name, "must have ", dim, " dimensions, got shape ", t.sizes());
}

inline void check_size(const at::Tensor& t, const char* op, const char* name, int64_t dim,
                       int64_t size) {
  UNO_CHECK_ARG(t.size(dim) == size, op, name, "must have size ", size, " in dimension ", dim,
                ", got shape ", t.sizes());
}

inline void check_dtype(const at::Tensor& t, const char* op, const char* name,
                        std::initializer_list<at::ScalarType> allowed) {
  check_defined(t, op, name);
  bool ok = false;
  for (auto s : allowed) ok = ok || t.scalar_type() == s;
  UNO_CHECK_ARG(ok, op, name, "has an unsupported dtype, got ", t.scalar_type());
}

inline void check_same_dtype(const at::Tensor& t, const at::Tensor& ref, const char* op,
                             const char* name, const char* ref_name) {
  UNO_CHECK_ARG(t.scalar_type() == ref.scalar_type(), op, name, "must have the dtype of '",
                ref_name, "' (", ref.scalar_type(), "), got ", t.scalar_type());
}

inline void check_same_device(const at::Tensor& t, const at::Tensor& ref, const char* op,
                              const char* name, const char* ref_name) {
  check_defined(t, op, name);
  UNO_CHECK_ARG(t.device() == ref.device(), op, name, "must be on the device of '", ref_name,
                "' (", ref.device(), "), got ", t.device());
}

// Items per at::parallel_for chunk for items of `work_per_item` multiply-adds each: about
// GRAIN_SIZE of them per chunk (the CPU kernels of the two gathers).
inline int64_t grain_for(int64_t work_per_item) {
  return std::max<int64_t>(1, at::internal::GRAIN_SIZE / std::max<int64_t>(1, work_per_item));
}

// The kernels index their tensors as dense row-major buffers, but every entry point accepts
// inputs of any strides (a transposed view, a slice, the layout torch.compile picked for a saved
// tensor): it reads such an input through a contiguous copy, and uses a contiguous one as it is,
// with no copy. None (an undefined tensor) stays undefined, for the checks to name.
inline at::Tensor dense(const at::Tensor& t) { return t.defined() ? t.contiguous() : t; }

inline std::optional<at::Tensor> dense(const std::optional<at::Tensor>& t) {
  return t.has_value() ? std::optional<at::Tensor>(dense(*t)) : std::nullopt;
}

inline void check_device(const at::Tensor& t, const char* op, const char* name,
                         c10::DeviceType type) {
  check_defined(t, op, name);
  UNO_CHECK_ARG(t.device().type() == type, op, name, "must be on ", type, ", got ", t.device());
}

inline void check_finite_list(c10::ArrayRef<double> v, const char* op, const char* name,
                              int64_t size) {
  UNO_CHECK_ARG(static_cast<int64_t>(v.size()) == size, op, name, "must have ", size,
                " entries, got ", v.size());
  for (double x : v) UNO_CHECK_ARG(std::isfinite(x), op, name, "must be finite, got ", v);
}

inline void check_positive_list(c10::ArrayRef<double> v, const char* op, const char* name,
                                int64_t size) {
  check_finite_list(v, op, name, size);
  for (double x : v) UNO_CHECK_ARG(x > 0, op, name, "must be positive, got ", v);
}

// A grid shape: `size` positive cell counts whose product (the number of cells) leaves room for
// 64-bit flat indices, so that allocating the grid cannot overflow its byte count.
inline void check_positive_list(c10::ArrayRef<int64_t> v, const char* op, const char* name,
                                int64_t size) {
  UNO_CHECK_ARG(static_cast<int64_t>(v.size()) == size, op, name, "must have ", size,
                " entries, got ", v.size());
  double cells = 1.0;  // in double: the int64 product may overflow
  for (int64_t x : v) {
    UNO_CHECK_ARG(x > 0, op, name, "must be positive, got ", v);
    cells *= static_cast<double>(x);
  }
  UNO_CHECK_ARG(cells < 0x1p62, op, name, "gives a grid too large to index, got ", v);
}

inline void check_finite_scalar(double x, const char* op, const char* name) {
  UNO_CHECK_ARG(std::isfinite(x), op, name, "must be finite, got ", x);
}

}  // namespace uno
