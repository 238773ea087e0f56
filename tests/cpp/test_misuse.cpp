// SPDX-License-Identifier: Apache-2.0
// Misuse of the C API that must be detected, not undefined: stale and copied handles, handles
// of the wrong kind, overlapping calls on one session, out-of-range status values, and the
// caller's floating-point rounding mode (docs/DESIGN.md, "Handles" and "Contracts").
#include <gtest/gtest.h>

#include <cstdlib>

#include <atomic>
#include <cfenv>
#include <chrono>
#include <climits>
#include <cstdio>
#include <limits>
#include <cstring>
#include <random>
#include <cmath>
#include <string>
#include <thread>
#include <vector>

#include "engine/handles.h"
#include "test_helpers.h"

namespace {

std::vector<float> noise_slice(int S, unsigned seed) {
  std::mt19937 g(seed);
  std::normal_distribution<float> d(100.f, 30.f);
  std::vector<float> px(size_t(S) * S);
  for (float& v : px) v = d(g);
  return px;
}

int input_size(dpmt_model* m) {
  dpmt_model_info info{};
  EXPECT_EQ(dpmt_model_get_info(m, &info), DPMT_OK);
  return info.input_size;
}

dpmt_slice canvas_slice(const std::vector<float>& px, int S) {
  dpmt_slice sl{};
  sl.pixels = px.data();
  sl.size_a = sl.size_b = S;
  sl.stride_a = S;
  sl.stride_b = 1;
  sl.spacing_a_mm = sl.spacing_b_mm = 2.f;
  return sl;
}

// All outputs of a short stream (estimates and predictions of every push), with or without a
// rounding mode set by the caller around every call.
std::vector<float> stream(dpmt_model* m, int threads, int rounding) {
  const int S = input_size(m);
  std::vector<std::vector<float>> slices;  // made under round-to-nearest: the same input
  for (int t = 0; t < 12; ++t) slices.push_back(noise_slice(S, 100 + unsigned(t)));
  dpmt_session_config cfg{10, 5, threads, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  std::fesetround(rounding);
  EXPECT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK) << dpmt_last_error();
  EXPECT_EQ(std::fegetround(), rounding) << "create did not restore the caller's rounding mode";
  std::vector<float> out;
  for (int t = 0; t < 12; ++t) {
    dpmt_slice sl = canvas_slice(slices[size_t(t)], S);
    dpmt_result r{};
    EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_OK) << dpmt_last_error();
    EXPECT_EQ(std::fegetround(), rounding) << "push did not restore the caller's rounding mode";
    std::fesetround(FE_TONEAREST);  // (the vector's growth is the test's own arithmetic)
    out.insert(out.end(), r.estimates, r.estimates + size_t(r.window_count) * DPMT_POSE_SIZE);
    out.insert(out.end(), r.predictions, r.predictions + size_t(r.horizon) * DPMT_POSE_SIZE);
    std::fesetround(rounding);
    EXPECT_EQ(dpmt_session_advance(s), DPMT_OK);
  }
  std::fesetround(FE_TONEAREST);
  dpmt_session_destroy(&s);
  return out;
}

}  // namespace

TEST(Misuse, StaleAndCopiedSessionHandlesAreDetected) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK);  // the session owns its memory
  dpmt_session* copy = s;
  ASSERT_EQ(dpmt_session_destroy(&s), DPMT_OK);
  EXPECT_EQ(s, nullptr);
  // The memory is freed: any dereference of the copy would be a use-after-free (ASan build).
  dpmt_result r{};
  EXPECT_EQ(dpmt_session_push_lost(copy, &r), DPMT_ERR_STATE);
  EXPECT_NE(std::string(dpmt_last_error()).find("not a live session"), std::string::npos) << dpmt_last_error();
  EXPECT_EQ(dpmt_session_advance(copy), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_session_reset(copy), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_session_destroy(&copy), DPMT_ERR_STATE);
  // A new session in the same slot does not revive the old handle.
  dpmt_session* s2 = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s2), DPMT_OK);
  EXPECT_NE(s2, copy);
  EXPECT_EQ(dpmt_session_push_lost(copy, &r), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_session_push_lost(s2, &r), DPMT_OK);
  EXPECT_EQ(dpmt_session_destroy(&s2), DPMT_OK);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_OK);
}

