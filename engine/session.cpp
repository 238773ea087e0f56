#include "engine/session.h"


#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <new>

namespace dpmt::engine {

namespace {

constexpr float kPi = 3.14159265358979323846f;

size_t align_floats(size_t n) {
  const size_t a = kArenaAlignment / sizeof(float);
  return (n + a - 1) / a * a;
}

void matvec(const Model& m, const float* W, int cols, const float* x, const float* bias, float* y,
            int row_begin, int row_end, bool reverse = false) {
  if (m.avx512)
    kernels::matvec_f32_avx512(W, cols, x, bias, y, row_begin, row_end, reverse);
  else
    kernels::matvec_f32_ref(W, cols, x, bias, y, row_begin, row_end);
}

void lstm_pointwise(const Model& m, int n, int stride, const float* gates, kernels::Gate g, float* c, float* h) {
  if (m.avx512)
    kernels::lstm_pointwise_f32_avx512(n, stride, gates, g, c, h);
  else
    kernels::lstm_pointwise_f32_ref(n, stride, gates, g, c, h);
}

void tanh_inplace(const Model& m, float* x, int n) {
  if (m.avx512)
    kernels::tanh_f32_avx512(x, n);
  else
    kernels::tanh_f32_ref(x, n);
}

kernels::Strided compact(int h, int w) { return kernels::Strided{w, size_t(h) * size_t(w), 0, false}; }

bool same(const kernels::Strided& x, const kernels::Strided& y) {
  return x.row == y.row && x.plane == y.plane && x.offset == y.offset && x.pairs == y.pairs;
}

}  // namespace

SessionPlan plan_session(const Model& model, int window, int horizon, int threads, int precision) {
  if (window == 0) window = model.training_window;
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
  if (precision != DPMT_PRECISION_FP32 && precision != DPMT_PRECISION_BF16)
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "precision must be DPMT_PRECISION_FP32 (0) or DPMT_PRECISION_BF16 (1)");
  if (precision == DPMT_PRECISION_BF16 && !model.bf16)
    throw Error(DPMT_ERR_UNSUPPORTED, "bf16 precision needs a CPU with AVX512-BF16 (and the optimised kernels)");
  SessionPlan p;
  p.bf16 = precision == DPMT_PRECISION_BF16;
  p.window = window;
  p.horizon = horizon;
  p.threads = threads < 1 ? 1 : threads;
  const size_t S2 = size_t(model.input_size) * model.input_size;
  const size_t H = size_t(model.hidden()), F = size_t(model.feature_size);
  // Per-block layouts. Direct blocks read a zero-padded input (fp32, or bf16 channel pairs) and
  // write "wide" rows; the others read and write compact planes.
  size_t act = S2;
  for (size_t i = 0; i < model.blocks.size(); ++i) {
    const ConvBlockW& b = model.blocks[i];
    BlockPlan& bp = p.block[i];
    const auto& S = b.run_shape;  // a phase-split block reads its phase images
    if (b.direct) {
      const kernels::DirectGeom g = kernels::conv2d_direct_geom(S);
      bp.in = kernels::Strided{g.Wp, g.in_plane, size_t(S.pad_top) * g.Wp + size_t(S.pad_left), p.bf16};
      bp.out = kernels::Strided{g.Wp, g.out_plane, 0, false};
      act = std::max(act, size_t(S.out_channels) * g.out_plane);
    } else {
      bp.in = compact(S.in_h, S.in_w);
      bp.out = compact(S.out_h, S.out_w);
      act = std::max(act, size_t(S.out_channels) * S.P());
    }
    act = std::max(act, size_t(S.out_channels) * b.out_h * b.out_w);
  }
  // A Winograd block without padding reads the previous unpooled direct block's wide rows in
  // place (fp32; bf16 needs its input as pairs): its kernel takes any row stride and reads only
  // its Hp x Wp extent, so the copy between them goes (paper blocks 1 -> 2: 16 us per slice).
  for (size_t i = 1; i < model.blocks.size(); ++i) {
    const ConvBlockW& b = model.blocks[i];
    const ConvBlockW& prev = model.blocks[i - 1];
    const auto& S = b.run_shape;
    if (p.bf16 || !b.winograd || !prev.direct || prev.pool) continue;
    const kernels::DirectGeom g = kernels::conv2d_direct_geom(S);
    if (S.pad_top == 0 && S.pad_left == 0 && g.Hp == S.in_h && g.Wp == S.in_w && p.block[i - 1].out.row >= g.Wp)
      p.block[i].in = p.block[i - 1].out;
  }
  act += kernels::kConvDirectSlack;  // a direct block may read past its last plane
  size_t off = 0;
  auto take = [&](size_t n) {
    size_t at = off;
    off += align_floats(n);
    return at;
  };
  // Dedicated padded inputs: zeroed once at create; only their interiors are ever written, so
  // the padding stays zero. Not needed when the producer's layout already is the input layout.
  for (size_t i = 0; i < model.blocks.size(); ++i) {
    BlockPlan& bp = p.block[i];
    const auto& S = model.blocks[i].run_shape;
    if (!model.blocks[i].direct) continue;
    // Block 1 reads the canvas, which has no slack; a block after an unpooled one may read its
    // conv output in place when the layouts agree (never for a phase split).
    if (i > 0 && !model.blocks[i].phase && !model.blocks[i - 1].pool && same(p.block[i - 1].out, bp.in)) continue;
    const size_t planes = bp.in.pairs ? size_t(S.in_channels + 1) / 2 : size_t(S.in_channels);
    bp.in_buffer = take(planes * bp.in.plane + kernels::kConvDirectSlack);
  }
  p.canvas = take(S2);
  p.act0 = take(act);
  p.act1 = take(act);
  // per-thread conv scratch: an im2col tile or the Winograd transforms
  p.scratch_per_thread = align_floats(model.conv_scratch_floats(p.bf16));
  p.scratch = take(p.scratch_per_thread * size_t(p.threads));
  // Batched last block for run_window: channel-major, fed a compact input (the rule that picks
  // channel-major already needs few pixels, so the window's im2col stays small).
  const ConvBlockW& last = model.blocks.back();
  size_t col = model.conv_col_floats(), colb = p.bf16 ? model.conv_bf16_col_words() : 0;
  const int batch = std::min(window, SessionPlan::kWindowBatch);
  if (last.channel_major) {
    kernels::ConvShape sb = last.run_shape;
    sb.out_h *= batch;  // P of the stacked batch
    col = std::max(col, kernels::conv2d_cm_col_floats(sb));
    if (p.bf16) colb = std::max(colb, kernels::conv2d_cm_bf16_col_words(sb));
    const auto& S = last.run_shape;
    p.batch_in = take(size_t(batch) * S.in_channels * S.in_h * S.in_w);
    p.batch_out = take(size_t(S.out_channels) * S.P() * batch);
    p.batch_xb = take(p.bf16 ? size_t(batch) * (F / 2 + 16) : 0);
  }
  p.col = take(col);
  p.colb = take(colb);
  p.xb = take(p.bf16 ? size_t(std::max(model.feature_size, 2 * model.hidden())) / 2 + 16 : 0);
  p.features = take(size_t(window) * F);
  p.xproj = take(size_t(window) * 4 * H);
  p.enc_h = take(H);
  p.enc_c = take(H);
  p.gates = take(4 * H);
  p.prefix_h = take(H);
  p.prefix_c = take(H);
  p.prefix_rec = take(4 * H);
  p.prefix_est = take(size_t(window) * DPMT_POSE_SIZE);
  p.est = take(size_t(window) * DPMT_POSE_SIZE);
  p.pred = take(size_t(horizon) * DPMT_POSE_SIZE);
  p.dec_h = take(H);
  p.dec_c = take(H);
  p.h_next = take(H);
  p.head_tmp = take(2 * H);
  p.lost_features = take(F);
  p.lost_xproj = take(4 * H);
  p.buffer_floats = off;
  p.header_bytes = (sizeof(Session) + kArenaAlignment - 1) / kArenaAlignment * kArenaAlignment;
  p.total_bytes = p.header_bytes + off * sizeof(float);
  return p;
}

