// Direct stride-1 convolution (no im2col) and the strided copy / 2x2 max pool that feeds it.
// AVX-512F; called only after cpu_has_avx512(). See kernels.h for the layouts.
#include <immintrin.h>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

namespace {
inline size_t round16(size_t n) { return (n + 15) / 16 * 16; }
inline int wide_pixels(const ConvShape& s) { return s.out_h * (s.out_w + s.kernel - 1); }
inline int direct_tiles(const ConvShape& s) { return (wide_pixels(s) + 31) / 32; }
// Layers with few tiles are split over output-channel chunks too, so both threads find work.
inline int direct_chunks(const ConvShape& s) {
  const int t = direct_tiles(s);
  return t >= 8 ? 1 : imin(panels_of(s), (16 + t - 1) / t);
}

// 8 output channels x 32 wide pixels. x points at pixel q0 of input channel 0, y at pixel q0
// of output channel n0. KK > 0 fixes the kernel size at compile time (unrolled taps).
template <int KK>
void direct_8x32(int cin, int kk_rt, int Wp, size_t in_plane, const float* x, const float* a, int rows,
                 const float* bias, const float* slope, float* y, size_t out_plane, int valid) {
  const int kk = KK > 0 ? KK : kk_rt;
  __m512 acc[kConvPanelRows][2];
  for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
  const float* ak = a;
  for (int ci = 0; ci < cin; ++ci) {
    const float* xc = x + size_t(ci) * in_plane;
    for (int ky = 0; ky < kk; ++ky) {
      const float* xr = xc + size_t(ky) * Wp;
#pragma GCC unroll 7
      for (int kx = 0; kx < kk; ++kx) {
        const __m512 c0 = _mm512_loadu_ps(xr + kx);
        const __m512 c1 = _mm512_loadu_ps(xr + kx + 16);
#pragma GCC unroll 8
        for (int r = 0; r < kConvPanelRows; ++r) {
          const __m512 w = _mm512_set1_ps(ak[r]);
          acc[r][0] = _mm512_fmadd_ps(w, c0, acc[r][0]);
          acc[r][1] = _mm512_fmadd_ps(w, c1, acc[r][1]);
        }
        ak += kConvPanelRows;
      }
    }
  }
  store_tile_8x32(acc, rows, bias, slope, y, out_plane, valid);
}
}  // namespace

DirectGeom conv2d_direct_geom(const ConvShape& s) {
  DirectGeom g;
  g.Wp = s.out_w + s.kernel - 1;
  g.Hp = s.out_h + s.kernel - 1;
  g.in_plane = round16(size_t(g.Hp) * g.Wp);
  g.out_plane = round16(size_t(wide_pixels(s)));
  return g;
}

bool conv2d_direct_applicable(const ConvShape& s) {
  const DirectGeom g = conv2d_direct_geom(s);
  return s.stride == 1 && s.kernel <= 33 && g.Wp >= s.in_w + s.pad_left && g.Hp >= s.in_h + s.pad_top &&
         s.pad_left >= 0 && s.pad_top >= 0;
}

int conv2d_direct_work_items(const ConvShape& s) { return direct_tiles(s) * direct_chunks(s); }
int conv2d_direct_chunks(const ConvShape& s) { return direct_chunks(s); }

void conv2d_direct_f32_avx512(const ConvShape& s, const float* x, const float* packed, const float* bias,
                              const float* slope, float* y, int item_begin, int item_end) {
  const DirectGeom g = conv2d_direct_geom(s);
  const int K = s.K();
  for_direct_items(s, g, direct_chunks(s), y, item_begin, item_end, [&](int pn, int rows, int q0, float* yt, int valid) {
    const float* a = packed + size_t(pn) * K * kConvPanelRows;
    const int n0 = pn * kConvPanelRows;
    if (s.kernel == 3)
      direct_8x32<3>(s.in_channels, 3, g.Wp, g.in_plane, x + q0, a, rows, bias + n0, slope + n0, yt, g.out_plane,
                     valid);
    else
      direct_8x32<0>(s.in_channels, s.kernel, g.Wp, g.in_plane, x + q0, a, rows, bias + n0, slope + n0, yt,
                     g.out_plane, valid);
  });
}

// ---------------------------------------------------------------- relayout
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