TEST(Misuse, StaleAndCopiedModelHandlesAreDetected) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_model* copy = m;
  ASSERT_EQ(dpmt_model_destroy(&m), DPMT_OK);
  EXPECT_EQ(m, nullptr);
  dpmt_model_info info{};
  EXPECT_NE(dpmt_model_get_info(copy, &info), DPMT_OK);
  EXPECT_EQ(dpmt_model_destroy(&copy), DPMT_ERR_STATE);
  EXPECT_NE(std::string(dpmt_last_error()).find("not a live model"), std::string::npos) << dpmt_last_error();
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  EXPECT_NE(dpmt_session_create(copy, &cfg, nullptr, 0, &s), DPMT_OK);
  EXPECT_EQ(s, nullptr);
}

TEST(Misuse, HandlesOfTheWrongKindOrMadeUpAreRefused) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_result r{};
  EXPECT_EQ(dpmt_session_push_lost(reinterpret_cast<dpmt_session*>(m), &r), DPMT_ERR_STATE);
  int local = 0;
  for (uintptr_t v : {uintptr_t(1), uintptr_t(0x1234), uintptr_t(0xffffffffffffffffull),
                      reinterpret_cast<uintptr_t>(&local)}) {
    EXPECT_EQ(dpmt_session_push_lost(reinterpret_cast<dpmt_session*>(v), &r), DPMT_ERR_STATE) << v;
    dpmt_model_info info{};
    EXPECT_EQ(dpmt_model_get_info(reinterpret_cast<dpmt_model*>(v), &info), DPMT_ERR_INVALID_ARGUMENT) << v;
  }
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK);
  dpmt_model* as_model = reinterpret_cast<dpmt_model*>(s);
  EXPECT_EQ(dpmt_model_destroy(&as_model), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_session_destroy(&s), DPMT_OK);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_OK);
}

TEST(Misuse, StatusNameTakesAnyValue) {
  EXPECT_STREQ(dpmt_status_name(DPMT_ERR_BAD_MODEL), "DPMT_ERR_BAD_MODEL");
  for (int v : {-1, 10, 1000, INT_MIN, INT_MAX}) EXPECT_STREQ(dpmt_status_name(v), "DPMT_ERR_UNKNOWN") << v;
}

TEST(Misuse, ACallOnABusySessionIsRefused) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  const int S = input_size(m);
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK);
  const auto px = noise_slice(S, 7);
  dpmt_slice sl = canvas_slice(px, S);
  dpmt_result r{};
  {
    // Deterministically: hold the session's busy flag, as a call in progress on another
    // thread does, and call into it.
    using dpmt::engine::HandleKind;
    using dpmt::engine::HandleTable;
    dpmt::engine::HandleSlot* slot = HandleTable::find(reinterpret_cast<uintptr_t>(s), HandleKind::session);
    ASSERT_NE(slot, nullptr);
    dpmt::engine::BusyGuard other_thread(slot);
    ASSERT_TRUE(other_thread.held());
    EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_STATE);
    EXPECT_NE(std::string(dpmt_last_error()).find("in use by another thread"), std::string::npos)
        << dpmt_last_error();
    EXPECT_EQ(dpmt_session_push_lost(s, &r), DPMT_ERR_STATE);
    EXPECT_EQ(dpmt_session_advance(s), DPMT_ERR_STATE);
    EXPECT_EQ(dpmt_session_reset(s), DPMT_ERR_STATE);
    dpmt_session* copy = s;
    EXPECT_EQ(dpmt_session_destroy(&copy), DPMT_ERR_STATE);
  }
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_OK) << dpmt_last_error();

  // And for real: two threads pushing to one session get OK or DPMT_ERR_STATE, never a race
  // (the TSan build runs this).
  std::atomic<int> ok{0}, busy{0}, other{0};
  auto hammer = [&] {
    dpmt_result rr{};
    for (int i = 0; i < 200; ++i) {
      const dpmt_status st = dpmt_session_push(s, &sl, &rr);
      (st == DPMT_OK ? ok : st == DPMT_ERR_STATE ? busy : other).fetch_add(1);
    }
  };
  std::thread a(hammer), b(hammer);
  a.join();
  b.join();
  EXPECT_EQ(other.load(), 0);
  EXPECT_EQ(ok.load() + busy.load(), 400);
  EXPECT_GT(ok.load(), 0);
  EXPECT_EQ(dpmt_session_destroy(&s), DPMT_OK);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_OK);
}

