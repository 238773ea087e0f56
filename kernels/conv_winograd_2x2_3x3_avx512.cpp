// SPDX-License-Identifier: Apache-2.0
// Winograd F(2x2, 3x3) convolution, fp32 (the shared pieces: winograd_inline.h).
//
// Per work item (a block of up to 32 consecutive tiles in row-major tile order, and a chunk of
// output-channel panels):
//   1. input transform of the block's patches, all input channels, into V[ci][xi][32 tiles]
//      (per-thread scratch), vectorised along each tile row (16 tiles per vector);
//   2. for each panel of 8 output channels and each of the 16 transform positions xi, an 8 x 32
//      product over the input channels (the direct kernel's micro-tile: two loads, eight
//      broadcasts, sixteen FMAs per channel) into M[xi][8][32];
//   3. output transform of M, bias and PReLU, stored as the direct kernel's wide rows (valid
//      pixels only), or max-pooled into the next block's input layout.
// AVX-512F; called only after cpu_has_avx512(). See kernels.h for the layouts.
#include <immintrin.h>

#include "avx512_inline.h"
#include "kernels.h"
#include "winograd_inline.h"

namespace dpmt::kernels {

namespace {
// Input transform of one run: V[ci][xi][lane ..] for the patches of tiles (ty, tx0 .. tx0 + n).
// The input's rows are in_row floats apart and its channels in_plane; g gives its padded extent.
void input_transform(const DirectGeom& g, int in_row, size_t in_plane, const float* x, int ty, int tx0, int n,
                     int lane, float* V, int ci_begin, int ci_end) {
  const int c0 = 2 * tx0;
  const PatchRow row_of(g.Wp - c0);
  const __mmask16 mv = mask16(n);
  for (int ci = ci_begin; ci < ci_end; ++ci) {
    const float* xc = x + size_t(ci) * in_plane + c0;
    __m512 h[4][4];
    for (int r = 0; r < 4; ++r) {
      if (2 * ty + r >= g.Hp) {  // below the padded input (an odd-height output's last tile row)
        h[r][0] = h[r][1] = h[r][2] = h[r][3] = _mm512_setzero_ps();
        continue;
      }
      __m512 d[4];
      row_of.load(xc + size_t(2 * ty + r) * in_row, d);
      wino_bt_row(d, h[r]);
    }
    __m512 v[kWinoXi];
    wino_bt_cols(h, v);
    float* vc = V + size_t(ci) * kWinoVStride + lane;
    for (int xi = 0; xi < kWinoXi; ++xi) _mm512_mask_storeu_ps(vc + xi * kWinoTiles, mv, v[xi]);
  }
}

}  // namespace

bool conv_winograd_applicable(const ConvShape& s) {
  return s.kernel == 3 && conv_direct_applicable(s);
}

bool conv_winograd_preferred(const ConvShape& s) {
  return conv_winograd_applicable(s) && wino_geom(s, false).T >= kWinoTiles;
}

size_t conv_winograd_packed_weight_floats(const ConvShape& s) { return wino_panel_floats(s); }

void conv_winograd_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  wino_pack_panels(s, weight, packed);
}

size_t conv_winograd_scratch_floats(const ConvShape& s) {
  return kWinoVStride * s.in_channels + size_t(kWinoXi) * kWinoTiles * kConvPanelRows;
}

int conv_winograd_work_items(const ConvShape& s, bool pooled) { return wino_items_of(s, pooled); }

