// The steering entry point (include/dpmt/dpmt.h, "steering"; docs/DESIGN.md, "Steering"): a
// tracker is one floor above the session. It owns a streaming session of horizon 1, keeps the
// reference pose and the world poses, and decides whether to steer, using only the public C
// API below it (session push and advance, dpmt_pose_to_world, dpmt_prescribe,
// dpmt_slice_to_reference). Its handle is a generation-checked slot like a session's.
#include <cmath>
#include <cstring>
#include <new>

#include "engine/boundary.h"

using namespace dpmt::engine::boundary;

namespace {

struct Tracker {
  dpmt_session* session = nullptr;
  dpmt_tracker_config config{};
  int64_t pushed = 0;
  bool advanced = true;  // the session's prefix is up to date for the next push
  // the reference: the first slice not lost
  int64_t reference = -1;
  double ref_rotation[3] = {0, 0, 0}, ref_centre[3] = {0, 0, 0};
  // the last push: its frame, canvas centre, estimate's world rotation and the prediction for
  // the next slice (horizon 1)
  bool has_last = false, last_lost = false;
  dpmt_slice_frame last_frame{};
  float last_canvas[2] = {0, 0}, last_prediction[4] = {0, 0, 0, 0};
  double last_rotation[3] = {0, 0, 0};
  int beyond = 0;  // estimates in a row beyond the gate, up to the last
};

// The angle (degrees) between two world rotations (angle-axis).
dpmt_status rotation_between_deg(const double a[3], const double b[3], double* deg) {
  double R[9], t[3];
  const double origin[3] = {0, 0, 0};
  const dpmt_status st = dpmt_slice_to_reference(a, b, origin, R, t);
  if (st != DPMT_OK) return st;
  const double c = std::fmax(-1.0, std::fmin(1.0, (R[0] + R[4] + R[8] - 1.0) / 2.0));
  *deg = std::acos(c) * 180.0 / M_PI;
  return DPMT_OK;
}

dpmt_status tracker_error(const dpmt_tracker* t) {
  if (!t) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "tracker is null (not created, or destroyed)");
  return fail_status(DPMT_ERR_STATE, "not a live tracker handle (destroyed already, or not a tracker)");
}

// Looks up a tracker handle and holds its busy flag for the call: `body(Tracker&)` through entry().
template <typename F>
dpmt_status with_tracker(dpmt_tracker* handle, F&& body) {
  HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(handle), HandleKind::tracker);
  if (!slot) return tracker_error(handle);
  BusyGuard busy(slot);
  if (!busy.held())
    return fail_status(DPMT_ERR_STATE, "the tracker is in use by another thread: calls on one tracker must not overlap");
  auto* t = static_cast<Tracker*>(slot->object.load(std::memory_order_acquire));
  if (!t) return tracker_error(handle);
  return entry([&] { return body(*t); });
}

// The world rotation of the prediction made after the last push, for the next slice.
dpmt_status predicted_rotation(const Tracker& t, double rotation[3]) {
  return dpmt_pose_to_world(&t.last_frame, t.last_canvas, t.last_prediction, rotation, nullptr);
}

dpmt_status push(Tracker& t, const dpmt_slice* slice, const dpmt_slice_frame& acquired, dpmt_tracker_result* out) {
  {  // the frame first: a bad one is refused before the session takes the slice
    const float zero2[2] = {0, 0}, zero4[4] = {0, 0, 0, 0};
    double r3[3];
    const dpmt_status fs = dpmt_pose_to_world(&acquired, zero2, zero4, r3, nullptr);
    if (fs != DPMT_OK) return fs;
  }
  dpmt_result r{};
  dpmt_status st = slice ? dpmt_session_push(t.session, slice, &r) : dpmt_session_push_lost(t.session, &r);
  if (st != DPMT_OK) return st;
  float canvas[2];
  int lost = 0;
  if ((st = dpmt_session_newest_canvas(t.session, canvas, &lost)) != DPMT_OK) return st;
  double rotation[3] = {0, 0, 0}, centre[3];
  std::memcpy(centre, acquired.centre_mm, sizeof centre);
  if (!lost) {
    st = dpmt_pose_to_world(&acquired, canvas, r.newest, rotation, centre);
  } else if (t.has_last) {  // a lost slice: the anatomy as predicted for it
    st = predicted_rotation(t, rotation);
  }
  if (st != DPMT_OK) return st;
  if (t.reference < 0 && !lost) {
    t.reference = t.pushed;
    std::memcpy(t.ref_rotation, rotation, sizeof rotation);
    std::memcpy(t.ref_centre, centre, sizeof centre);
  }
  double motion = 0.0;
  if (t.reference >= 0 && (st = rotation_between_deg(t.ref_rotation, rotation, &motion)) != DPMT_OK) return st;
  // an estimate beyond the gate extends the run; a lost slice (no estimate) leaves it as it was
  if (!lost) t.beyond = t.reference >= 0 && t.config.gate_deg >= 0.f && motion >= t.config.gate_deg ? t.beyond + 1 : 0;
  t.has_last = true;
  t.last_lost = lost != 0;
  t.last_frame = acquired;
  std::memcpy(t.last_canvas, canvas, sizeof canvas);
  std::memcpy(t.last_prediction, r.predictions, sizeof t.last_prediction);
  std::memcpy(t.last_rotation, rotation, sizeof rotation);
  t.advanced = false;
  if (out) {
    out->slice_index = t.pushed;
    out->lost = lost;
    std::memcpy(out->estimate, r.newest, sizeof out->estimate);
    std::memcpy(out->rotation_world, rotation, sizeof rotation);
    std::memcpy(out->brain_centre_mm, centre, sizeof centre);
    out->reference_slice = int(t.reference);
    out->motion_deg = motion;
    out->beyond_gate = t.beyond;
  }
  ++t.pushed;
  return DPMT_OK;
}

