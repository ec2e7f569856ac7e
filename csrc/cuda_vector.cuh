// Aligned vectors of V consecutive channels for the CUDA kernels: one 16-byte (or smaller) load or
// store per lane, so a channels-last row is read and written in coalesced transactions.
#pragma once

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

}  // namespace uno
