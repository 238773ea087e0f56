// Direct stride-1 convolution (no im2col) over a zero-padded input: 8 output channels x 32
// pixels of wide rows per step, fp32. See kernels.h for the layouts.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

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

}  // namespace dpmt::kernels