TEST(Misuse, ResultsDoNotDependOnTheCallersRoundingMode) {
  for (int threads : {1, 2}) {
    std::fesetround(FE_TONEAREST);
    dpmt_model* m = load_test_model("small");
    ASSERT_NE(m, nullptr);
    const std::vector<float> base = stream(m, threads, FE_TONEAREST);
    ASSERT_FALSE(base.empty());
    for (int mode : {FE_UPWARD, FE_DOWNWARD, FE_TOWARDZERO}) {
      // The model is loaded (batch-norm folding, packing) under the mode as well.
      std::fesetround(mode);
      dpmt_model* mm = load_test_model("small");
      std::fesetround(FE_TONEAREST);
      ASSERT_NE(mm, nullptr);
      const std::vector<float> got = stream(mm, threads, mode);
      ASSERT_EQ(got.size(), base.size());
      EXPECT_EQ(0, std::memcmp(got.data(), base.data(), base.size() * sizeof(float)))
          << "threads " << threads << ", rounding mode " << mode;
      dpmt_model_destroy(&mm);
    }
    dpmt_model_destroy(&m);
  }
}

TEST(Misuse, SpacingsAndSizesOutsideTheRangeAreRefusedWithTheRange) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  const int S = input_size(m);
  std::vector<float> px(size_t(S) * S, 1.f);
  std::vector<float> canvas(size_t(S) * S);
  for (float sp : {0.f, -1.f, 1e-30f, 1e-4f, 1000.f, 1e30f, std::numeric_limits<float>::infinity(),
                   std::numeric_limits<float>::quiet_NaN()}) {
    dpmt_slice sl = canvas_slice(px, S);
    sl.spacing_a_mm = sp;
    int lost = 0;
    EXPECT_EQ(dpmt_model_preprocess(m, &sl, canvas.data(), &lost), DPMT_ERR_INVALID_ARGUMENT) << sp;
    EXPECT_NE(std::string(dpmt_last_error()).find("outside the supported range [0.001, 1000) mm"), std::string::npos)
        << dpmt_last_error();
  }
  // The extremes of the range are fine (the resampling's coordinates stay in range; the UBSan
  // build checks float-to-int conversions).
  for (float sp : {0.001f, 999.f}) {
    dpmt_slice sl = canvas_slice(px, S);
    sl.spacing_a_mm = sl.spacing_b_mm = sp;
    int lost = 0;
    EXPECT_EQ(dpmt_model_preprocess(m, &sl, canvas.data(), &lost), DPMT_OK) << sp << ": " << dpmt_last_error();
  }
  dpmt_slice sl = canvas_slice(px, S);
  sl.size_a = 8193;
  int lost = 0;
  EXPECT_EQ(dpmt_model_preprocess(m, &sl, canvas.data(), &lost), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_model_destroy(&m);
}

