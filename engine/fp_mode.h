// SPDX-License-Identifier: Apache-2.0
// The floating-point mode of every engine call: round to nearest, flush-to-zero and
// denormals-are-zero, for the scope of the call; the caller's mode is restored on exit.
//
// Round to nearest makes results independent of the caller's rounding mode (under
// round-upward they would move by up to 7e-4 and 2 threads would differ from 1 thread);
// FTZ/DAZ keep denormal activations off the slow microcode path (a latency spike). Worker
// threads hold it for their lifetime. Nested guards are harmless.
#pragma once

#include <cfenv>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

namespace dpmt::engine {

class FpModeGuard {
 public:
  FpModeGuard() : round_(std::fegetround()) {
    if (round_ != FE_TONEAREST) std::fesetround(FE_TONEAREST);  // x87 and SSE rounding
#if defined(__x86_64__) || defined(__i386__)
    csr_ = _mm_getcsr();
    _mm_setcsr((csr_ | kFtzDaz) & ~kRoundingBits);
#endif
  }
  ~FpModeGuard() {
#if defined(__x86_64__) || defined(__i386__)
    _mm_setcsr(csr_);
#endif
    if (round_ != FE_TONEAREST) std::fesetround(round_);
  }
  FpModeGuard(const FpModeGuard&) = delete;
  FpModeGuard& operator=(const FpModeGuard&) = delete;

 private:
  static constexpr unsigned kFtzDaz = 0x8040u;        // MXCSR FTZ (bit 15) | DAZ (bit 6)
  static constexpr unsigned kRoundingBits = 0x6000u;  // MXCSR RC (bits 13-14); 0 = nearest
  int round_;
  unsigned csr_ = 0;
};

}  // namespace dpmt::engine
