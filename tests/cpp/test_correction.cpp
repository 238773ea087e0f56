// SPDX-License-Identifier: Apache-2.0
// The output correction (schema Correction; engine/correction.cpp): applied to published outputs
// only, skipped where it must be, refused when malformed.
#include <algorithm>
#include <cmath>
#include <memory>

#include "model_file_edit.h"

namespace {

using OutputCorrection = ModelFiles;

// An output correction for (window, horizon) whose map of prediction k keeps c_k = `own` (the
// network's own prediction k) and zeroes the rest (own 1: the identity; own 0: the newest
// estimate's rotation). Estimates: with `pull`, each older estimate takes the newest's rotation
// (a = 1 on the newest), else all zero (the identity).
std::unique_ptr<dpmt::fb::CorrectionT> correction(int window, int horizon, float own, bool pull = false) {
  auto c = std::make_unique<dpmt::fb::CorrectionT>();
  c->window = window;
  c->horizon = horizon;
  for (int n = 1; n <= window; ++n) {
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j)
        if (j != i) c->estimates.push_back(pull && i != n - 1 && j == n - 1 ? 1.f : 0.f);
    for (int k = 0; k < horizon; ++k)
      for (int f = 0; f < n + k; ++f) c->predictions.push_back(f == n - 1 + k ? own : 0.f);
  }
  c->fit = "{\"test\": true}";
  return c;
}

}  // namespace

// The correction is applied to published outputs only: the identity maps give the network's
// outputs back bit for bit; the hold map the newest estimate's rotation for every prediction within the
// correction's horizon (z untouched, those beyond it untouched); the pull map the newest
// estimate's rotation for every older estimate; windows beyond the correction's are left alone;
// raw_outputs turns it off; model_info reports it.
TEST_F(OutputCorrection, IsApplied) {
  std::vector<float> e0, p0, e, p;
  run_four(good_, 0, e0, p0);  // no correction in the file
  run_four(mutate(good_, [](auto& m) { m.correction = correction(10, 10, 1.f); }), 0, e, p);
  EXPECT_EQ(e, e0);  // identity maps are skipped: the network's outputs bit for bit
  EXPECT_EQ(p, p0);
  const auto hold = mutate(good_, [](auto& m) { m.correction = correction(10, 2, 0.f, true); });
  run_four(hold, 0, e, p);
  const float* newest = &e0[3 * 4];
  for (int k = 0; k < 3; ++k)
    for (int d = 0; d < 4; ++d) {
      const float want = k < 2 && d < 3 ? newest[d] : p0[size_t(4 * k + d)];
      EXPECT_NEAR(p[size_t(4 * k + d)], want, 2e-6f) << "prediction " << k << " value " << d;
    }
  for (int i = 0; i < 4; ++i)
    for (int d = 0; d < 4; ++d)
      EXPECT_NEAR(e[size_t(4 * i + d)], d < 3 ? newest[d] : e0[size_t(4 * i + d)], 2e-6f) << "estimate " << i << " value " << d;
  run_four(hold, 1, e, p);
  EXPECT_EQ(e, e0);  // raw_outputs: the network's own, bit for bit
  EXPECT_EQ(p, p0);
  run_four(mutate(good_, [](auto& m) { m.correction = correction(3, 10, 0.f, true); }), 0, e, p);
  EXPECT_EQ(e, e0);  // a window of 4 is beyond a correction for 1..3
  EXPECT_EQ(p, p0);
  dpmt_model* m = nullptr;
  ASSERT_EQ(dpmt_model_load_buffer(hold.data(), hold.size(), &m), DPMT_OK);
  dpmt_model_info info{};
  ASSERT_EQ(dpmt_model_get_info(m, &info), DPMT_OK);
  EXPECT_EQ(info.correction_window, 10);
  EXPECT_EQ(info.correction_horizon, 2);
  dpmt_session_config bad{4, 3, 1, 0, 2};
  dpmt_session* s = nullptr;
  EXPECT_EQ(dpmt_session_create(m, &bad, nullptr, 0, &s), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("raw_outputs"), std::string::npos) << dpmt_last_error();
  dpmt_model_destroy(&m);
}

