// SPDX-License-Identifier: Apache-2.0
// Session guarantees: streaming equals the full-window computation, results are bit-identical
// across runs and sessions, concurrent sessions on one model equal sequential runs, calls out
// of order return a status, bad pixels are rejected.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <random>
#include <thread>
#include <vector>

#include "test_helpers.h"

namespace {

struct Fixture {
  dpmt_model* model = nullptr;
  int S = 0;
  explicit Fixture(const char* name = "small") {
    model = load_test_model(name);
    if (model) {
      dpmt_model_info info{};
      dpmt_model_get_info(model, &info);
      S = info.input_size;
    }
  }
  ~Fixture() {
    if (model) dpmt_model_destroy(&model);
  }
};

// Random "acquired" slices on the canvas geometry (S x S, fov/S mm pixels); some lost.
std::vector<std::vector<float>> make_slices(int S, int n, unsigned seed, std::vector<int> lost = {}) {
  std::mt19937 g(seed);
  std::normal_distribution<float> d(100.f, 30.f);
  std::vector<std::vector<float>> out(size_t(n), std::vector<float>(size_t(S) * S));
  for (int t = 0; t < n; ++t) {
    bool is_lost = false;
    for (int l : lost) is_lost |= l == t;
    for (float& v : out[size_t(t)]) v = is_lost ? 0.f : d(g);
  }
  return out;
}

dpmt_slice as_slice(const std::vector<float>& px, int S, float spacing) {
  return dpmt_slice{px.data(), S, S, S, 1, spacing, spacing, nullptr, 0, 0, 0.f, 0.f};
}

dpmt_session* make_session(dpmt_model* m, int W, int H) {
  dpmt_session_config cfg{W, H, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  EXPECT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK) << dpmt_last_error();
  return s;
}

// Pushes every slice, returning all outputs (window estimates + predictions) concatenated.
std::vector<float> run_stream(dpmt_session* s, const std::vector<std::vector<float>>& slices, int S,
                              bool advance) {
  std::vector<float> all;
  for (const auto& px : slices) {
    dpmt_slice sl = as_slice(px, S, 128.f / S);
    dpmt_result r{};
    EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_OK) << dpmt_last_error();
    all.insert(all.end(), r.estimates, r.estimates + 4 * r.window_count);
    all.insert(all.end(), r.predictions, r.predictions + 4 * r.horizon);
    if (advance) {
      EXPECT_EQ(dpmt_session_advance(s), DPMT_OK);
    }
  }
  return all;
}

}  // namespace

TEST(Session, StreamingEqualsFullWindow) {
  // paper: its 3 x 3 block 6 runs channel-major, so run_window takes the batched path.
  for (const char* name : {"small", "small_hard_single", "paper"}) {
    Fixture f(name);
    ASSERT_NE(f.model, nullptr);
    const int W = 10, H = 7, N = 25;
    auto slices = make_slices(f.S, N, 11, {3, 14});
    dpmt_session* stream = make_session(f.model, W, H);
    dpmt_session* full = make_session(f.model, W, H);
    for (int t = 0; t < N; ++t) {
      dpmt_slice sl = as_slice(slices[size_t(t)], f.S, 128.f / f.S);
      dpmt_result r{};
      ASSERT_EQ(dpmt_session_push(stream, &sl, &r), DPMT_OK) << dpmt_last_error();
      if (t % 2) dpmt_session_advance(stream);  // both with and without the explicit advance
      if (t % 4 == 1) dpmt_session_advance(stream);  // and twice
      // Full-window reference: the last min(t+1, W) slices, preprocessed, from zero state.
      const int n = std::min(t + 1, W);
      std::vector<float> window(size_t(n) * f.S * f.S);
      for (int i = 0; i < n; ++i) {
        dpmt_slice si = as_slice(slices[size_t(t - n + 1 + i)], f.S, 128.f / f.S);
        int lost = 0;
        ASSERT_EQ(dpmt_model_preprocess(f.model, &si, window.data() + size_t(i) * f.S * f.S, &lost), DPMT_OK);
      }
      std::vector<float> est(size_t(n) * 4), pred(size_t(H) * 4);
      ASSERT_EQ(dpmt_session_run_window(full, window.data(), n, H, est.data(), pred.data()), DPMT_OK);
      ASSERT_EQ(r.window_count, n);
      ASSERT_EQ(r.slice_index, t);
      // Bit for bit: run_window batches the last conv block and the input projection over the
      // window, computing every pixel and row exactly as a single-slice push does.
      for (int i = 0; i < 4 * n; ++i) ASSERT_EQ(r.estimates[i], est[size_t(i)]) << name << " t=" << t;
      for (int i = 0; i < 4 * H; ++i) ASSERT_EQ(r.predictions[i], pred[size_t(i)]) << name << " t=" << t;
      for (int i = 0; i < 4; ++i) ASSERT_EQ(r.newest[i], r.estimates[4 * (n - 1) + i]);
    }
    dpmt_session_destroy(&stream);
    dpmt_session_destroy(&full);
  }
}

