// SPDX-License-Identifier: Apache-2.0
// The streaming state machine: create (arena, pool, warm-up), reset, push, run_window. A push
// runs the phases one way: preprocessing (preprocess.cpp), the spatial encoder
// (spatial_encoder.cpp), the encoder window (window.cpp), the decoder (decoder.cpp).
#include "engine/session.h"
#include "engine/correction.h"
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

void SpatialEncoder::init_calls() {
  for (size_t bi = 0; bi < model->blocks.size(); ++bi) {
    const ConvBlockW& b = model->blocks[bi];
    kernels::ConvCall& c = block_call[bi];
    c = kernels::ConvCall{};
    c.s = b.run_shape;
    c.in = plan->block[bi].in;
    c.packed = b.packed_for(plan->bf16());
    c.bias = b.bias.data();
    c.slope = b.slope.data();
    c.scratch = scratch;
    c.scratch_stride = plan->scratch_per_thread;
    c.shared = shared;
  }
}

Session* Session::create(const Model& model, const SessionPlan& plan, void* memory, void* owned) {
  Session* s = new (memory) Session();
  s->model = &model;
  s->plan = plan;
  s->owned_memory = owned;
  s->pool = nullptr;
  if (plan.threads > 1) {  // may throw: nothing to undo yet
    try {
      s->pool = new SpinPool(plan.threads);
    } catch (const std::runtime_error& e) {  // a worker could not start: the host runs out of threads or memory
      throw Error(DPMT_ERR_OUT_OF_MEMORY, e.what());
    }
  }
  float* base = reinterpret_cast<float*>(static_cast<char*>(memory) + plan.header_bytes);
  std::memset(base, 0, plan.buffer_floats * sizeof(float));  // touch every page now, not on push
  // Each phase's slice of the arena, and the shared buffers in all three.
  struct Arena {
#define DPMT_POINTER(T, name) T* name;
    DPMT_SESSION_BUFFERS(DPMT_POINTER)
#undef DPMT_POINTER
  } A{};
#define DPMT_PLACE(T, name) A.name = reinterpret_cast<T*>(base + plan.name);
  DPMT_SESSION_BUFFERS(DPMT_PLACE)
#undef DPMT_PLACE
  s->canvas = A.canvas;
  for (Compute* c : {static_cast<Compute*>(&s->encoder), static_cast<Compute*>(&s->window),
                     static_cast<Compute*>(&s->decoder)}) {
    c->model = &model;
    c->plan = &s->plan;
    c->pool = s->pool;
    c->xb = A.xb;
    c->gates = A.gates;
    c->h_next = A.h_next;
    c->head_tmp = A.head_tmp;
  }
  SpatialEncoder& e = s->encoder;
  e.buffer_base = reinterpret_cast<char*>(base);
  e.act0 = A.act0, e.act1 = A.act1, e.scratch = A.scratch, e.shared = A.shared;
  e.batch_in = A.batch_in, e.batch_out = A.batch_out, e.batch_xb = A.batch_xb;
  e.init_calls();
  EncoderWindow& w = s->window;
  w.features = A.features, w.xproj = A.xproj, w.enc_h = A.enc_h, w.enc_c = A.enc_c;
  w.prefix_h = A.prefix_h, w.prefix_c = A.prefix_c, w.prefix_rec = A.prefix_rec, w.prefix_est = A.prefix_est;
  w.est = A.est, w.lost_features = A.lost_features, w.lost_xproj = A.lost_xproj;
  w.lost_cached = false;
  Decoder& d = s->decoder;
  d.pred = A.pred, d.dec_h = A.dec_h, d.dec_c = A.dec_c;
  s->public_est = A.public_est, s->public_pred = A.public_pred;
  s->reset();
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
  newest_known = false;
  newest_area_mm2 = 0.f;
  window.reset();
}

// One push walks one way: the spatial encoder (the new slice into the window's next slot), the
// window (prefix, encoder step, heads), the decoder.
dpmt_status Session::push_canvas(const float* input, int horizon, dpmt_result* result, bool encoded) {
  // (the floating-point mode is set once, at the C boundary: engine/fp_mode.h)
  const int slot = window.next_slot();
  if (!input && !encoded) window.last_lost = window.pushed;
  if (encoded) {
    // run_window encoded this slot already (encode_many)
  } else if (input) {
    encoder.encode(input, window.features_of(slot), window.xproj_of(slot));
  } else if (!window.place_lost()) {
    std::memset(canvas, 0, size_t(model->input_size) * model->input_size * sizeof(float));
    encoder.encode(canvas, window.features_of(slot), window.xproj_of(slot));
    window.keep_lost();
  }
  const int count = window.push();
  decoder.decode(window.enc_h, window.enc_c, window.newest(), horizon);
  if (result) {
    publish(count, horizon);
    result->slice_index = window.pushed - 1;
    result->window_count = count;
    result->estimates = public_est;
    result->newest = public_est + size_t(count - 1) * DPMT_POSE_SIZE;
    result->horizon = horizon;
    result->predictions = public_pred;
  }
  return DPMT_OK;
}