dpmt_status next_plane(Tracker& t, const dpmt_slice_frame& planned, dpmt_slice_frame* excite, int* steered) {
  *excite = planned;
  bool steer = false;
  double pred[3];
  if (t.reference >= 0 && t.has_last && t.config.gate_deg >= 0.f) {
    dpmt_status st = predicted_rotation(t, pred);
    double moved_pred = 0.0;
    if (st == DPMT_OK) st = rotation_between_deg(t.ref_rotation, pred, &moved_pred);
    if (st != DPMT_OK) return st;
    steer = moved_pred >= t.config.gate_deg && t.beyond >= t.config.persistence;
    if (steer && (st = dpmt_prescribe(&planned, t.ref_rotation, pred, t.ref_centre, excite)) != DPMT_OK) return st;
  }
  if (steered) *steered = steer ? 1 : 0;
  if (!t.advanced && t.has_last) {  // the idle time before the next slice
    const dpmt_status st = dpmt_session_advance(t.session);
    if (st != DPMT_OK) return st;
    t.advanced = true;
  }
  return DPMT_OK;
}

}  // namespace

extern "C" {

dpmt_tracker_config dpmt_tracker_default_config(void) {
  dpmt_tracker_config c{};
  c.window = 0;
  c.threads = 1;
  c.precision = DPMT_PRECISION_FP32;
  c.gate_deg = DPMT_TRACKER_DEFAULT_GATE_DEG;
  c.persistence = DPMT_TRACKER_DEFAULT_PERSISTENCE;
  return c;
}

dpmt_status dpmt_tracker_create(const dpmt_model* model, const dpmt_tracker_config* config, dpmt_tracker** out) {
  if (!out) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "out tracker is null");
  *out = nullptr;
  const dpmt_tracker_config cfg = config ? *config : dpmt_tracker_default_config();
  if (!std::isfinite(cfg.gate_deg) || cfg.gate_deg > 180.f)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "gate_deg %g must be finite and at most 180 (negative: never steer)",
                       double(cfg.gate_deg));
  if (cfg.persistence < 1 || cfg.persistence > 64)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "persistence %d must be in 1..64", cfg.persistence);
  return entry([&]() -> dpmt_status {
    auto* t = new Tracker();
    t->config = cfg;
    const dpmt_session_config sc{cfg.window, 1, cfg.threads, cfg.precision};
    dpmt_status st = dpmt_session_create(model, &sc, nullptr, 0, &t->session);
    if (st != DPMT_OK) {
      delete t;
      return st;
    }
    const uintptr_t h = HandleTable::add(HandleKind::tracker, t, nullptr, 0, nullptr);
    if (!h) {
      dpmt_session_destroy(&t->session);
      delete t;
      return fail_status(DPMT_ERR_OUT_OF_MEMORY, "too many live handles (at most %d models, sessions and trackers)",
                         DPMT_MAX_HANDLES);
    }
    *out = reinterpret_cast<dpmt_tracker*>(h);
    return DPMT_OK;
  });
}

dpmt_status dpmt_tracker_destroy(dpmt_tracker** tracker) {
  if (!tracker || !*tracker) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "tracker is null");
  HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(*tracker), HandleKind::tracker);
  if (!slot) return tracker_error(*tracker);
  if (slot->busy.exchange(1, std::memory_order_acquire) != 0)
    return fail_status(DPMT_ERR_STATE, "the tracker is in use by another thread");
  auto* t = static_cast<Tracker*>(slot->object.load(std::memory_order_acquire));
  HandleTable::remove(reinterpret_cast<uintptr_t>(*tracker));  // clears busy with the slot
  dpmt_session_destroy(&t->session);
  delete t;
  *tracker = nullptr;
  return DPMT_OK;
}

dpmt_status dpmt_tracker_push(dpmt_tracker* tracker, const dpmt_slice* slice, const dpmt_slice_frame* acquired,
                              dpmt_tracker_result* result) {
  if (!acquired) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "acquired frame is null");
  return with_tracker(tracker, [&](Tracker& t) { return push(t, slice, *acquired, result); });
}

dpmt_status dpmt_tracker_next_plane(dpmt_tracker* tracker, const dpmt_slice_frame* planned, dpmt_slice_frame* excite,
                                    int* steered) {
  if (!planned || !excite) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "planned or excite is null");
  return with_tracker(tracker, [&](Tracker& t) { return next_plane(t, *planned, excite, steered); });
}

}  // extern "C"
