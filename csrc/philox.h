// Counter-based random numbers: Philox4x32-10 (Salmon et al., "Parallel random numbers: as easy
// as 1, 2, 3", SC 2011), shared by the CPU loops and the CUDA kernels so both draw the same stream.
//
// philox4x32_10(counter, key) is a pure function: a 128-bit counter and a 64-bit key give four
// uniformly distributed 32-bit words. An op keys it by its seed and uses the index of the sample
// (plus a sub-stream id) as the counter, so every sample is computable on its own, in any order,
// on any thread, with no generator state.
//
// Checked against the known-answer vectors of Random123 (tests/test_sampler.py).
#pragma once

#include <cstdint>

#include "common.h"

namespace uno {

struct Philox4x32 {
  uint32_t v[4];
};

UNO_HD uint32_t philox_mulhi(uint32_t a, uint32_t b) {
#if defined(__CUDA_ARCH__)
  return __umulhi(a, b);
#else
  return static_cast<uint32_t>((static_cast<uint64_t>(a) * b) >> 32);
#endif
}

// Ten rounds of Philox4x32 on counter (c0, c1, c2, c3) with key (k0, k1).
UNO_HD Philox4x32 philox4x32_10(uint32_t c0, uint32_t c1, uint32_t c2, uint32_t c3, uint32_t k0,
                                uint32_t k1) {
  constexpr uint32_t kMul0 = 0xD2511F53u, kMul1 = 0xCD9E8D57u;
  constexpr uint32_t kWeyl0 = 0x9E3779B9u, kWeyl1 = 0xBB67AE85u;
  for (int round = 0; round < 10; ++round) {
    const uint32_t hi0 = philox_mulhi(kMul0, c0), lo0 = kMul0 * c0;
    const uint32_t hi1 = philox_mulhi(kMul1, c2), lo1 = kMul1 * c2;
    c0 = hi1 ^ c1 ^ k0;
    c1 = lo1;
    c2 = hi0 ^ c3 ^ k1;
    c3 = lo0;
    k0 += kWeyl0;
    k1 += kWeyl1;
  }
  return Philox4x32{{c0, c1, c2, c3}};
}

// Uniform double in [0, 1) with 53 random bits from two words.
UNO_HD double uniform53(uint32_t hi, uint32_t lo) {
  const uint64_t bits = ((static_cast<uint64_t>(hi) << 32) | lo) >> 11;
  return static_cast<double>(bits) * 0x1.0p-53;
}

// Uniform double in [0, 1) from one word.
UNO_HD double uniform32(uint32_t x) { return static_cast<double>(x) * 0x1.0p-32; }

// Uniform double in the open interval (0, 1) from one word: 0 and 1 are never returned.
UNO_HD double uniform32_open(uint32_t x) { return (static_cast<double>(x) + 0.5) * 0x1.0p-32; }

}  // namespace uno
