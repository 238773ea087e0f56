// SPDX-License-Identifier: Apache-2.0
// The per-stage interface of the benchmarks (engine/stages.h).
#include "engine/stages.h"

#include <cstdlib>
#include <new>

#include "engine/session.h"

namespace dpmt::engine {

StageSession::StageSession(const Model& model, int window, int horizon, int threads, int precision) {
  const SessionPlan plan = plan_session(model, window, horizon, threads, precision);
  void* memory = Session::allocate(plan);
  if (!memory) throw std::bad_alloc();
  try {
    s_ = Session::create(model, plan, memory, memory);  // as dpmt_session_create does
  } catch (...) {
    std::free(memory);
    throw;
  }
  for (int i = 0; i < window; ++i) s_->push_lost(nullptr);
}

StageSession::~StageSession() { s_->destroy(); }

bool StageSession::bf16() const { return s_->plan.bf16(); }

void StageSession::conv_block(int bi) {
  SpatialEncoder& e = s_->encoder;
  const ConvBlockW& b = s_->model->blocks[size_t(bi)];
  void* in = e.block_input(bi);
  const kernels::Strided pooled = compact(b.out_h, b.out_w);
  if (e.fuses_pool(bi)) {  // the pool runs inside the convolution
    e.conv_block(bi, in ? in : e.act0, e.act1, &pooled);
    return;
  }
  e.conv_block(bi, in ? in : e.act0, e.act1);
  if (b.pool)
    e.relayout(b.shape.out_channels, b.shape.out_h, b.shape.out_w, true, e.act1, s_->plan.block[bi].out, e.act0, pooled);
}

void StageSession::spatial_encoder() {
  s_->encoder.encode(s_->canvas, s_->window.features_of(0), s_->window.xproj_of(0));
}

void StageSession::encoder_step() { s_->window.encoder_step(0, s_->window.enc_h, s_->window.enc_c); }

void StageSession::heads(float out[4]) { s_->window.heads(s_->model->enc_heads, s_->window.enc_h, out); }

void StageSession::decoder(int horizon) {
  const EncoderWindow& w = s_->window;
  s_->decoder.decode(w.enc_h, w.enc_c, w.newest(), horizon);
}

void StageSession::rest_of_push(bool skip_spatial_encoder, bool skip_decoder) {
  EncoderWindow& w = s_->window;
  if (!skip_spatial_encoder) spatial_encoder();
  w.encoder_step(0, w.enc_h, w.enc_c);
  w.heads(s_->model->enc_heads, w.enc_h, w.est);
  if (!skip_decoder) decoder(10);
  w.prefix_ready = false;
  w.advance_prefix();
}

}  // namespace dpmt::engine
