// SPDX-License-Identifier: Apache-2.0
// Winograd F(2x2, 3x3) convolution, fp32, written once with Google Highway (AVX2 + FMA on
// x86-64, NEON on aarch64): the AVX-512 kernel's algorithm (conv_winograd_2x2_3x3_avx512.cpp) on
// the same block geometry and work items (winograd_geom_inline.h), with vectors of kL tiles.
//
// Per work item (a block of up to 32 consecutive tiles and a chunk of output-channel panels):
//   1. input transform of the block's 4 x 4 patches, all input channels, into V[ci][xi][32]
//      (per-thread scratch), kL tiles per vector (even/odd lanes of a patch row);
//   2. for each panel of 8 output channels and each of the 16 transform positions xi, the
//      products over the input channels, 4 channels x 2 vectors of tiles per step, into
//      M[xi][8][32];
//   3. output transform of M, bias and PReLU, stored as the direct kernel's wide rows (valid
//      pixels only), or max-pooled into the next block's input layout.
// Its weights are packed here ([panel][xi][ci][8], G g G^T in double): this file's rounding is
// its own, held to the reference within the table test's tolerance.
#include <hwy/highway.h>

#include <cstring>

#include "kernels/conv_layout_inline.h"
#include "kernels/hwy_inline.h"
#include "kernels/hwy_kernels.h"
#include "kernels/winograd_geom_inline.h"

HWY_BEFORE_NAMESPACE();
namespace dpmt::kernels {
namespace {

// A product step is the 4 x 2 tile of hwy_inline.h: kRows output channels x kStep tiles.
static_assert(kWinoTiles % kStep == 0, "a 32-tile block must split into whole product steps");
constexpr size_t kMPlane = size_t(kConvPanelRows) * kWinoTiles;  // M: [xi][8][32]

// The four columns of a patch row for nn <= kL tiles from column c0 of `row` (Wp - c0 columns
// left before the padded input ends; the rest read as zero): d[c] lane l = row[c0 + 2l + c].
inline void patch_row(const float* row, int left, int nn, V (&d)[4]) {
  const D dd;
  const int need = 2 * nn + 2;
  if (nn == int(kL) && left >= need) {
    const V lo = hn::LoadU(dd, row), hi = hn::LoadU(dd, row + kL);
    const V lo2 = hn::LoadU(dd, row + 2), hi2 = hn::LoadU(dd, row + 2 + kL);
    d[0] = hn::ConcatEven(dd, hi, lo), d[1] = hn::ConcatOdd(dd, hi, lo);
    d[2] = hn::ConcatEven(dd, hi2, lo2), d[3] = hn::ConcatOdd(dd, hi2, lo2);
    return;
  }
  alignas(64) float buf[3 * kL + 2] = {};
  const int count = imin(need, left);
  if (count > 0) std::memcpy(buf, row, sizeof(float) * size_t(count));
  patch_row(buf, 2 * int(kL) + 2, int(kL), d);  // the buffer's zero padding is its columns past the row
}

// Stores the first nn lanes of v at p.
inline void store_n(V v, int nn, float* p) {
  const D d;
  if (nn == int(kL))
    hn::StoreU(v, d, p);
  else
    hn::BlendedStore(v, hn::FirstN(d, size_t(nn)), d, p);
}

// V[ci][xi][lane ..] for the patches of tiles (ty, tx0 .. tx0 + n) of input channels
// [0, cin): B^T d B along the rows, then down the columns.
void input_transform(const DirectGeom& g, int in_row, size_t in_plane, const float* x, int cin, int ty, int tx0,
                     int n, int lane, float* Vt) {
  const D d;
  for (int ci = 0; ci < cin; ++ci) {
    const float* xc = x + size_t(ci) * in_plane;
    float* vc = Vt + size_t(ci) * kWinoVStride + lane;
    for (int j0 = 0; j0 < n; j0 += int(kL)) {
      const int nn = imin(int(kL), n - j0), c0 = 2 * (tx0 + j0);
      V h[4][4];
      for (int r = 0; r < 4; ++r) {
        if (2 * ty + r >= g.Hp) {  // below the padded input (an odd-height output's last tile row)
          h[r][0] = h[r][1] = h[r][2] = h[r][3] = hn::Zero(d);
          continue;
        }
        V p[4];
        patch_row(xc + size_t(2 * ty + r) * in_row + c0, g.Wp - c0, nn, p);
        h[r][0] = hn::Sub(p[0], p[2]);
        h[r][1] = hn::Add(p[1], p[2]);
        h[r][2] = hn::Sub(p[2], p[1]);
        h[r][3] = hn::Sub(p[1], p[3]);
      }
      for (int j = 0; j < 4; ++j) {
        store_n(hn::Sub(h[0][j], h[2][j]), nn, vc + (0 * 4 + j) * kWinoTiles + j0);
        store_n(hn::Add(h[1][j], h[2][j]), nn, vc + (1 * 4 + j) * kWinoTiles + j0);
        store_n(hn::Sub(h[2][j], h[1][j]), nn, vc + (2 * 4 + j) * kWinoTiles + j0);
        store_n(hn::Sub(h[1][j], h[3][j]), nn, vc + (3 * 4 + j) * kWinoTiles + j0);
      }
    }
  }
}

// M[xi][r][t] = sum_ci U[xi][ci][r] V[ci][xi][t] for one panel (U: its weights [xi][ci][8]) and
// the block's first `tiles` tiles (rounded up to whole steps).
void products(int cin, const float* Vt, const float* U, int tiles, float* M) {
  const D d;
  for (int xi = 0; xi < kWinoXi; ++xi) {
    const float* u = U + size_t(xi) * cin * kConvPanelRows;
    const float* v = Vt + size_t(xi) * kWinoTiles;
    float* m = M + size_t(xi) * kMPlane;
    for (int r0 = 0; r0 < kConvPanelRows; r0 += kRows)
      for (int t0 = 0; t0 < tiles; t0 += kStep) {
        Acc4x2 acc;
        for (int ci = 0; ci < cin; ++ci) {
          const float* vp = v + size_t(ci) * kWinoVStride + t0;
          acc.madd(u + size_t(ci) * kConvPanelRows + r0, hn::LoadU(d, vp), hn::LoadU(d, vp + kL));
        }
        acc.store_rows(m + size_t(r0) * kWinoTiles + t0, kWinoTiles);
      }
  }
}

// A^T M A + bias and PReLU for kL tiles of one output channel (m: lane 0 of its plane xi = 0,
// planes kMPlane apart): y[a][b] = output (2ty + a, 2tx + b).
inline void outputs(const float* m, V b, V sl, V (&y)[2][2]) {
  const D d;
  V t[2][4];
  for (int j = 0; j < 4; ++j) {
    const V m0 = hn::LoadU(d, m + (0 * 4 + j) * kMPlane), m1 = hn::LoadU(d, m + (1 * 4 + j) * kMPlane);
    const V m2 = hn::LoadU(d, m + (2 * 4 + j) * kMPlane), m3 = hn::LoadU(d, m + (3 * 4 + j) * kMPlane);
    t[0][j] = hn::Add(hn::Add(m0, m1), m2);
    t[1][j] = hn::Sub(hn::Sub(m1, m2), m3);
  }
  for (int a = 0; a < 2; ++a) {
    y[a][0] = prelu_bias(hn::Add(hn::Add(t[a][0], t[a][1]), t[a][2]), b, sl);
    y[a][1] = prelu_bias(hn::Sub(hn::Sub(t[a][1], t[a][2]), t[a][3]), b, sl);
  }
}

// One output channel's outputs of a run of n tiles (ty, tx0 ..; lane: the run's first tile in
// the block): the wide rows of the direct layout (valid pixels only; yc = the channel's plane),
// or with `pool` the pooled pixels.
void store_run(const ConvShape& s, const DirectGeom& g, const Strided* pool, const float* m, float bias, float slope,
               float* yc, int ty, int tx0, int n, int lane) {
  const D d;
  const V b = hn::Set(d, bias), sl = hn::Set(d, slope);
  for (int j0 = 0; j0 < n; j0 += int(kL)) {
    const int nn = imin(int(kL), n - j0);
    V y[2][2];
    outputs(m + lane + j0, b, sl, y);
    if (pool) {
      const V p = hn::Max(hn::Max(y[0][0], y[0][1]), hn::Max(y[1][0], y[1][1]));
      store_n(p, nn, yc + pool->offset + size_t(ty) * pool->row + tx0 + j0);
      continue;
    }
    const int c0 = 2 * (tx0 + j0), cols = imin(2 * nn, s.out_w - c0);
    for (int a = 0; a < imin(2, s.out_h - 2 * ty); ++a) {
      alignas(64) float e[kL], o[kL];
      hn::Store(y[a][0], d, e);
      hn::Store(y[a][1], d, o);
      float* dst = yc + size_t(2 * ty + a) * g.Wp + c0;
      for (int k = 0; k < cols; ++k) dst[k] = (k & 1) ? o[k >> 1] : e[k >> 1];
    }
  }
}

}  // namespace

bool conv_winograd_hwy_preferred(const ConvShape& s) {
  return s.kernel == 3 && conv_direct_applicable(s) && wino_geom(s, false).T >= int(kL);
}

size_t conv_winograd_hwy_packed_weight_floats(const ConvShape& s) { return wino_panel_floats(s); }

void conv_winograd_hwy_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  wino_pack_panels(s, weight, packed);
}

