// SPDX-License-Identifier: Apache-2.0
// The C++ wrapper (include/dpmt/dpmt.hpp) against the C API it wraps: the same values, RAII
// handles, and dpmt::Error with the status where the C call fails.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <cstring>
#include <vector>

#include "dpmt/dpmt.hpp"
#include "test_helpers.h"

namespace {

std::vector<float> test_slice(int S) {
  std::vector<float> px(size_t(S) * S);
  for (size_t i = 0; i < px.size(); ++i) px[i] = float((i * 37) % 101);
  return px;
}

dpmt_slice canvas_slice(const std::vector<float>& px, int S, float fov) {
  dpmt_slice sl{};
  sl.pixels = px.data();
  sl.size_a = sl.size_b = S;
  sl.stride_a = S;
  sl.stride_b = 1;
  sl.spacing_a_mm = sl.spacing_b_mm = fov / float(S);
  return sl;
}

}  // namespace

TEST(CppApi, SessionOverCallerMemoryWithTheAlignment) {
  dpmt::Model m(test_model_path("small"));
  const dpmt_model_info info = m.info();
  const dpmt_session_config cfg{0, 2, 1, DPMT_PRECISION_FP32, 0};
  const dpmt::Model::Memory need = m.session_memory(cfg);
  ASSERT_GT(need.bytes, 0u);
  EXPECT_GT(m.weight_bytes(), size_t(info.parameters) * sizeof(float));  // fp32 plus the packed forms
  ASSERT_GE(need.alignment, sizeof(void*));
  EXPECT_EQ(need.bytes, m.session_bytes(0, 2));
  void* memory = std::aligned_alloc(need.alignment, (need.bytes + need.alignment - 1) / need.alignment * need.alignment);
  ASSERT_NE(memory, nullptr);
  {
    dpmt::Session s(m, cfg, memory, need.bytes);
    const std::vector<float> px = test_slice(info.input_size);
    const dpmt_result r = s.push(canvas_slice(px, info.input_size, info.field_of_view_mm));
    EXPECT_EQ(r.slice_index, 0);
    EXPECT_EQ(r.horizon, 2);
    const dpmt::Session::Canvas c = s.newest_canvas();
    EXPECT_FALSE(c.lost);
    // the C API's answer for the same session
    float centre[2];
    int lost = 1;
    ASSERT_EQ(dpmt_session_newest_canvas(s.get(), centre, &lost), DPMT_OK);
    EXPECT_EQ(c.centre_mm[0], centre[0]);
    EXPECT_EQ(c.centre_mm[1], centre[1]);
    EXPECT_EQ(lost, 0);
  }
  std::free(memory);
  try {
    dpmt::Session bad(m, dpmt_session_config{100000, 1, 1, DPMT_PRECISION_FP32, 0});
    ADD_FAILURE() << "a window of 100000 was accepted";
  } catch (const dpmt::Error& e) {
    EXPECT_EQ(e.status(), DPMT_ERR_INVALID_ARGUMENT);
    EXPECT_NE(std::string(e.what()).find("window"), std::string::npos) << e.what();
  }
  const dpmt_self_test_result t = m.self_test(0);
  EXPECT_TRUE(t.passed) << t.max_abs_error_estimates;
}

TEST(CppApi, GeometryAndTheTrackerGiveWhatTheCApiGives) {
  dpmt::Model m(test_model_path("small"));
  const dpmt_model_info info = m.info();
  const int S = info.input_size;
  const double A[16] = {2, 0, 0, -32, 0, 0, 5, -10, 0, 2, 0, -32, 0, 0, 0, 1};  // coronal: j superior, k anterior
  const dpmt_stack_layout L = m.stack_layout(A, DPMT_WORLD_RAS, S, S);
  const dpmt_slice_frame f3 = dpmt::slice_frame(L, 3.0);
  dpmt_slice_frame want{};
  ASSERT_EQ(dpmt_stack_layout_slice_frame(&L, 3.0, &want), DPMT_OK);
  EXPECT_EQ(std::memcmp(&f3, &want, sizeof want), 0);
  const float canvas[2] = {1.5f, -2.0f}, pose[4] = {0.2f, -0.1f, 0.3f, 70.f};
  const dpmt::WorldPose w = dpmt::pose_to_world(f3, canvas, pose);
  double rot[3], c[3];
  ASSERT_EQ(dpmt_pose_to_world(&f3, canvas, pose, rot, c), DPMT_OK);
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(w.rotation[i], rot[i]);
    EXPECT_EQ(w.brain_centre_mm[i], c[i]);
  }
  const double ref[3] = {0.05, 0.0, -0.02};
  const dpmt_slice_frame ex = dpmt::prescribe(f3, ref, w.rotation, w.brain_centre_mm);
  ASSERT_EQ(dpmt_prescribe(&f3, ref, w.rotation, w.brain_centre_mm, &want), DPMT_OK);
  EXPECT_EQ(std::memcmp(&ex, &want, sizeof want), 0);
  const dpmt::RigidTransform x = dpmt::slice_to_reference(ref, w.rotation, w.brain_centre_mm);
  double R[9], t[3];
  ASSERT_EQ(dpmt_slice_to_reference(ref, w.rotation, w.brain_centre_mm, R, t), DPMT_OK);
  EXPECT_EQ(std::memcmp(x.R, R, sizeof R), 0);
  EXPECT_EQ(std::memcmp(x.t_mm, t, sizeof t), 0);
  EXPECT_THROW(dpmt::slice_frame(L, std::nan("")), dpmt::Error);

  // The tracker: gate 0 steers from the second slice on; a lost slice keeps the reference.
  dpmt_tracker_config cfg = dpmt_tracker_default_config();
  cfg.gate_deg = 0.f;
  cfg.horizon = 3;
  dpmt::Tracker tracker(m, cfg);
  const std::vector<float> px = test_slice(S);
  const dpmt_slice sl = canvas_slice(px, S, info.field_of_view_mm);
  const dpmt_tracker_result r0 = tracker.push(sl, dpmt::slice_frame(L, 0));
  EXPECT_EQ(r0.reference_slice, 0);
  EXPECT_EQ(r0.horizon, 3);
  ASSERT_NE(r0.predictions, nullptr);
  const dpmt::Tracker::Plane p1 = tracker.next_plane(dpmt::slice_frame(L, 1));
  EXPECT_TRUE(p1.steered);
  const dpmt_tracker_result r1 = tracker.push_lost(p1.frame);
  EXPECT_TRUE(r1.lost);
  EXPECT_EQ(r1.reference_slice, 0);
  dpmt_tracker_config bad = dpmt_tracker_default_config();
  bad.gate_deg = std::nanf("");
  try {
    dpmt::Tracker t2(m, bad);
    ADD_FAILURE() << "a NaN gate was accepted";
  } catch (const dpmt::Error& e) {
    EXPECT_EQ(e.status(), DPMT_ERR_INVALID_ARGUMENT);
  }
}
