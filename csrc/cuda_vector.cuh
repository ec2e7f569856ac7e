// Aligned vectors of V consecutive channels for the CUDA kernels: one 16-byte (or smaller) load or
// store per lane, so a channels-last row is read and written in coalesced transactions.
#pragma once

#include <algorithm>
#include <cstdint>
#include <initializer_list>
#include <type_traits>

namespace uno {

template <typename T, int V>
struct alignas(sizeof(T) * V) Pack {
  T v[V];
};

template <typename T, int V>
__device__ __forceinline__ Pack<T, V> load_pack(const T* p) {
  return *reinterpret_cast<const Pack<T, V>*>(p);
}

template <typename T, int V>
__device__ __forceinline__ void store_pack(T* p, const Pack<T, V>& v) {
  *reinterpret_cast<Pack<T, V>*>(p) = v;
}

// Calls f(std::integral_constant<int, V>) with V channels per vector: kBytes bytes when C and every
// row pointer allow it, else 1.
template <typename value_t, int kBytes = 16, typename F>
void with_vector_width(int64_t C, std::initializer_list<const void*> ptrs, F&& f) {
  constexpr int V = kBytes / sizeof(value_t);
  bool ok = C % V == 0;
  for (const void* p : ptrs) ok = ok && reinterpret_cast<uintptr_t>(p) % kBytes == 0;
  if (ok)
    f(std::integral_constant<int, V>{});
  else
    f(std::integral_constant<int, 1>{});
}

// Lanes of a group that owns one row of `vectors` vectors: the power of two >= vectors, at most a
// warp (a group of fewer lanes than vectors loops over them).
inline int lanes_for(int64_t vectors) {
  int lanes = 1;
  while (lanes < 32 && lanes < vectors) lanes *= 2;
  return lanes;
}

// Blocks of `per_block` items (threads, or queries) for `work` items: at least one, at most
// kMaxBlocks (the kernels' grid-stride loops cover the rest).
constexpr int64_t kMaxBlocks = int64_t(1) << 20;

inline unsigned int blocks_for(int64_t work, int64_t per_block) {
  return static_cast<unsigned int>(
      std::min<int64_t>(kMaxBlocks, std::max<int64_t>(1, (work + per_block - 1) / per_block)));
}

}  // namespace uno