// (+ kL: the output transform loads whole vectors from a run's first tile, past M's last row)
size_t conv_winograd_hwy_scratch_floats(const ConvShape& s) {
  return kWinoVStride * s.in_channels + size_t(kWinoXi) * kMPlane + kL;
}

int conv_winograd_hwy_work_items(const ConvShape& s, bool pooled) { return wino_items_of(s, pooled); }

void conv_winograd_f32_hwy(const ConvShape& s, const float* x, int in_row, size_t in_plane, const float* packed,
                         const float* bias, const float* slope, float* y, const Strided* pool, float* scratch,
                         int item_begin, int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv_direct_geom(s);
  const int cin = s.in_channels;
  const size_t plane = pool ? pool->plane : g.out_plane;
  float* Vt = scratch;
  float* M = scratch + kWinoVStride * cin;
  int tiles = 0;  // the current block's tiles, rounded up to whole product steps
  for_wino_items(
      s, w, item_begin, item_end,
      [&](int block) {
        tiles = 0;
        for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) {
          input_transform(g, in_row, in_plane, x, cin, ty, tx0, n, lane, Vt);
          tiles = (lane + n + kStep - 1) / kStep * kStep;
        });
      },
      [&](int pn) { products(cin, Vt, packed + size_t(pn) * kWinoXi * cin * kConvPanelRows, tiles, M); },
      [&](int n0, int rows, int ty, int tx0, int n, int lane) {
        for (int r = 0; r < rows; ++r)
          store_run(s, g, pool, M + size_t(r) * kWinoTiles, bias[n0 + r], slope[n0 + r], y + size_t(n0 + r) * plane,
                    ty, tx0, n, lane);
      });
}

}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
