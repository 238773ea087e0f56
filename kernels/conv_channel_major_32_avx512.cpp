// SPDX-License-Identifier: Apache-2.0
// Channel-major convolution for layers of few pixels: a pixel-major im2col of the whole layer,
// then tiles of up to 12 pixels x 32 output channels, fp32.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "conv_tiles_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

void conv_channel_major_im2col(const ConvShape& s, const float* x, float* col) {
  // Each pixel's taps read the same offsets in every input channel: computed once per pixel
  // (-1 for padding), so the copy has no bounds tests (bench/README.md).
  const int kk = s.kernel, taps = kk * kk, K = s.K();
  const size_t plane = size_t(s.in_h) * s.in_w;
  constexpr int kGatherTaps = 49;
  int off[kConvCmMaxKernel * kConvCmMaxKernel];  // kernel <= kConvCmMaxKernel (conv_channel_major_applicable)
  for (int oy = 0; oy < s.out_h; ++oy) {
    for (int ox = 0; ox < s.out_w; ++ox) {
      for (int ky = 0, t = 0; ky < kk; ++ky) {
        const int iy = oy * s.stride - s.pad_top + ky;
        for (int kx = 0; kx < kk; ++kx, ++t) {
          const int ix = ox * s.stride - s.pad_left + kx;
          off[t] = (iy >= 0 && iy < s.in_h && ix >= 0 && ix < s.in_w) ? iy * s.in_w + ix : -1;
        }
      }
      float* dst = col + size_t(oy * s.out_w + ox) * K;
      int ci = 0;
      if (taps <= kGatherTaps && plane * 16 < (size_t(1) << 31)) {
        // 16 channels at a time: their taps * 16 values are `taps` vectors, vector q holding
        // k = 16 q + lane of the block, that is channel k / taps, tap k % taps.
        __m512i idx[kGatherTaps];
        __mmask16 valid[kGatherTaps];
        for (int q = 0; q < taps; ++q) {
          alignas(64) int iv[16];
          __mmask16 m = 0;
          for (int lane = 0; lane < 16; ++lane) {
            const int k = 16 * q + lane, t = k % taps;
            iv[lane] = off[t] >= 0 ? int(size_t(k / taps) * plane) + off[t] : 0;
            if (off[t] >= 0) m = __mmask16(m | (1u << lane));
          }
          idx[q] = _mm512_load_si512(iv);
          valid[q] = m;
        }
        for (; ci + 16 <= s.in_channels; ci += 16, dst += 16 * taps) {
          const float* xc = x + size_t(ci) * plane;
          for (int q = 0; q < taps; ++q)
            _mm512_storeu_ps(dst + 16 * q, _mm512_mask_i32gather_ps(_mm512_setzero_ps(), valid[q], idx[q], xc, 4));
        }
      }
      for (; ci < s.in_channels; ++ci, dst += taps) {
        const float* xc = x + size_t(ci) * plane;
        for (int t = 0; t < taps; ++t) dst[t] = off[t] >= 0 ? xc[off[t]] : 0.f;
      }
    }
  }
}

int conv_channel_major_f32_avx512_work_items(const ConvShape& s) {
  return (s.out_channels + kConvCmChannels - 1) / kConvCmChannels;
}


void conv_channel_major_f32_avx512(const ConvShape& s, const float* col, const float* packed, const float* bias,
                          const float* slope, float* y, int item_begin, int item_end) {
  cm_run<MaccF32>(s, s.K(), col, packed, bias, slope, y, item_begin, item_end);
}

}  // namespace dpmt::kernels
