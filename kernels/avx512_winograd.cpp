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

#include <utility>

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

// M[xi][r][32] = sum_ci U[xi][ci][r] * V[ci][xi][32] for one panel (U: this panel's weights).
void products(int cin, const float* V, const float* U, float* M) {
  for (int xi = 0; xi < kWinoXi; ++xi) {
    __m512 acc[kConvPanelRows][2];
    for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
    const float* v = V + size_t(xi) * kWinoTiles;
    const float* u = U + size_t(xi) * cin * kConvPanelRows;
    for (int ci = 0; ci < cin; ++ci) {
      const __m512 v0 = _mm512_loadu_ps(v), v1 = _mm512_loadu_ps(v + 16);
#pragma GCC unroll 8
      for (int r = 0; r < kConvPanelRows; ++r) {
        const __m512 w = _mm512_set1_ps(u[r]);
        acc[r][0] = _mm512_fmadd_ps(w, v0, acc[r][0]);
        acc[r][1] = _mm512_fmadd_ps(w, v1, acc[r][1]);
      }
      v += kWinoVStride;
      u += kConvPanelRows;
    }
    float* m = M + size_t(xi) * kConvPanelRows * kWinoTiles;
    for (int r = 0; r < kConvPanelRows; ++r) {
      _mm512_storeu_ps(m + r * kWinoTiles, acc[r][0]);
      _mm512_storeu_ps(m + r * kWinoTiles + 16, acc[r][1]);
    }
  }
}

// Channel-vector products for a layer of few tiles (T <= kWinoCvMaxTiles, one block): output
// channels along the lanes, tiles broadcast. M[xi][t][32] = sum_ci V[ci][xi][t] * U[xi][ci][32]
// for NT tiles from t0 and the 32 channels of one chunk (U: the chunk's weights).
template <int NT>
void products_cv(int cin, const float* V, int t0, const float* U, float* M) {
  for (int xi = 0; xi < kWinoXi; ++xi) {
    __m512 acc[NT][2];
    for (int t = 0; t < NT; ++t) acc[t][0] = acc[t][1] = _mm512_setzero_ps();
    const float* v = V + size_t(xi) * kWinoTiles + t0;
    const float* u = U + size_t(xi) * cin * kWinoCvChannels;
    for (int ci = 0; ci < cin; ++ci) {
      const __m512 u0 = _mm512_loadu_ps(u), u1 = _mm512_loadu_ps(u + 16);
#pragma GCC unroll 12
      for (int t = 0; t < NT; ++t) {
        const __m512 b = _mm512_set1_ps(v[t]);
        acc[t][0] = _mm512_fmadd_ps(b, u0, acc[t][0]);
        acc[t][1] = _mm512_fmadd_ps(b, u1, acc[t][1]);
      }
      v += kWinoVStride;
      u += kWinoCvChannels;
    }
    float* m = M + (size_t(xi) * kWinoCvMaxTiles + t0) * kWinoCvChannels;
    for (int t = 0; t < NT; ++t) {
      _mm512_storeu_ps(m + t * kWinoCvChannels, acc[t][0]);
      _mm512_storeu_ps(m + t * kWinoCvChannels + 16, acc[t][1]);
    }
  }
}

template <int... NT>
void products_cv_n(int nt, int cin, const float* V, int t0, const float* U, float* M,
                   std::integer_sequence<int, NT...>) {
  ((nt == NT + 1 ? products_cv<NT + 1>(cin, V, t0, U, M) : void()), ...);
}
}  // namespace

bool conv2d_wino_applicable(const ConvShape& s) {
  return s.kernel == 3 && conv2d_direct_applicable(s);
}

bool conv2d_wino_preferred(const ConvShape& s) {
  return conv2d_wino_applicable(s) && wino_geom(s, false).T >= kWinoTiles;
}

size_t conv2d_wino_packed_weight_floats(const ConvShape& s) {
  return size_t(panels_of(s)) * kWinoXi * s.in_channels * kConvPanelRows;
}

// U = G g G^T per (output, input) channel, packed [panel][xi][ci][8], zero rows past out_channels.
void conv2d_wino_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  const int cin = s.in_channels;
  for (int pn = 0; pn < panels_of(s); ++pn)
    for (int r = 0; r < kConvPanelRows; ++r) {
      const int co = pn * kConvPanelRows + r;
      for (int ci = 0; ci < cin; ++ci) {
        double u[kWinoXi] = {};
        if (co < s.out_channels) wino_weight(weight + (size_t(co) * cin + ci) * 9, u);
        for (int xi = 0; xi < kWinoXi; ++xi)
          packed[((size_t(pn) * kWinoXi + xi) * cin + ci) * kConvPanelRows + r] = float(u[xi]);
      }
    }
}

size_t conv2d_wino_scratch_floats(const ConvShape& s) {
  return kWinoVStride * s.in_channels + size_t(kWinoXi) * kWinoTiles * kConvPanelRows;
}

int conv2d_wino_work_items(const ConvShape& s, bool pooled) {
  const WinoGeom w = wino_geom(s, pooled);
  return w.blocks * w.chunks;
}