void Session::publish(int count, int horizon) {
  const auto copy = [z0 = model->z_offset_mm](const float* from, float* to, int poses) {
    std::memcpy(to, from, size_t(poses) * DPMT_POSE_SIZE * sizeof(float));
    for (int i = 0; i < poses; ++i) to[size_t(i) * DPMT_POSE_SIZE + 3] -= z0;
  };
  // a tracker's session publishes (and corrects) only the newest estimate: the one it reads
  const int first = plan.newest_only ? count - 1 : 0;
  copy(window.est + size_t(first) * DPMT_POSE_SIZE, public_est + size_t(first) * DPMT_POSE_SIZE, count - first);
  copy(decoder.pred, public_pred, horizon);
  // the correction was fitted on windows without lost slices: a window with one keeps the
  // network's own outputs
  if (plan.correct && !window.holds_lost())
    correct_outputs(model->correction, window.est, count, first, public_est, public_pred, horizon);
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
  int last_lost = -1;  // an all-zero slice is a lost one (the correction's rule)
  for (int t = 0; t < n; ++t) {
    bool zero = true;
    for (const float* x = slices + size_t(t) * S2; x != slices + size_t(t + 1) * S2; ++x) {
      if (!std::isfinite(*x)) return fail(DPMT_ERR_BAD_INPUT, "input slice %d has a non-finite value", t);
      zero = zero && *x == 0.f;
    }
    if (zero) last_lost = t;
  }
  reset();
  window.last_lost = last_lost;  // slot t is push t: run_window starts from reset
  dpmt_result r{};
  encoder.encode_many(slices, n, window.features_of(0), window.xproj_of(0));  // slots 0..n-1
  // only the last push publishes a result (the window's n estimates and the predictions)
  for (int t = 0; t < n; ++t) push_canvas(nullptr, t == n - 1 ? horizon : 0, t == n - 1 ? &r : nullptr, true);
  std::memcpy(estimates, r.estimates, size_t(n) * DPMT_POSE_SIZE * sizeof(float));
  if (horizon > 0) std::memcpy(predictions, r.predictions, size_t(horizon) * DPMT_POSE_SIZE * sizeof(float));
  return DPMT_OK;
}

float self_test_tolerance(const Model& model, int index, int precision) {
  const float t = model.self_tests[size_t(index)].tolerance;
  // The recorded outputs are PyTorch's fp32: a reduced precision is held to the error its own
  // rounding makes (measured on the shipped and the random paper models: bench/README.md).
  if (precision == DPMT_PRECISION_BF16_WEIGHTS) return std::max(t, 0.01f);
  if (precision == DPMT_PRECISION_INT8_WEIGHTS) return std::max(t, 0.02f);
  if (precision == DPMT_PRECISION_BF16) return std::max(t, 0.1f);
  return t;
}

dpmt_self_test_result run_self_test(const Model& model, int index, int precision) {
  if (index < 0 || index >= int(model.self_tests.size()))
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "self-test " + std::to_string(index) + " out of range [0, " +
                                               std::to_string(model.self_tests.size()) + ")");
  const SelfTestData& t = model.self_tests[size_t(index)];
  SessionPlan plan = plan_session(model, t.window, t.horizon, 1, precision);
  plan.correct = false;  // the recorded outputs are the network's own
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
  // The recorded outputs are the trained network's, z in the model's convention (plus
  // z_offset_mm); run_window publishes plain mm.
  const auto z_of = [&](size_t i) { return i % DPMT_POSE_SIZE == 3 ? model.z_offset_mm : 0.f; };
  float e1 = 0.f, e2 = 0.f;
  for (size_t i = 0; i < est.size(); ++i) e1 = std::fmax(e1, std::fabs(est[i] + z_of(i) - t.estimates[i]));
  for (size_t i = 0; i < pred.size(); ++i) e2 = std::fmax(e2, std::fabs(pred[i] + z_of(i) - t.predictions[i]));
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
