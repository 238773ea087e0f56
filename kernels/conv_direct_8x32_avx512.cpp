// Direct stride-1 convolution (no im2col) over a zero-padded input: 8 output channels x 32
// pixels of wide rows per step, fp32. See kernels.h for the layouts.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "conv_tiles_inline.h"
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
  direct_run<MaccF32>(s, x, packed, bias, slope, y, item_begin, item_end);
}

}  // namespace dpmt::kernels