TEST(Session, BitIdenticalAcrossRunsSessionsAndReset) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  auto slices = make_slices(f.S, 23, 5, {7});
  dpmt_session* a = make_session(f.model, 10, 10);
  dpmt_session* b = make_session(f.model, 10, 10);
  auto ra = run_stream(a, slices, f.S, true);
  auto rb = run_stream(b, slices, f.S, false);
  ASSERT_EQ(dpmt_session_reset(a), DPMT_OK);
  auto ra2 = run_stream(a, slices, f.S, false);
  ASSERT_EQ(ra.size(), rb.size());
  EXPECT_EQ(0, std::memcmp(ra.data(), rb.data(), ra.size() * sizeof(float)));
  EXPECT_EQ(0, std::memcmp(ra.data(), ra2.data(), ra.size() * sizeof(float)));
  dpmt_session_destroy(&a);
  dpmt_session_destroy(&b);
}

TEST(Session, ConcurrentSessionsEqualSequential) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  const int kThreads = 8;
  std::vector<std::vector<std::vector<float>>> inputs;
  for (int i = 0; i < kThreads; ++i) inputs.push_back(make_slices(f.S, 15, 100 + unsigned(i), {i % 10}));
  std::vector<std::vector<float>> sequential(kThreads), concurrent(kThreads);
  for (int i = 0; i < kThreads; ++i) {
    dpmt_session* s = make_session(f.model, 10, 10);
    sequential[size_t(i)] = run_stream(s, inputs[size_t(i)], f.S, i % 2);
    dpmt_session_destroy(&s);
  }
  std::vector<dpmt_session*> sessions(kThreads);
  for (int i = 0; i < kThreads; ++i) sessions[size_t(i)] = make_session(f.model, 10, 10);
  std::vector<std::thread> threads;
  for (int i = 0; i < kThreads; ++i)
    threads.emplace_back([&, i] { concurrent[size_t(i)] = run_stream(sessions[size_t(i)], inputs[size_t(i)], f.S, i % 2 == 0); });
  for (auto& t : threads) t.join();
  for (int i = 0; i < kThreads; ++i) {
    ASSERT_EQ(sequential[size_t(i)].size(), concurrent[size_t(i)].size());
    EXPECT_EQ(0, std::memcmp(sequential[size_t(i)].data(), concurrent[size_t(i)].data(),
                             sequential[size_t(i)].size() * sizeof(float)))
        << "session " << i;
    dpmt_session_destroy(&sessions[size_t(i)]);
  }
}

