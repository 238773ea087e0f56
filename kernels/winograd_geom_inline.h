// SPDX-License-Identifier: Apache-2.0
// The parts of Winograd F(2x2, 3x3) that every instruction set's kernel shares: the block
// geometry, the order of the work items and the weight transform. Plain C++ (integer
// arithmetic, and the weight transform in double); internal linkage. Included by
// winograd_inline.h (AVX-512) and conv_winograd_2x2_3x3_hwy.cpp (Highway).
#pragma once

#include <cstddef>

#include "kernels/conv_layout_inline.h"
#include "kernels/kernels.h"

namespace dpmt::kernels {
namespace {

constexpr int kWinoTiles = 32;  // tiles per block: two 16-lane vectors
constexpr int kWinoXi = 16;     // transform positions

// The transformed inputs of a block, per input channel (fp32) or channel pair (bf16): 16
// planes of 32 tiles, kWinoVStride elements apart. The extra cache line spreads consecutive
// channels over the L1 sets: the products read one plane of every channel, a 2 KB stride
// without it, all in four sets. (With the planes outermost instead, the 16 stores of one
// channel's transform fell into one set at 32 channels and the transform took 42 % of block 2's
// time, perf annotate.)
constexpr size_t kWinoVStride = size_t(kWinoXi) * kWinoTiles + 16;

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
  const int whole = w.TW <= kWinoTiles ? kWinoTiles / w.TW * w.TW : 0;
  w.per_block = whole >= 24 ? whole : kWinoTiles;
  w.blocks = (w.T + w.per_block - 1) / w.per_block;
  // A single block is split over output panels as well so two threads find work. Each chunk
  // repeats the block's input transform, so only then (splitting the paper's block 4, two
  // blocks, into chunks was slower: bench/README.md).
  w.chunks = w.blocks >= 2 ? 1 : imin(panels_of(s), 2);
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

// Tile blocks: for each item (block, chunk of output panels), transform(block) fills V, then
// for each panel of the chunk products(pn) fills M and store(n0, rows, ty, tx0, n, lane) writes
// the outputs of each run of the block for the panel's `rows` channels from n0.
template <typename Transform, typename Products, typename Store>
inline void for_wino_items(const ConvShape& s, const WinoGeom& w, int item_begin, int item_end,
                           const Transform& transform, const Products& products, const Store& store) {
  const int np = panels_of(s), per_chunk = (np + w.chunks - 1) / w.chunks;
  for (int item = item_begin; item < item_end; ++item) {
    const int block = item / w.chunks, chunk = item % w.chunks;
    transform(block);
    const int pn_end = imin(np, (chunk + 1) * per_chunk);
    for (int pn = chunk * per_chunk; pn < pn_end; ++pn) {
      products(pn);
      const int n0 = pn * kConvPanelRows, rows = imin(kConvPanelRows, s.out_channels - n0);
      for_block_runs(w, block, [&](int ty, int tx0, int n, int lane) { store(n0, rows, ty, tx0, n, lane); });
    }
  }
}

// U = G g G^T of one 3 x 3 kernel, in double: G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0 1].
inline void wino_weight(const float* gk, double (&u)[kWinoXi]) {
  const double G[4][3] = {{1, 0, 0}, {0.5, 0.5, 0.5}, {0.5, -0.5, 0.5}, {0, 0, 1}};
  double t[4][3];
  for (int i = 0; i < 4; ++i)
    for (int c = 0; c < 3; ++c) t[i][c] = G[i][0] * gk[c] + G[i][1] * gk[3 + c] + G[i][2] * gk[6 + c];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) u[4 * i + j] = t[i][0] * G[j][0] + t[i][1] * G[j][1] + t[i][2] * G[j][2];
}

// Tile-block Winograd weights, U = G g G^T per (output, input) channel, packed
// [panel][xi][ci][8] with zero rows past out_channels; their size in floats; the work items.
inline size_t wino_panel_floats(const ConvShape& s) {
  return size_t(panels_of(s)) * kWinoXi * s.in_channels * kConvPanelRows;
}
inline void wino_pack_panels(const ConvShape& s, const float* weight, float* packed) {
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
inline int wino_items_of(const ConvShape& s, bool pooled) {
  const WinoGeom w = wino_geom(s, pooled);
  return w.blocks * w.chunks;
}

}  // namespace
}  // namespace dpmt::kernels
