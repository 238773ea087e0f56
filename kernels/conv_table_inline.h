// SPDX-License-Identifier: Apache-2.0
// Adapters that every instruction set's kernel table uses to turn a kernel's functions
// (kernels.h) into the common call of conv_table.h. Plain C++; internal linkage.
#pragma once

#include "kernels/conv_table.h"

namespace dpmt::kernels {
namespace {

inline size_t none(const ConvShape&) { return 0; }
inline size_t no_shared(const ConvShape&, int) { return 0; }
inline int one_item(const ConvShape&, int, bool) { return 1; }
inline bool always(const ConvShape&, bool) { return true; }
inline int one_prepare_item(const ConvShape&) { return 1; }

inline const float* fx(const ConvCall& c) { return static_cast<const float*>(c.x); }
inline const uint32_t* wx(const ConvCall& c) { return static_cast<const uint32_t*>(c.x); }
inline const float* fp(const ConvCall& c) { return static_cast<const float*>(c.packed); }
inline const uint32_t* wp(const ConvCall& c) { return static_cast<const uint32_t*>(c.packed); }
inline float* fy(const ConvCall& c) { return static_cast<float*>(c.y); }
inline float* tile(const ConvCall& c, int thread) { return c.scratch + size_t(thread) * c.scratch_stride; }
inline size_t align16(size_t n) { return (n + 15) / 16 * 16; }

// The slices of a call stacked along the output rows (channel-major: pixel-major im2col rows).
inline ConvShape stacked(const ConvShape& s, int slices) {
  ConvShape t = s;
  t.out_h *= slices;
  return t;
}

// The direct kernel computes 32-pixel tiles of wide rows; where most of a tile would be junk (a
// 3 x 3 output: 9 of 32 pixels) the channel-major kernel wastes less (bench/README.md, "Where the
// direct kernel loses"): direct where at least half of its tiles' pixels are useful.
inline bool direct_suits(const ConvShape& s, bool direct_first) {
  if (!conv_direct_applicable(s)) return false;
  const int wide = s.out_h * conv_direct_geom(s).Wp;
  return direct_first || !conv_channel_major_applicable(s) || 2 * s.P() >= (wide + 31) / 32 * 32;
}
// The entries every set's table shares: the weight panels of the pixel-tile and direct kernels,
// the channel-major kernel's shapes and panels, the direct kernel's work items.
inline size_t tiles_packed(const ConvShape& s) { return conv_pixel_tiles_packed_weight_floats(s); }
inline void tiles_pack(const ConvShape& s, const float* w, void* p) { conv_pixel_tiles_pack_weights(s, w, static_cast<float*>(p)); }
inline bool cm_suits(const ConvShape& s, bool) { return conv_channel_major_applicable(s); }
inline size_t cm_packed(const ConvShape& s) { return conv_channel_major_packed_weight_floats(s); }
inline void cm_pack(const ConvShape& s, const float* w, void* p) {
  conv_channel_major_pack_weights(s, w, static_cast<float*>(p));
}
inline size_t cm_shared(const ConvShape& s, int slices) { return conv_channel_major_col_floats(stacked(s, slices)); }
inline int direct_items(const ConvShape& s, int, bool) { return conv_direct_work_items(s); }
// One pixel-major im2col per slice, one after the other (the stacked slices' im2col), with the
// set's im2col.
inline void cm_im2col_slices(const ConvCall& c, int begin, int end,
                             void (*im2col)(const ConvShape&, const float*, float*)) {
  if (begin >= end) return;
  const size_t PK = size_t(c.s.P()) * size_t(c.s.K());
  for (int t = 0; t < c.slices; ++t) im2col(c.s, fx(c) + size_t(t) * c.x_slice, c.shared + size_t(t) * PK);
}
}  // namespace
}  // namespace dpmt::kernels