TEST(Session, CallerProvidedMemory) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  dpmt_session_config cfg{10, 10, 1, DPMT_PRECISION_FP32, 0};
  size_t bytes = 0, align = 0;
  ASSERT_EQ(dpmt_session_memory_size(f.model, &cfg, &bytes, &align), DPMT_OK);
  ASSERT_GT(bytes, 0u);
  ASSERT_EQ(align, 64u);
  std::vector<uint8_t> arena(bytes + 2 * align, 0xab);
  uint8_t* base = arena.data() + (align - reinterpret_cast<uintptr_t>(arena.data()) % align);
  dpmt_session* s = nullptr;
  EXPECT_EQ(dpmt_session_create(f.model, &cfg, base, bytes - 1, &s), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_session_create(f.model, &cfg, base + 4, bytes, &s), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("aligned"), std::string::npos);
  ASSERT_EQ(dpmt_session_create(f.model, &cfg, base, bytes, &s), DPMT_OK) << dpmt_last_error();
  // The session lives in the arena (the handle is an opaque table entry, not its address):
  // create wrote into it, and nothing outside it.
  EXPECT_NE(std::count(base, base + bytes, uint8_t(0xab)), std::ptrdiff_t(bytes));
  EXPECT_EQ(std::count(base + bytes, arena.data() + arena.size(), uint8_t(0xab)),
            arena.data() + arena.size() - (base + bytes));
  // Memory that this live session occupies cannot host a second one.
  dpmt_session* twin = nullptr;
  EXPECT_EQ(dpmt_session_create(f.model, &cfg, base, bytes, &twin), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("overlaps"), std::string::npos) << dpmt_last_error();
  EXPECT_EQ(twin, nullptr);
  auto slices = make_slices(f.S, 12, 9);
  auto in_arena = run_stream(s, slices, f.S, true);
  dpmt_session* owned = make_session(f.model, 10, 10);
  auto self_alloc = run_stream(owned, slices, f.S, true);
  EXPECT_EQ(0, std::memcmp(in_arena.data(), self_alloc.data(), in_arena.size() * sizeof(float)));
  dpmt_session* stale = s;
  EXPECT_EQ(dpmt_session_destroy(&s), DPMT_OK);
  // The arena still exists, so a stale handle is detected rather than undefined.
  dpmt_result r{};
  EXPECT_EQ(dpmt_session_push_lost(stale, &r), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_session_destroy(&stale), DPMT_ERR_STATE);
  dpmt_session_destroy(&owned);
}

TEST(Session, CallsOutOfOrderReturnStatus) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  std::vector<float> px(size_t(f.S) * f.S, 1.f);
  dpmt_slice sl = as_slice(px, f.S, 2.f);
  dpmt_result r{};
  EXPECT_EQ(dpmt_session_push(nullptr, &sl, &r), DPMT_ERR_STATE);  // push before create
  EXPECT_EQ(dpmt_session_advance(nullptr), DPMT_ERR_STATE);
  EXPECT_EQ(dpmt_session_reset(nullptr), DPMT_ERR_STATE);
  dpmt_session* s = make_session(f.model, 10, 3);
  ASSERT_NE(s, nullptr);
  EXPECT_EQ(dpmt_session_destroy(&s), DPMT_OK);
  EXPECT_EQ(s, nullptr);
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_STATE);  // push after destroy
  EXPECT_EQ(dpmt_session_destroy(&s), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_session_config bad{-1, 3, 1, DPMT_PRECISION_FP32, 0};
  EXPECT_EQ(dpmt_session_create(f.model, &bad, nullptr, 0, &s), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("window"), std::string::npos);
  bad = {10, 5000, 1, DPMT_PRECISION_FP32, 0};
  EXPECT_EQ(dpmt_session_create(f.model, &bad, nullptr, 0, &s), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_session_create(nullptr, &bad, nullptr, 0, &s), DPMT_ERR_INVALID_ARGUMENT);
  s = make_session(f.model, 4, 3);
  std::vector<float> window(size_t(5) * f.S * f.S, 0.f), est(20), pred(12);
  EXPECT_EQ(dpmt_session_run_window(s, window.data(), 5, 3, est.data(), pred.data()), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_session_run_window(s, window.data(), 4, 4, est.data(), pred.data()), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_session_run_window(s, window.data(), 4, 3, est.data(), pred.data()), DPMT_OK);
  dpmt_session_destroy(&s);
}

