// SPDX-License-Identifier: Apache-2.0
// The C boundary for sessions (memory, create, destroy, reset, push, advance, run_window), model
// preprocessing and self-tests, and slice geometry. Every entry point passes through
// engine/boundary.h; no exception leaves this file.
#include <cmath>
#include <cstdlib>
#include <type_traits>

#include "engine/boundary.h"
#include "engine/geometry.h"

using namespace dpmt::engine::boundary;

extern "C" {

dpmt_status dpmt_session_memory_size(const dpmt_model* model, const dpmt_session_config* config,
                                     size_t* bytes, size_t* alignment) {
  if (!config || !bytes) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "config or bytes is null");
  return with_model(model, [&](const Model& m) {
    SessionPlan p = dpmt::engine::plan_session(m, config->window, config->horizon, config->threads, config->precision);
    *bytes = p.total_bytes;
    if (alignment) *alignment = dpmt::engine::kArenaAlignment;
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_create(const dpmt_model* model, const dpmt_session_config* config,
                                void* memory, size_t memory_size, dpmt_session** out) {
  if (!out) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "out session is null");
  *out = nullptr;
  if (!config) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "config is null");
  return with_model(model, [&](const Model& m) -> dpmt_status {
    if (config->raw_outputs != 0 && config->raw_outputs != 1)
      return fail_status(DPMT_ERR_INVALID_ARGUMENT, "raw_outputs is %d, must be 0 or 1", config->raw_outputs);
    SessionPlan p = dpmt::engine::plan_session(m, config->window, config->horizon, config->threads, config->precision);
    p.correct = config->raw_outputs == 0;
    void* owned = nullptr;
    if (memory) {
      if (memory_size < p.total_bytes)
        return fail_status(DPMT_ERR_INVALID_ARGUMENT, "session memory is %zu bytes, needs %zu",
                         memory_size, p.total_bytes);
      if (reinterpret_cast<uintptr_t>(memory) % dpmt::engine::kArenaAlignment)
        return fail_status(DPMT_ERR_INVALID_ARGUMENT, "session memory must be %zu-byte aligned",
                         dpmt::engine::kArenaAlignment);
    } else {
      owned = Session::allocate(p);
      if (!owned) return fail_status(DPMT_ERR_OUT_OF_MEMORY, "cannot allocate %zu bytes", p.total_bytes);
      memory = owned;
    }
    // The slot is taken (with no object yet) before anything is written into the memory, so
    // memory that a live session occupies is refused before it is touched.
    bool overlap = false;
    const uintptr_t h = HandleTable::add(HandleKind::session, nullptr, memory, p.total_bytes, &overlap);
    if (!h) {
      std::free(owned);
      if (overlap)
        return fail_status(DPMT_ERR_INVALID_ARGUMENT, "session memory %p (%zu bytes) overlaps the memory of a "
                         "live session", memory, p.total_bytes);
      return fail_status(DPMT_ERR_OUT_OF_MEMORY, "too many live handles (at most %d models and sessions)",
                       DPMT_MAX_HANDLES);
    }
    Session* s = nullptr;
    try {
      s = Session::create(m, p, memory, owned);
    } catch (...) {
      HandleTable::remove(h);
      std::free(owned);
      throw;
    }
    m.live_sessions.fetch_add(1);
    HandleTable::find(h, HandleKind::session)->object.store(s, std::memory_order_release);
    *out = reinterpret_cast<dpmt_session*>(h);
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_destroy(dpmt_session** session) {
  return destroy_object<Session>(session, HandleKind::session, [](Session* s) {
    s->model->live_sessions.fetch_sub(1);
    static_assert(std::is_trivially_destructible<Session>::value, "Session must stay trivial");
    s->destroy();  // frees the arena when the library allocated it
  });
}

dpmt_status dpmt_session_reset(dpmt_session* session) {
  return with_session(session, [](Session& s) {
    s.reset();
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_push(dpmt_session* session, const dpmt_slice* slice, dpmt_result* result) {
  return with_session(session, [&](Session& s) {
    if (!slice) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "slice is null");
    return s.push_slice(*slice, result);
  });
}

dpmt_status dpmt_session_push_lost(dpmt_session* session, dpmt_result* result) {
  return with_session(session, [&](Session& s) { return s.push_lost(result); });
}

dpmt_status dpmt_session_newest_canvas(dpmt_session* session, float centre_mm[2], int* is_lost) {
  if (!centre_mm) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "centre_mm is null");
  return with_session(session, [&](Session& s) {
    if (!s.newest_known)
      return fail_status(DPMT_ERR_STATE, s.pushed() ? "the window was filled by dpmt_session_run_window (preprocessed "
                                                  "input): there is no canvas centre" : "no slice pushed yet");
    centre_mm[0] = s.newest_centre[0];
    centre_mm[1] = s.newest_centre[1];
    if (is_lost) *is_lost = s.newest_lost;
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_advance(dpmt_session* session) {
  return with_session(session, [](Session& s) {
    s.advance_prefix();
    return DPMT_OK;
  });
}

dpmt_status dpmt_session_run_window(dpmt_session* session, const float* slices, int n, int horizon,
                                    float* estimates, float* predictions) {
  return with_session(session, [&](Session& s) {
    return s.run_window(slices, n, horizon, estimates, predictions);
  });
}

dpmt_status dpmt_model_preprocess(const dpmt_model* model, const dpmt_slice* slice, float* canvas,
                                  int* is_lost) {
  if (!slice || !canvas) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return with_model(model, [&](const Model& m) {
    bool lost = false;
    const dpmt_status st = dpmt::engine::preprocess_slice(m, *slice, canvas, &lost);
    if (is_lost) *is_lost = lost;
    return st;
  });
}

dpmt_status dpmt_model_run_self_test(const dpmt_model* model, int index, dpmt_self_test_result* res) {
  return dpmt_model_run_self_test_precision(model, index, DPMT_PRECISION_FP32, res);
}

dpmt_status dpmt_model_run_self_test_precision(const dpmt_model* model, int index, int precision,
                                               dpmt_self_test_result* res) {
  if (!res) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "result is null");
  return with_model(model, [&](const Model& m) {
    if (index < 0 || index >= int(m.self_tests.size()))
      return fail_status(DPMT_ERR_INVALID_ARGUMENT, "self-test %d out of range [0, %d)", index,
                         int(m.self_tests.size()));
    *res = dpmt::engine::run_self_test(m, index, precision);
    return res->passed ? DPMT_OK
                       : fail_status(DPMT_ERR_SELF_TEST, "self-test %d: max error %g / %g above tolerance %g", index,
                                   double(res->max_abs_error_estimates), double(res->max_abs_error_predictions),
                                   double(res->tolerance));
  });
}

dpmt_status dpmt_stack_layout_from_affine(const dpmt_model* model, const double affine[16], int world_frame,
                                          int size_i, int size_j, dpmt_stack_layout* layout) {
  if (!affine || !layout) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return with_model(model, [&](const Model& m) {
    return dpmt::engine::stack_layout(m.training_slice_normal, world_frame, affine, size_i, size_j, layout);
  });
}

dpmt_status dpmt_stack_layout_slice_frame(const dpmt_stack_layout* layout, double k, dpmt_slice_frame* frame) {
  if (!layout || !frame) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  if (!std::isfinite(k)) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "slice index k is not finite");
  return entry([&] {
    dpmt_slice_frame f = layout->slice0;
    for (int i = 0; i < 3; ++i) f.centre_mm[i] += k * layout->slice_step_mm[i];
    *frame = f;
    return DPMT_OK;
  });
}

dpmt_status dpmt_pose_to_world(const dpmt_slice_frame* frame, const float canvas_centre_mm[2], const float pose[4],
                               double rotation_world[3], double brain_centre_mm[3]) {
  if (!frame || !canvas_centre_mm || !pose) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return entry([&] {
    return dpmt::engine::pose_to_world(*frame, canvas_centre_mm, pose, rotation_world, brain_centre_mm);
  });
}

dpmt_status dpmt_prescribe(const dpmt_slice_frame* planned, const double reference_rotation_world[3],
                           const double predicted_rotation_world[3], const double brain_centre_mm[3],
                           dpmt_slice_frame* excite) {
  if (!planned || !reference_rotation_world || !predicted_rotation_world || !brain_centre_mm || !excite)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return entry([&] {
    return dpmt::engine::prescribe(*planned, reference_rotation_world, predicted_rotation_world, brain_centre_mm,
                                   excite);
  });
}

dpmt_status dpmt_slice_to_reference(const double reference_rotation_world[3], const double slice_rotation_world[3],
                                    const double brain_centre_mm[3], double rotation[9], double translation_mm[3]) {
  if (!reference_rotation_world || !slice_rotation_world || !brain_centre_mm || !rotation || !translation_mm)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "null argument");
  return entry([&] {
    return dpmt::engine::slice_to_reference(reference_rotation_world, slice_rotation_world, brain_centre_mm, rotation,
                                            translation_mm);
  });
}

}  // extern "C"
