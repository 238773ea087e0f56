// SPDX-License-Identifier: Apache-2.0
// The matrix-vector loops of every AVX-512 product with fp32 inputs and sums, on weights stored
// as fp32 (matvec_avx512.cpp) or as bf16 widened to fp32 in registers (matvec_w16_avx512.cpp;
// the int8-stored products sum in integers: matvec_w8_avx512_inline.h). Four-row groups, one
// prefetch per cache line of each row, the same row order; matmat for the narrow form (fp32's
// own matmat reads each row once for up to 8 vectors). A `Stored` policy gives the element type
// and how 16 of them become fp32 lanes. y[r] = sum_c widen(W[r][c]) x[c] + bias[r]. Include only
// from files compiled with AVX-512 flags.
#pragma once

#include <immintrin.h>

#include <cstddef>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {
namespace {

// One row's sum, as every caller computes it (so matmat and matvec agree bit for bit).
template <typename Stored>
inline float stored_row_dot(const typename Stored::T* w, const float* x, int full, __mmask16 tail) {
  __m512 a = _mm512_setzero_ps();
  for (int c = 0; c < full; c += 16) a = _mm512_fmadd_ps(Stored::widen(w + c), _mm512_loadu_ps(x + c), a);
  if (tail) a = _mm512_fmadd_ps(Stored::widen(w + full, tail), _mm512_maskz_loadu_ps(tail, x + full), a);
  return _mm512_reduce_add_ps(a);
}

// A row's sum to its output: plus its bias (if any).
inline float stored_out(float sum, const float* bias, int r) { return sum + (bias ? bias[r] : 0.f); }

template <typename Stored>
void stored_matvec(const typename Stored::T* W, int cols, const float* x, const float* bias,
                   float* y, int row_begin, int row_end, bool reverse) {
  using T = typename Stored::T;
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(cols) * sizeof(T))) * (reverse ? -1 : 1);
  constexpr int kLine = int(64 / sizeof(T));  // elements per cache line
  auto group = [&](int r) {
    const T* w0 = W + static_cast<size_t>(r) * cols;
    const T* w1 = w0 + cols;
    const T* w2 = w1 + cols;
    const T* w3 = w2 + cols;
    __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
    for (int c = 0; c < full; c += 16) {
      if ((c & (kLine - 1)) == 0) {  // one prefetch per cache line of each row
        prefetch_ahead(w0 + c, pf);
        prefetch_ahead(w1 + c, pf);
        prefetch_ahead(w2 + c, pf);
        prefetch_ahead(w3 + c, pf);
      }
      const __m512 xv = _mm512_loadu_ps(x + c);
      a0 = _mm512_fmadd_ps(Stored::widen(w0 + c), xv, a0);
      a1 = _mm512_fmadd_ps(Stored::widen(w1 + c), xv, a1);
      a2 = _mm512_fmadd_ps(Stored::widen(w2 + c), xv, a2);
      a3 = _mm512_fmadd_ps(Stored::widen(w3 + c), xv, a3);
    }
    if (tail) {
      const __m512 xv = _mm512_maskz_loadu_ps(tail, x + full);
      a0 = _mm512_fmadd_ps(Stored::widen(w0 + full, tail), xv, a0);
      a1 = _mm512_fmadd_ps(Stored::widen(w1 + full, tail), xv, a1);
      a2 = _mm512_fmadd_ps(Stored::widen(w2 + full, tail), xv, a2);
      a3 = _mm512_fmadd_ps(Stored::widen(w3 + full, tail), xv, a3);
    }
    y[r] = stored_out(_mm512_reduce_add_ps(a0), bias, r);
    y[r + 1] = stored_out(_mm512_reduce_add_ps(a1), bias, r + 1);
    y[r + 2] = stored_out(_mm512_reduce_add_ps(a2), bias, r + 2);
    y[r + 3] = stored_out(_mm512_reduce_add_ps(a3), bias, r + 3);
  };
  auto single = [&](int r) {
    y[r] = stored_out(stored_row_dot<Stored>(W + static_cast<size_t>(r) * cols, x, full, tail), bias, r);
  };
  visit_rows(row_begin, row_end, reverse, group, single);
}

template <typename Stored>
void stored_matmat(const typename Stored::T* W, int cols, const float* X, size_t ldx, int nx,
                   const float* bias, float* Y, size_t ldy, int row_begin, int row_end) {
  const int full = cols & ~15;
  const __mmask16 tail = static_cast<__mmask16>((1u << (cols - full)) - 1);
  for (int r = row_begin; r < row_end; ++r)
    for (int j = 0; j < nx; ++j)
      Y[size_t(j) * ldy + r] = stored_out(
          stored_row_dot<Stored>(W + static_cast<size_t>(r) * cols, X + size_t(j) * ldx, full, tail), bias, r);
}

}  // namespace
}  // namespace dpmt::kernels
