// Misuse of the C API that must be detected, not undefined: stale and copied handles, handles
// of the wrong kind, overlapping calls on one session, out-of-range status values, and the
// caller's floating-point rounding mode (docs/DESIGN.md, "Handles" and "Contracts").
#include <gtest/gtest.h>

#include <atomic>
#include <cfenv>
#include <climits>
#include <cstdio>
#include <limits>
#include <cstring>
#include <random>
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
  dpmt_session_config cfg{10, 5, threads, DPMT_PRECISION_FP32};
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
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32};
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
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32};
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
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32};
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
  dpmt_session_config cfg{10, 3, 1, DPMT_PRECISION_FP32};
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