Session* Session::create_in(const Model& model, const SessionPlan& plan, void* memory) {
  Session* s = new (memory) Session();
  s->magic = kMagic;
  s->model = &model;
  s->plan = plan;
  s->owned_memory = nullptr;
  s->pool = nullptr;
  float* base = reinterpret_cast<float*>(static_cast<char*>(memory) + plan.header_bytes);
  std::memset(base, 0, plan.buffer_floats * sizeof(float));  // touch every page now, not on push
  s->buffer_base = reinterpret_cast<char*>(base);
  s->canvas = base + plan.canvas;
  s->act0 = base + plan.act0;
  s->act1 = base + plan.act1;
  s->scratch = base + plan.scratch;
  s->col = base + plan.col;
  s->colb = reinterpret_cast<uint32_t*>(base + plan.colb);
  s->xb = reinterpret_cast<uint32_t*>(base + plan.xb);
  s->features = base + plan.features;
  s->xproj = base + plan.xproj;
  s->enc_h = base + plan.enc_h;
  s->enc_c = base + plan.enc_c;
  s->gates = base + plan.gates;
  s->prefix_h = base + plan.prefix_h;
  s->prefix_c = base + plan.prefix_c;
  s->prefix_rec = base + plan.prefix_rec;
  s->prefix_est = base + plan.prefix_est;
  s->est = base + plan.est;
  s->pred = base + plan.pred;
  s->dec_h = base + plan.dec_h;
  s->dec_c = base + plan.dec_c;
  s->h_next = base + plan.h_next;
  s->head_tmp = base + plan.head_tmp;
  s->lost_features = base + plan.lost_features;
  s->lost_xproj = base + plan.lost_xproj;
  s->lost_cached = false;
  s->reset();
  return s;
}

void Session::reset() {
  pushed = 0;
  newest_known = false;
  prefix_ready = true;  // the empty prefix: zero state
  rec_ready = false;
  const size_t H = size_t(model->hidden());
  std::memset(prefix_h, 0, H * sizeof(float));
  std::memset(prefix_c, 0, H * sizeof(float));
}

void Session::relayout(int channels, int h, int w, bool pool, const float* x, const kernels::Strided& xs, void* y,
                       const kernels::Strided& ys) const {
  if (!model->avx512) {
    kernels::relayout_f32_ref(channels, h, w, pool, x, xs, y, ys, 0, channels);
    return;
  }
  // Split across the pool only when the layer is big enough to pay for the hand-off. A copy is
  // split by rows: the convolution before it split its output by pixel rows the same way, so
  // each thread copies rows it wrote itself, from its own L2 (block 1 -> 2 of the paper
  // configuration: 34 -> 15-18 us). A pool is split by channels: its few output rows (3-31)
  // balance badly, and by rows it was no faster (bench/README.md).
  if (int64_t(channels) * h * w < 16384) {
    kernels::relayout_f32_avx512(channels, h, w, pool, x, xs, y, ys, 0, channels);
  } else if (!pool) {
    parallel(h, [&](int r0, int r1, int) {
      kernels::Strided xr = xs, yr = ys;
      xr.offset += size_t(r0) * size_t(xs.row);
      yr.offset += size_t(r0) * size_t(ys.row);
      kernels::relayout_f32_avx512(channels, r1 - r0, w, false, x, xr, y, yr, 0, channels);
    });
  } else {
    const int unit = ys.pairs ? 2 : 1, units = (channels + unit - 1) / unit;  // bf16 pairs: whole pairs
    parallel(units, [&](int u0, int u1, int) {
      kernels::relayout_f32_avx512(channels, h, w, true, x, xs, y, ys, u0 * unit, std::min(channels, u1 * unit));
    });
  }
}

