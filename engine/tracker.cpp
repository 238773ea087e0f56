// SPDX-License-Identifier: Apache-2.0
// The steering entry point (include/dpmt/dpmt.h, "steering"; docs/DESIGN.md, "Steering"): a
// tracker is one floor above the session. It owns a streaming session (horizon: the config's), keeps the
// reference pose and the world poses, and decides whether to steer. Its entry points pass the
// boundary once (with_object: handle, busy flag, FP mode); below it they call the session and
// the geometry room directly, so a push is one session push and the conversions it needs, with
// no second handle lookup or mode switch. The session's handle stays registered (its model
// counts it) but is never handed out, so no other call reaches the session.
#include <cmath>
#include <cstring>
#include <memory>
#include <new>
#include <vector>

#include "engine/boundary.h"
#include "engine/geometry.h"

using namespace dpmt::engine::boundary;
using dpmt::engine::check_frame;
using dpmt::engine::pose_to_world;
using dpmt::engine::rotation_between_deg;
using dpmt::engine::rotation_part_way;

namespace {

struct Tracker {
  dpmt_session* handle = nullptr;  // the session's handle (for destroy)
  Session* session = nullptr;      // the session itself
  dpmt_tracker_config config{};
  // (slices pushed and the prefix's state are the session's own: session->pushed(),
  // advance_prefix() returns at once when the prefix is up to date)
  // The anchors: the reference (anchor 0, the first slice not lost at or after config.reference)
  // and the slices not lost after it, up to gate_anchors, by world rotation and slice index; the
  // gate's motion is the mean motion from the anchors older than the slice it is measured on.
  static constexpr int kMaxAnchors = 8;
  double anchors[kMaxAnchors][3] = {};
  int64_t anchor_index[kMaxAnchors] = {};
  int anchor_count = 0;
  bool has_reference() const { return anchor_count > 0; }
  const double* ref_rotation() const { return anchors[0]; }
  // The brain centre: the mean of the last `window` slices' own estimates (centroid of the
  // mask plus the estimated through-plane offset), each weighted by its mask's area. One
  // cross-section's centroid is off the centre by up to several mm, and differently for each
  // plane; the model's motion is a rotation about a centre fixed in the scanner, so the
  // estimates of recent slices average. Filled at create (no allocation after).
  std::vector<double> centres;  // window x 3, a ring
  std::vector<double> weights;  // window
  int centre_next = 0, centre_count = 0;
  double centre[3] = {0, 0, 0};
  // the last push (after one): its frame, canvas centre and the prediction for the next slice
  // (the first of the horizon), kept because a lost push overwrites the session's
  dpmt_slice_frame last_frame{};
  float last_canvas[2] = {0, 0}, last_prediction[4] = {0, 0, 0, 0};
  int beyond = 0;  // estimates in a row beyond the gate, up to the last
};

// Adds one slice's own centre estimate (weight: its mask's area, 1 without a mask) and
// recomputes the brain centre.
void add_centre(Tracker& t, const double slice_centre[3], double weight) {
  const int W = int(t.weights.size());
  std::memcpy(&t.centres[size_t(t.centre_next) * 3], slice_centre, 3 * sizeof(double));
  t.weights[size_t(t.centre_next)] = weight > 0.0 ? weight : 1.0;
  t.centre_next = (t.centre_next + 1) % W;
  if (t.centre_count < W) ++t.centre_count;
  double sum[3] = {0, 0, 0}, total = 0.0;
  for (int k = 0; k < t.centre_count; ++k) {
    const double w = t.weights[size_t(k)];
    for (int i = 0; i < 3; ++i) sum[i] += w * t.centres[size_t(k) * 3 + size_t(i)];
    total += w;
  }
  for (int i = 0; i < 3; ++i) t.centre[i] = sum[i] / total;
}

template <typename F>
dpmt_status with_tracker(dpmt_tracker* handle, F&& body) {
  return with_object<Tracker>(handle, HandleKind::tracker, body);
}

// The world rotation of the prediction made after the last push, for the next slice.
dpmt_status predicted_rotation(const Tracker& t, double rotation[3]) {
  return pose_to_world(t.last_frame, t.last_canvas, t.last_prediction, rotation, nullptr);
}

// The gate's motion of world rotation `rotation` (of slice `index`, or the one predicted after it)
// whose rotation from the reference is `from_reference`: the mean rotation from the anchors older
// than that slice (the reference always counts). One anchor's own error then moves the mean by
// 1 / anchors of it.
dpmt_status gate_motion(const Tracker& t, const double rotation[3], int64_t index, double from_reference,
                        double* motion) {
  double sum = from_reference;
  int n = 1;
  for (; n < t.anchor_count && t.anchor_index[n] < index; ++n) {
    double m = 0.0;
    const dpmt_status st = rotation_between_deg(t.anchors[n], rotation, &m);
    if (st != DPMT_OK) return st;
    sum += m;
  }
  *motion = sum / n;
  return DPMT_OK;
}

dpmt_status push(Tracker& t, const dpmt_slice* slice, const dpmt_slice_frame& acquired, dpmt_tracker_result* out) {
  dpmt_status st = check_frame(acquired);  // refused before the session takes the slice
  if (st != DPMT_OK) return st;
  Session& s = *t.session;
  const int64_t index = s.pushed();  // this slice's
  dpmt_result r{};
  if ((st = slice ? s.push_slice(*slice, &r) : s.push_lost(&r)) != DPMT_OK) return st;
  const bool lost = s.newest_lost;
  double rotation[3] = {0, 0, 0}, slice_centre[3];
  if (!lost)
    st = pose_to_world(acquired, s.newest_centre, r.newest, rotation, slice_centre);
  else if (index > 0)  // a lost slice: the anatomy as predicted for it
    st = predicted_rotation(t, rotation);
  if (st != DPMT_OK) return st;
  if (!lost)
    add_centre(t, slice_centre, s.newest_area_mm2);
  else if (t.centre_count == 0)  // nothing seen yet: the acquired plane's centre
    std::memcpy(t.centre, acquired.centre_mm, sizeof t.centre);
  if (lost) std::memcpy(slice_centre, t.centre, sizeof slice_centre);
  // the first anchor is the reference; the next follow it
  if (!lost && t.anchor_count < t.config.gate_anchors && (t.has_reference() || index >= t.config.reference)) {
    std::memcpy(t.anchors[t.anchor_count], rotation, sizeof rotation);
    t.anchor_index[t.anchor_count++] = index;
  }
  double motion = 0.0, gated = 0.0;
  if (t.has_reference() && (st = rotation_between_deg(t.ref_rotation(), rotation, &motion)) != DPMT_OK) return st;
  if (t.has_reference() && !lost && (st = gate_motion(t, rotation, index, motion, &gated)) != DPMT_OK) return st;
  // an estimate beyond the gate extends the run; a lost slice (no estimate) leaves it as it was
  if (!lost) t.beyond = t.has_reference() && t.config.gate_deg >= 0.f && gated >= t.config.gate_deg ? t.beyond + 1 : 0;
  t.last_frame = acquired;
  std::memcpy(t.last_canvas, s.newest_centre, sizeof t.last_canvas);
  std::memcpy(t.last_prediction, r.predictions, sizeof t.last_prediction);
  if (out) {
    out->slice_index = index;
    out->lost = lost;
    std::memcpy(out->estimate, r.newest, sizeof out->estimate);
    std::memcpy(out->rotation_world, rotation, sizeof rotation);
    std::memcpy(out->brain_centre_mm, t.centre, sizeof t.centre);
    std::memcpy(out->slice_centre_mm, slice_centre, sizeof slice_centre);
    out->reference_slice = t.has_reference() ? int(t.anchor_index[0]) : -1;
    out->motion_deg = motion;
    out->beyond_gate = t.beyond;
    std::memcpy(out->canvas_centre_mm, s.newest_centre, sizeof out->canvas_centre_mm);
    out->horizon = r.horizon;
    out->predictions = r.predictions;
    out->gate_motion_deg = gated;
  }
  return DPMT_OK;
}

dpmt_status next_plane(Tracker& t, const dpmt_slice_frame& planned, dpmt_slice_frame* excite, int* steered) {
  *excite = planned;
  bool steer = false;
  // a reference exists only after a push; the run of estimates beyond the gate is tested first
  if (t.has_reference() && t.config.gate_deg >= 0.f && t.beyond >= t.config.persistence) {
    double pred[3], from_reference = 0.0, moved = 0.0;
    dpmt_status st = predicted_rotation(t, pred);
    if (st == DPMT_OK) st = rotation_between_deg(t.ref_rotation(), pred, &from_reference);
    // measured from the anchors of the newest estimate
    if (st == DPMT_OK) st = gate_motion(t, pred, t.session->pushed() - 1, from_reference, &moved);
    if (st != DPMT_OK) return st;
    steer = moved >= t.config.gate_deg;
    if (steer && t.config.ramp_deg > 0.f) {  // the soft gate: part of the way just beyond it
      const double w = std::fmin(1.0, (moved - double(t.config.gate_deg)) / double(t.config.ramp_deg));
      if (w < 1.0 && (st = rotation_part_way(t.ref_rotation(), pred, w, pred)) != DPMT_OK) return st;
      steer = w > 0.0;
    }
    if (steer && (st = dpmt::engine::prescribe(planned, t.ref_rotation(), pred, t.centre, excite)) != DPMT_OK)
      return st;
  }
  if (steered) *steered = steer ? 1 : 0;
  t.session->advance_prefix();  // the idle time before the next slice (a no-op when done already)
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
  c.horizon = 1;
  c.reference = -1;
  c.ramp_deg = DPMT_TRACKER_DEFAULT_RAMP_DEG;
  c.gate_anchors = DPMT_TRACKER_DEFAULT_GATE_ANCHORS;
  return c;
}

dpmt_status dpmt_tracker_create(const dpmt_model* model, const dpmt_tracker_config* config, dpmt_tracker** out) {
  if (!out) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "out tracker is null");
  *out = nullptr;
  const dpmt_tracker_config cfg = config ? *config : dpmt_tracker_default_config();
  if (!std::isfinite(cfg.gate_deg) || cfg.gate_deg > 180.f)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "gate_deg %g must be finite and at most 180 (negative: never steer)",
                       double(cfg.gate_deg));
  if (!std::isfinite(cfg.ramp_deg) || cfg.ramp_deg < 0.f || cfg.ramp_deg > 180.f)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "ramp_deg %g must be in 0..180 (0: a hard gate)", double(cfg.ramp_deg));
  if (cfg.gate_anchors < 1 || cfg.gate_anchors > 8)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "gate_anchors %d must be in 1..8", cfg.gate_anchors);
  if (cfg.persistence < 1 || cfg.persistence > 64)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "persistence %d must be in 1..64", cfg.persistence);
  if (cfg.reference < -1)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "reference %d must be a slice index (or -1: the first not lost)",
                       cfg.reference);
  return entry([&]() -> dpmt_status {
    auto t = std::make_unique<Tracker>();
    t->config = cfg;
    const dpmt_session_config sc{cfg.window, cfg.horizon == 0 ? 1 : cfg.horizon, cfg.threads, cfg.precision, 0};
    const dpmt_status st = dpmt_session_create(model, &sc, nullptr, 0, &t->handle);
    if (st != DPMT_OK) return st;
    t->session = object_in<Session>(live_slot(t->handle, HandleKind::session));
    t->session->plan.newest_only = true;  // a push reads only the newest estimate and the predictions
    t->centres.assign(size_t(t->session->plan.window) * 3, 0.0);
    t->weights.assign(size_t(t->session->plan.window), 0.0);
    const uintptr_t h = HandleTable::add(HandleKind::tracker, t.get(), nullptr, 0, nullptr);
    if (!h) {
      dpmt_session_destroy(&t->handle);
      return fail_status(DPMT_ERR_OUT_OF_MEMORY, "too many live handles (at most %d models, sessions and trackers)",
                         DPMT_MAX_HANDLES);
    }
    t.release();
    *out = reinterpret_cast<dpmt_tracker*>(h);
    return DPMT_OK;
  });
}

dpmt_status dpmt_tracker_destroy(dpmt_tracker** tracker) {
  return destroy_object<Tracker>(tracker, HandleKind::tracker, [](Tracker* t) {
    dpmt_session_destroy(&t->handle);
    delete t;
  });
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
