// SPDX-License-Identifier: Apache-2.0
// Planning a session's memory: validates (window, horizon, threads, precision), lays out each
// conv block's input and output and every buffer of the arena (one list: DPMT_SESSION_BUFFERS).
#include <algorithm>
#include <string>

#include "engine/session.h"

namespace dpmt::engine {

namespace {

size_t align_floats(size_t n) {
  const size_t a = kArenaAlignment / sizeof(float);
  return (n + a - 1) / a * a;
}

// Hands out the arena's buffers one after the other, each 64-byte aligned (offsets in floats).
struct ArenaCursor {
  size_t off = 0;
  size_t take(size_t n) {
    const size_t at = off;
    off += align_floats(n);
    return at;
  }
};

// Throws Error unless (window, horizon, threads, precision) is a session this model can run.
void check_arguments(const Model& model, int window, int horizon, int threads, int precision) {
  if (window < 1 || window > Limits::kMaxWindow)
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "window must be in [1, " +
                                               std::to_string(Limits::kMaxWindow) + "], got " +
                                               std::to_string(window));
  if (horizon < 0 || horizon > Limits::kMaxHorizon)
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "horizon must be in [0, " +
                                               std::to_string(Limits::kMaxHorizon) + "], got " +
                                               std::to_string(horizon));
  if (threads < 0 || threads > DPMT_MAX_THREADS)
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "threads must be in [0, " + std::to_string(DPMT_MAX_THREADS) +
                                               "], got " + std::to_string(threads));
  if (precision != DPMT_PRECISION_FP32 && precision != DPMT_PRECISION_BF16 && precision != DPMT_PRECISION_BF16_WEIGHTS &&
      precision != DPMT_PRECISION_INT8_WEIGHTS)
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "precision must be DPMT_PRECISION_FP32 (0), DPMT_PRECISION_BF16 (1), "
                                           "DPMT_PRECISION_BF16_WEIGHTS (2) or DPMT_PRECISION_INT8_WEIGHTS (3), got " +
                                               std::to_string(precision));
  if (precision == DPMT_PRECISION_BF16 && !model.bf16)
    throw Error(DPMT_ERR_UNSUPPORTED, "bf16 precision needs a CPU with AVX512-BF16 and the optimised kernels, not capped below them "
                "(DPMT_ISA=avx512 or lower, DPMT_KERNELS=reference)");
}

// Each block's input and output layout; returns the floats an activation buffer needs.
size_t plan_block_layouts(const Model& model, SessionPlan& p) {
  const size_t S2 = size_t(model.input_size) * model.input_size;
  // Per-block layouts. Direct blocks read a zero-padded input (fp32, or bf16 channel pairs) and
  // write "wide" rows; the others read and write compact planes.
  size_t act = S2;
  for (size_t i = 0; i < model.blocks.size(); ++i) {
    const ConvBlockW& b = model.blocks[i];
    BlockPlan& bp = p.block[i];
    const auto& S = b.run_shape;  // a phase-split block reads its phase images
    const kernels::ConvKernel& k = b.kernel_for(p.bf16());
    bp.in = kernels::conv_input_layout(k, S);
    bp.out = kernels::conv_output_layout(k, S);
    act = std::max(act, size_t(S.out_channels) * bp.out.plane);
    act = std::max(act, size_t(S.out_channels) * b.out_h * b.out_w);
  }
  // A kernel that takes any input stride, without padding, reads the previous unpooled
  // padded-input block's wide rows in place (only its Hp x Wp extent), so the copy between them
  // goes (the fp32 Winograd kernel after the paper's block 1; bf16 needs its input as pairs;
  // measured in bench/README.md).
  for (size_t i = 1; i < model.blocks.size(); ++i) {
    const ConvBlockW& b = model.blocks[i];
    const ConvBlockW& prev = model.blocks[i - 1];
    const auto& S = b.run_shape;
    if (!b.kernel_for(p.bf16()).any_input_stride || prev.kernel->input != kernels::ConvInput::padded || prev.pool)
      continue;
    const kernels::DirectGeom g = kernels::conv_direct_geom(S);
    if (S.pad_top == 0 && S.pad_left == 0 && g.Hp == S.in_h && g.Wp == S.in_w && p.block[i - 1].out.row >= g.Wp)
      p.block[i].in = p.block[i - 1].out;
  }
  return act + kernels::kConvDirectSlack;  // a direct block may read past its last plane
}

void plan_padded_inputs(const Model& model, SessionPlan& p, ArenaCursor& arena) {
  // Dedicated padded inputs: zeroed once at create; only their interiors are ever written, so
  // the padding stays zero. Not needed when the producer's layout already is the input layout.
  for (size_t i = 0; i < model.blocks.size(); ++i) {
    BlockPlan& bp = p.block[i];
    const auto& S = model.blocks[i].run_shape;
    if (model.blocks[i].kernel->input != kernels::ConvInput::padded) continue;
    // Block 1 reads the canvas, which has no slack; a block after an unpooled one may read its
    // conv output in place when the layouts agree (never for a phase split).
    if (i > 0 && !model.blocks[i].phase && !model.blocks[i - 1].pool && same(p.block[i - 1].out, bp.in)) continue;
    const size_t planes = bp.in.pairs ? size_t(S.in_channels + 1) / 2 : size_t(S.in_channels);
    bp.in_buffer = arena.take(planes * bp.in.plane + kernels::kConvDirectSlack);
  }
}

