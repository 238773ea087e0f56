// SPDX-License-Identifier: Apache-2.0
// The streaming state machine: create (arena, pool, warm-up), reset, push, run_window. The
// work of a push is in the spatial encoder (spatial_encoder.cpp) and the recurrent part
// (recurrent.cpp).
#include "engine/session.h"
#include "engine/status.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <stdexcept>
#include <string>
#include <vector>

namespace dpmt::engine {

Session* Session::create(const Model& model, const SessionPlan& plan, void* memory, void* owned) {
  Session* s = new (memory) Session();
  s->model = &model;
  s->plan = plan;
  s->owned_memory = owned;
  s->pool = nullptr;
  float* base = reinterpret_cast<float*>(static_cast<char*>(memory) + plan.header_bytes);
  std::memset(base, 0, plan.buffer_floats * sizeof(float));  // touch every page now, not on push
  s->buffer_base = reinterpret_cast<char*>(base);
#define DPMT_PLACE(T, name) s->name = reinterpret_cast<T*>(base + plan.name);
  DPMT_SESSION_BUFFERS(DPMT_PLACE)
#undef DPMT_PLACE
  for (size_t bi = 0; bi < model.blocks.size(); ++bi) {
    const ConvBlockW& b = model.blocks[bi];
    kernels::ConvCall& c = s->block_call[bi];
    c = kernels::ConvCall{};
    c.s = b.run_shape;
    c.in = plan.block[bi].in;
    c.packed = b.packed_for(plan.bf16);
    c.bias = b.bias.data();
    c.slope = b.slope.data();
    c.scratch = s->scratch;
    c.scratch_stride = plan.scratch_per_thread;
    c.shared = s->shared;
  }
  s->lost_cached = false;
  s->reset();
  if (plan.threads > 1) {  // may throw: nothing to undo yet
    try {
      s->pool = new SpinPool(plan.threads);
    } catch (const std::runtime_error& e) {  // a worker could not start: the host runs out of threads or memory
      throw Error(DPMT_ERR_OUT_OF_MEMORY, e.what());
    }
  }
  // Warm up at create, not on the first slice: one lost-slice pass touches every weight and
  // buffer, then the session starts empty.
  s->push_canvas(nullptr, plan.horizon, nullptr);
  s->reset();
  return s;
}

void* Session::allocate(const SessionPlan& plan) {
  return std::aligned_alloc(kArenaAlignment, plan.total_bytes);  // a multiple of the alignment (plan_session)
}

void Session::destroy() {
  delete pool;  // joins the workers
  pool = nullptr;
  std::free(owned_memory);
}

void Session::reset() {
  pushed = 0;
  newest_known = false;
  newest_area_mm2 = 0.f;
  prefix_ready = true;  // the empty prefix: zero state
  rec_ready = false;
  const size_t H = size_t(model->hidden());
  std::memset(prefix_h, 0, H * sizeof(float));
  std::memset(prefix_c, 0, H * sizeof(float));
}

// One push walks one way: the spatial encoder (the new slice into its ring slot), the window
// (prefix, encoder step, heads), the decoder.
dpmt_status Session::push_canvas(const float* input, int horizon, dpmt_result* result, bool encoded) {
  // (the floating-point mode is set once, at the C boundary: engine/fp_mode.h)
  const int W = plan.window;
  const int H = model->hidden();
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
  // The window: the prefix (a no-op when the host advanced it between slices; the new slice's
  // slot is not one of the prefix's), then the encoder step and heads of the new slice.
  advance_prefix();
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

dpmt_status Session::push_slice(const dpmt_slice& slice, dpmt_result* result) {
  bool lost = false;
  float centre[2], area = 0.f;
  const dpmt_status st = preprocess_slice(*model, slice, canvas, &lost, centre, &area);
  if (st != DPMT_OK) return st;
  const dpmt_status pst = push_canvas(lost ? nullptr : canvas, plan.horizon, result);
  if (pst == DPMT_OK) note_newest(centre, area, lost);
  return pst;
}

dpmt_status Session::push_lost(dpmt_result* result) {
  const dpmt_status st = push_canvas(nullptr, plan.horizon, result);
  const float centre[2] = {0.f, 0.f};
  if (st == DPMT_OK) note_newest(centre, 0.f, true);
  return st;
}

dpmt_status Session::run_window(const float* slices, int n, int horizon, float* estimates, float* predictions) {
  auto fail = [](dpmt_status st, const char* fmt, auto... args) { return fail_status(st, fmt, args...); };
  if (!slices || !estimates || (horizon > 0 && !predictions)) return fail(DPMT_ERR_INVALID_ARGUMENT, "null buffer");
  if (n < 1 || n > plan.window)
    return fail(DPMT_ERR_INVALID_ARGUMENT, "window of %d slices; this session holds 1..%d", n, plan.window);
  if (horizon < 0 || horizon > plan.horizon)
    return fail(DPMT_ERR_INVALID_ARGUMENT, "horizon %d; this session predicts 0..%d", horizon, plan.horizon);
  const size_t S2 = size_t(model->input_size) * model->input_size;
  for (size_t i = 0; i < size_t(n) * S2; ++i)
    if (!std::isfinite(slices[i]))
      return fail(DPMT_ERR_BAD_INPUT, "input slice %zu has a non-finite value", i / S2);
  reset();
  dpmt_result r{};
  encode_window(slices, n);  // slots 0..n-1, the CNN's last block batched over the window
  for (int t = 0; t < n; ++t) push_canvas(nullptr, t == n - 1 ? horizon : 0, &r, true);
  std::memcpy(estimates, r.estimates, size_t(n) * DPMT_POSE_SIZE * sizeof(float));
  if (horizon > 0) std::memcpy(predictions, r.predictions, size_t(horizon) * DPMT_POSE_SIZE * sizeof(float));
  return DPMT_OK;
}

float self_test_tolerance(const Model& model, int index, int precision) {
  const float t = model.self_tests[size_t(index)].tolerance;
  // The recorded outputs are PyTorch's fp32: a reduced precision is held to the error its own
  // rounding makes (measured on the shipped and the random paper models: bench/README.md).
  if (precision == DPMT_PRECISION_BF16_WEIGHTS) return std::max(t, 0.01f);
  if (precision == DPMT_PRECISION_BF16) return std::max(t, 0.1f);
  return t;
}

dpmt_self_test_result run_self_test(const Model& model, int index, int precision) {
  if (index < 0 || index >= int(model.self_tests.size()))
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "self-test " + std::to_string(index) + " out of range [0, " +
                                               std::to_string(model.self_tests.size()) + ")");
  const SelfTestData& t = model.self_tests[size_t(index)];
  const SessionPlan plan = plan_session(model, t.window, t.horizon, 1, precision);
  void* memory = Session::allocate(plan);
  if (!memory) throw std::bad_alloc();
  Session* s = nullptr;
  try {
    s = Session::create(model, plan, memory, memory);
  } catch (...) {
    std::free(memory);
    throw;
  }
  std::vector<float> est(size_t(t.window) * DPMT_POSE_SIZE), pred(size_t(t.horizon) * DPMT_POSE_SIZE);
  const dpmt_status st = s->run_window(t.slices.data(), t.window, t.horizon, est.data(), pred.data());
  s->destroy();  // frees the arena
  if (st != DPMT_OK) throw Error(st, last_message());
  float e1 = 0.f, e2 = 0.f;
  for (size_t i = 0; i < est.size(); ++i) e1 = std::fmax(e1, std::fabs(est[i] - t.estimates[i]));
  for (size_t i = 0; i < pred.size(); ++i) e2 = std::fmax(e2, std::fabs(pred[i] - t.predictions[i]));
  dpmt_self_test_result r{};
  r.window = t.window;
  r.horizon = t.horizon;
  r.max_abs_error_estimates = e1;
  r.max_abs_error_predictions = e2;
  r.tolerance = self_test_tolerance(model, index, precision);
  r.passed = std::isfinite(e1) && std::isfinite(e2) && e1 <= r.tolerance && e2 <= r.tolerance;
  return r;
}

}  // namespace dpmt::engine
