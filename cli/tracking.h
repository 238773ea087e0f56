// SPDX-License-Identifier: Apache-2.0
// The tracking loop of `dpmt track` and what is computed from its results (docs/DESIGN.md
// section 6): the slices pushed in acquisition order through the steering entry point
// (dpmt_tracker_*), as a scanner host would (push a slice, take its result, then ask for the
// next slice's plane, which also advances the window's prefix, while waiting for it); then
// world poses, the tracker's next-slice planes, and per-slice transforms for reconstruction.
#pragma once
#include <string>
#include <vector>

#include "cli/acquisition.h"
#include "dpmt/dpmt.hpp"

namespace dpmt::cli {

// Owners of one C API handle each (dpmt.hpp's, the C++ wrapper's own), destroyed with its
// destroy function when they go out of scope; `.h` is the handle.
using ModelHandle = ::dpmt::detail::Owned<dpmt_model, dpmt_model_destroy>;
using SessionHandle = ::dpmt::detail::Owned<dpmt_session, dpmt_session_destroy>;
using TrackerHandle = ::dpmt::detail::Owned<dpmt_tracker, dpmt_tracker_destroy>;

// What the engine returned for each acquisition t (in acquisition order).
struct Track {
  int slices = 0, horizon = 0;
  std::vector<float> newest;       // slices x DPMT_POSE_SIZE: the estimate of acquisition t
  std::vector<float> predictions;  // slices x horizon x DPMT_POSE_SIZE: made after t, for t + 1 ..
  std::vector<float> canvas;       // slices x 2: the canvas centre of acquisition t
  std::vector<char> lost;          // slices
  std::vector<int> lost_slices;    // slice ids of the lost acquisitions
  // The tracker's plane for acquisition t + 1, asked after acquisition t with t + 1's planned
  // plane (its acquired frame): next[t], steered[t] (1: moved; 0: the planned plane); valid for
  // t < slices - 1 when reference[t] >= 0 (the tracker's reference acquisition so far, -1: none).
  std::vector<dpmt_slice_frame> next;
  std::vector<char> steered;
  std::vector<int> reference;
  std::vector<double> push_ms, advance_ms;  // advance: the next-plane call (prefix and plane)
  const float* estimate(int t) const { return &newest[size_t(t) * DPMT_POSE_SIZE]; }
  const float* prediction(int t, int h) const {  // h = 1 .. horizon
    return &predictions[(size_t(t) * size_t(horizon) + size_t(h - 1)) * DPMT_POSE_SIZE];
  }
};

// Pushes every slice of `acq` in its order through `tracker` (made with at least `horizon`
// predictions), timing each push and each next-plane call; `name` (the input file) is for
// messages. Progress every 10 slices on stderr unless `quiet`.
Track track_acquisition(dpmt_tracker* tracker, const Acquisition& acq, const std::string& name, int horizon,
                        bool quiet);

// The prescription's reference: the world pose estimated for one acquisition.
struct Reference {
  int t = -1;  // -1: every slice was lost
  double rotation[3] = {0, 0, 0}, centre[3] = {0, 0, 0};
};
// `requested` (-1: the first acquisition not lost); a usage Error when it is out of range, an
// Error when its slice was lost.
Reference choose_reference(const Acquisition& acq, const Track& track, int requested);

// One pose of the track in the world (cli/columns.h describes the fields as CSV columns).
struct WorldPose {
  int t = 0, horizon = 0;
  int target = 0;           // t + horizon
  const float* pose = nullptr;
  double rotation[3] = {0, 0, 0};
  bool has_centre = false;  // false beyond the last acquisition
  double centre[3] = {0, 0, 0};
  bool has_plane = false;   // h = 1, a next acquisition of the plan, at or after the reference
  bool steered = false;     // the tracker moved that plane (else it is the planned one)
  double plane_centre[3] = {0, 0, 0}, plane_normal[3] = {0, 0, 0}, plane_read[3] = {0, 0, 0};
};
// Every (t, horizon) in order: t = 0 .. slices - 1, horizon 0 .. track.horizon.
std::vector<WorldPose> world_poses(const Acquisition& acq, const Track& track);

// Slice id's rigid transform to the reference pose, x -> R x + t in the input's world frame
// (cli/README.md, "Reconstruction hand-off"). `estimated` is false for a slice not tracked or
// lost, whose pose is the prediction made one acquisition before it, or else the reference's.
struct SliceTransform {
  int id = 0;
  bool estimated = false;
  double R[9] = {}, t[3] = {};
};
std::vector<SliceTransform> slice_transforms(const Acquisition& acq, const Track& track, const Reference& ref);

// The acquisition index of each slice id (-1: not tracked).
std::vector<int> acquisition_of_slice(const Acquisition& acq);

}  // namespace dpmt::cli