TEST_F(OutputCorrection, BadOnesAreRefused) {
  auto with = [&](auto&& edit) {
    return mutate(good_, [&](auto& m) {
      m.correction = correction(10, 10, 1.f);
      edit(*m.correction);
    });
  };
  EXPECT_LOAD_FAILS(with([](auto& c) { c.predictions.pop_back(); }), DPMT_ERR_BAD_MODEL, "prediction coefficients");
  EXPECT_LOAD_FAILS(with([](auto& c) { c.estimates.push_back(0.f); }), DPMT_ERR_BAD_MODEL, "estimate coefficients");
  EXPECT_LOAD_FAILS(with([](auto& c) { c.predictions[7] = NAN; }), DPMT_ERR_BAD_MODEL, "output correction");
  EXPECT_LOAD_FAILS(with([](auto& c) { c.estimates[7] = 1e6f; }), DPMT_ERR_BAD_MODEL, "output correction");
  EXPECT_LOAD_FAILS(with([](auto& c) { c.window = 0; }), DPMT_ERR_BAD_MODEL, "window 0");
  EXPECT_LOAD_FAILS(with([](auto& c) { c.horizon = 65; }), DPMT_ERR_BAD_MODEL, "horizon 65");
  EXPECT_LOAD_FAILS(with([](auto& c) { c.predictions.clear(); }), DPMT_ERR_BAD_MODEL, "0 prediction coefficients");
}

// The correction was fitted on windows without lost slices: a window that holds one (pushed
// lost, an empty slice, or all zero in run_window) keeps the network's outputs, and the
// correction resumes once the lost slice has left the window.
TEST_F(OutputCorrection, SkipsWindowsWithALostSlice) {
  const auto hold = mutate(good_, [](auto& m) { m.correction = correction(10, 10, 0.f, true); });
  dpmt_model* m = nullptr;
  ASSERT_EQ(dpmt_model_load_buffer(hold.data(), hold.size(), &m), DPMT_OK) << dpmt_last_error();
  dpmt_model_info info{};
  ASSERT_EQ(dpmt_model_get_info(m, &info), DPMT_OK);
  const int S = info.input_size, W = 3, H = 2;
  dpmt_session *corrected = nullptr, *raw = nullptr;
  dpmt_session_config cc{W, H, 1, 0, 0}, rc{W, H, 1, 0, 1};
  ASSERT_EQ(dpmt_session_create(m, &cc, nullptr, 0, &corrected), DPMT_OK);
  ASSERT_EQ(dpmt_session_create(m, &rc, nullptr, 0, &raw), DPMT_OK);
  std::mt19937 rng(9);
  std::normal_distribution<float> g;
  std::vector<float> px(size_t(S) * S);
  for (int t = 0; t < 5; ++t) {
    for (float& v : px) v = g(rng);
    dpmt_slice sl{px.data(), S, S, S, 1, 128.f / S, 128.f / S, nullptr, 0, 0, 0.f, 0.f};
    dpmt_result a{}, b{};
    if (t == 1) {
      ASSERT_EQ(dpmt_session_push_lost(corrected, &a), DPMT_OK);
      ASSERT_EQ(dpmt_session_push_lost(raw, &b), DPMT_OK);
    } else {
      ASSERT_EQ(dpmt_session_push(corrected, &sl, &a), DPMT_OK) << dpmt_last_error();
      ASSERT_EQ(dpmt_session_push(raw, &sl, &b), DPMT_OK);
    }
    const bool holds_lost = t >= 1 && t <= 1 + W - 1;  // pushes 1..3 have the lost slice in the window
    const bool same = std::equal(a.predictions, a.predictions + 4 * H, b.predictions) &&
                      std::equal(a.estimates, a.estimates + 4 * a.window_count, b.estimates);
    EXPECT_EQ(same, holds_lost) << "push " << t;
    if (!holds_lost) {
      for (int k = 0; k < H; ++k) EXPECT_NEAR(a.predictions[4 * k], a.newest[0], 2e-6f) << "push " << t;
    }
  }
  // run_window: an all-zero slice is lost
  std::vector<float> x(size_t(W) * S * S), e1(4 * W), p1(4 * H), e2(4 * W), p2(4 * H);
  for (float& v : x) v = g(rng);
  std::fill(x.begin(), x.begin() + S * S, 0.f);
  ASSERT_EQ(dpmt_session_run_window(corrected, x.data(), W, H, e1.data(), p1.data()), DPMT_OK);
  ASSERT_EQ(dpmt_session_run_window(raw, x.data(), W, H, e2.data(), p2.data()), DPMT_OK);
  EXPECT_EQ(e1, e2);
  EXPECT_EQ(p1, p2);
  x[0] = 0.5f;  // no longer all zero: corrected
  ASSERT_EQ(dpmt_session_run_window(corrected, x.data(), W, H, e1.data(), p1.data()), DPMT_OK);
  ASSERT_EQ(dpmt_session_run_window(raw, x.data(), W, H, e2.data(), p2.data()), DPMT_OK);
  EXPECT_NE(p1, p2);
  dpmt_session_destroy(&corrected);
  dpmt_session_destroy(&raw);
  dpmt_model_destroy(&m);
}
