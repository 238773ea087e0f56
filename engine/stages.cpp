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

bool StageSession::bf16() const { return s_->plan.bf16; }

void StageSession::conv_block(int bi) {
  const ConvBlockW& b = s_->model->blocks[size_t(bi)];
  void* in = s_->block_input(bi);
  const kernels::Strided pooled = compact(b.out_h, b.out_w);
  if (s_->fuses_pool(bi)) {  // the pool runs inside the convolution
    s_->conv_block(bi, in ? in : s_->act0, s_->act1, &pooled);
    return;
  }
  s_->conv_block(bi, in ? in : s_->act0, s_->act1);
  if (b.pool)
    s_->relayout(b.shape.out_channels, b.shape.out_h, b.shape.out_w, true, s_->act1, s_->plan.block[bi].out, s_->act0,
                 pooled);
}

void StageSession::spatial_encoder() { s_->encode_slice(s_->canvas, 0); }

void StageSession::encoder_step() { s_->encoder_step(0, s_->enc_h, s_->enc_c); }

void StageSession::heads(float out[4]) { s_->heads(s_->model->enc_heads, s_->enc_h, out); }

void StageSession::decoder(int horizon) { s_->decode(horizon); }

void StageSession::rest_of_push(bool skip_spatial_encoder, bool skip_decoder) {
  if (!skip_spatial_encoder) s_->encode_slice(s_->canvas, 0);
  s_->encoder_step(0, s_->enc_h, s_->enc_c);
  s_->heads(s_->model->enc_heads, s_->enc_h, s_->est);
  if (!skip_decoder) s_->decode(10);
  s_->prefix_ready = false;
  s_->advance_prefix();
}

}  // namespace dpmt::engine