void conv_winograd_f32_avx512(const ConvShape& s, const float* x, int in_row, size_t in_plane, const float* packed,
                            const float* bias, const float* slope, float* y, const Strided* pool, float* scratch,
                            int item_begin, int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv_direct_geom(s);
  const int cin = s.in_channels;
  const size_t plane = pool ? pool->plane : g.out_plane, xs = size_t(kConvPanelRows) * kWinoTiles;
  float* V = scratch;
  float* M = scratch + kWinoVStride * cin;
  for_wino_items(
      s, w, item_begin, item_end,
      [&](int block) {
        for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) {
          input_transform(g, in_row, in_plane, x, ty, tx0, n, lane, V, 0, cin);
        });
      },
      [&](int pn) { wino_products<MaccF32>(cin, V, packed + size_t(pn) * kWinoXi * cin * kConvPanelRows, M); },
      [&](int n0, int rows, int ty, int tx0, int n, int lane) {
        for (int r = 0; r < rows; ++r) {
          __m512 out[2][2];
          // M's lanes past the run may lie past the scratch: masked
          wino_outputs(M + size_t(r) * kWinoTiles + lane, xs, mask16(n), _mm512_set1_ps(bias[n0 + r]),
                       _mm512_set1_ps(slope[n0 + r]), out);
          wino_store_f32(s, g, pool, out, y + size_t(n0 + r) * plane, ty, tx0, n);
        }
      });
}

}  // namespace dpmt::kernels

// ---------------------------------------------------------------- few tiles: channel vectors
namespace dpmt::kernels {

bool conv_winograd_cv_applicable(const ConvShape& s) {
  return conv_winograd_applicable(s) && s.out_channels % kWinoCvChannels == 0 &&
         wino_geom(s, false).T <= kWinoCvMaxTiles;
}

size_t conv_winograd_cv_packed_weight_floats(const ConvShape& s) {
  return size_t(kWinoXi) * s.in_channels * s.out_channels;
}

// [chunk of 32 output channels][xi][ci][32]
void conv_winograd_cv_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  const int cin = s.in_channels;
  for (int co = 0; co < s.out_channels; ++co)
    for (int ci = 0; ci < cin; ++ci) {
      double u[kWinoXi];
      wino_weight(weight + (size_t(co) * cin + ci) * 9, u);
      const int chunk = co / kWinoCvChannels, lane = co % kWinoCvChannels;
      for (int xi = 0; xi < kWinoXi; ++xi)
        packed[((size_t(chunk) * kWinoXi + xi) * cin + ci) * kWinoCvChannels + lane] = float(u[xi]);
    }
}

size_t conv_winograd_cv_v_floats(const ConvShape& s) { return kWinoVStride * s.in_channels; }
size_t conv_winograd_cv_scratch_floats(const ConvShape&) {
  return size_t(kWinoXi) * kWinoCvMaxTiles * kWinoCvChannels;
}
int conv_winograd_cv_work_items(const ConvShape& s) { return s.out_channels / kWinoCvChannels; }

void conv_winograd_cv_input_f32_avx512(const ConvShape& s, const float* x, bool pooled, float* V, int ci_begin,
                                     int ci_end) {
  const WinoGeom w = wino_geom(s, pooled);
  const DirectGeom g = conv_direct_geom(s);
  for_block_runs(w, 0, [&](int ty, int tx0, int n, int lane) {
    input_transform(g, g.Wp, g.in_plane, x, ty, tx0, n, lane, V, ci_begin, ci_end);
  });
}

void conv_winograd_cv_f32_avx512(const ConvShape& s, const float* V, const float* packed, const float* bias,
                               const float* slope, float* y, const Strided* pool, float* scratch, int item_begin,
                               int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv_direct_geom(s);
  const int cin = s.in_channels;
  const size_t plane = pool ? pool->plane : g.out_plane;
  const __m512i vplane = lane_offsets(plane);
  for_wino_cv_chunks(
      w, packed, size_t(kWinoXi) * cin * kWinoCvChannels, bias, slope, scratch, item_begin, item_end,
      [&](const float* U, int t0, int nt) {
        wino_products_cv_n<MaccF32>(nt, cin, V, t0, U, scratch, std::make_integer_sequence<int, 12>{});
      },
      [&](int c0, int ty, int tx, const __m512 (&out)[2][2]) {
        wino_cv_store_f32(s, g, pool, vplane, y + size_t(c0) * plane, ty, tx, out);
      });
}

}  // namespace dpmt::kernels