TEST(Misuse, AFileThatIsNotAModelIsRefusedByItsIdentifier) {
  const std::string path = ::testing::TempDir() + "/not_a_model.bin";
  {
    std::FILE* f = std::fopen(path.c_str(), "wb");
    ASSERT_NE(f, nullptr);
    std::vector<uint8_t> junk(size_t(4) << 20, 0x5a);
    std::fwrite(junk.data(), 1, junk.size(), f);
    std::fclose(f);
  }
  dpmt_model* m = nullptr;
  EXPECT_EQ(dpmt_model_load_file(path.c_str(), &m), DPMT_ERR_BAD_MODEL);
  EXPECT_NE(std::string(dpmt_last_error()).find("no DPMT file identifier"), std::string::npos) << dpmt_last_error();
  const std::string empty = ::testing::TempDir() + "/empty.dpmt";
  std::fclose(std::fopen(empty.c_str(), "wb"));
  EXPECT_EQ(dpmt_model_load_file(empty.c_str(), &m), DPMT_ERR_BAD_MODEL);
  EXPECT_NE(std::string(dpmt_last_error()).find("empty"), std::string::npos) << dpmt_last_error();
  std::remove(path.c_str());
  std::remove(empty.c_str());
}

// Geometry calls (engine/geometry.cpp): every storage of the same stack shows the model the
// same canvas axes, and bad arguments are refused with a status, never a crash.
// Every C entry point sets the engine's FP mode (dpmt.h), the geometry calls included: their
// outputs under the caller's other rounding modes are those under round-to-nearest, bit for bit.
std::vector<double> geometry_outputs(dpmt_model* m, int rounding) {
  std::fesetround(rounding);
  // an oblique stack: voxel axes rotated 0.2 rad about (1, 2, 3), 1.3 x 2.1 x 4.9 mm
  const double A[16] = {1.275937511823,  -0.328528629445, 0.541276891633, 10.7, 0.210778708363, 2.070099866762,
                        -0.21831321265,  -20.1,           -0.132498309516, 0.129442965307, 4.865116511222, 3.3,
                        0, 0, 0, 1};
  dpmt_stack_layout L{};
  std::vector<double> out;
  const float canvas[2] = {3.7f, -1.9f}, pose[4] = {0.31f, -0.22f, 0.13f, 61.7f};
  double w[3], c[3], ref[3] = {0.1, 0.2, -0.3}, R[9], t[3];
  dpmt_slice_frame ex{};
  const bool ok = dpmt_stack_layout_from_affine(m, A, DPMT_WORLD_RAS, 7, 5, &L) == DPMT_OK &&
                  dpmt_pose_to_world(&L.slice0, canvas, pose, w, c) == DPMT_OK &&
                  dpmt_prescribe(&L.slice0, ref, w, c, &ex) == DPMT_OK &&
                  dpmt_slice_to_reference(ref, w, c, R, t) == DPMT_OK;
  std::fesetround(FE_TONEAREST);
  EXPECT_TRUE(ok) << dpmt_last_error();
  auto put = [&](const double* v, int n) { out.insert(out.end(), v, v + n); };
  put(L.slice0.centre_mm, 3), put(L.slice0.e_u, 3), put(L.slice0.e_n, 3), put(L.slice0.e_v, 3);
  put(L.slice_step_mm, 3), out.push_back(L.normal_angle_deg), out.push_back(L.spacing_a_mm);
  put(w, 3), put(c, 3), put(ex.centre_mm, 3), put(ex.e_u, 3), put(ex.e_n, 3), put(ex.e_v, 3), put(R, 9), put(t, 3);
  return out;
}

TEST(Misuse, GeometryResultsDoNotDependOnTheCallersRoundingMode) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  const std::vector<double> base = geometry_outputs(m, FE_TONEAREST);
  for (int mode : {FE_UPWARD, FE_DOWNWARD, FE_TOWARDZERO}) {
    const std::vector<double> got = geometry_outputs(m, mode);
    ASSERT_EQ(got.size(), base.size());
    for (size_t i = 0; i < got.size(); ++i) EXPECT_EQ(got[i], base[i]) << "output " << i << ", rounding mode " << mode;
  }
  dpmt_model_destroy(&m);
}