TEST(Session, BadPixelsAndSizes) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  dpmt_session* s = make_session(f.model, 10, 2);
  std::vector<float> px(size_t(f.S) * f.S, 3.f);
  px[size_t(5) * f.S + 7] = NAN;
  dpmt_slice sl = as_slice(px, f.S, 2.f);
  dpmt_result r{};
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_BAD_INPUT);
  EXPECT_NE(std::string(dpmt_last_error()).find("pixel (5, 7) is not finite"), std::string::npos)
      << dpmt_last_error();
  px[size_t(5) * f.S + 7] = INFINITY;
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_BAD_INPUT);
  sl.size_a = 0;
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_INVALID_ARGUMENT);
  sl = as_slice(px, f.S, -1.f);
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_INVALID_ARGUMENT);
  sl.pixels = nullptr;
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_EQ(dpmt_session_push(s, nullptr, &r), DPMT_ERR_INVALID_ARGUMENT);
  // A pixel pointer that is not float-aligned is refused, not read (undefined behaviour).
  std::vector<unsigned char> bytes(px.size() * sizeof(float) + 8);
  sl = as_slice(px, f.S, 2.f);
  sl.pixels = reinterpret_cast<const float*>(bytes.data() + 1);
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("not aligned"), std::string::npos) << dpmt_last_error();
  sl = as_slice(px, f.S, 2.f);
  sl.size_a = DPMT_MAX_SLICE_SIZE + 1;
  EXPECT_EQ(dpmt_session_push(s, &sl, &r), DPMT_ERR_INVALID_ARGUMENT);
  // Rejected pushes leave the session untouched: the first good push is slice 0.
  px[size_t(5) * f.S + 7] = 1.f;
  sl = as_slice(px, f.S, 2.f);
  ASSERT_EQ(dpmt_session_push(s, &sl, &r), DPMT_OK);
  EXPECT_EQ(r.slice_index, 0);
  EXPECT_EQ(r.window_count, 1);
  dpmt_session_destroy(&s);
}

// Huge but finite intensities (near FLT_MAX) cannot be normalised in float: the resampling's sums
// overflow, or 1 / sd flushes to zero. Such a slice is refused with DPMT_ERR_BAD_INPUT (never a
// NaN or all-zero canvas with status OK), at canvas spacing and at finer spacing; a merely large
// one (1e30) still works and whitens like a small one.
TEST(Preprocess, HugeFinitePixelsAreRefusedNotGarbage) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  const int S = f.S;
  const float d = 128.f / S;
  std::vector<float> canvas(size_t(S) * S);
  for (int fine = 0; fine < 2; ++fine) {
    const int N = fine ? 2 * S : S;
    std::vector<float> px(size_t(N) * N);
    for (size_t i = 0; i < px.size(); ++i) px[i] = 3e38f * (i % 7 == 0 ? -1.f : 0.5f + 0.5f * float(i % 5) / 5.f);
    dpmt_slice sl = as_slice(px, N, fine ? d / 2 : d);
    int lost = -1;
    EXPECT_EQ(dpmt_model_preprocess(f.model, &sl, canvas.data(), &lost), DPMT_ERR_BAD_INPUT)
        << (fine ? "finer spacing" : "canvas spacing");
    EXPECT_NE(std::string(dpmt_last_error()).find("too large"), std::string::npos) << dpmt_last_error();
    for (float& v : px) v *= 1e30f / 3e38f;
    std::vector<float> small = px;
    for (float& v : small) v *= 1e-30f;
    std::vector<float> c_small(size_t(S) * S);
    ASSERT_EQ(dpmt_model_preprocess(f.model, &sl, canvas.data(), &lost), DPMT_OK) << dpmt_last_error();
    dpmt_slice ss = as_slice(small, N, fine ? d / 2 : d);
    ASSERT_EQ(dpmt_model_preprocess(f.model, &ss, c_small.data(), &lost), DPMT_OK);
    for (size_t i = 0; i < canvas.size(); ++i) ASSERT_NEAR(canvas[i], c_small[i], 1e-3f) << i;
  }
}

