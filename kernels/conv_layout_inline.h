// SPDX-License-Identifier: Apache-2.0
// Layout helpers that every instruction set's convolution and matrix-vector kernels share:
// panel counts, pixel tiles, weight panels, the direct kernel's work items and the row order
// of the matrix-vector products. Plain C++ (no intrinsics), so any kernel file may include it;
// internal linkage, so each file gets its own copy compiled with its own flags.
#pragma once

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

// Software prefetch distance, in bytes, for a kernel that streams four consecutive rows of
// `row_bytes` each, one cache line per row per iteration: the same column of the next group of
// four rows while that is at most 16 KB ahead (rows up to 4 KB), else 8 KB further along the
// same row. The hardware prefetchers alone leave the decoder's matrix-vector products short of
// the read rate; the figures are in bench/README.md ("Matrix-vector prefetch").
inline size_t row_group_prefetch_bytes(size_t row_bytes) {
  return row_bytes <= 4096 ? 4 * row_bytes : 8192;
}

}  // namespace
}  // namespace dpmt::kernels
