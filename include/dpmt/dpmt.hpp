// SPDX-License-Identifier: Apache-2.0
// The C++ wrapper over the whole dpmt C API (include/dpmt/dpmt.h): RAII handles (Model,
// Session, Tracker), exceptions (dpmt::Error with the status and the engine's message) instead of
// status codes, and the geometry calls as functions returning values. Header-only; the C ABI
// stays the only link-time interface. Frames and poses mean what dpmt.h says they mean.
#pragma once

#include <cstddef>
#include <stdexcept>
#include <string>
#include <utility>

#include "dpmt/dpmt.h"

namespace dpmt {

class Error : public std::runtime_error {
 public:
  Error(dpmt_status s, const std::string& msg) : std::runtime_error(msg), status_(s) {}
  dpmt_status status() const { return status_; }

 private:
  dpmt_status status_;
};

inline void check(dpmt_status s) {
  if (s != DPMT_OK) throw Error(s, std::string(dpmt_status_name(s)) + ": " + dpmt_last_error());
}

namespace detail {
// One owned C handle: destroyed with its class, movable, never copied (the handle classes below
// hold one, so each is movable and not copyable without saying so).
template <typename T, dpmt_status (*Destroy)(T**)>
struct Owned {
  T* h = nullptr;
  Owned() = default;
  Owned(const Owned&) = delete;
  Owned& operator=(const Owned&) = delete;
  Owned(Owned&& o) noexcept : h(std::exchange(o.h, nullptr)) {}
  ~Owned() {
    if (h) Destroy(&h);
  }
};
}  // namespace detail

class Model {
 public:
  explicit Model(const std::string& path) { check(dpmt_model_load_file(path.c_str(), &h_.h)); }
  Model(const void* data, size_t size) { check(dpmt_model_load_buffer(data, size, &h_.h)); }

  const dpmt_model* get() const { return h_.h; }
  dpmt_model_info info() const {
    dpmt_model_info i{};
    check(dpmt_model_get_info(h_.h, &i));
    return i;
  }
  // Bytes the weights hold in every stored form, shared by the model's sessions.
  size_t weight_bytes() const {
    size_t n = 0;
    check(dpmt_model_weight_bytes(h_.h, &n));
    return n;
  }
  dpmt_block_info block(int index) const {
    dpmt_block_info b{};
    check(dpmt_model_get_block(h_.h, index, &b));
    return b;
  }
  // The kernel this machine runs for the block (a dpmt_conv_kernel_name, "-phase" appended for a
  // phase split: "winograd", "direct-phase", "channel-major", ...).
  std::string block_kernel(int index) const {
    const char* k = dpmt_model_block_kernel(h_.h, index);
    if (!k) check(DPMT_ERR_INVALID_ARGUMENT);
    return k;
  }
  std::string provenance(const char* key) const {
    const char* v = nullptr;
    check(dpmt_model_get_provenance(h_.h, key, &v));
    return v;
  }
  size_t session_bytes(int window, int horizon, int threads = 1,
                       dpmt_precision precision = DPMT_PRECISION_FP32) const {
    return session_memory({window, horizon, threads, precision, 0}).bytes;
  }
  // What a session over caller memory needs: `bytes` starting at an address aligned to `alignment`.
  struct Memory {
    size_t bytes = 0, alignment = 0;
  };
  Memory session_memory(const dpmt_session_config& config) const {
    Memory m;
    check(dpmt_session_memory_size(h_.h, &config, &m.bytes, &m.alignment));
    return m;
  }
  // The layout of a stack for this model (dpmt_stack_layout_from_affine; affine row-major 4 x 4).
  dpmt_stack_layout stack_layout(const double affine[16], dpmt_world_frame world, int size_i, int size_j) const {
    dpmt_stack_layout l{};
    check(dpmt_stack_layout_from_affine(h_.h, affine, world, size_i, size_j, &l));
    return l;
  }
  // The engine's preprocessing of one slice into `canvas` (input_size^2 floats); true: lost.
  bool preprocess(const dpmt_slice& slice, float* canvas) const {
    int lost = 0;
    check(dpmt_model_preprocess(h_.h, &slice, canvas, &lost));
    return lost != 0;
  }
  // Embedded self-test `index` in a session of `precision`; a failed comparison is a result with
  // passed == 0, not an exception.
  dpmt_self_test_result self_test(int index, dpmt_precision precision = DPMT_PRECISION_FP32) const {
    dpmt_self_test_result r{};
    const dpmt_status st = dpmt_model_run_self_test_precision(h_.h, index, precision, &r);
    if (st != DPMT_ERR_SELF_TEST) check(st);
    return r;
  }