TEST(Preprocess, WhitenLostAndResample) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  const int S = f.S;
  const float d = 128.f / S;
  std::vector<float> canvas(size_t(S) * S);
  int lost = -1;
  // All zero: a lost slice, stays zero.
  std::vector<float> zero(size_t(S) * S, 0.f);
  dpmt_slice sl = as_slice(zero, S, d);
  ASSERT_EQ(dpmt_model_preprocess(f.model, &sl, canvas.data(), &lost), DPMT_OK);
  EXPECT_EQ(lost, 1);
  for (float v : canvas) ASSERT_EQ(v, 0.f);
  // Same geometry: whitened, mean 0, std 1.
  auto px = make_slices(S, 1, 4)[0];
  sl = as_slice(px, S, d);
  ASSERT_EQ(dpmt_model_preprocess(f.model, &sl, canvas.data(), &lost), DPMT_OK);
  EXPECT_EQ(lost, 0);
  double m = 0, q = 0;
  for (float v : canvas) m += v;
  m /= canvas.size();
  for (float v : canvas) q += (v - m) * (v - m);
  EXPECT_NEAR(m, 0.0, 1e-5);
  EXPECT_NEAR(std::sqrt(q / canvas.size()), 1.0, 1e-4);
  // Twice the resolution (2S x 2S at d/2), each canvas pixel's 2x2 block constant: the
  // bilinear sample at the canvas pixel centre is that constant, so the result is identical.
  std::vector<float> fine(size_t(4) * S * S);
  for (int a = 0; a < 2 * S; ++a)
    for (int b = 0; b < 2 * S; ++b) fine[size_t(a) * 2 * S + b] = px[size_t(a / 2) * S + b / 2];
  dpmt_slice fs{fine.data(), 2 * S, 2 * S, 2 * S, 1, d / 2, d / 2, nullptr, 0, 0, 0.f, 0.f};
  std::vector<float> canvas2(size_t(S) * S);
  ASSERT_EQ(dpmt_model_preprocess(f.model, &fs, canvas2.data(), &lost), DPMT_OK);
  for (size_t i = 0; i < canvas.size(); ++i) ASSERT_NEAR(canvas2[i], canvas[i], 1e-5f) << i;
  // Strides: the same slice stored transposed (a fastest) gives the same canvas.
  std::vector<float> tr(size_t(S) * S);
  for (int a = 0; a < S; ++a)
    for (int b = 0; b < S; ++b) tr[size_t(b) * S + a] = px[size_t(a) * S + b];
  dpmt_slice ts{tr.data(), S, S, 1, S, d, d, nullptr, 0, 0, 0.f, 0.f};
  ASSERT_EQ(dpmt_model_preprocess(f.model, &ts, canvas2.data(), &lost), DPMT_OK);
  EXPECT_EQ(0, std::memcmp(canvas.data(), canvas2.data(), canvas.size() * sizeof(float)));
}

TEST(Session, TwoThreadsBitIdenticalToOne) {
  for (const char* name : {"small", "paper"}) {
    Fixture f(name);
    ASSERT_NE(f.model, nullptr);
    auto slices = make_slices(f.S, 13, 21, {2});
    std::vector<float> out[2];
    for (int threads = 1; threads <= 2; ++threads) {
      dpmt_session_config cfg{10, 10, threads, DPMT_PRECISION_FP32, 0};
      dpmt_session* s = nullptr;
      ASSERT_EQ(dpmt_session_create(f.model, &cfg, nullptr, 0, &s), DPMT_OK) << dpmt_last_error();
      out[threads - 1] = run_stream(s, slices, f.S, threads == 2);
      dpmt_session_destroy(&s);
    }
    ASSERT_EQ(out[0].size(), out[1].size());
    EXPECT_EQ(0, std::memcmp(out[0].data(), out[1].data(), out[0].size() * sizeof(float))) << name;
  }
}

TEST(Session, ConcurrentTwoThreadSessions) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  auto slices = make_slices(f.S, 12, 33, {5});
  dpmt_session* ref = make_session(f.model, 10, 10);
  auto expected = run_stream(ref, slices, f.S, false);
  dpmt_session_destroy(&ref);
  std::vector<std::vector<float>> got(3);
  std::vector<std::thread> th;
  for (int i = 0; i < 3; ++i)
    th.emplace_back([&, i] {
      dpmt_session_config cfg{10, 10, 2, DPMT_PRECISION_FP32, 0};
      dpmt_session* s = nullptr;
      if (dpmt_session_create(f.model, &cfg, nullptr, 0, &s) != DPMT_OK) return;
      got[size_t(i)] = run_stream(s, slices, f.S, true);
      dpmt_session_destroy(&s);
    });
  for (auto& t : th) t.join();
  for (int i = 0; i < 3; ++i) {
    ASSERT_EQ(got[size_t(i)].size(), expected.size());
    EXPECT_EQ(0, std::memcmp(got[size_t(i)].data(), expected.data(), expected.size() * sizeof(float)));
  }
}