TEST(Geometry, SliceFrameIsSliceZeroMovedByKSteps) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  // slice k's centre is the world point of voxel ((ni - 1) / 2, (nj - 1) / 2, k)
  const double A[16] = {1.5, 0, 0, 10, 0, 0, 5, -20, 0, 2, 0, 3, 0, 0, 0, 1};
  const int ni = 7, nj = 5;
  dpmt_stack_layout L{};
  ASSERT_EQ(dpmt_stack_layout_from_affine(m, A, DPMT_WORLD_RAS, ni, nj, &L), DPMT_OK) << dpmt_last_error();
  for (double k : {0.0, 1.0, 3.0, -2.5}) {
    dpmt_slice_frame f{};
    ASSERT_EQ(dpmt_stack_layout_slice_frame(&L, k, &f), DPMT_OK) << dpmt_last_error();
    const double v[3] = {(ni - 1) / 2.0, (nj - 1) / 2.0, k};
    for (int r = 0; r < 3; ++r) {
      const double want = A[4 * r] * v[0] + A[4 * r + 1] * v[1] + A[4 * r + 2] * v[2] + A[4 * r + 3];
      EXPECT_NEAR(f.centre_mm[r], want, 1e-12) << "k " << k << " axis " << r;
      EXPECT_EQ(f.e_u[r], L.slice0.e_u[r]);
      EXPECT_EQ(f.e_n[r], L.slice0.e_n[r]);
      EXPECT_EQ(f.e_v[r], L.slice0.e_v[r]);
    }
  }
  dpmt_slice_frame f{};
  EXPECT_EQ(dpmt_stack_layout_slice_frame(nullptr, 0.0, &f), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_stack_layout_slice_frame(&L, 0.0, nullptr), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_stack_layout_slice_frame(&L, std::nan(""), &f), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("not finite"), std::string::npos);
  dpmt_model_destroy(&m);
}

TEST(Geometry, EveryInPlaneStorageGivesTheSameCanvasAxes) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  // a coronal stack: i -> +x (1.5 mm), j -> +z (2 mm), k -> +y (5 mm); 6 x 4 pixels
  const int ni = 6, nj = 4;
  std::vector<float> stack(size_t(ni) * nj);
  for (size_t e = 0; e < stack.size(); ++e) stack[e] = float(e);
  const double A[16] = {1.5, 0, 0, 10, 0, 0, 5, -20, 0, 2, 0, 3, 0, 0, 0, 1};
  dpmt_stack_layout ref{};
  ASSERT_EQ(dpmt_stack_layout_from_affine(m, A, DPMT_WORLD_RAS, ni, nj, &ref), DPMT_OK) << dpmt_last_error();
  EXPECT_EQ(ref.swap_ij + ref.flip_a + ref.flip_b, 0);
  EXPECT_DOUBLE_EQ(ref.normal_angle_deg, 0.0);
  for (int storage = 1; storage < 8; ++storage) {
    const bool swap = storage & 4, fi = storage & 1, fj = storage & 2;
    // the same voxels stored otherwise, with the affine that says so
    const int mi = swap ? nj : ni, mj = swap ? ni : nj;
    std::vector<float> other(stack.size());
    double B[16];
    std::memcpy(B, A, sizeof B);
    if (swap)
      for (int r = 0; r < 3; ++r) std::swap(B[4 * r], B[4 * r + 1]);
    for (int ax = 0; ax < 2; ++ax)
      if (ax == 0 ? fi : fj)
        for (int r = 0; r < 3; ++r) {
          B[4 * r + 3] += ((ax == 0 ? mi : mj) - 1) * B[4 * r + ax];
          B[4 * r + ax] = -B[4 * r + ax];
        }
    for (int i = 0; i < mi; ++i)
      for (int j = 0; j < mj; ++j) {
        const int si = fi ? mi - 1 - i : i, sj = fj ? mj - 1 - j : j;  // storage index before the flips
        const int oi = swap ? sj : si, oj = swap ? si : sj;            // ... and before the swap
        other[size_t(i) + size_t(mi) * size_t(j)] = stack[size_t(oi) + size_t(ni) * size_t(oj)];
      }
    dpmt_stack_layout L{};
    ASSERT_EQ(dpmt_stack_layout_from_affine(m, B, DPMT_WORLD_RAS, mi, mj, &L), DPMT_OK) << dpmt_last_error();
    ASSERT_EQ(L.size_a, ref.size_a);
    ASSERT_EQ(L.size_b, ref.size_b);
    EXPECT_EQ(L.spacing_a_mm, ref.spacing_a_mm);
    EXPECT_EQ(L.spacing_b_mm, ref.spacing_b_mm);
    for (int a = 0; a < L.size_a; ++a)
      for (int b = 0; b < L.size_b; ++b)
        ASSERT_EQ(other[size_t(L.offset + a * L.stride_a + b * L.stride_b)],
                  stack[size_t(ref.offset + a * ref.stride_a + b * ref.stride_b)])
            << "storage " << storage << " pixel " << a << "," << b;
    for (int i = 0; i < 3; ++i) {
      EXPECT_NEAR(L.slice0.centre_mm[i], ref.slice0.centre_mm[i], 1e-12);
      EXPECT_NEAR(L.slice0.e_u[i], ref.slice0.e_u[i], 1e-12);
      EXPECT_NEAR(L.slice0.e_n[i], ref.slice0.e_n[i], 1e-12);
    }
  }
  dpmt_model_destroy(&m);
}