 private:
  detail::Owned<dpmt_model, dpmt_model_destroy> h_;
};

class Session {
 public:
  // window 0: the model's training window. Over caller memory: Model::session_memory gives the
  // bytes and the alignment; the memory must outlive the session.
  explicit Session(const Model& model, const dpmt_session_config& config, void* memory = nullptr,
                   size_t memory_size = 0) {
    check(dpmt_session_create(model.get(), &config, memory, memory_size, &h_.h));
  }
  Session(const Model& model, int window, int horizon, int threads = 1, void* memory = nullptr,
          size_t memory_size = 0, dpmt_precision precision = DPMT_PRECISION_FP32)
      : Session(model, dpmt_session_config{window, horizon, threads, precision, 0}, memory, memory_size) {}

  dpmt_session* get() { return h_.h; }
  dpmt_result push(const dpmt_slice& slice) {
    dpmt_result r{};
    check(dpmt_session_push(h_.h, &slice, &r));
    return r;
  }
  dpmt_result push_lost() {
    dpmt_result r{};
    check(dpmt_session_push_lost(h_.h, &r));
    return r;
  }
  void advance() { check(dpmt_session_advance(h_.h)); }
  void reset() { check(dpmt_session_reset(h_.h)); }
  void run_window(const float* slices, int n, int horizon, float* estimates, float* predictions) {
    check(dpmt_session_run_window(h_.h, slices, n, horizon, estimates, predictions));
  }
  // Where the last pushed slice's canvas was centred (mm from the slice centre along a, b), and
  // whether it was lost (dpmt_session_newest_canvas).
  struct Canvas {
    float centre_mm[2] = {0.f, 0.f};
    bool lost = false;
  };
  Canvas newest_canvas() {
    Canvas c;
    int lost = 0;
    check(dpmt_session_newest_canvas(h_.h, c.centre_mm, &lost));
    c.lost = lost != 0;
    return c;
  }

 private:
  detail::Owned<dpmt_session, dpmt_session_destroy> h_;
};

// ------------------------------------------------------------------ geometry (dpmt.h)
// Stack slice k's frame (dpmt_stack_layout_slice_frame).
inline dpmt_slice_frame slice_frame(const dpmt_stack_layout& layout, double k) {
  dpmt_slice_frame f{};
  check(dpmt_stack_layout_slice_frame(&layout, k, &f));
  return f;
}

struct WorldPose {
  double rotation[3] = {0, 0, 0};      // F R(pose), angle-axis radians
  double brain_centre_mm[3] = {0, 0, 0};
};
// A model pose on a slice of `frame`, its canvas centred at canvas_centre_mm (dpmt_pose_to_world).
inline WorldPose pose_to_world(const dpmt_slice_frame& frame, const float canvas_centre_mm[2], const float pose[4]) {
  WorldPose w;
  check(dpmt_pose_to_world(&frame, canvas_centre_mm, pose, w.rotation, w.brain_centre_mm));
  return w;
}
// The plane to excite so that `planned` images what it held at the reference pose (dpmt_prescribe).
inline dpmt_slice_frame prescribe(const dpmt_slice_frame& planned, const double reference_rotation[3],
                                  const double predicted_rotation[3], const double brain_centre_mm[3]) {
  dpmt_slice_frame f{};
  check(dpmt_prescribe(&planned, reference_rotation, predicted_rotation, brain_centre_mm, &f));
  return f;
}
struct RigidTransform {
  double R[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};  // row-major
  double t_mm[3] = {0, 0, 0};
};
// The slice-to-reference transform x -> R x + t (dpmt_slice_to_reference).
inline RigidTransform slice_to_reference(const double reference_rotation[3], const double slice_rotation[3],
                                         const double brain_centre_mm[3]) {
  RigidTransform x;
  check(dpmt_slice_to_reference(reference_rotation, slice_rotation, brain_centre_mm, x.R, x.t_mm));
  return x;
}

// ------------------------------------------------------------------ steering (dpmt_tracker_*)
class Tracker {
 public:
  explicit Tracker(const Model& model, const dpmt_tracker_config& config = dpmt_tracker_default_config()) {
    check(dpmt_tracker_create(model.get(), &config, &h_.h));
  }

  dpmt_tracker* get() { return h_.h; }
  // The slice acquired on `acquired`; the result's predictions stay valid until the next push.
  dpmt_tracker_result push(const dpmt_slice& slice, const dpmt_slice_frame& acquired) {
    dpmt_tracker_result r{};
    check(dpmt_tracker_push(h_.h, &slice, &acquired, &r));
    return r;
  }
  dpmt_tracker_result push_lost(const dpmt_slice_frame& acquired) {
    dpmt_tracker_result r{};
    check(dpmt_tracker_push(h_.h, nullptr, &acquired, &r));
    return r;
  }
  struct Plane {
    dpmt_slice_frame frame{};
    bool steered = false;  // false: the planned plane itself
  };
  Plane next_plane(const dpmt_slice_frame& planned) {
    Plane p;
    int steered = 0;
    check(dpmt_tracker_next_plane(h_.h, &planned, &p.frame, &steered));
    p.steered = steered != 0;
    return p;
  }

 private:
  detail::Owned<dpmt_tracker, dpmt_tracker_destroy> h_;
};

}  // namespace dpmt
