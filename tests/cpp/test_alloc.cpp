// SPDX-License-Identifier: Apache-2.0
// No heap allocation on the push path (nor in advance / run_window), measured by counting
// every allocation in the process while the calls run.
#include <gtest/gtest.h>

#include <vector>

#include "alloc_counter.h"
#include "test_helpers.h"

TEST(AllocCounter, CountsAllocations) {
  alloc_counter::start();
  std::vector<int>* v = new std::vector<int>(100);
  void* p = std::malloc(10);
  asm volatile("" : : "g"(v), "g"(p) : "memory");  // keep the compiler from eliding them
  const long n = alloc_counter::stop();
  delete v;
  std::free(p);
  EXPECT_GE(n, 3);  // the test can fail: the counter sees allocations
}

TEST(NoAllocation, PushAdvanceRunWindow) {
  // paper-<mode>: the paper configuration in a reduced precision
  for (const char* name : {"small", "small_corrected", "paper", "paper-bf16", "paper-bf16w", "paper-int8w"}) {
    const std::string n = name;
    const bool bf16 = n == "paper-bf16";
    const int precision = bf16 ? DPMT_PRECISION_BF16
                          : n == "paper-bf16w" ? DPMT_PRECISION_BF16_WEIGHTS
                          : n == "paper-int8w" ? DPMT_PRECISION_INT8_WEIGHTS
                                               : DPMT_PRECISION_FP32;
    dpmt_model* m = load_test_model(n.rfind("paper", 0) == 0 ? "paper" : name);
    ASSERT_NE(m, nullptr);
    dpmt_model_info info{};
    dpmt_model_get_info(m, &info);
    const int S = info.input_size;
    if (bf16 && !info.bf16_available) {
      dpmt_model_destroy(&m);
      continue;
    }
    dpmt_session_config cfg{10, 10, 1, precision, 0};
    size_t bytes = 0, align = 0;
    ASSERT_EQ(dpmt_session_memory_size(m, &cfg, &bytes, &align), DPMT_OK);
    std::vector<float> px(size_t(S) * S), window(size_t(10) * S * S, 0.5f), est(40), pred(40);
    for (size_t i = 0; i < px.size(); ++i) px[i] = float(i % 97);
    dpmt_slice sl{px.data(), S, S, S, 1, 128.f / S, 128.f / S, nullptr, 0, 0, 0.f, 0.f};
    std::vector<float> coarse(size_t(S / 2) * (S / 2), 7.f);
    dpmt_slice other{coarse.data(), S / 2, S / 2, S / 2, 1, 256.f / S, 256.f / S, nullptr, 0, 0, 0.f, 0.f};  // resampled
    for (int caller_memory = 0; caller_memory < 2; ++caller_memory) {
      void* arena = caller_memory ? std::aligned_alloc(align, bytes) : nullptr;
      dpmt_session* s = nullptr;
      ASSERT_EQ(dpmt_session_create(m, &cfg, arena, arena ? bytes : 0, &s), DPMT_OK);
      dpmt_result r{};
      long total = 0;
      for (int t = 0; t < 25; ++t) {
        alloc_counter::start();
        dpmt_status st = (t % 7 == 3) ? dpmt_session_push_lost(s, &r)
                         : (t % 5 == 1) ? dpmt_session_push(s, &other, &r)
                                        : dpmt_session_push(s, &sl, &r);
        if (t % 2) dpmt_session_advance(s);
        total += alloc_counter::stop();
        ASSERT_EQ(st, DPMT_OK) << dpmt_last_error();
      }
      alloc_counter::start();
      ASSERT_EQ(dpmt_session_run_window(s, window.data(), 10, 10, est.data(), pred.data()), DPMT_OK);
      dpmt_session_reset(s);
      total += alloc_counter::stop();
      EXPECT_EQ(total, 0) << name << ": allocations during push/advance/run_window";
      dpmt_session_destroy(&s);
      std::free(arena);
    }
    dpmt_model_destroy(&m);
  }
}

// No system calls on the push path: a child process enters seccomp strict mode (only read,
// write, exit and sigreturn allowed; anything else kills it with SIGKILL) and then pushes.
// A lock that had to wait (futex), an allocation that maps memory (mmap/brk), a clock read
// through a syscall or file I/O would all kill the child.
#include <sys/prctl.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <linux/seccomp.h>
#include <unistd.h>

// Runs `body` in a forked child under seccomp strict mode and checks that it exited 0: a
// system call kills the child, `body` returning false (a failed call) makes it exit 1.
template <typename Body>
void expect_no_system_calls(Body body) {
  // qemu-user (scripts/cross-test.sh sets DPMT_UNDER_EMULATOR) does not emulate seccomp: the
  // emulator itself makes system calls for the emulated program, so strict mode cannot hold.
  if (getenv("DPMT_UNDER_EMULATOR")) GTEST_SKIP() << "seccomp strict mode cannot run under user-mode emulation";
  const pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {
    if (prctl(PR_SET_SECCOMP, SECCOMP_MODE_STRICT) != 0) syscall(SYS_exit, 3);
    const bool ok = body();
    // DPMT_PROVE_SECCOMP=1 makes one deliberate system call: the test must then fail.
    if (getenv("DPMT_PROVE_SECCOMP")) (void)getpid();
    syscall(SYS_exit, ok ? 0 : 1);  // exit_group (std::exit) is not allowed in strict mode
  }
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  EXPECT_TRUE(WIFEXITED(status)) << "the child was killed (signal " << (WIFSIGNALED(status) ? WTERMSIG(status) : 0)
                                 << "): push or advance made a system call";
  if (WIFEXITED(status)) {
    EXPECT_EQ(WEXITSTATUS(status), 0) << "3 = seccomp unavailable, 1 = push failed";
  }
}

