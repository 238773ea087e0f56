// SPDX-License-Identifier: Apache-2.0
// Copy or 2x2 pool into bf16 channel pairs (the bf16 direct and Winograd kernels' input).
// Compiled with AVX512-BF16 flags; called only after cpu_has_avx512_bf16() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_bf16_inline.h"
#include "avx512_inline.h"
#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

// Channels c, c+1 (c even) read as fp32 (copied or pooled), written as one bf16 pair per pixel.
void relayout_pairs_bf16_avx512(int channels, int h, int w, bool pool, const float* x, const Strided& xs,
                                uint32_t* y, const Strided& ys, int c_begin, int c_end) {
  const int oh = pool ? h / 2 : h, ow = pool ? w / 2 : w;
  // 16 output pixels of channel c at output row oy, columns j.. (zero for a missing channel)
  auto load = [&](int c, int oy, int j) -> __m512 {
    if (c >= channels) return _mm512_setzero_ps();
    const float* base = x + xs.offset + size_t(c) * xs.plane;
    if (!pool) return _mm512_maskz_loadu_ps(mask16(ow - j), base + size_t(oy) * xs.row + j);
    const float* r0 = base + size_t(2 * oy) * xs.row + 2 * j;
    return pool16(r0, r0 + xs.row, ow - j);
  };
  for (int c = c_begin & ~1; c < c_end; c += 2)
    for (int oy = 0; oy < oh; ++oy) {
      uint32_t* dst = y + ys.offset + size_t(c / 2) * ys.plane + size_t(oy) * ys.row;
      for (int j = 0; j < ow; j += 16)
        _mm512_mask_storeu_epi32(dst + j, mask16(ow - j), pair_rows(load(c, oy, j), load(c + 1, oy, j)));
    }
}

}  // namespace dpmt::kernels