TEST(Geometry, BadArgumentsAreRefused) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  const double I[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  dpmt_stack_layout L{};
  EXPECT_EQ(dpmt_stack_layout_from_affine(nullptr, I, DPMT_WORLD_RAS, 4, 4, &L), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_stack_layout_from_affine(m, nullptr, DPMT_WORLD_RAS, 4, 4, &L), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_stack_layout_from_affine(m, I, 7, 4, 4, &L), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_stack_layout_from_affine(m, I, DPMT_WORLD_RAS, 0, 4, &L), DPMT_ERR_BAD_INPUT);
  double sheared[16];
  std::memcpy(sheared, I, sizeof sheared);
  sheared[1] = 0.01;
  EXPECT_EQ(dpmt_stack_layout_from_affine(m, sheared, DPMT_WORLD_RAS, 4, 4, &L), DPMT_ERR_BAD_INPUT);
  EXPECT_NE(std::string(dpmt_last_error()).find("not orthogonal"), std::string::npos);
  ASSERT_EQ(dpmt_stack_layout_from_affine(m, I, DPMT_WORLD_LPS, 4, 4, &L), DPMT_OK);
  const float centre[2] = {0.f, 0.f}, pose[4] = {0.f, 0.f, 0.f, 0.f};
  const float bad_pose[4] = {std::numeric_limits<float>::quiet_NaN(), 0.f, 0.f, 0.f};
  double rot[3], c[3];
  EXPECT_EQ(dpmt_pose_to_world(&L.slice0, centre, pose, rot, c), DPMT_OK);
  EXPECT_EQ(dpmt_pose_to_world(&L.slice0, centre, bad_pose, rot, c), DPMT_ERR_BAD_INPUT);
  EXPECT_EQ(dpmt_pose_to_world(nullptr, centre, pose, rot, c), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_slice_frame ex{};
  const double r0[3] = {0, 0, 0}, big[3] = {4, 0, 0};
  EXPECT_EQ(dpmt_prescribe(&L.slice0, r0, big, c, &ex), DPMT_ERR_BAD_INPUT);
  EXPECT_EQ(dpmt_prescribe(&L.slice0, r0, r0, c, nullptr), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_session_config cfg{4, 1, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK);
  float cc[2];
  int lost = 0;
  EXPECT_EQ(dpmt_session_newest_canvas(s, cc, &lost), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_session_newest_canvas(s, nullptr, &lost), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_result r{};
  ASSERT_EQ(dpmt_session_push_lost(s, &r), DPMT_OK);
  EXPECT_EQ(dpmt_session_newest_canvas(s, cc, &lost), DPMT_OK);
  EXPECT_EQ(lost, 1);
  dpmt_session_destroy(&s);
  EXPECT_EQ(dpmt_session_newest_canvas(s, cc, &lost), DPMT_ERR_STATE);
  dpmt_model_destroy(&m);
}

// A session whose worker threads cannot all start (no address space left for their stacks) is
// refused with DPMT_ERR_OUT_OF_MEMORY and a message naming the thread; the host is not aborted.
#include "address_space_limit.h"

TEST(Misuse, ASessionWhoseThreadsCannotStartIsRefusedNotAborted) {
#ifdef DPMT_UNDER_SANITIZER
  GTEST_SKIP() << "an address-space limit breaks the sanitizer runtime's own mappings";
#endif
  // qemu-user (scripts/cross-test.sh sets DPMT_UNDER_EMULATOR) maps the guest's memory itself: a
  // guest address-space limit does not make a thread's stack mapping fail there
  if (std::getenv("DPMT_UNDER_EMULATOR")) GTEST_SKIP() << "RLIMIT_AS does not bind threads under user-mode emulation";
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_session_config cfg{10, 10, DPMT_MAX_THREADS, DPMT_PRECISION_FP32, 0};
  size_t bytes = 0, align = 0;
  ASSERT_EQ(dpmt_session_memory_size(m, &cfg, &bytes, &align), DPMT_OK);
  void* arena = std::aligned_alloc(align, (bytes + align - 1) / align * align);
  ASSERT_NE(arena, nullptr);
  const int status = run_with_address_space_slack(40, [&] {
    dpmt_session* s = nullptr;
    const dpmt_status st = dpmt_session_create(m, &cfg, arena, bytes, &s);
    if (st == DPMT_OK) return 3;
    return st == DPMT_ERR_OUT_OF_MEMORY && std::strstr(dpmt_last_error(), "worker thread") ? 0 : 2;
  });
  ASSERT_TRUE(WIFEXITED(status)) << "the child died of signal " << (WIFSIGNALED(status) ? WTERMSIG(status) : 0);
  EXPECT_EQ(WEXITSTATUS(status), 0) << "2 = another status or message, 3 = the limit let every thread start, "
                                       "4 = set-up failed";
  std::free(arena);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_OK);
}

// Destroying a model while another thread creates sessions of it (caller misuse the header
// describes): each call either sees the model alive and whole, or fails with DPMT_ERR_STATE /
// DPMT_ERR_INVALID_ARGUMENT; no call reads the freed model (ASan and TSan run this test too), and
// a destroy never succeeds while a session of the model exists.
TEST(Misuse, DestroyRacingCreateAndPreprocessNeverUsesAFreedModel) {
  for (int round = 0; round < 24; ++round) {
    dpmt_model* m = load_test_model("small");
    ASSERT_NE(m, nullptr);
    std::atomic<bool> go{false}, destroyed{false};
    std::atomic<int> bad{0};
    std::thread user([&] {
      std::vector<float> px(64 * 64, 1.f), canvas(64 * 64);
      dpmt_slice sl{};
      sl.pixels = px.data();
      sl.size_a = sl.size_b = 64;
      sl.stride_a = 64;
      sl.stride_b = 1;
      sl.spacing_a_mm = sl.spacing_b_mm = 2.f;
      while (!go.load()) {
      }
      for (int i = 0; i < 40; ++i) {
        dpmt_session_config cfg{10, 2, 1, DPMT_PRECISION_FP32, 0};
        dpmt_session* s = nullptr;
        const dpmt_status st = dpmt_session_create(m, &cfg, nullptr, 0, &s);
        if (st == DPMT_OK) {
          if (destroyed.load()) bad.fetch_add(1);  // a session of a destroyed model
          dpmt_session_destroy(&s);
        } else if (st != DPMT_ERR_STATE && st != DPMT_ERR_INVALID_ARGUMENT) {
          bad.fetch_add(1);
        }
        int lost = 0;
        const dpmt_status sp = dpmt_model_preprocess(m, &sl, canvas.data(), &lost);
        if (sp != DPMT_OK && sp != DPMT_ERR_STATE && sp != DPMT_ERR_INVALID_ARGUMENT) bad.fetch_add(1);
      }
    });
    go.store(true);
    dpmt_model* victim = m;  // the user thread keeps its copy of the handle
    // destroy at a different moment of the user's calls each round (a session create takes a
    // few milliseconds: the window the check of the live sessions used to miss)
    std::this_thread::sleep_for(std::chrono::microseconds(200 * round));
    while (dpmt_model_destroy(&victim) != DPMT_OK) std::this_thread::yield();
    destroyed.store(true);
    user.join();
    EXPECT_EQ(bad.load(), 0) << "round " << round;
  }
}

// Tracker handles are checked as session handles are: null, destroyed, copied and other kinds
// are refused with a message, never dereferenced.
TEST(Misuse, TrackerHandlesAreChecked) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_tracker* t = nullptr;
  EXPECT_EQ(dpmt_tracker_create(m, nullptr, nullptr), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_tracker_config bad = dpmt_tracker_default_config();
  bad.persistence = 0;
  EXPECT_EQ(dpmt_tracker_create(m, &bad, &t), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("persistence"), std::string::npos);
  EXPECT_EQ(t, nullptr);
  for (float ramp : {-1.f, NAN, 200.f}) {
    bad = dpmt_tracker_default_config();
    bad.ramp_deg = ramp;
    EXPECT_EQ(dpmt_tracker_create(m, &bad, &t), DPMT_ERR_INVALID_ARGUMENT);
    EXPECT_NE(std::string(dpmt_last_error()).find("ramp_deg"), std::string::npos);
  }
  for (int anchors : {0, 9}) {
    bad = dpmt_tracker_default_config();
    bad.gate_anchors = anchors;
    EXPECT_EQ(dpmt_tracker_create(m, &bad, &t), DPMT_ERR_INVALID_ARGUMENT);
    EXPECT_NE(std::string(dpmt_last_error()).find("gate_anchors"), std::string::npos);
  }
  EXPECT_EQ(t, nullptr);
  ASSERT_EQ(dpmt_tracker_create(m, nullptr, &t), DPMT_OK) << dpmt_last_error();
  const dpmt_slice_frame f{{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  dpmt_slice_frame out{};
  EXPECT_EQ(dpmt_tracker_next_plane(t, &f, nullptr, nullptr), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_tracker_push(t, nullptr, nullptr, nullptr), DPMT_ERR_INVALID_ARGUMENT);
  // a model handle is not a tracker
  EXPECT_EQ(dpmt_tracker_next_plane(reinterpret_cast<dpmt_tracker*>(m), &f, &out, nullptr), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_ERR_STATE) << "the tracker's session keeps the model";
  dpmt_tracker* copy = t;
  ASSERT_EQ(dpmt_tracker_destroy(&t), DPMT_OK);
  EXPECT_EQ(t, nullptr);
  EXPECT_EQ(dpmt_tracker_push(copy, nullptr, &f, nullptr), DPMT_ERR_STATE);
  EXPECT_NE(std::string(dpmt_last_error()).find("not a live tracker"), std::string::npos);
  EXPECT_EQ(dpmt_tracker_destroy(&copy), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_OK);
}