TEST(NoSystemCalls, PushUnderSeccompStrict) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_session_config cfg{10, 10, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK);
  std::vector<float> px(64 * 64);
  for (size_t i = 0; i < px.size(); ++i) px[i] = float(i % 31);
  dpmt_slice sl{px.data(), 64, 64, 64, 1, 2.f, 2.f, nullptr, 0, 0, 0.f, 0.f};
  std::vector<float> coarse(32 * 32, 3.f);
  dpmt_slice other{coarse.data(), 32, 32, 32, 1, 4.f, 4.f, nullptr, 0, 0, 0.f, 0.f};
  expect_no_system_calls([&] {
    dpmt_result r{};
    for (int t = 0; t < 30; ++t) {
      dpmt_status st = (t % 4 == 0) ? dpmt_session_push(s, &other, &r)
                       : (t % 5 == 0) ? dpmt_session_push_lost(s, &r)
                                      : dpmt_session_push(s, &sl, &r);
      if (st != DPMT_OK) return false;
      if (t % 2) dpmt_session_advance(s);
    }
    return true;
  });
  dpmt_session_destroy(&s);
  dpmt_model_destroy(&m);
}

// A mask-centred model's push (mask centroid, masking, box-prefiltered resampling of a finer
// slice) allocates nothing and makes no system call either.
TEST(NoAllocation, MaskedPushOfAFineSlice) {
  dpmt_model* m = load_test_model("small_mask");
  ASSERT_NE(m, nullptr);
  dpmt_session_config cfg{10, 10, 1, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  ASSERT_EQ(dpmt_session_create(m, &cfg, nullptr, 0, &s), DPMT_OK);
  const int N = 256;  // 0.5 mm pixels: 4 x 4 samples per canvas pixel
  std::vector<float> px(size_t(N) * N);
  std::vector<uint8_t> mask(size_t(N) * N);
  for (int a = 0; a < N; ++a)
    for (int b = 0; b < N; ++b) {
      const float u = (a - 140) * 0.5f, v = (b - 120) * 0.5f;
      mask[size_t(a) * N + b] = u * u + v * v < 40.f * 40.f;
      px[size_t(a) * N + b] = float((a * 7 + b * 3) % 53);
    }
  dpmt_slice sl{px.data(), N, N, N, 1, 0.5f, 0.5f, mask.data(), 0, 0, 0.f, 0.f};
  dpmt_result r{};
  long total = 0;
  for (int t = 0; t < 12; ++t) {
    alloc_counter::start();
    const dpmt_status st = dpmt_session_push(s, &sl, &r);
    dpmt_session_advance(s);
    total += alloc_counter::stop();
    ASSERT_EQ(st, DPMT_OK) << dpmt_last_error();
  }
  EXPECT_EQ(total, 0);
  expect_no_system_calls([&] {
    for (int t = 0; t < 5; ++t)
      if (dpmt_session_push(s, &sl, &r) != DPMT_OK) return false;
    return true;
  });
  dpmt_session_destroy(&s);
  dpmt_model_destroy(&m);
}

// The steering loop (dpmt_tracker_next_plane, dpmt_tracker_push, lost slices included) allocates
// nothing after create.
TEST(NoAllocation, TrackerPushAndNextPlane) {
  dpmt_model* m = load_test_model("small");
  ASSERT_NE(m, nullptr);
  dpmt_model_info info{};
  dpmt_model_get_info(m, &info);
  const int S = info.input_size;
  dpmt_tracker_config cfg = dpmt_tracker_default_config();
  cfg.gate_deg = 0.f;  // steer every slice: the prescription runs too
  cfg.persistence = 1;
  dpmt_tracker* tr = nullptr;
  ASSERT_EQ(dpmt_tracker_create(m, &cfg, &tr), DPMT_OK) << dpmt_last_error();
  std::vector<float> px(size_t(S) * S);
  for (size_t i = 0; i < px.size(); ++i) px[i] = float(i % 89);
  const dpmt_slice sl{px.data(), S, S, S, 1, 128.f / S, 128.f / S, nullptr, 0, 0, 0.f, 0.f};
  long total = 0;
  int steered_count = 0;
  for (int t = 0; t < 24; ++t) {
    const dpmt_slice_frame planned{{0.0, 5.0 * t, 0.0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    dpmt_slice_frame excite{};
    int steered = 0;
    dpmt_tracker_result r{};
    alloc_counter::start();
    const dpmt_status a = t ? dpmt_tracker_next_plane(tr, &planned, &excite, &steered) : DPMT_OK;
    const dpmt_status b = dpmt_tracker_push(tr, t == 5 ? nullptr : &sl, t ? &excite : &planned, &r);
    total += alloc_counter::stop();
    ASSERT_EQ(a, DPMT_OK) << dpmt_last_error();
    ASSERT_EQ(b, DPMT_OK) << dpmt_last_error();
    steered_count += steered;
  }
  EXPECT_EQ(total, 0) << "allocations in 24 steered tracker pushes";
  EXPECT_GT(steered_count, 0) << "the test must exercise the prescription";
  EXPECT_EQ(dpmt_tracker_destroy(&tr), DPMT_OK);
  EXPECT_EQ(dpmt_model_destroy(&m), DPMT_OK);
}