namespace {
// A reduced-precision session (bf16, or bf16-stored weights) on the paper configuration: the same
// bits with 1 and 2 threads, close to fp32 but not equal to it, and its run_window (batched last
// block and projection, 2 threads) equal to its pushes bit for bit.
void expect_precision_exact_and_close(Fixture& f, int precision, const char* name) {
  dpmt_session* s = nullptr;
  auto slices = make_slices(f.S, 12, 44, {3});
  std::vector<float> out[3];
  const int threads[3] = {1, 2, 1};
  const int prec[3] = {precision, precision, DPMT_PRECISION_FP32};
  for (int i = 0; i < 3; ++i) {
    dpmt_session_config cfg{10, 10, threads[i], prec[i], 0};
    ASSERT_EQ(dpmt_session_create(f.model, &cfg, nullptr, 0, &s), DPMT_OK) << dpmt_last_error();
    out[i] = run_stream(s, slices, f.S, i == 1);
    dpmt_session_destroy(&s);
  }
  EXPECT_EQ(0, std::memcmp(out[0].data(), out[1].data(), out[0].size() * sizeof(float)))
      << name << " with 2 threads differs from 1 thread";
  float worst = 0.f;
  for (size_t i = 0; i < out[0].size(); ++i) worst = std::max(worst, std::fabs(out[0][i] - out[2][i]));
  EXPECT_GT(worst, 0.f) << name << " gave exactly the fp32 results: it did not run";
  EXPECT_LT(worst, 0.5f) << name << " far from fp32 on the paper configuration";
  std::printf("paper config, random weights: max |%s - fp32| over all outputs %.4g\n", name, double(worst));
  dpmt_session_config c1{10, 10, 1, precision, 0}, c2{10, 10, 2, precision, 0};
  dpmt_session *st = nullptr, *fw = nullptr;
  ASSERT_EQ(dpmt_session_create(f.model, &c1, nullptr, 0, &st), DPMT_OK);
  ASSERT_EQ(dpmt_session_create(f.model, &c2, nullptr, 0, &fw), DPMT_OK);
  std::vector<float> window(size_t(10) * f.S * f.S);
  dpmt_result r{};
  for (int i = 0; i < 10; ++i) {
    dpmt_slice sl = as_slice(slices[size_t(i)], f.S, 128.f / f.S);
    ASSERT_EQ(dpmt_session_push(st, &sl, &r), DPMT_OK);
    int lost = 0;
    ASSERT_EQ(dpmt_model_preprocess(f.model, &sl, window.data() + size_t(i) * f.S * f.S, &lost), DPMT_OK);
  }
  std::vector<float> est(40), pred(40);
  ASSERT_EQ(dpmt_session_run_window(fw, window.data(), 10, 10, est.data(), pred.data()), DPMT_OK);
  EXPECT_EQ(0, std::memcmp(est.data(), r.estimates, 40 * sizeof(float))) << name << " run_window estimates differ";
  EXPECT_EQ(0, std::memcmp(pred.data(), r.predictions, 40 * sizeof(float))) << name << " run_window predictions differ";
  dpmt_session_destroy(&st);
  dpmt_session_destroy(&fw);
}
}  // namespace

TEST(Session, Bf16StreamingExactAndCloseToFp32) {
  Fixture f("paper");
  ASSERT_NE(f.model, nullptr);
  dpmt_model_info info{};
  dpmt_model_get_info(f.model, &info);
  dpmt_session_config bad{10, 10, 1, 7, 0};
  dpmt_session* s = nullptr;
  EXPECT_EQ(dpmt_session_create(f.model, &bad, nullptr, 0, &s), DPMT_ERR_INVALID_ARGUMENT);
  if (!info.bf16_available) {
    dpmt_session_config b{10, 10, 1, DPMT_PRECISION_BF16, 0};
    EXPECT_EQ(dpmt_session_create(f.model, &b, nullptr, 0, &s), DPMT_ERR_UNSUPPORTED);
    GTEST_SKIP() << "CPU has no AVX512-BF16: bf16 sessions are refused with DPMT_ERR_UNSUPPORTED";
  }
  expect_precision_exact_and_close(f, DPMT_PRECISION_BF16, "bf16");
}