void Session::conv_cm_from_col(const kernels::ConvShape& S, const ConvBlockW& b, float* dst) {
  if (plan.bf16) {
    kernels::conv2d_cm_bf16_convert_col(S, col, colb);
    parallel(kernels::conv2d_cm_f32_avx512_work_items(S), [&](int i0, int i1, int) {
      kernels::conv2d_cm_bf16_avx512(S, colb, b.packed_bf16.data(), b.bias.data(), b.slope.data(), dst, i0, i1);
    });
  } else {
    parallel(kernels::conv2d_cm_f32_avx512_work_items(S), [&](int i0, int i1, int) {
      kernels::conv2d_cm_f32_avx512(S, col, b.packed.data(), b.bias.data(), b.slope.data(), dst, i0, i1);
    });
  }
}

bool Session::fuses_pool(int bi) const {
  const ConvBlockW& b = model->blocks[size_t(bi)];
  return b.pool && (b.winograd || b.winograd_cv);
}

void Session::conv_block(int bi, const void* in, float* dst, const kernels::Strided* pooled) {
  const ConvBlockW& b = model->blocks[size_t(bi)];
  const auto& S = b.run_shape;
  const float* cur = static_cast<const float*>(in);
  if (!model->avx512) {
    kernels::conv2d_f32_ref(S, cur, b.weight.data(), b.bias.data(), b.slope.data(), dst);
    return;
  }
  if (b.winograd) {  // Winograd F(2x2, 3x3) on the direct layouts
    parallel(kernels::conv2d_wino_work_items(S, pooled != nullptr), [&](int i0, int i1, int t) {
      float* tile = scratch + size_t(t) * plan.scratch_per_thread;
      if (plan.bf16)
        kernels::conv2d_wino_bf16_avx512(S, static_cast<const uint32_t*>(in), b.packed_bf16.data(), b.bias.data(),
                                         b.slope.data(), dst, pooled, tile, i0, i1);
      else
        kernels::conv2d_wino_f32_avx512(S, cur, plan.block[bi].in.row, plan.block[bi].in.plane, b.packed.data(),
                                        b.bias.data(), b.slope.data(), dst, pooled, tile, i0, i1);
    });
    return;
  }
  if (b.winograd_cv) {  // few tiles: shared input transform (in `col`), then channel chunks
    uint32_t* vb = reinterpret_cast<uint32_t*>(col);
    if (plan.bf16)
      parallel((S.in_channels + 1) / 2, [&](int p0, int p1, int) {
        kernels::conv2d_wino_cv_input_bf16_avx512(S, static_cast<const uint32_t*>(in), pooled != nullptr, vb, p0, p1);
      });
    else
      parallel(S.in_channels, [&](int c0, int c1, int) {
        kernels::conv2d_wino_cv_input_f32_avx512(S, cur, pooled != nullptr, col, c0, c1);
      });
    parallel(kernels::conv2d_wino_cv_work_items(S), [&](int i0, int i1, int t) {
      float* tile = scratch + size_t(t) * plan.scratch_per_thread;
      if (plan.bf16)
        kernels::conv2d_wino_cv_bf16_avx512(S, vb, b.packed_bf16.data(), b.bias.data(), b.slope.data(), dst, pooled,
                                            tile, i0, i1);
      else
        kernels::conv2d_wino_cv_f32_avx512(S, col, b.packed.data(), b.bias.data(), b.slope.data(), dst, pooled, tile,
                                           i0, i1);
    });
    return;
  }
  if (b.direct) {  // implicit GEMM over the zero-padded input, no im2col
    parallel(kernels::conv2d_direct_work_items(S), [&](int i0, int i1, int) {
      if (plan.bf16)
        kernels::conv2d_direct_bf16_avx512(S, static_cast<const uint32_t*>(in), b.packed_bf16.data(), b.bias.data(),
                                           b.slope.data(), dst, i0, i1);
      else
        kernels::conv2d_direct_f32_avx512(S, cur, b.packed.data(), b.bias.data(), b.slope.data(), dst, i0, i1);
    });
    return;
  }
  if (b.channel_major) {  // one shared im2col of the whole (small) layer, then channel panels
    kernels::conv2d_cm_im2col(S, cur, col);
    conv_cm_from_col(S, b, dst);
    return;
  }
  // pixel tiles, each thread with its own im2col tile
  parallel(kernels::conv2d_f32_avx512_work_items(S), [&](int i0, int i1, int t) {
    float* tile = scratch + size_t(t) * plan.scratch_per_thread;
    if (plan.bf16)
      kernels::conv2d_bf16_avx512(S, cur, b.packed_bf16.data(), b.bias.data(), b.slope.data(), dst, tile, i0, i1);
    else
      kernels::conv2d_f32_avx512(S, cur, b.packed.data(), b.bias.data(), b.slope.data(), dst, tile, i0, i1);
  });
}

