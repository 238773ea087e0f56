// SPDX-License-Identifier: Apache-2.0
// The tracking loop and the world poses computed from its results (cli/tracking.h).
#include "cli/tracking.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>

#include "cli/error.h"
#include "cli/latency.h"

namespace dpmt::cli {

namespace {

double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

Track track_acquisition(dpmt_tracker* tracker, const Acquisition& acq, const std::string& name, int horizon,
                        bool quiet) {
  using clock = std::chrono::steady_clock;
  const int T = int(acq.order.size()), m = horizon;
  Track tr;
  tr.slices = T;
  tr.horizon = m;
  tr.newest.resize(size_t(T) * DPMT_POSE_SIZE);
  tr.predictions.resize(size_t(T) * size_t(m) * DPMT_POSE_SIZE);
  tr.canvas.resize(size_t(T) * 2);
  tr.lost.assign(size_t(T), 0);
  tr.next.assign(size_t(T), dpmt_slice_frame{});
  tr.steered.assign(size_t(T), 0);
  tr.reference.assign(size_t(T), -1);
  tr.push_ms.reserve(size_t(T));
  tr.advance_ms.reserve(size_t(T));
  for (int t = 0; t < T; ++t) {
    const int k = acq.order[size_t(t)];
    const dpmt_slice sl = acq.slice(k);
    const dpmt_slice_frame frame = acq.frame(k);  // the plane it was acquired on
    dpmt_tracker_result r{};
    const auto t0 = clock::now();
    dpmt_status st = dpmt_tracker_push(tracker, &sl, &frame, &r);
    tr.push_ms.push_back(ms_since(t0));
    if (st == DPMT_ERR_BAD_INPUT)
      fail(kExitFailure, "slice %d (acquisition %d) of %s is not valid input: %s", k, t, name.c_str(),
           engine_error(st).c_str());
    if (st) fail(kExitFailure, "push of slice %d (acquisition %d) failed: %s", k, t, engine_error(st).c_str());
    std::memcpy(&tr.canvas[size_t(t) * 2], r.canvas_centre_mm, 2 * sizeof(float));
    if (r.lost) tr.lost_slices.push_back(k), tr.lost[size_t(t)] = 1;
    tr.reference[size_t(t)] = r.reference_slice;
    std::memcpy(&tr.newest[size_t(t) * DPMT_POSE_SIZE], r.estimate, DPMT_POSE_SIZE * sizeof(float));
    if (m > 0)
      std::memcpy(&tr.predictions[size_t(t) * size_t(m) * DPMT_POSE_SIZE], r.predictions,
                  size_t(m) * DPMT_POSE_SIZE * sizeof(float));
    if (t + 1 < T) {  // idle time before the next slice: its plane (and the window's prefix)
      const dpmt_slice_frame planned = acq.frame(acq.order[size_t(t + 1)]);
      int steered = 0;
      const auto a0 = clock::now();
      st = dpmt_tracker_next_plane(tracker, &planned, &tr.next[size_t(t)], &steered);
      tr.advance_ms.push_back(ms_since(a0));
      if (st) fail(kExitFailure, "next plane after slice %d failed: %s", k, engine_error(st).c_str());
      tr.steered[size_t(t)] = char(steered);
    }
    if (!quiet && ((t + 1) % 10 == 0 || t + 1 == T))
      std::fprintf(stderr, "dpmt track: %d/%d slices, p50 %.3g ms/push\n", t + 1, T, latency(tr.push_ms).p50);
  }
  return tr;
}

Reference choose_reference(const Acquisition& acq, const Track& track, int requested) {
  const int T = track.slices;
  Reference ref;
  if (requested >= T)
    fail(kExitUsage, "--reference %d: the acquisition has only %d slices (0..%d)", requested, T, T - 1);
  if (requested >= 0 && track.lost[size_t(requested)])
    fail(kExitFailure, "--reference %d: that acquisition's slice was lost; choose another", requested);
  ref.t = requested;
  for (int t = 0; t < T && ref.t < 0; ++t)
    if (!track.lost[size_t(t)]) ref.t = t;
  if (ref.t < 0) return ref;
  const dpmt_slice_frame fr = acq.frame(acq.order[size_t(ref.t)]);
  const dpmt_status st =
      dpmt_pose_to_world(&fr, &track.canvas[size_t(ref.t) * 2], track.estimate(ref.t), ref.rotation, ref.centre);
  if (st) fail(kExitFailure, "cannot convert the reference pose to world: %s", engine_error(st).c_str());
  return ref;
}

namespace {

// A slice's read direction (its voxel axis i) in frame coordinates (e_u, e_n, e_v).
void read_in_frame(const dpmt_stack_layout& L, double out[3]) {
  out[0] = L.swap_ij ? 0.0 : (L.flip_a ? -1.0 : 1.0);
  out[1] = 0.0;
  out[2] = L.swap_ij ? (L.flip_b ? -1.0 : 1.0) : 0.0;
}

WorldPose world_pose(const Acquisition& acq, const Track& track, int t, int h) {
  const int T = track.slices;
  WorldPose w;
  w.t = t;
  w.horizon = h;
  w.target = t + h;
  w.pose = h == 0 ? track.estimate(t) : track.prediction(t, h);
  // The rotation F R on every row; the brain centre on the target acquisition's plane, with the
  // in-plane position of acquisition t's canvas centre (none beyond the last acquisition, which
  // has no plane).
  const bool in_plan = w.target < T;
  const int plane_id = in_plan ? acq.order[size_t(w.target)] : acq.order[size_t(t)];
  const dpmt_slice_frame fr = acq.frame(plane_id);
  dpmt_status st = dpmt_pose_to_world(&fr, &track.canvas[size_t(t) * 2], w.pose, w.rotation, w.centre);
  if (st) fail(kExitFailure, "cannot convert the pose of acquisition %d to world: %s", t, engine_error(st).c_str());
  w.has_centre = in_plan;
  // The tracker's plane for the next acquisition, asked after t once it had a reference.
  if (h == 1 && in_plan && track.reference[size_t(t)] >= 0) {
    const dpmt_slice_frame& ex = track.next[size_t(t)];
    double rf[3];
    read_in_frame(acq.layouts[size_t(plane_id)], rf);
    for (int i = 0; i < 3; ++i) {
      w.plane_centre[i] = ex.centre_mm[i];
      w.plane_normal[i] = ex.e_n[i];
      w.plane_read[i] = rf[0] * ex.e_u[i] + rf[1] * ex.e_n[i] + rf[2] * ex.e_v[i];
    }
    w.has_plane = true;
    w.steered = track.steered[size_t(t)] != 0;
  }
  return w;
}

}  // namespace

std::vector<WorldPose> world_poses(const Acquisition& acq, const Track& track) {
  std::vector<WorldPose> out;
  out.reserve(size_t(track.slices) * size_t(track.horizon + 1));
  for (int t = 0; t < track.slices; ++t)
    for (int h = 0; h <= track.horizon; ++h) out.push_back(world_pose(acq, track, t, h));
  return out;
}

std::vector<int> acquisition_of_slice(const Acquisition& acq) {
  std::vector<int> acq_of(acq.slices(), -1);
  for (size_t t = 0; t < acq.order.size(); ++t) acq_of[size_t(acq.order[t])] = int(t);
  return acq_of;
}

std::vector<SliceTransform> slice_transforms(const Acquisition& acq, const Track& track, const Reference& ref) {
  if (ref.t < 0) fail(kExitFailure, "every slice was lost: nothing to export");
  const std::vector<int> acq_of = acquisition_of_slice(acq);
  std::vector<SliceTransform> out(acq.slices());
  for (size_t id = 0; id < acq.slices(); ++id) {
    const int t = acq_of[id];
    SliceTransform& x = out[id];
    x.id = int(id);
    // The pose of the slice: its estimate; for a lost slice the prediction made one acquisition
    // before it (none: the reference pose, the identity).
    const float* pose = nullptr;
    x.estimated = t >= 0 && !track.lost[size_t(t)];
    if (x.estimated) pose = track.estimate(t);
    else if (t >= 1 && track.horizon >= 1 && !track.lost[size_t(t - 1)]) pose = track.prediction(t - 1, 1);
    double w[3] = {ref.rotation[0], ref.rotation[1], ref.rotation[2]};
    if (pose) {
      const dpmt_slice_frame fr = acq.frame(int(id));
      const float cc[2] = {0.f, 0.f};  // (only the rotation is used)
      const dpmt_status st = dpmt_pose_to_world(&fr, cc, pose, w, nullptr);
      if (st) fail(kExitFailure, "cannot convert slice %zu's pose: %s", id, engine_error(st).c_str());
    }
    const dpmt_status st = dpmt_slice_to_reference(ref.rotation, w, ref.centre, x.R, x.t);
    if (st) fail(kExitFailure, "cannot compute slice %zu's transform: %s", id, engine_error(st).c_str());
  }
  return out;
}

}  // namespace dpmt::cli
