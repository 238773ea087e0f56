// Winograd F(2x2, 3x3) convolution, fp32 (Lavin & Gray, "Fast algorithms for convolutional
// neural networks", 2016). Each 2x2 block of outputs ("tile") is computed from the 4x4 input
// patch above it as A^T [ (G g G^T) .* (B^T d B) ] A: 16 products per input channel and tile
// instead of the direct kernel's 36, at the price of the transforms (additions only).
//
// Per work item (a block of up to 32 consecutive tiles in row-major tile order, and a chunk of
// output-channel panels):
//   1. input transform of the block's patches, all input channels, into V[ci][xi][32 tiles]
//      (per-thread scratch), vectorised along each tile row (16 tiles per vector);
//   2. for each panel of 8 output channels and each of the 16 transform positions xi, an 8 x 32
//      product over the input channels (the direct kernel's micro-tile: two loads, eight
//      broadcasts, sixteen FMAs per channel) into M[xi][8][32];
//   3. output transform of M, bias and PReLU, stored as the direct kernel's wide rows (valid
//      pixels only).
// AVX-512F; called only after cpu_has_avx512(). Same input layout and output layout as
// conv2d_direct_f32_avx512 (see kernels.h).
#include <immintrin.h>

#include "avx512_inline.h"
#include "kernels.h"