void* Session::block_input(int bi) const {
  const size_t off = plan.block[bi].in_buffer;
  return off == BlockPlan::kNoBuffer ? nullptr : buffer_base + off * sizeof(float);
}

const void* Session::run_blocks(const float* input, int count, float* out) {
  const Model& m = *model;
  const int nb = int(m.blocks.size());
  // `cur` holds the current activation in layout `cur_l`; each block's input is brought into
  // its own layout (a copy, or the previous block's pool writing there directly).
  const void* cur = input;
  kernels::Strided cur_l = compact(m.blocks[0].shape.in_h, m.blocks[0].shape.in_w);
  auto other_act = [&](const void* p) { return p == act0 ? act1 : act0; };
  for (int bi = 0; bi < nb; ++bi) {
    const ConvBlockW& b = m.blocks[size_t(bi)];
    const BlockPlan& bp = plan.block[bi];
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
        kernels::space_to_depth_f32(S, src, own, bp.in, u0 * unit, std::min(phases, u1 * unit));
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
    const kernels::Strided next_l = (!last && next) ? plan.block[bi + 1].in : compact(b.out_h, b.out_w);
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

void Session::encode_slice(const float* input, int slot) {
  const Model& m = *model;
  const size_t F = size_t(m.feature_size), H4 = 4 * size_t(m.hidden());
  float* f = features + size_t(slot) * F;
  run_blocks(input, int(m.blocks.size()), f);
  // The input projection depends on the slice alone: computed once, kept with the slice.
  mvb(m.encoder.w_ih_bf16, m.encoder.w_ih.data(), int(F), f, m.encoder.bias.data(), xproj + size_t(slot) * H4,
         int(H4));
}

void Session::encode_window(const float* canvases, int count) {
  const Model& m = *model;
  const size_t S2 = size_t(m.input_size) * m.input_size;
  if (!m.blocks.back().channel_major || count < 2) {
    for (int t = 0; t < count; ++t) encode_slice(canvases + size_t(t) * S2, t);
    return;
  }
  for (int t0 = 0; t0 < count; t0 += SessionPlan::kWindowBatch)
    encode_batch(canvases + size_t(t0) * S2, t0, std::min(SessionPlan::kWindowBatch, count - t0));
}

void Session::encode_batch(const float* canvases, int slot0, int n) {
  const Model& m = *model;
  const size_t S2 = size_t(m.input_size) * m.input_size;
  const int nb = int(m.blocks.size());
  const ConvBlockW& b = m.blocks.back();
  const auto& S = b.run_shape;  // the outputs its pool reads
  const size_t in_floats = size_t(S.in_channels) * S.in_h * S.in_w, P = size_t(S.P()), K = size_t(S.K());
  float* bin = reinterpret_cast<float*>(buffer_base + plan.batch_in * sizeof(float));
  float* bout = reinterpret_cast<float*>(buffer_base + plan.batch_out * sizeof(float));
  // Blocks before the last, slice by slice (their weights stay in cache across slices).
  for (int t = 0; t < n; ++t) {
    const void* x = run_blocks(canvases + size_t(t) * S2, nb - 1, nullptr);
    std::memcpy(bin + size_t(t) * in_floats, x, in_floats * sizeof(float));
  }
  // The last block once over the stacked window: pixel rows of every slice in one im2col, each
  // pixel computed exactly as in a single-slice pass.
  for (int t = 0; t < n; ++t) kernels::conv2d_cm_im2col(S, bin + size_t(t) * in_floats, col + size_t(t) * P * K);
  kernels::ConvShape sb = S;
  sb.out_h *= n;
  conv_cm_from_col(sb, b, bout);
  const size_t F = size_t(m.feature_size), H4 = 4 * size_t(m.hidden());
  for (int t = 0; t < n; ++t)  // slice t's planes: offset t * P, plane stride n * P
    relayout(S.out_channels, S.out_h, S.out_w, b.pool, bout,
             kernels::Strided{S.out_w, P * size_t(n), size_t(t) * P, false}, features + size_t(slot0 + t) * F,
             compact(b.out_h, b.out_w));
  // Input projections of all n slices in one pass over W_ih.
  const LstmW& E = m.encoder;
  if (plan.bf16 && !E.w_ih_bf16.empty()) {
    uint32_t* xbt = reinterpret_cast<uint32_t*>(buffer_base + plan.batch_xb * sizeof(float));
    const size_t ld = F / 2 + 16;
    for (int t = 0; t < n; ++t)
      kernels::matvec_bf16_convert_x(features + size_t(slot0 + t) * F, int(F), xbt + size_t(t) * ld);
    parallel(int(H4), [&](int r0, int r1, int) {
      kernels::matmat_bf16_avx512(E.w_ih_bf16.data(), int(F), xbt, ld, n, E.bias.data(), xproj + size_t(slot0) * H4,
                                  H4, r0, r1);
    });
  } else {
    parallel(int(H4), [&](int r0, int r1, int) {
      kernels::matmat_f32_avx512(E.w_ih.data(), int(F), features + size_t(slot0) * F, F, n, E.bias.data(),
                                 xproj + size_t(slot0) * H4, H4, r0, r1);
    });
  }
}

void Session::mv(const float* W, int cols, const float* x, const float* bias, float* y, int rows) const {
  parallel_macs(int64_t(rows) * cols, rows,
                [&](int r0, int r1, int) { matvec(*model, W, cols, x, bias, y, r0, r1); });
}

bool Session::use_bf16(const std::vector<uint32_t>& Wb, const float* x, int cols) const {
  if (!plan.bf16 || Wb.empty()) return false;
  kernels::matvec_bf16_convert_x(x, cols, xb);
  return true;
}

void Session::mv_rows(bool b16, const std::vector<uint32_t>& Wb, const float* W, int cols, const float* x,
                      const float* bias, float* y, int r0, int r1, bool reverse) const {
  if (b16)
    kernels::matvec_bf16_avx512(Wb.data(), cols, xb, bias, y, r0, r1, reverse);
  else
    matvec(*model, W, cols, x, bias, y, r0, r1, reverse);
}

void Session::mvb(const std::vector<uint32_t>& Wb, const float* W, int cols, const float* x, const float* bias,
                  float* y, int rows) const {
  const bool b16 = use_bf16(Wb, x, cols);
  parallel_macs(int64_t(rows) * cols, rows,
                [&](int r0, int r1, int) { mv_rows(b16, Wb, W, cols, x, bias, y, r0, r1); });
}

void Session::lstm_step(const LstmW& L, const float* base, float* h, float* c, const float* rec) {
  const Model& m = *model;
  const int H = L.hidden;
  const bool b16 = !rec && use_bf16(L.w_hh_bf16, h, H);
  auto run = [&](int u0, int u1, int) {
    const int j0 = u0 * 16, j1 = std::min(H, u1 * 16);
    for (int g = 0; g < 4; ++g) {
      const int r0 = g * H + j0, r1 = g * H + j1;
      if (rec) {  // the kernel's dot product + bias, with the dot product from before
        for (int r = r0; r < r1; ++r) gates[r] = rec[r] + base[r];
      } else {
        mv_rows(b16, L.w_hh_bf16, L.w_hh.data(), H, h, base, gates, r0, r1);
      }
    }
    lstm_pointwise(m, j1 - j0, H, gates + j0, L.gate, c + j0, h_next + j0);
  };
  if (rec)  // 4H additions and H pointwise updates: less than a hand-off to the pool costs
    run(0, (H + 15) / 16, 0);
  else
    parallel_macs(int64_t(4) * H * H, (H + 15) / 16, run);
  std::memcpy(h, h_next, size_t(H) * sizeof(float));
}

void Session::encoder_step(int slot, float* h, float* c, const float* rec) {
  lstm_step(model->encoder, xproj + size_t(slot) * 4 * model->hidden(), h, c, rec);
}

void Session::heads(const HeadsW& w, const float* h, float* out) const {
  const Model& m = *model;
  const int H = m.hidden();
  if (w.split) {
    // Both hidden layers in one pass, each thread applying tanh to its own rows.
    const bool b16 = use_bf16(w.hidden_w_bf16, h, H);
    parallel_macs(int64_t(2) * H * H, (2 * H + 15) / 16, [&](int u0, int u1, int) {
      const int r0 = u0 * 16, r1 = std::min(2 * H, u1 * 16);
      mv_rows(b16, w.hidden_w_bf16, w.hidden_w.data(), H, h, w.hidden_b.data(), head_tmp, r0, r1);
      tanh_inplace(m, head_tmp + r0, r1 - r0);
    });
  }
  head_outputs(w, h, out);
}

void Session::head_outputs(const HeadsW& w, const float* h, float* out) const {
  const int H = model->hidden();
  if (w.split) {
    mv(w.xy_w.data(), H, head_tmp, w.xy_b.data(), out, 2);
    mv(w.z_w.data(), H, head_tmp + H, w.z_b.data(), out + 2, 1);
  } else {
    mv(w.rot_w.data(), H, h, w.rot_b.data(), out, 3);
  }
  for (int j = 0; j < 3; ++j) out[j] = kPi * std::tanh(out[j]);
  mv(w.pos_w.data(), H, h, w.pos_b.data(), out + 3, 1);
  if (w.z_relu) out[3] = out[3] > 0.f ? out[3] : 0.f;
}

void Session::advance_prefix() {
  if (prefix_ready && rec_ready) return;
  const LstmW& E = model->encoder;
  const int H = E.hidden;
  const int k = prefix_length();
  // The zero state's recurrent product W_hh 0 is zero: the first step of a prefix, and the
  // step after an empty one (the first slice after create or reset), need no pass over W_hh.
  std::memset(prefix_rec, 0, 4 * size_t(H) * sizeof(float));
  if (!prefix_ready) {
    // The next window's prefix, encoded again from zero state as in training.
    std::memset(prefix_h, 0, size_t(H) * sizeof(float));
    std::memset(prefix_c, 0, size_t(H) * sizeof(float));
    for (int i = 0; i < k; ++i) {
      const int64_t t = pushed - k + i;
      encoder_step(slot_of(t), prefix_h, prefix_c, i == 0 ? prefix_rec : nullptr);
      heads(model->enc_heads, prefix_h, prefix_est + size_t(i) * DPMT_POSE_SIZE);
    }
    prefix_ready = true;
  }
  // The recurrent half of the next push's encoder step depends on the prefix alone.
  if (k > 0) {  // else the prefix is empty: zero state
    const bool b16 = use_bf16(E.w_hh_bf16, prefix_h, H);
    parallel_macs(int64_t(4) * H * H, (4 * H + 15) / 16, [&](int u0, int u1, int) {
      mv_rows(b16, E.w_hh_bf16, E.w_hh.data(), H, prefix_h, nullptr, prefix_rec, u0 * 16, std::min(4 * H, u1 * 16));
    });
  }
  rec_ready = true;
}

void Session::decode(int horizon) {
  const Model& m = *model;
  const LstmW& L = m.decoder;
  const HeadsW& hw = m.dec_heads;
  const int H = m.hidden(), in = L.input;
  std::memcpy(dec_h, enc_h, size_t(H) * sizeof(float));
  std::memcpy(dec_c, enc_c, size_t(H) * sizeof(float));
  const float* x = est + size_t(window_count() - 1) * DPMT_POSE_SIZE;
  // Pass k multiplies h_k by the recurrent matrix (the gates of step k, for k < horizon) and by
  // the heads' hidden layers (prediction k, for k > 0) in one sweep over both matrices, since
  // both read the same h. Each thread keeps the same rows from pass to pass (SpinPool shares)
  // and walks them in the opposite direction every other pass, so a pass starts with the rows
  // the previous one left in that core's L2 (about 1 MB of its 3 MB in the paper
  // configuration). The results do not depend on the order.
  const int G = 4 * H, HR = hw.split ? 2 * H : 0;
  for (int k = 0; k <= horizon; ++k) {
    const int g_rows = k < horizon ? G : 0, h_rows = k > 0 ? HR : 0, rows = g_rows + h_rows;
    if (rows > 0) {
      // Both matrices multiply dec_h: one bf16 conversion serves the pass.
      const bool b16g = g_rows > 0 && plan.bf16 && !L.w_hh_bf16.empty();
      const bool b16h = h_rows > 0 && plan.bf16 && !hw.hidden_w_bf16.empty();
      if (b16g || b16h) kernels::matvec_bf16_convert_x(dec_h, H, xb);
      const bool reverse = (k & 1) != 0;
      const int items = (rows + 15) / 16;
      const int64_t macs = int64_t(rows) * H;
      const int T = pool && macs >= kParallelMacs ? pool->threads() : 1;
      auto sweep = [&](int i0, int i1, int) {
        if (reverse) {  // mirror the chunk inside its share (chunks never cross shares)
          int t = 0;
          while (t + 1 < T && SpinPool::share_begin(items, t + 1, T) <= i0) ++t;
          int b = SpinPool::share_begin(items, t, T), e = SpinPool::share_begin(items, t + 1, T);
          if (i1 > e) b = 0, e = items;  // run in one piece after all: mirror the whole range
          const int j0 = b + e - i1;
          i1 = b + e - i0;
          i0 = j0;
        }
        const int r0 = i0 * 16, r1 = std::min(rows, i1 * 16);
        auto gate_part = [&] {
          if (r0 < g_rows)
            mv_rows(b16g, L.w_hh_bf16, L.w_hh.data(), H, dec_h, nullptr, gates, r0, std::min(r1, g_rows), reverse);
        };
        auto head_part = [&] {
          if (r1 <= g_rows) return;
          const int q0 = std::max(r0, g_rows) - g_rows, q1 = r1 - g_rows;
          mv_rows(b16h, hw.hidden_w_bf16, hw.hidden_w.data(), H, dec_h, hw.hidden_b.data(), head_tmp, q0, q1,
                  reverse);
          tanh_inplace(m, head_tmp + q0, q1 - q0);
        };
        if (reverse) {
          head_part();
          gate_part();
        } else {
          gate_part();
          head_part();
        }
      };
      parallel_macs(macs, items, sweep);
    }
    if (k > 0) {
      float* y = pred + size_t(k - 1) * DPMT_POSE_SIZE;
      head_outputs(hw, dec_h, y);
      if (m.decoder_residual)  // the heads give the increment from the decoder's input
        for (int j = 0; j < DPMT_POSE_SIZE; ++j) y[j] = x[j] + y[j];
      x = y;
    }
    if (k == horizon) break;
    // Step k: gates += W_ih x + b, then the pointwise update. A few thousand operations, so on
    // this thread: handing them to the pool took longer than they do (BM_Decoder/10, bench/README.md).
    (m.avx512 ? kernels::lstm_input_add_f32_avx512 : kernels::lstm_input_add_f32_ref)(
        G, in, L.w_ih_t.data(), L.bias.data(), x, gates, 0, G);
    lstm_pointwise(m, H, H, gates, L.gate, dec_c, h_next);
    std::memcpy(dec_h, h_next, size_t(H) * sizeof(float));
  }
}

dpmt_status Session::push_canvas(const float* input, int horizon, dpmt_result* result, bool encoded) {
  // (the floating-point mode is set once, at the C boundary: engine/fp_mode.h)
  const int W = plan.window;
  const int H = model->hidden();
  advance_prefix();  // no-op when the host already called it
  const int k = prefix_length();
  const int slot = slot_of(pushed);
  const size_t F = size_t(model->feature_size), H4 = 4 * size_t(H);
  if (encoded) {
    // run_window encoded this slot already (encode_window)
  } else if (input) {
    encode_slice(input, slot);
  } else if (lost_cached) {
    // An all-zero slice always encodes the same: computed once (at create), copied since.
    std::memcpy(features + size_t(slot) * F, lost_features, F * sizeof(float));
    std::memcpy(xproj + size_t(slot) * H4, lost_xproj, H4 * sizeof(float));
  } else {
    std::memset(canvas, 0, size_t(model->input_size) * model->input_size * sizeof(float));
    encode_slice(canvas, slot);
    std::memcpy(lost_features, features + size_t(slot) * F, F * sizeof(float));
    std::memcpy(lost_xproj, xproj + size_t(slot) * H4, H4 * sizeof(float));
    lost_cached = true;
  }
  std::memcpy(enc_h, prefix_h, size_t(H) * sizeof(float));
  std::memcpy(enc_c, prefix_c, size_t(H) * sizeof(float));
  encoder_step(slot, enc_h, enc_c, prefix_rec);
  std::memcpy(est, prefix_est, size_t(k) * DPMT_POSE_SIZE * sizeof(float));
  heads(model->enc_heads, enc_h, est + size_t(k) * DPMT_POSE_SIZE);
  ++pushed;
  decode(horizon);
  if (pushed < W) {
    // The window is not full yet: the next window extends this one, so its prefix is the
    // state just computed.
    std::memcpy(prefix_h, enc_h, size_t(H) * sizeof(float));
    std::memcpy(prefix_c, enc_c, size_t(H) * sizeof(float));
    std::memcpy(prefix_est, est, size_t(k + 1) * DPMT_POSE_SIZE * sizeof(float));
    prefix_ready = true;
  } else {
    prefix_ready = false;
  }
  rec_ready = false;
  if (result) {
    result->slice_index = pushed - 1;
    result->window_count = k + 1;
    result->estimates = est;
    result->newest = est + size_t(k) * DPMT_POSE_SIZE;
    result->horizon = horizon;
    result->predictions = pred;
  }
  return DPMT_OK;
}

// Box-prefilter samples per canvas pixel and axis, at most (preprocess_slice).
constexpr int kMaxBoxSamples = 16;

dpmt_status preprocess_slice(const Model& model, const dpmt_slice& sl, float* canvas, bool* lost,
                             char* message, size_t message_size, float* centre) {
  auto fail = [&](dpmt_status st, const char* fmt, auto... args) {
    if (message) std::snprintf(message, message_size, fmt, args...);
    return st;
  };
  if (!sl.pixels) return fail(DPMT_ERR_INVALID_ARGUMENT, "slice pixels pointer is null");
  if (sl.size_a < 1 || sl.size_b < 1 || sl.size_a > 8192 || sl.size_b > 8192)
    return fail(DPMT_ERR_INVALID_ARGUMENT, "slice size %d x %d is out of range [1, 8192]",
                sl.size_a, sl.size_b);
  // The range check keeps every later coordinate (mm / spacing) and sample count finite and
  // small enough for its int casts.
  auto spacing_ok = [](float s) { return s >= DPMT_MIN_SPACING_MM && s < DPMT_MAX_SPACING_MM; };
  if (!spacing_ok(sl.spacing_a_mm) || !spacing_ok(sl.spacing_b_mm))
    return fail(DPMT_ERR_INVALID_ARGUMENT, "slice pixel spacing (%g, %g) mm is outside the supported range "
                "[%g, %g) mm", double(sl.spacing_a_mm), double(sl.spacing_b_mm), double(DPMT_MIN_SPACING_MM),
                double(DPMT_MAX_SPACING_MM));
  const bool by_mask = model.slice_mask_centring;
  if (by_mask && !sl.mask)
    return fail(DPMT_ERR_INVALID_ARGUMENT,
                "this model centres each slice on its brain mask (centring slice_mask): the slice "
                "needs its mask (dpmt_slice.mask; dpmt track --mask)");
  if (!by_mask && sl.mask)
    return fail(DPMT_ERR_INVALID_ARGUMENT,
                "this model was trained on slices centred on the brain centre (centring "
                "brain_centre): give centre_a_mm, centre_b_mm, not a mask");
  if (!by_mask && !(std::isfinite(sl.centre_a_mm) && std::isfinite(sl.centre_b_mm) &&
                    std::fabs(sl.centre_a_mm) < 1e4f && std::fabs(sl.centre_b_mm) < 1e4f))
    return fail(DPMT_ERR_INVALID_ARGUMENT, "slice brain centre (%g, %g) mm must be finite and within 10 m",
                double(sl.centre_a_mm), double(sl.centre_b_mm));
  const ptrdiff_t msa = sl.mask_stride_a || sl.mask_stride_b ? sl.mask_stride_a : sl.stride_a;
  const ptrdiff_t msb = sl.mask_stride_a || sl.mask_stride_b ? sl.mask_stride_b : sl.stride_b;
  const int S = model.input_size;
  const size_t S2 = size_t(S) * S;
  const float d = model.fov_mm / float(S);
  const bool canvas_sized = sl.size_a == S && sl.size_b == S && sl.spacing_a_mm == d && sl.spacing_b_mm == d &&
                            !by_mask && sl.centre_a_mm == 0.f && sl.centre_b_mm == 0.f;
  // The common case (canvas-sized with contiguous rows): checked and copied onto the canvas in
  // one pass.
  const bool direct = canvas_sized && sl.stride_b == 1;
  bool all_zero = true;
  double ca = sl.centre_a_mm, cb = sl.centre_b_mm;  // canvas centre, mm from the slice's centre
  if (direct) {
    const long bad = model.avx512 ? kernels::slice_copy_check_f32_avx512(sl.pixels, S, S, sl.stride_a, canvas, &all_zero)
                                  : kernels::slice_copy_check_f32_ref(sl.pixels, S, S, sl.stride_a, canvas, &all_zero);
    if (bad >= 0)
      return fail(DPMT_ERR_BAD_INPUT, "slice pixel (%d, %d) is not finite", int(bad / S), int(bad % S));
  } else {
    // Finiteness everywhere; "all zero" and the mask's centroid over the brain only.
    double sa = 0.0, sb = 0.0;
    int64_t count = 0;
    for (int a = 0; a < sl.size_a; ++a) {
      for (int b = 0; b < sl.size_b; ++b) {
        const float v = sl.pixels[a * sl.stride_a + b * sl.stride_b];
        if (!std::isfinite(v))
          return fail(DPMT_ERR_BAD_INPUT, "slice pixel (%d, %d) is not finite", a, b);
        if (by_mask) {
          if (!sl.mask[a * msa + b * msb]) continue;
          sa += a, sb += b, ++count;
        }
        all_zero = all_zero && v == 0.f;
      }
    }
    if (by_mask && count > 0) {
      ca = (sa / double(count) + 0.5 - sl.size_a / 2.0) * sl.spacing_a_mm;
      cb = (sb / double(count) + 0.5 - sl.size_b / 2.0) * sl.spacing_b_mm;
    }
  }
  *lost = all_zero;
  if (centre) {
    centre[0] = all_zero ? 0.f : float(ca);
    centre[1] = all_zero ? 0.f : float(cb);
  }
  if (all_zero) {
    std::memset(canvas, 0, S2 * sizeof(float));
    return DPMT_OK;
  }
  if (canvas_sized && !direct) {
    for (int a = 0; a < S; ++a)
      for (int b = 0; b < S; ++b) canvas[a * S + b] = sl.pixels[a * sl.stride_a + b * sl.stride_b];
  } else if (!canvas_sized) {
    // Canvas pixel (i, j) covers [u - d/2, u + d/2] x [v - d/2, v + d/2] around its centre
    // (u, v) = ((i + 0.5 - S/2) d + ca, (j + 0.5 - S/2) d + cb); it is the mean of ka x kb
    // bilinear samples at the centres of an even ka x kb grid over that footprint (ka = 1 when
    // the slice's pixels are as coarse as the canvas's or coarser: plain bilinear), of the
    // slice with its pixels outside the mask zeroed; zero outside the slice. With a mask, the
    // same mean of the mask's bilinear samples (0 or 1 per pixel) must reach 0.5, else the
    // canvas pixel is outside the brain and 0. The reference is
    // dpmt_ref.preprocess.preprocess_slice.
    // At most kMaxBoxSamples per axis: a slice of absurdly fine pixels costs a bounded time
    // (and the ratio never reaches an int cast out of range).
    auto samples = [&](float spacing) {
      const double r = double(d) / spacing;
      return r >= kMaxBoxSamples ? kMaxBoxSamples : std::max(1, int(std::ceil(r - 1e-3)));
    };
    const int ka = samples(sl.spacing_a_mm), kb = samples(sl.spacing_b_mm);
    auto px = [&](int a, int b) -> float {
      if (a < 0 || b < 0 || a >= sl.size_a || b >= sl.size_b) return 0.f;
      if (by_mask && !sl.mask[a * msa + b * msb]) return 0.f;
      return sl.pixels[a * sl.stride_a + b * sl.stride_b];
    };
    auto mk = [&](int a, int b) -> float {
      if (a < 0 || b < 0 || a >= sl.size_a || b >= sl.size_b) return 0.f;
      return sl.mask[a * msa + b * msb] ? 1.f : 0.f;
    };
    // Sample coordinates in slice pixels, clamped far outside so the int casts stay defined.
    auto coord = [](double mm, double spacing, int n) {
      const double f = mm / spacing + n / 2.0 - 0.5;
      return std::min(std::max(f, -4.0), double(n) + 4.0);
    };
    const float inv_k = 1.f / float(ka * kb);
    // Row by row: a row's ka sample rows (their coordinate along a) are computed once, and each
    // pixel of the row accumulates its samples in the same order (qa, then qb) as one pixel at a
    // time would. acc/macc hold the row's sums (S <= Limits::kMaxInputSize).
    float acc[Limits::kMaxInputSize], macc[Limits::kMaxInputSize];
    for (int i = 0; i < S; ++i) {
      std::fill(acc, acc + S, 0.f);
      std::fill(macc, macc + S, 0.f);
      for (int qa = 0; qa < ka; ++qa) {
        const double u = (i + 0.5 - S / 2.0) * d + ca + ((qa + 0.5) / ka - 0.5) * d;
        const double fa = coord(u, sl.spacing_a_mm, sl.size_a);
        const int a0 = int(std::floor(fa));
        const float wa = float(fa - a0);
        for (int j = 0; j < S; ++j) {
          for (int qb = 0; qb < kb; ++qb) {
            const double v = (j + 0.5 - S / 2.0) * d + cb + ((qb + 0.5) / kb - 0.5) * d;
            const double fb = coord(v, sl.spacing_b_mm, sl.size_b);
            const int b0 = int(std::floor(fb));
            const float wb = float(fb - b0);
            acc[j] += (1 - wa) * ((1 - wb) * px(a0, b0) + wb * px(a0, b0 + 1)) +
                      wa * ((1 - wb) * px(a0 + 1, b0) + wb * px(a0 + 1, b0 + 1));
            if (by_mask)
              macc[j] += (1 - wa) * ((1 - wb) * mk(a0, b0) + wb * mk(a0, b0 + 1)) +
                         wa * ((1 - wb) * mk(a0 + 1, b0) + wb * mk(a0 + 1, b0 + 1));
          }
        }
      }
      for (int j = 0; j < S; ++j) canvas[i * S + j] = by_mask && macc[j] * inv_k < 0.5f ? 0.f : acc[j] * inv_k;
    }
  }
  // Mean and standard deviation in double, over 8 interleaved partial sums so the adds do not
  // wait on each other (one dependent chain of 16384 adds took ~20 us per pass).
  double mean = 0.0, sd = 0.0;
  (model.avx512 ? kernels::mean_sd_f64_avx512 : kernels::mean_sd_f64_ref)(canvas, S2, &mean, &sd);
  const float inv = sd > 0.0 ? float(1.0 / sd) : 0.f;
  (model.avx512 ? kernels::whiten_f32_avx512 : kernels::whiten_f32_ref)(canvas, S2, float(mean), inv);
  return DPMT_OK;
}

}  // namespace dpmt::engine