void conv2d_wino_f32_avx512(const ConvShape& s, const float* x, int in_row, size_t in_plane, const float* packed,
                            const float* bias, const float* slope, float* y, const Strided* pool, float* scratch,
                            int item_begin, int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv2d_direct_geom(s);
  const int np = panels_of(s), per_chunk = (np + w.chunks - 1) / w.chunks, cin = s.in_channels;
  const size_t plane = pool ? pool->plane : g.out_plane, xs = size_t(kConvPanelRows) * kWinoTiles;
  float* V = scratch;
  float* M = scratch + kWinoVStride * cin;
  for (int item = item_begin; item < item_end; ++item) {
    const int block = item / w.chunks, chunk = item % w.chunks;
    for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) {
      input_transform(g, in_row, in_plane, x, ty, tx0, n, lane, V, 0, cin);
    });
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      products(cin, V, packed + size_t(pn) * kWinoXi * cin * kConvPanelRows, M);
      const int n0 = pn * kConvPanelRows, rows = imin(kConvPanelRows, s.out_channels - n0);
      for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) {
        for (int r = 0; r < rows; ++r) {
          __m512 out[2][2];
          // M's lanes past the run may lie past the scratch: masked
          wino_outputs(M + size_t(r) * kWinoTiles + lane, xs, mask16(n), _mm512_set1_ps(bias[n0 + r]),
                       _mm512_set1_ps(slope[n0 + r]), out);
          wino_store_f32(s, g, pool, out, y + size_t(n0 + r) * plane, ty, tx0, n);
        }
      });
    }
  }
}

}  // namespace dpmt::kernels

// ---------------------------------------------------------------- few tiles: channel vectors
namespace dpmt::kernels {

bool conv2d_wino_cv_applicable(const ConvShape& s) {
  return conv2d_wino_applicable(s) && s.out_channels % kWinoCvChannels == 0 &&
         wino_geom(s, false).T <= kWinoCvMaxTiles;
}

size_t conv2d_wino_cv_packed_weight_floats(const ConvShape& s) {
  return size_t(kWinoXi) * s.in_channels * s.out_channels;
}

// [chunk of 32 output channels][xi][ci][32]
void conv2d_wino_cv_pack_weights(const ConvShape& s, const float* weight, float* packed) {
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

size_t conv2d_wino_cv_v_floats(const ConvShape& s) { return kWinoVStride * s.in_channels; }
size_t conv2d_wino_cv_scratch_floats(const ConvShape&) {
  return size_t(kWinoXi) * kWinoCvMaxTiles * kWinoCvChannels;
}
int conv2d_wino_cv_work_items(const ConvShape& s) { return s.out_channels / kWinoCvChannels; }

void conv2d_wino_cv_input_f32_avx512(const ConvShape& s, const float* x, bool pooled, float* V, int ci_begin,
                                     int ci_end) {
  const WinoGeom w = wino_geom(s, pooled);
  const DirectGeom g = conv2d_direct_geom(s);
  for_block_runs(w, 0, [&](int ty, int tx0, int n, int lane) {
    input_transform(g, g.Wp, g.in_plane, x, ty, tx0, n, lane, V, ci_begin, ci_end);
  });
}

void conv2d_wino_cv_f32_avx512(const ConvShape& s, const float* V, const float* packed, const float* bias,
                               const float* slope, float* y, const Strided* pool, float* scratch, int item_begin,
                               int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv2d_direct_geom(s);
  const int cin = s.in_channels;
  const size_t plane = pool ? pool->plane : g.out_plane;
  const __m512i lanes = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  const __m512i vplane = _mm512_mullo_epi32(lanes, _mm512_set1_epi32(int(plane)));
  float* M = scratch;
  const size_t xs = size_t(kWinoCvMaxTiles) * kWinoCvChannels;  // between M's planes
  for (int chunk = item_begin; chunk < item_end; ++chunk) {
    const float* U = packed + size_t(chunk) * kWinoXi * cin * kWinoCvChannels;
    for (int t0 = 0; t0 < w.T; t0 += 12)
      products_cv_n(imin(12, w.T - t0), cin, V, t0, U, M, std::make_integer_sequence<int, 12>{});
    for (int t = 0; t < w.T; ++t) {
      const int ty = t / w.TW, tx = t % w.TW;
      for (int k = 0; k < kWinoCvChannels / 16; ++k) {
        const int c0 = chunk * kWinoCvChannels + 16 * k;
        __m512 out[2][2];
        wino_outputs(M + size_t(t) * kWinoCvChannels + 16 * k, xs, __mmask16(0xFFFF), _mm512_loadu_ps(bias + c0),
                     _mm512_loadu_ps(slope + c0), out);
        float* yc = y + size_t(c0) * plane;
        if (pool) {
          _mm512_i32scatter_ps(yc + pool->offset + size_t(ty) * pool->row + tx, vplane, wino_pool(out), 4);
          continue;
        }
        for (int a = 0; a < 2 && 2 * ty + a < s.out_h; ++a)
          for (int b = 0; b < 2 && 2 * tx + b < s.out_w; ++b)
            _mm512_i32scatter_ps(yc + size_t(2 * ty + a) * g.Wp + 2 * tx + b, vplane, out[a][b], 4);
      }
    }
  }
}

}  // namespace dpmt::kernels
