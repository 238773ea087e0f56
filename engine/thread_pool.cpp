// SPDX-License-Identifier: Apache-2.0
#include "engine/thread_pool.h"

#include "engine/fp_mode.h"

#include <stdexcept>
#include <string>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define DPMT_PAUSE() _mm_pause()
#else
#define DPMT_PAUSE() ((void)0)
#endif

namespace dpmt::engine {

namespace {
constexpr uint32_t kGenMask = (1u << 24) - 1;
constexpr uint64_t kItemMask = (1u << 20) - 1;
uint64_t pack(uint32_t g, int next, int end) {
  return (uint64_t(g & kGenMask) << 40) | (uint64_t(next) << 20) | uint64_t(end);
}
}  // namespace

SpinPool::SpinPool(int threads) : threads_(threads < 1 ? 1 : threads), shares_(size_t(threads_)) {
  workers_.reserve(size_t(threads_));
  for (int i = 1; i < threads_; ++i) {
    try {
      workers_.emplace_back([this, i] { worker(i); });
    } catch (const std::exception& e) {
      // The workers already started must be stopped and joined here: a joinable std::thread
      // destroyed by the unwinding would call std::terminate and abort the host.
      stop_.store(true, std::memory_order_release);
      for (auto& w : workers_) w.join();
      throw std::runtime_error("cannot start worker thread " + std::to_string(i) + " of " +
                               std::to_string(threads_ - 1) + " (" + e.what() +
                               "; fewer threads, or more memory or processes for this host)");
    }
  }
}

SpinPool::~SpinPool() {
  stop_.store(true, std::memory_order_release);
  for (auto& w : workers_) w.join();
}

bool SpinPool::claim(Share& s, uint32_t g, int* begin, int* end) {
  uint64_t v = s.range.load(std::memory_order_acquire);
  for (;;) {
    if (uint32_t(v >> 40) != (g & kGenMask)) return false;  // another region's range
    const int next = int((v >> 20) & kItemMask), stop = int(v & kItemMask);
    if (next >= stop) return false;
    const int grain = s.grain.load(std::memory_order_relaxed);  // a stale value fails the CAS below
    const int to = next + grain < stop ? next + grain : stop;
    if (s.range.compare_exchange_weak(v, pack(g, to, stop), std::memory_order_acq_rel,
                                      std::memory_order_acquire)) {
      *begin = next;
      *end = to;
      return true;
    }
  }
}

int SpinPool::work(uint32_t g, int thread) {
  int done = 0, b = 0, e = 0;
  for (int k = 0; k < threads_; ++k) {
    Share& s = shares_[size_t((thread + k) % threads_)];
    while (claim(s, g, &b, &e)) {
      // fn_ and ctx_ were written before the range was published, and cannot change before
      // this chunk is counted as completed.
      fn_(ctx_, b, e, thread);
      done += e - b;
    }
  }
  return done;
}

void SpinPool::worker(int thread) {
  FpModeGuard fp_mode;
  uint32_t seen = 0;
  for (;;) {
    uint32_t g;
    while ((g = generation_.load(std::memory_order_acquire)) == seen) {
      if (stop_.load(std::memory_order_relaxed)) return;
      DPMT_PAUSE();
    }
    seen = g;
    const int done = work(g, thread);
    if (done > 0) completed_.fetch_add(done, std::memory_order_acq_rel);
  }
}

void SpinPool::run(Fn fn, const void* ctx, int n) {
  if (threads_ == 1 || n < 2 || n >= kMaxItems) {  // (no caller comes near kMaxItems)
    if (n > 0) fn(ctx, 0, n, 0);
    return;
  }
  fn_ = fn;
  ctx_ = ctx;
  const uint32_t g = generation_.load(std::memory_order_relaxed) + 1;
  const int T = threads_;
  completed_.store(0, std::memory_order_relaxed);
  for (int t = 0; t < T; ++t) {
    const int b = share_begin(n, t, T), e = share_begin(n, t + 1, T);
    Share& s = shares_[size_t(t)];
    const int grain = (e - b + kChunksPerShare - 1) / kChunksPerShare;
    s.grain.store(grain < 1 ? 1 : grain, std::memory_order_relaxed);
    s.range.store(pack(g, b, e), std::memory_order_release);
  }
  generation_.store(g, std::memory_order_release);  // wakes the workers
  const int mine = work(g, 0);
  completed_.fetch_add(mine, std::memory_order_acq_rel);
  while (completed_.load(std::memory_order_acquire) != n) DPMT_PAUSE();
}

}  // namespace dpmt::engine