// The last block batched over run_window's slices: the sizes of batch_in, batch_out and
// batch_xb, and the shared buffer it needs.
struct BatchSizes {
  size_t in = 0, out = 0, xb = 0, shared = 0;
};

BatchSizes plan_batch(const Model& model, SessionPlan& p) {
  // run_window runs the last block once over a batch of slices when its kernel stacks them (its
  // compact inputs in batch_in, outputs in batch_out) and the input projection over the batch.
  const ConvBlockW& last = model.blocks.back();
  const int batch = std::min(p.window, SessionPlan::kWindowBatch);
  p.batch_last_block = last.kernel_for(p.bf16()).stacks_slices && last.kernel_for(p.bf16()).input ==
                                                                      kernels::ConvInput::compact;
  BatchSizes b;
  if (p.batch_last_block) {
    const auto& S = last.run_shape;
    b.shared = last.kernel_for(p.bf16()).shared_floats(S, batch);
    b.in = size_t(batch) * S.in_channels * S.in_h * S.in_w;
    b.out = size_t(S.out_channels) * S.P() * batch;
    b.xb = p.bf16() ? size_t(batch) * bf16_vector_words(size_t(model.feature_size)) : 0;
  }
  return b;
}

}  // namespace

SessionPlan plan_session(const Model& model, int window, int horizon, int threads, int precision) {
  if (window == 0) window = model.training_window;
  check_arguments(model, window, horizon, threads, precision);
  SessionPlan p;
  p.precision = precision;
  p.window = window;
  p.horizon = horizon;
  p.threads = threads < 1 ? 1 : threads;
  const size_t S2 = size_t(model.input_size) * model.input_size;
  const size_t H = size_t(model.hidden()), F = size_t(model.feature_size);
  const size_t act = plan_block_layouts(model, p);
  ArenaCursor arena;
  plan_padded_inputs(model, p, arena);
  // Per-thread conv scratch (an im2col tile, Winograd transforms) and the buffer the threads
  // share (an im2col, a transformed input): the largest any block's kernel asks for.
  size_t scratch = 0, shared = 0;
  for (const ConvBlockW& b : model.blocks) {
    const kernels::ConvKernel& k = b.kernel_for(p.bf16());
    scratch = std::max(scratch, k.scratch_floats(b.run_shape));
    shared = std::max(shared, k.shared_floats(b.run_shape, 1));
  }
  const BatchSizes batch = plan_batch(model, p);
  shared = std::max(shared, batch.shared);
  p.scratch_per_thread = align_floats(scratch);
  // The buffers in arena order (DPMT_SESSION_BUFFERS), each with its size in floats.
  const size_t sizes[] = {
      S2,                                  // canvas
      act, act,                            // act0, act1: activations between blocks
      p.scratch_per_thread * size_t(p.threads),  // scratch
      batch.in, batch.out, batch.xb,       // the batched last block
      shared,                              // shared
      p.bf16() ? bf16_vector_words(std::max(F, 2 * H)) : 0,  // xb: one bf16 x
      size_t(window) * F,                  // features, per slot
      size_t(window) * 4 * H,              // xproj: input projections, per slot
      H, H, 4 * H,                         // enc_h, enc_c, gates
      H, H, 4 * H,                         // prefix_h, prefix_c, prefix_rec
      size_t(window) * DPMT_POSE_SIZE,     // prefix_est
      size_t(window) * DPMT_POSE_SIZE,     // est
      size_t(horizon) * DPMT_POSE_SIZE,    // pred
      H, H, H,                             // dec_h, dec_c, h_next
      2 * H,                               // head_tmp
      F, 4 * H,                            // lost_features, lost_xproj
      size_t(window) * DPMT_POSE_SIZE,     // public_est: est as the result publishes it
      size_t(horizon) * DPMT_POSE_SIZE,    // public_pred: pred as the result publishes it
  };
  size_t* offsets[] = {
#define DPMT_OFFSET_OF(T, name) &p.name,
      DPMT_SESSION_BUFFERS(DPMT_OFFSET_OF)
#undef DPMT_OFFSET_OF
  };
  static_assert(sizeof sizes / sizeof sizes[0] == sizeof offsets / sizeof offsets[0],
                "one size per session buffer (DPMT_SESSION_BUFFERS)");
  for (size_t i = 0; i < sizeof sizes / sizeof sizes[0]; ++i) *offsets[i] = arena.take(sizes[i]);
  p.buffer_floats = arena.off;
  p.header_bytes = (sizeof(Session) + kArenaAlignment - 1) / kArenaAlignment * kArenaAlignment;
  p.total_bytes = p.header_bytes + arena.off * sizeof(float);
  return p;
}

}  // namespace dpmt::engine
