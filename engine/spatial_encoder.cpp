// SPDX-License-Identifier: Apache-2.0
// Phase 1, the spatial encoder (engine/session.h, SpatialEncoder): each conv block through its
// kernel (kernels/conv_table.h), the layout changes and pools between blocks, and the input
// projection of the features into a window slot.
#include <algorithm>
#include <cstring>

#include "engine/session.h"

namespace dpmt::engine {

void SpatialEncoder::relayout(int channels, int h, int w, bool pool, const float* x, const kernels::Strided& xs, void* y,
                       const kernels::Strided& ys) const {
  // Split across the pool only when the layer is big enough to pay for the hand-off. A copy is
  // split by rows: the convolution before it split its output by pixel rows the same way, so
  // each thread copies rows it wrote itself, from its own L2. A pool is split by channels: its
  // few output rows (3-31) balance badly, and by rows it was no faster (both measured in
  // bench/README.md).
  if (int64_t(channels) * h * w < 16384) {
    model->ops->relayout(channels, h, w, pool, x, xs, y, ys, 0, channels);
  } else if (!pool) {
    parallel(h, [&](int r0, int r1, int) {
      kernels::Strided xr = xs, yr = ys;
      xr.offset += size_t(r0) * size_t(xs.row);
      yr.offset += size_t(r0) * size_t(ys.row);
      model->ops->relayout(channels, r1 - r0, w, false, x, xr, y, yr, 0, channels);
    });
  } else {
    const int unit = ys.pairs ? 2 : 1, units = (channels + unit - 1) / unit;  // bf16 pairs: whole pairs
    parallel(units, [&](int u0, int u1, int) {
      model->ops->relayout(channels, h, w, true, x, xs, y, ys, u0 * unit, std::min(channels, u1 * unit));
    });
  }
}

void SpatialEncoder::conv_block(int bi, const void* in, float* dst, const kernels::Strided* pooled, int slices,
                         size_t x_slice) {
  const kernels::ConvKernel& k = block_kernel(bi);
  kernels::ConvCall c = block_call[bi];  // the invariant part, filled at create
  c.slices = slices;
  c.x_slice = x_slice;
  c.x = in;
  c.y = dst;
  c.pool = pooled;
  if (k.prepare) parallel(k.prepare_items(c.s), [&](int i0, int i1, int) { k.prepare(c, i0, i1); });
  parallel(k.work_items(c.s, slices, pooled != nullptr), [&](int i0, int i1, int t) { k.run(c, i0, i1, t); });
}

void* SpatialEncoder::block_input(int bi) const {
  const size_t off = plan->block[bi].in_buffer;
  return off == BlockPlan::kNoBuffer ? nullptr : buffer_base + off * sizeof(float);
}

const void* SpatialEncoder::run_blocks(const float* input, int count, float* out) {
  const Model& m = *model;
  const int nb = int(m.blocks.size());
  // `cur` holds the current activation in layout `cur_l`; each block's input is brought into
  // its own layout (a copy, or the previous block's pool writing there directly).
  const void* cur = input;
  kernels::Strided cur_l = compact(m.blocks[0].shape.in_h, m.blocks[0].shape.in_w);
  auto other_act = [&](const void* p) { return p == act0 ? act1 : act0; };
  for (int bi = 0; bi < nb; ++bi) {
    const ConvBlockW& b = m.blocks[size_t(bi)];
    const BlockPlan& bp = plan->block[bi];
    const auto& S = b.shape;
    void* own = block_input(bi);
    if (b.phase) {  // strided block: split its (compact) input into phases
      const kernels::Strided in_l = compact(S.in_h, S.in_w);
      if (!same(cur_l, in_l)) {
        float* c = other_act(cur);
        relayout(S.in_channels, S.in_h, S.in_w, false, static_cast<const float*>(cur), cur_l, c, in_l);
        cur = c;
      }
      const int phases = b.run_shape.in_channels, unit = bp.in.pairs ? 2 : 1;
      const float* src = static_cast<const float*>(cur);
      parallel((phases + unit - 1) / unit, [&](int u0, int u1, int) {
        m.ops->space_to_depth(S, src, own, bp.in, u0 * unit, std::min(phases, u1 * unit));
      });
      cur = own;
      cur_l = bp.in;
    } else if (own ? cur != own : !same(cur_l, bp.in)) {
      void* in = own ? own : other_act(cur);
      relayout(S.in_channels, S.in_h, S.in_w, false, static_cast<const float*>(cur), cur_l, in, bp.in);
      cur = in;
      cur_l = bp.in;
    }
    if (bi == count) return cur;
    const bool last = bi + 1 == nb;
    // Where a pooled (or the last) output goes: the next block's own input buffer, or `out`,
    // else (null here) the act buffer its producer does not occupy.
    void* next = last ? out : block_input(bi + 1);
    const kernels::Strided next_l = (!last && next) ? plan->block[bi + 1].in : compact(b.out_h, b.out_w);
    if (fuses_pool(bi)) {  // the pool is the convolution's epilogue: straight into the next input
      if (!next) next = other_act(cur);
      conv_block(bi, cur, static_cast<float*>(next), &next_l);
      cur = next;
      cur_l = next_l;
      continue;
    }
    float* dst = other_act(cur);
    conv_block(bi, cur, dst);
    cur_l = bp.out;
    if (!b.pool && !last) {  // the next block copies it into its own layout if it must
      cur = dst;
      continue;
    }
    // Pool (or compact the last block's output) straight into the next input layout.
    if (!next) next = other_act(dst);
    relayout(S.out_channels, S.out_h, S.out_w, b.pool, dst, cur_l, next, next_l);
    cur = next;
    cur_l = next_l;
  }
  return cur;
}

void SpatialEncoder::encode(const float* input, float* f, float* xp) {
  const Model& m = *model;
  const size_t F = size_t(m.feature_size), H4 = 4 * size_t(m.hidden());
  run_blocks(input, int(m.blocks.size()), f);
  // The input projection depends on the slice alone: computed once, kept with the slice.
  multiply(product(m.encoder.w_ih_s, m.encoder.w_ih.data(), int(F), f, m.encoder.bias.data()),
           xp, int(H4));
}

void SpatialEncoder::encode_many(const float* canvases, int count, float* features, float* xproj) {
  const Model& m = *model;
  const size_t S2 = size_t(m.input_size) * m.input_size, F = size_t(m.feature_size), H4 = 4 * size_t(m.hidden());
  if (!plan->batch_last_block || count < 2) {
    for (int t = 0; t < count; ++t) encode(canvases + size_t(t) * S2, features + size_t(t) * F, xproj + size_t(t) * H4);
    return;
  }
  for (int t0 = 0; t0 < count; t0 += SessionPlan::kWindowBatch)
    encode_batch(canvases + size_t(t0) * S2, std::min(SessionPlan::kWindowBatch, count - t0), features + size_t(t0) * F,
                 xproj + size_t(t0) * H4);
}

void SpatialEncoder::encode_batch(const float* canvases, int n, float* features, float* xproj) {
  const Model& m = *model;
  const size_t S2 = size_t(m.input_size) * m.input_size;
  const int nb = int(m.blocks.size());
  const ConvBlockW& b = m.blocks.back();
  const auto& S = b.run_shape;  // the outputs its pool reads
  const size_t in_floats = size_t(S.in_channels) * S.in_h * S.in_w, P = size_t(S.P());
  // Blocks before the last, slice by slice (their weights stay in cache across slices).
  for (int t = 0; t < n; ++t) {
    const void* x = run_blocks(canvases + size_t(t) * S2, nb - 1, nullptr);
    std::memcpy(batch_in + size_t(t) * in_floats, x, in_floats * sizeof(float));
  }
  // The last block once over the stacked slices, each pixel computed exactly as in a
  // single-slice pass.
  conv_block(nb - 1, batch_in, batch_out, nullptr, n, in_floats);
  const size_t F = size_t(m.feature_size), H4 = 4 * size_t(m.hidden());
  for (int t = 0; t < n; ++t)  // slice t's planes: offset t * P, plane stride n * P
    relayout(S.out_channels, S.out_h, S.out_w, b.pool, batch_out,
             kernels::Strided{S.out_w, P * size_t(n), size_t(t) * P, false}, features + size_t(t) * F,
             compact(b.out_h, b.out_w));
  // Input projections of all n slices in one pass over W_ih.
  const LstmW& E = m.encoder;
  const Product p = stored(E.w_ih_s, E.w_ih.data(), int(F), features, E.bias.data());
  const size_t ld = bf16_vector_words(F);  // words per converted feature vector (bf16)
  if (p.form == Product::Form::bf16)
    for (int t = 0; t < n; ++t) m.ops->bf16_convert_x(features + size_t(t) * F, int(F), batch_xb + size_t(t) * ld);
  parallel(int(H4), [&](int r0, int r1, int) { p.many(*m.ops, features, F, batch_xb, ld, n, xproj, H4, r0, r1); });
}

}  // namespace dpmt::engine