// bf16-stored weights run on every CPU and instruction set.
TEST(Session, Bf16WeightsStreamingExactAndCloseToFp32) {
  Fixture f("paper");
  ASSERT_NE(f.model, nullptr);
  expect_precision_exact_and_close(f, DPMT_PRECISION_BF16_WEIGHTS, "bf16w");
}

// int8-stored weights (the decoder's; the encoder's bf16-stored) likewise.
TEST(Session, Int8WeightsStreamingExactAndCloseToFp32) {
  Fixture f("paper");
  ASSERT_NE(f.model, nullptr);
  expect_precision_exact_and_close(f, DPMT_PRECISION_INT8_WEIGHTS, "int8w");
}

// int8w differs from bf16w in the predictions alone: the encoder's matrices are bf16-stored in
// both, so every estimate is bit-identical, and the decoder's int8 rows change the predictions.
TEST(Session, Int8WeightsChangeOnlyTheDecoder) {
  Fixture f("paper");
  ASSERT_NE(f.model, nullptr);
  auto slices = make_slices(f.S, 12, 44, {3});
  dpmt_result r[2] = {};
  std::vector<float> est[2], pred[2];
  const int prec[2] = {DPMT_PRECISION_BF16_WEIGHTS, DPMT_PRECISION_INT8_WEIGHTS};
  for (int i = 0; i < 2; ++i) {
    dpmt_session_config cfg{10, 10, 1, prec[i], 0};
    dpmt_session* s = nullptr;
    ASSERT_EQ(dpmt_session_create(f.model, &cfg, nullptr, 0, &s), DPMT_OK) << dpmt_last_error();
    for (const auto& px : slices) {
      dpmt_slice sl = as_slice(px, f.S, 128.f / f.S);
      ASSERT_EQ(dpmt_session_push(s, &sl, &r[i]), DPMT_OK);
    }
    est[i].assign(r[i].estimates, r[i].estimates + 40);
    pred[i].assign(r[i].predictions, r[i].predictions + 40);
    dpmt_session_destroy(&s);
  }
  EXPECT_EQ(est[0], est[1]) << "int8w changed an estimate: the encoder's matrices are not bf16-stored";
  EXPECT_NE(pred[0], pred[1]) << "int8w gave bf16w's predictions: the decoder's int8 rows did not run";
}

#if defined(__x86_64__)
#include <immintrin.h>
TEST(Session, CallerFloatingPointModeRestored) {
  Fixture f;
  ASSERT_NE(f.model, nullptr);
  dpmt_session* s = make_session(f.model, 10, 3);
  const unsigned before = _mm_getcsr();
  dpmt_result r{};
  ASSERT_EQ(dpmt_session_push_lost(s, &r), DPMT_OK);
  ASSERT_EQ(dpmt_session_push_lost(s, &r), DPMT_OK);
  dpmt_session_advance(s);
  EXPECT_EQ(_mm_getcsr(), before) << "push must not leave flush-to-zero set on the host thread";
  dpmt_session_destroy(&s);
}
#endif

