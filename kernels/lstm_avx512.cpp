// SPDX-License-Identifier: Apache-2.0
// LSTM pointwise update, the decoder's few-input term and tanh, with polynomial exp, fp32.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

namespace {

// exp(x) = 2^n * e^r, n = round(x / ln 2), |r| <= ln2 / 2; degree-7 Taylor polynomial for e^r
// (relative error below 1e-7 on that interval), 2^n applied exactly by vscalefps.
inline __m512 exp_ps(__m512 x) {
  x = _mm512_max_ps(_mm512_min_ps(x, _mm512_set1_ps(88.0f)), _mm512_set1_ps(-88.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);  // ln2 split hi/lo
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.f / 5040.f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 720.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 120.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 24.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 6.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  return _mm512_scalef_ps(p, n);
}

inline __m512 sigmoid_ps(__m512 x) {
  const __m512 one = _mm512_set1_ps(1.f);
  return _mm512_div_ps(one, _mm512_add_ps(one, exp_ps(_mm512_sub_ps(_mm512_setzero_ps(), x))));
}

// tanh(x) = sign(x) * (1 - e) / (1 + e), e = exp(-2|x|): no cancellation for large |x|, and
// for small |x| the absolute error stays near 1e-7.
inline __m512 tanh_ps(__m512 x) {
  const __m512 ax = _mm512_abs_ps(x);
  const __m512 e = exp_ps(_mm512_mul_ps(ax, _mm512_set1_ps(-2.f)));
  const __m512 one = _mm512_set1_ps(1.f);
  const __m512 t = _mm512_div_ps(_mm512_sub_ps(one, e), _mm512_add_ps(one, e));
  const __mmask16 neg = _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LT_OQ);
  return _mm512_mask_sub_ps(t, neg, _mm512_setzero_ps(), t);
}

inline __m512 gate_ps(__m512 x, Gate g) {
  if (g == Gate::hard_sigmoid)
    return _mm512_min_ps(_mm512_set1_ps(1.f),
                         _mm512_max_ps(_mm512_setzero_ps(),
                                       _mm512_fmadd_ps(x, _mm512_set1_ps(0.2f), _mm512_set1_ps(0.5f))));
  return sigmoid_ps(x);
}

}  // namespace

void lstm_pointwise_f32_avx512(int n, int stride, const float* gates, Gate gate, float* c, float* h) {
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = mask16(n - j);
    const __m512 i = gate_ps(_mm512_maskz_loadu_ps(m, gates + j), gate);
    const __m512 f = gate_ps(_mm512_maskz_loadu_ps(m, gates + stride + j), gate);
    const __m512 g = tanh_ps(_mm512_maskz_loadu_ps(m, gates + 2 * stride + j));
    const __m512 o = gate_ps(_mm512_maskz_loadu_ps(m, gates + 3 * stride + j), gate);
    const __m512 cn = _mm512_fmadd_ps(f, _mm512_maskz_loadu_ps(m, c + j), _mm512_mul_ps(i, g));
    _mm512_mask_storeu_ps(c + j, m, cn);
    _mm512_mask_storeu_ps(h + j, m, _mm512_mul_ps(o, tanh_ps(cn)));
  }
}

void lstm_input_add_f32_avx512(int rows, int in, const float* w_t, const float* bias, const float* x,
                               float* gates, int r0, int r1) {
  for (int r = r0; r < r1; r += 16) {
    const __mmask16 m = mask16(r1 - r);
    __m512 acc = _mm512_maskz_loadu_ps(m, bias + r);
    // Rounded multiply, then rounded add, as the reference does. The explicit-rounding forms
    // keep the compiler from contracting them into a fused multiply-add (-mfma here).
    constexpr int kRn = _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC;
    for (int i = 0; i < in; ++i) {
      const __m512 p = _mm512_mul_round_ps(_mm512_maskz_loadu_ps(m, w_t + size_t(i) * rows + r), _mm512_set1_ps(x[i]), kRn);
      acc = _mm512_add_round_ps(acc, p, kRn);
    }
    _mm512_mask_storeu_ps(gates + r, m, _mm512_add_round_ps(_mm512_maskz_loadu_ps(m, gates + r), acc, kRn));
  }
}

void tanh_f32_avx512(float* x, int n) {
  for (int j = 0; j < n; j += 16) {
    const __mmask16 m = mask16(n - j);
    _mm512_mask_storeu_ps(x + j, m, tanh_ps(_mm512_maskz_loadu_ps(m, x + j)));
  }
}

}  // namespace dpmt::kernels
