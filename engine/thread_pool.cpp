#include "engine/thread_pool.h"

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define DPMT_PAUSE() _mm_pause()
#else
#define DPMT_PAUSE() ((void)0)
#endif

namespace dpmt::engine {

#if defined(__x86_64__) || defined(__i386__)
FlushDenormals::FlushDenormals() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | 0x8040u); }  // FTZ | DAZ
FlushDenormals::~FlushDenormals() { _mm_setcsr(saved_); }
#else
FlushDenormals::FlushDenormals() : saved_(0) {}
FlushDenormals::~FlushDenormals() {}
#endif

SpinPool::SpinPool(int threads) : threads_(threads < 1 ? 1 : threads), slots_(size_t(threads_ - 1)) {
  for (int i = 0; i + 1 < threads_; ++i) workers_.emplace_back([this, i] { worker(i); });
}

SpinPool::~SpinPool() {
  stop_.store(true, std::memory_order_release);
  for (auto& w : workers_) w.join();
}

void SpinPool::worker(int index) {
  FlushDenormals ftz;
  Slot& s = slots_[size_t(index)];
  uint64_t seen = 0;
  for (;;) {
    uint64_t g;
    while ((g = s.go.load(std::memory_order_acquire)) == seen) {
      if (stop_.load(std::memory_order_relaxed)) return;
      DPMT_PAUSE();
    }
    seen = g;
    if (s.begin < s.end) fn_(ctx_, s.begin, s.end, index + 1);
    s.done.store(g, std::memory_order_release);
  }
}

void SpinPool::run(Fn fn, const void* ctx, int n) {
  if (threads_ == 1 || n < 2) {
    if (n > 0) fn(ctx, 0, n, 0);
    return;
  }
  fn_ = fn;
  ctx_ = ctx;
  const uint64_t g = ++generation_;
  const int T = threads_;
  for (int w = 1; w < T; ++w) {
    Slot& s = slots_[size_t(w - 1)];
    s.begin = int(int64_t(n) * w / T);
    s.end = int(int64_t(n) * (w + 1) / T);
    s.go.store(g, std::memory_order_release);  // publishes fn_, ctx_, begin, end
  }
  const int end0 = int(int64_t(n) / T);
  if (end0 > 0) fn(ctx, 0, end0, 0);
  for (int w = 1; w < T; ++w) {
    Slot& s = slots_[size_t(w - 1)];
    while (s.done.load(std::memory_order_acquire) != g) DPMT_PAUSE();
  }
}

}  // namespace dpmt::engine