namespace dpmt::kernels {

namespace {
constexpr int kTilesPerBlock = 32;
constexpr int kXi = 16;  // transform positions of F(2x2, 3x3)

// V holds, per input channel, the 16 transformed planes of the block's 32 tiles: V[ci][xi][32],
// channels kVStride floats apart. The extra cache line spreads consecutive channels over the L1
// sets: the products read one xi of every channel (a 2 KB stride without it, all in four sets).
// With V as [xi][ci][32] instead, the 16 stores of one channel's transform fell into one set
// (a 4 KB stride at 32 channels) and the transform took 42 % of block 2's time (perf annotate).
constexpr size_t kVStride = size_t(kXi) * kTilesPerBlock + 16;

struct WinoGeom {
  int TH, TW, T, per_block, blocks, chunks;
};

// pooled: only the tiles a 2x2/stride-2 max pool (floor) reads, each pooled into one pixel.
inline WinoGeom wino_geom(const ConvShape& s, bool pooled) {
  WinoGeom w;
  w.TH = pooled ? s.out_h / 2 : (s.out_h + 1) / 2;
  w.TW = pooled ? s.out_w / 2 : (s.out_w + 1) / 2;
  w.T = w.TH * w.TW;
  // Whole tile rows per block where that fills at least 24 of the 32 lanes (31 tiles for the
  // paper's block 2: two runs per channel instead of three, one being a run of 1-2 tiles).
  const int whole = w.TW <= kTilesPerBlock ? kTilesPerBlock / w.TW * w.TW : 0;
  w.per_block = whole >= 24 ? whole : kTilesPerBlock;
  w.blocks = (w.T + w.per_block - 1) / w.per_block;
  // Few blocks (the deep layers): split the output panels as well so both threads find work;
  // each chunk repeats its block's input transform, which is cheap next to the products.
  w.chunks = w.blocks >= 8 ? 1 : imin(panels_of(s), (8 + w.blocks - 1) / w.blocks);
  return w;
}

// A run of n <= 16 consecutive tiles inside one tile row: tile row ty, first tile column tx0,
// lane offset `lane` inside the block. Calls f(ty, tx0, n, lane) for every run of the block.
template <typename F>
inline void for_block_runs(const WinoGeom& w, int block, const F& f) {
  const int t0 = block * w.per_block, t1 = imin(w.T, t0 + w.per_block);
  for (int ty = t0 / w.TW; ty * w.TW < t1; ++ty) {
    const int a = imin(w.TW, t1 - ty * w.TW), b = t0 > ty * w.TW ? t0 - ty * w.TW : 0;
    for (int tx = b; tx < a; tx += 16) f(ty, tx, imin(16, a - tx), ty * w.TW + tx - t0);
  }
}

// Input transform of one run: V[ci][xi][lane ..] for the patches of tiles (ty, tx0 .. tx0 + n).
void input_transform(const ConvShape& s, const DirectGeom& g, const float* x, int ty, int tx0, int n, int lane,
                     float* V) {
  const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
  const __m512i odd = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
  const int c0 = 2 * tx0;
  // Columns c0 .. c0 + 33 are read; those at or past Wp count as zero (the padding of the last
  // tile of an odd-width output). Rows at or past Hp likewise.
  const int left = g.Wp - c0;
  const __mmask16 m00 = mask16(left), m01 = mask16(left - 16), m20 = mask16(left - 2), m21 = mask16(left - 18);
  const __mmask16 mv = mask16(n);
  for (int ci = 0; ci < s.in_channels; ++ci) {
    const float* xc = x + size_t(ci) * g.in_plane + c0;
    __m512 h[4][4];
    for (int r = 0; r < 4; ++r) {
      const int row = 2 * ty + r;
      if (row >= g.Hp) {
        h[r][0] = h[r][1] = h[r][2] = h[r][3] = _mm512_setzero_ps();
        continue;
      }
      const float* p = xc + size_t(row) * g.Wp;
      const __m512 a0 = _mm512_maskz_loadu_ps(m00, p), a1 = _mm512_maskz_loadu_ps(m01, p + 16);
      const __m512 b0 = _mm512_maskz_loadu_ps(m20, p + 2), b1 = _mm512_maskz_loadu_ps(m21, p + 18);
      const __m512 d0 = _mm512_permutex2var_ps(a0, even, a1), d1 = _mm512_permutex2var_ps(a0, odd, a1);
      const __m512 d2 = _mm512_permutex2var_ps(b0, even, b1), d3 = _mm512_permutex2var_ps(b0, odd, b1);
      // rows of B^T: [1 0 -1 0], [0 1 1 0], [0 -1 1 0], [0 1 0 -1]
      h[r][0] = _mm512_sub_ps(d0, d2);
      h[r][1] = _mm512_add_ps(d1, d2);
      h[r][2] = _mm512_sub_ps(d2, d1);
      h[r][3] = _mm512_sub_ps(d1, d3);
    }
    float* v = V + size_t(ci) * kVStride + lane;
    for (int j = 0; j < 4; ++j) {
      _mm512_mask_storeu_ps(v + (0 * 4 + j) * kTilesPerBlock, mv, _mm512_sub_ps(h[0][j], h[2][j]));
      _mm512_mask_storeu_ps(v + (1 * 4 + j) * kTilesPerBlock, mv, _mm512_add_ps(h[1][j], h[2][j]));
      _mm512_mask_storeu_ps(v + (2 * 4 + j) * kTilesPerBlock, mv, _mm512_sub_ps(h[2][j], h[1][j]));
      _mm512_mask_storeu_ps(v + (3 * 4 + j) * kTilesPerBlock, mv, _mm512_sub_ps(h[1][j], h[3][j]));
    }
  }
}

// M[xi][r][32] = sum_ci U[xi][ci][r] * V[ci][xi][32] for one panel (U: this panel's weights).
void products(int cin, const float* V, const float* U, float* M) {
  for (int xi = 0; xi < kXi; ++xi) {
    __m512 acc[kConvPanelRows][2];
    for (int r = 0; r < kConvPanelRows; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
    const float* v = V + size_t(xi) * kTilesPerBlock;
    const float* u = U + size_t(xi) * cin * kConvPanelRows;
    for (int ci = 0; ci < cin; ++ci) {
      const __m512 v0 = _mm512_loadu_ps(v), v1 = _mm512_loadu_ps(v + 16);
#pragma GCC unroll 8
      for (int r = 0; r < kConvPanelRows; ++r) {
        const __m512 w = _mm512_set1_ps(u[r]);
        acc[r][0] = _mm512_fmadd_ps(w, v0, acc[r][0]);
        acc[r][1] = _mm512_fmadd_ps(w, v1, acc[r][1]);
      }
      v += kVStride;
      u += kConvPanelRows;
    }
    float* m = M + size_t(xi) * kConvPanelRows * kTilesPerBlock;
    for (int r = 0; r < kConvPanelRows; ++r) {
      _mm512_storeu_ps(m + r * kTilesPerBlock, acc[r][0]);
      _mm512_storeu_ps(m + r * kTilesPerBlock + 16, acc[r][1]);
    }
  }
}

// Output transform of one run for `rows` channels of a panel: A^T M A + bias, PReLU, stored at
// output rows 2ty, 2ty + 1 and columns 2tx0 .., valid pixels only; or, with `pool`, the maximum
// of each tile's four outputs stored at pixel (ty, tx) of the pooled layout.
void output_transform(const ConvShape& s, const DirectGeom& g, const Strided* pool, const float* M, int rows,
                      const float* bias, const float* slope, float* y, int ty, int tx0, int n, int lane) {
  const __m512i lo = _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
  const __m512i hi = _mm512_set_epi32(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8);
  const int c0 = 2 * tx0, cols = imin(2 * n, s.out_w - c0);
  const __mmask16 mlo = mask16(cols), mhi = mask16(cols - 16);
  const int nrows = imin(2, s.out_h - 2 * ty);
  const __mmask16 mv = mask16(n);  // M's lanes past the run may lie past the scratch
  const size_t xs = size_t(kConvPanelRows) * kTilesPerBlock;
  for (int r = 0; r < rows; ++r) {
    const float* m = M + size_t(r) * kTilesPerBlock + lane;
    __m512 t[2][4];
    for (int j = 0; j < 4; ++j) {
      const __m512 m0 = _mm512_maskz_loadu_ps(mv, m + (0 * 4 + j) * xs);
      const __m512 m1 = _mm512_maskz_loadu_ps(mv, m + (1 * 4 + j) * xs);
      const __m512 m2 = _mm512_maskz_loadu_ps(mv, m + (2 * 4 + j) * xs);
      const __m512 m3 = _mm512_maskz_loadu_ps(mv, m + (3 * 4 + j) * xs);
      // rows of A^T: [1 1 1 0], [0 1 -1 -1]
      t[0][j] = _mm512_add_ps(_mm512_add_ps(m0, m1), m2);
      t[1][j] = _mm512_sub_ps(_mm512_sub_ps(m1, m2), m3);
    }
    const __m512 b = _mm512_set1_ps(bias[r]), sl = _mm512_set1_ps(slope[r]);
    if (pool) {
      const __m512 p0 = _mm512_max_ps(prelu_bias(_mm512_add_ps(_mm512_add_ps(t[0][0], t[0][1]), t[0][2]), b, sl),
                                      prelu_bias(_mm512_sub_ps(_mm512_sub_ps(t[0][1], t[0][2]), t[0][3]), b, sl));
      const __m512 p1 = _mm512_max_ps(prelu_bias(_mm512_add_ps(_mm512_add_ps(t[1][0], t[1][1]), t[1][2]), b, sl),
                                      prelu_bias(_mm512_sub_ps(_mm512_sub_ps(t[1][1], t[1][2]), t[1][3]), b, sl));
      _mm512_mask_storeu_ps(y + pool->offset + size_t(r) * pool->plane + size_t(ty) * pool->row + tx0, mv,
                            _mm512_max_ps(p0, p1));
      continue;
    }
    float* yr = y + size_t(r) * g.out_plane + size_t(2 * ty) * g.Wp + c0;
    for (int a = 0; a < nrows; ++a) {
      const __m512 y0 = prelu_bias(_mm512_add_ps(_mm512_add_ps(t[a][0], t[a][1]), t[a][2]), b, sl);
      const __m512 y1 = prelu_bias(_mm512_sub_ps(_mm512_sub_ps(t[a][1], t[a][2]), t[a][3]), b, sl);
      float* dst = yr + size_t(a) * g.Wp;
      _mm512_mask_storeu_ps(dst, mlo, _mm512_permutex2var_ps(y0, lo, y1));
      _mm512_mask_storeu_ps(dst + 16, mhi, _mm512_permutex2var_ps(y0, hi, y1));
    }
  }
}
}  // namespace

bool conv2d_wino_applicable(const ConvShape& s) {
  return s.kernel == 3 && conv2d_direct_applicable(s);
}

bool conv2d_wino_preferred(const ConvShape& s) {
  return conv2d_wino_applicable(s) && wino_geom(s, false).T >= kTilesPerBlock;
}

size_t conv2d_wino_packed_weight_floats(const ConvShape& s) {
  return size_t(panels_of(s)) * kXi * s.in_channels * kConvPanelRows;
}

// U = G g G^T per (output, input) channel, G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0 1],
// computed in double; packed [panel][xi][ci][8], zero rows past out_channels.
void conv2d_wino_pack_weights(const ConvShape& s, const float* weight, float* packed) {
  const double G[4][3] = {{1, 0, 0}, {0.5, 0.5, 0.5}, {0.5, -0.5, 0.5}, {0, 0, 1}};
  const int cin = s.in_channels;
  for (int pn = 0; pn < panels_of(s); ++pn)
    for (int r = 0; r < kConvPanelRows; ++r) {
      const int co = pn * kConvPanelRows + r;
      for (int ci = 0; ci < cin; ++ci) {
        double u[4][4] = {};
        if (co < s.out_channels) {
          const float* gk = weight + (size_t(co) * cin + ci) * 9;
          double t[4][3];
          for (int i = 0; i < 4; ++i)
            for (int c = 0; c < 3; ++c) t[i][c] = G[i][0] * gk[c] + G[i][1] * gk[3 + c] + G[i][2] * gk[6 + c];
          for (int i = 0; i < 4; ++i)
            for (int j = 0; j < 4; ++j) u[i][j] = t[i][0] * G[j][0] + t[i][1] * G[j][1] + t[i][2] * G[j][2];
        }
        for (int xi = 0; xi < kXi; ++xi)
          packed[((size_t(pn) * kXi + xi) * cin + ci) * kConvPanelRows + r] = float(u[xi / 4][xi % 4]);
      }
    }
}

size_t conv2d_wino_scratch_floats(const ConvShape& s) {
  return kVStride * s.in_channels + size_t(kXi) * kTilesPerBlock * kConvPanelRows;
}

int conv2d_wino_work_items(const ConvShape& s, bool pooled) {
  const WinoGeom w = wino_geom(s, pooled);
  return w.blocks * w.chunks;
}

void conv2d_wino_f32_avx512(const ConvShape& s, const float* x, const float* packed, const float* bias,
                            const float* slope, float* y, const Strided* pool, float* scratch, int item_begin,
                            int item_end) {
  const WinoGeom w = wino_geom(s, pool != nullptr);
  const DirectGeom g = conv2d_direct_geom(s);
  const int np = panels_of(s), per_chunk = (np + w.chunks - 1) / w.chunks, cin = s.in_channels;
  float* V = scratch;
  float* M = scratch + kVStride * cin;
  for (int item = item_begin; item < item_end; ++item) {
    const int block = item / w.chunks, chunk = item % w.chunks;
    for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) { input_transform(s, g, x, ty, tx0, n, lane, V); });
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      products(cin, V, packed + size_t(pn) * kXi * cin * kConvPanelRows, M);
      const int n0 = pn * kConvPanelRows, rows = imin(kConvPanelRows, s.out_channels - n0);
      for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) {
        float* yp = y + size_t(n0) * (pool ? pool->plane : g.out_plane);
        output_transform(s, g, pool, M, rows, bias + n0, slope + n0, yp, ty, tx0, n, lane);
      });
    }
  }
}

}  // namespace dpmt::kernels