// Memory is a tested number: a session of the paper configuration (W 10, m 10) measured
// 1,625,600 bytes when this test was written; growing it past the budget must be a decision.
TEST(Session, MemoryBudget) {
  Fixture f("paper");
  ASSERT_NE(f.model, nullptr);
  size_t bytes[3] = {0, 0, 0};
  const dpmt_session_config cfgs[3] = {{10, 10, 1, DPMT_PRECISION_FP32, 0}, {10, 10, 2, DPMT_PRECISION_FP32, 0},
                                       {20, 10, 1, DPMT_PRECISION_FP32, 0}};
  for (int i = 0; i < 3; ++i) ASSERT_EQ(dpmt_session_memory_size(f.model, &cfgs[i], &bytes[i], nullptr), DPMT_OK);
  // 2.25 MB since the direct kernels (zero-padded inputs for blocks 2-5, block 1's phase images,
  // wide output rows), 3.3 MB with run_window's batch of the last block (up to 10 slices), 3.43 MB
  // with a Winograd scratch per thread (transformed inputs of 32 tiles: 135 KB for block 4's 64
  // channels, and the products of one panel, 16 KB).
  EXPECT_LE(bytes[0], size_t(3500000)) << "session arena grew";
  EXPECT_GT(bytes[0], size_t(1000000)) << "suspiciously small: buffers missing from the plan?";
  // Pixel-tile blocks keep a per-thread im2col tile and Winograd blocks a per-thread scratch.
  EXPECT_GE(bytes[1], bytes[0]);
  // Ten more slices in the window add their features and input projections, 10 * (512 + 2048)
  // floats, plus their estimates (a few hundred bytes with alignment).
  const size_t per_slices = size_t(10) * (512 + 2048) * sizeof(float);
  EXPECT_GE(bytes[2] - bytes[0], per_slices);
  EXPECT_LE(bytes[2] - bytes[0], per_slices + 1024);
}

// The model's centring decides what a push needs; a mismatch is an error with a message, and
// a slice whose mask is empty is a lost slice.
TEST(Session, CentringContract) {
  dpmt_model* mm = load_test_model("small_mask");
  dpmt_model* mb = load_test_model("small");
  ASSERT_NE(mm, nullptr);
  ASSERT_NE(mb, nullptr);
  dpmt_model_info info{};
  ASSERT_EQ(dpmt_model_get_info(mm, &info), DPMT_OK);
  EXPECT_EQ(info.centring, DPMT_CENTRING_SLICE_MASK);
  EXPECT_EQ(info.decoder_residual, 1);
  ASSERT_EQ(dpmt_model_get_info(mb, &info), DPMT_OK);
  EXPECT_EQ(info.centring, DPMT_CENTRING_BRAIN_CENTRE);
  EXPECT_EQ(info.decoder_residual, 0);
  const int S = 64;
  std::vector<float> px(size_t(S) * S, 5.f), canvas(size_t(S) * S);
  std::vector<uint8_t> mask(size_t(S) * S, 0);
  int lost = -1;
  dpmt_slice sl{px.data(), S, S, S, 1, 2.f, 2.f, nullptr, 0, 0, 0.f, 0.f};
  EXPECT_EQ(dpmt_model_preprocess(mm, &sl, canvas.data(), &lost), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("needs its mask"), std::string::npos) << dpmt_last_error();
  sl.mask = mask.data();
  EXPECT_EQ(dpmt_model_preprocess(mb, &sl, canvas.data(), &lost), DPMT_ERR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(dpmt_last_error()).find("not a mask"), std::string::npos) << dpmt_last_error();
  ASSERT_EQ(dpmt_model_preprocess(mm, &sl, canvas.data(), &lost), DPMT_OK);  // empty mask
  EXPECT_EQ(lost, 1);
  for (int a = 20; a < 40; ++a)
    for (int b = 10; b < 30; ++b) mask[size_t(a) * S + b] = 1, px[size_t(a) * S + b] = float(a + b);
  ASSERT_EQ(dpmt_model_preprocess(mm, &sl, canvas.data(), &lost), DPMT_OK);
  EXPECT_EQ(lost, 0);
  // centred on the mask: the square's centroid (a 29.5, b 19.5) lands at the canvas centre, so
  // the canvas pixels that differ from the corner (outside the mask) are centred there
  double sa = 0, sb = 0, n = 0;
  for (int a = 0; a < S; ++a)
    for (int b = 0; b < S; ++b)
      if (canvas[size_t(a) * S + b] != canvas[0]) sa += a, sb += b, ++n;
  ASSERT_GT(n, 0);
  EXPECT_NEAR(sa / n, 31.5, 0.6);
  EXPECT_NEAR(sb / n, 31.5, 0.6);
  // a brain-centre model with a non-finite centre offset
  sl.mask = nullptr;
  sl.centre_a_mm = std::nanf("");
  EXPECT_EQ(dpmt_model_preprocess(mb, &sl, canvas.data(), &lost), DPMT_ERR_INVALID_ARGUMENT);
  dpmt_model_destroy(&mm);
  dpmt_model_destroy(&mb);
}
