// SPDX-License-Identifier: Apache-2.0
// Copy or 2x2 max pool between strided activation layouts (pairs: relayout_avx512_bf16.cpp).
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

void relayout_f32_avx512(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* yv,
                         const Strided& ys, int c_begin, int c_end) {
  if (ys.pairs) {  // bf16 channel pairs: the AVX512-BF16 variant
    relayout_pairs_bf16_avx512(channels, h, w, pool, x, xs, static_cast<uint32_t*>(yv), ys, c_begin, c_end);
    return;
  }
  float* y = static_cast<float*>(yv);
  if (!pool) {
    for (int c = c_begin; c < c_end; ++c)
      for (int r = 0; r < h; ++r) {
        const float* src = x + xs.offset + size_t(c) * xs.plane + size_t(r) * xs.row;
        float* dst = y + ys.offset + size_t(c) * ys.plane + size_t(r) * ys.row;
        for (int j = 0; j < w; j += 16) {
          const __mmask16 m = mask16(w - j);
          _mm512_mask_storeu_ps(dst + j, m, _mm512_maskz_loadu_ps(m, src + j));
        }
      }
    return;
  }
  const int oh = h / 2, ow = w / 2;
  for (int c = c_begin; c < c_end; ++c)
    for (int oy = 0; oy < oh; ++oy) {
      const float* r0 = x + xs.offset + size_t(c) * xs.plane + size_t(2 * oy) * xs.row;
      float* dst = y + ys.offset + size_t(c) * ys.plane + size_t(oy) * ys.row;
      for (int j = 0; j < ow; j += 16)
        _mm512_mask_storeu_ps(dst + j, mask16(ow - j), pool16(r0 + 2 * j, r0 + xs.row + 2 * j, ow - j));
    }
}

}  // namespace dpmt::kernels
