// Small AVX-512F helpers shared by the optimised kernel files (*_avx512.cpp and
// *_avx512_bf16.cpp). Include only from files compiled with AVX-512 flags. Everything is in an
// unnamed namespace, so each file gets its own copy and nothing compiled with AVX-512 can be
// picked by the linker for a caller in a generic file.
#pragma once

#include <immintrin.h>

#include <cstddef>

#include "kernels.h"

namespace dpmt::kernels {
namespace {

inline int imin(int a, int b) { return a < b ? a : b; }

// Output-channel panels of kConvPanelRows rows (pixel-tile and direct kernels).
inline int panels_of(const ConvShape& s) { return (s.out_channels + kConvPanelRows - 1) / kConvPanelRows; }

// The im2col pixel-tile kernels (fp32 and bf16): tiles of conv_tile_pixels(s) pixels; layers
// with few tiles are split over output-panel chunks as well, so two threads always find work.
inline int pixel_tiles(const ConvShape& s) { return (s.P() + conv_tile_pixels(s) - 1) / conv_tile_pixels(s); }
inline int pixel_tile_chunks(const ConvShape& s) { return pixel_tiles(s) >= 4 ? 1 : imin(panels_of(s), 4); }

// Output channels in panels of `width`: packed[panel][k][lane], zero beyond the layer.
inline void pack_panels(const ConvShape& s, const float* weight, float* packed, int width) {
  const int K = s.K(), np = (s.out_channels + width - 1) / width;
  for (int pn = 0; pn < np; ++pn)
    for (int k = 0; k < K; ++k)
      for (int j = 0; j < width; ++j) {
        const int n = pn * width + j;
        packed[(size_t(pn) * K + k) * width + j] = n < s.out_channels ? weight[size_t(n) * K + k] : 0.f;
      }
}

// fp32 multiply-accumulate for the shared tiles (conv_tiles_inline.h).
struct MaccF32 {
  using T = float;
  using V = __m512;
  static V load(const float* p) { return _mm512_loadu_ps(p); }
  static V broadcast(float v) { return _mm512_set1_ps(v); }
  static __m512 madd(__m512 acc, V x, V w) { return _mm512_fmadd_ps(w, x, acc); }
  static int planes(int channels) { return channels; }
};

// Lanes [0, left) of a 16-lane vector; empty for left <= 0.
inline __mmask16 mask16(int left) {
  return left >= 16 ? __mmask16(0xFFFF) : __mmask16(left > 0 ? (1u << left) - 1 : 0);
}

// Conv epilogue: bias, then PReLU with per-lane slopes.
inline __m512 prelu_bias(__m512 acc, __m512 b, __m512 sl) {
  const __m512 o = _mm512_add_ps(acc, b);
  return _mm512_mask_mul_ps(o, _mm512_cmp_ps_mask(o, _mm512_setzero_ps(), _CMP_LT_OQ), o, sl);
}

// Epilogue of a kConvPanelRows x 32-pixel conv tile: bias and PReLU per output channel, stored
// at y + r * row_stride for rows r < rows, `valid` pixels of the 32 (masked).
inline void store_tile_8x32(const __m512 (&acc)[kConvPanelRows][2], int rows, const float* bias, const float* slope,
                            float* y, size_t row_stride, int valid) {
  const __mmask16 m0 = mask16(valid), m1 = mask16(valid - 16);
  for (int r = 0; r < rows; ++r) {
    const __m512 b = _mm512_set1_ps(bias[r]), sl = _mm512_set1_ps(slope[r]);
    float* yr = y + size_t(r) * row_stride;
    _mm512_mask_storeu_ps(yr, m0, prelu_bias(acc[r][0], b, sl));
    _mm512_mask_storeu_ps(yr + 16, m1, prelu_bias(acc[r][1], b, sl));
  }
}

// The work items [item_begin, item_end) of a direct convolution (fp32 or bf16): item = tile *
// chunks + chunk, a 32-pixel tile of wide rows and a chunk of output panels. Calls
// f(panel, rows, q0, y_tile, valid) for each panel: `rows` output channels from panel *
// kConvPanelRows, pixels q0 .. q0 + 31 of which `valid` lie inside the wide rows.
template <typename F>
inline void for_direct_items(const ConvShape& s, const DirectGeom& g, int chunks, float* y, int item_begin,
                             int item_end, const F& f) {
  const int np = panels_of(s), per_chunk = (np + chunks - 1) / chunks, Q = s.out_h * g.Wp;
  for (int item = item_begin; item < item_end; ++item) {
    const int tile = item / chunks, chunk = item % chunks, q0 = tile * 32;
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      const int n0 = pn * kConvPanelRows;
      f(pn, imin(kConvPanelRows, s.out_channels - n0), q0, y + size_t(n0) * g.out_plane + q0, Q - q0);
    }
  }
}

// The row order of the matrix-vector kernels: groups of four rows through group(r) (rows r ..
// r + 3), the rest one by one through single(r); with reverse, the same rows from the top down.
template <typename Group, typename Single>
inline void visit_rows(int row_begin, int row_end, bool reverse, const Group& group, const Single& single) {
  const int groups = (row_end - row_begin) / 4, split = row_begin + 4 * groups;
  if (!reverse) {
    for (int k = 0; k < groups; ++k) group(row_begin + 4 * k);
    for (int r = split; r < row_end; ++r) single(r);
  } else {
    for (int r = row_end - 1; r >= split; --r) single(r);
    for (int k = groups - 1; k >= 0; --k) group(row_begin + 4 * k);
  }
}

// 2x2/stride-2 max pool of 16 output pixels from input rows r0, r1 (input columns 2j ..), for
// an output row of `left` more pixels; lanes past it are zero.
inline __m512 pool16(const float* r0, const float* r1, int left) {
  const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
  const __m512i odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
  const __mmask16 ma = mask16(2 * left), mb = mask16(2 * left - 16);
  const __m512 a = _mm512_max_ps(_mm512_maskz_loadu_ps(ma, r0), _mm512_maskz_loadu_ps(ma, r1));
  const __m512 b = _mm512_max_ps(_mm512_maskz_loadu_ps(mb, r0 + 16), _mm512_maskz_loadu_ps(mb, r1 + 16));
  return _mm512_max_ps(_mm512_permutex2var_ps(a, even, b), _mm512_permutex2var_ps(a, odd, b));
}

// Software prefetch distance, in bytes, for a kernel that streams four consecutive rows of
// `row_bytes` each, one cache line per row per iteration: the same column of the next group of
// four rows while that is at most 16 KB ahead (rows up to 4 KB), else 8 KB further along the
// same row. The hardware prefetchers alone leave the decoder's matrix-vector products short of
// the read rate; the figures are in bench/README.md ("Matrix-vector prefetch").
inline size_t row_group_prefetch_bytes(size_t row_bytes) {
  return row_bytes <= 4096 ? 4 * row_bytes : 8192;
}

// Prefetch (into L1) the line `ahead` bytes from p (negative: before it). A hint only: it never
// faults, also outside an allocation.
inline void prefetch_ahead(const void* p, ptrdiff_t ahead) {
  _mm_prefetch(static_cast<const char*>(p) + ahead, _MM_HINT_T0);
}

}  // namespace
}  // namespace dpmt::kernels
