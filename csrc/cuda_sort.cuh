// Stable device-wide radix sort of (key, value) int64 pairs by keys in [0, max_key] (CUB), shared
// by the kernels that reorder work by cell: only the keys' low bits get sorting passes.
#pragma once

#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <cuda_runtime.h>

#include <cub/device/device_radix_sort.cuh>

#include <cstdint>
#include <utility>

namespace uno {

// {keys sorted, values in that order}; equal keys keep their input order.
inline std::pair<at::Tensor, at::Tensor> sort_pairs_by_key(const at::Tensor& keys,
                                                           const at::Tensor& values,
                                                           int64_t max_key, cudaStream_t stream) {
  const int64_t n = keys.numel();
  at::Tensor keys_sorted = at::empty_like(keys);
  at::Tensor values_sorted = at::empty_like(values);
  if (n == 0) return {keys_sorted, values_sorted};
  int end_bit = 1;
  while (end_bit < 64 && (uint64_t(1) << end_bit) <= static_cast<uint64_t>(max_key)) ++end_bit;
  const auto* k_in = reinterpret_cast<const uint64_t*>(keys.const_data_ptr<int64_t>());
  auto* k_out = reinterpret_cast<uint64_t*>(keys_sorted.mutable_data_ptr<int64_t>());
  const int64_t* v_in = values.const_data_ptr<int64_t>();
  int64_t* v_out = values_sorted.mutable_data_ptr<int64_t>();
  size_t bytes = 0;
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(nullptr, bytes, k_in, k_out, v_in, v_out, n, 0,
                                                 end_bit, stream));
  at::Tensor temp = at::empty({static_cast<int64_t>(bytes)}, keys.options().dtype(at::kByte));
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(temp.data_ptr(), bytes, k_in, k_out, v_in, v_out,
                                                 n, 0, end_bit, stream));
  return {keys_sorted, values_sorted};
}

}  // namespace uno
