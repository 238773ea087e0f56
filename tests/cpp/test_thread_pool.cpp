// SPDX-License-Identifier: Apache-2.0
// The spin pool: every item of every region runs exactly once, whatever the timing, and a
// thread that stalls inside its share has the rest of that share taken by the others.
#include <gtest/gtest.h>

#include <cstdlib>

#include <atomic>
#include <vector>

#include "engine/thread_pool.h"

namespace {

using dpmt::engine::SpinPool;

TEST(SpinPool, EveryItemExactlyOnce) {
  for (int threads : {2, 3, 4}) {
    SpinPool pool(threads);
    std::vector<std::atomic<int>> hits(400);
    for (int region = 0; region < 2000; ++region) {
      const int n = (region * 37) % 400;
      for (int i = 0; i < n; ++i) hits[size_t(i)].store(0);
      std::atomic<int> bad_thread{0};
      pool.parallel_for(n, [&](int b, int e, int t) {
        if (t < 0 || t >= threads || b < 0 || e > n || b >= e) bad_thread.fetch_add(1);
        for (int i = b; i < e; ++i) hits[size_t(i)].fetch_add(1);
      });
      ASSERT_EQ(bad_thread.load(), 0) << "bad range or thread index, region " << region;
      for (int i = 0; i < n; ++i)
        ASSERT_EQ(hits[size_t(i)].load(), 1) << "item " << i << " of " << n << ", region " << region
                                             << ", " << threads << " threads";
    }
  }
}

TEST(SpinPool, StalledThreadsShareIsTakenOver) {
  SpinPool pool(2);
  const int n = 64;  // shares of 32, chunks of 8
  for (int region = 0; region < 50; ++region) {
    std::atomic<int> by_caller{0};
    std::atomic<bool> worker_held{false};
    pool.parallel_for(n, [&](int b, int e, int t) {
      if (t == 0) {
        by_caller.fetch_add(e - b);
        return;
      }
      // The worker stalls in its first chunk until the caller has run every other item, which
      // it can only do by taking the worker's unstarted chunks.
      if (!worker_held.exchange(true))
        while (by_caller.load() < n - (e - b)) {
        }
    });
    // Either the worker held one chunk (the caller ran all the others), or it woke too late
    // to claim anything (the caller ran everything). In both cases the caller took work from
    // the worker's share.
    const int chunk = (n / 2) / SpinPool::kChunksPerShare;
    EXPECT_GE(by_caller.load(), n - chunk) << "region " << region;
  }
}

TEST(SpinPool, SingleThreadAndTinyRegionsRunInline) {
  SpinPool pool(1);
  int calls = 0, first = -1, last = -1, thread = -1;
  pool.parallel_for(10, [&](int b, int e, int t) {
    ++calls;
    first = b;
    last = e;
    thread = t;
  });
  EXPECT_EQ(calls, 1);
  EXPECT_EQ(first, 0);
  EXPECT_EQ(last, 10);
  EXPECT_EQ(thread, 0);
}



// A worker thread that cannot start (here: no address space left for its stack) is an error the
// caller gets back, with the workers already started stopped and joined: never std::terminate.
// In a forked child, so the address-space limit stays there.
#include "address_space_limit.h"

#include <cstdio>
#include <stdexcept>

TEST(SpinPool, AThreadThatCannotStartIsAnErrorNotAnAbort) {
#ifdef DPMT_UNDER_SANITIZER
  GTEST_SKIP() << "an address-space limit breaks the sanitizer runtime's own mappings";
#endif
  // qemu-user (scripts/cross-test.sh sets DPMT_UNDER_EMULATOR) maps the guest's memory itself: a
  // guest address-space limit does not make a thread's stack mapping fail there
  if (std::getenv("DPMT_UNDER_EMULATOR")) GTEST_SKIP() << "RLIMIT_AS does not bind threads under user-mode emulation";
  // room for a few 8 MB thread stacks, not for 64
  const int status = run_with_address_space_slack(40, [] {
    try {
      SpinPool pool(64);
      return 3;  // every thread started: the limit did not bite
    } catch (const std::runtime_error& e) {
      return std::string(e.what()).find("worker thread") != std::string::npos ? 0 : 2;
    } catch (...) {
      return 2;
    }
  });
  ASSERT_TRUE(WIFEXITED(status)) << "the child died of signal " << (WIFSIGNALED(status) ? WTERMSIG(status) : 0)
                                 << " (std::terminate aborts with SIGABRT)";
  EXPECT_EQ(WEXITSTATUS(status), 0) << "2 = another error than a runtime_error naming the worker thread, "
                                       "3 = the limit let every thread start, 4 = set-up failed";
}

}  // namespace
