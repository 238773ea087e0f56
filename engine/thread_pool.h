// SPDX-License-Identifier: Apache-2.0
// A spin-waiting pool for splitting one push across cores. Workers are started at session
// create and spin on an atomic generation counter, so dispatching work on the push path takes
// no lock and makes no system call. The price: each worker keeps one core busy while the
// session exists (opt-in with threads > 1).
#pragma once

#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

namespace dpmt::engine {

class SpinPool {
 public:
  using Fn = void (*)(const void* ctx, int begin, int end, int thread);

  explicit SpinPool(int threads);  // threads - 1 workers; the caller is thread 0
  ~SpinPool();
  SpinPool(const SpinPool&) = delete;
  SpinPool& operator=(const SpinPool&) = delete;

  int threads() const { return threads_; }

  // Runs fn over [0, n) and returns when every item is done. Each thread starts on its own
  // contiguous share, taken in a few chunks; a thread that runs out takes the chunks another
  // has not started yet (from the front of that share). So a core that is slowed down or
  // preempted (a shared VM) hands its remaining work to the other instead of making it wait.
  // Which thread runs an item depends on timing; callers must make an item's result independent
  // of the thread and of how [0, n) was cut (every caller here writes disjoint outputs and keeps
  // per-thread scratch local to one call), so results stay bit-identical from run to run.
  // n must be below 2^20.
  void run(Fn fn, const void* ctx, int n);

  template <typename F>
  void parallel_for(int n, const F& f) {
    run([](const void* c, int b, int e, int t) { (*static_cast<const F*>(c))(b, e, t); }, &f, n);
  }

  // First item of thread t's share of n items (t == threads gives n).
  static int share_begin(int n, int t, int threads) { return int(int64_t(n) * t / threads); }

  // Mirrors the range [*begin, *end) of n items inside the share (of `threads`) that it starts
  // in, or inside [0, n) when it runs past that share's end (a region run in one piece): a
  // caller that walks its items backwards every other region with the mirrored ranges keeps
  // each thread on the items of its own share (the decoder's alternating sweeps).
  static void mirror_in_share(int n, int threads, int* begin, int* end) {
    int t = 0;
    while (t + 1 < threads && share_begin(n, t + 1, threads) <= *begin) ++t;
    int b = share_begin(n, t, threads), e = share_begin(n, t + 1, threads);
    if (*end > e) b = 0, e = n;
    const int j0 = b + e - *end;
    *end = b + e - *begin;
    *begin = j0;
  }

  static constexpr int kChunksPerShare = 4;
  static constexpr int kMaxItems = 1 << 20;

 private:
  // A share's unclaimed items, packed so one compare-and-swap claims a chunk: the generation
  // (24 bits) that the range belongs to, the next unclaimed item and the share's end (20 bits
  // each). A thread that wakes after its region finished sees a newer or exhausted range and
  // claims nothing.
  struct alignas(64) Share {
    std::atomic<uint64_t> range{0};
    std::atomic<int> grain{1};  // chunk size of the current region
  };
  // Claims up to one chunk of share s for generation g; false when it is exhausted.
  bool claim(Share& s, uint32_t g, int* begin, int* end);
  // Claims and runs chunks, own share first, then the others'; returns the items it ran.
  int work(uint32_t g, int thread);
  void worker(int thread);

  int threads_;
  std::vector<Share> shares_;  // one per thread, the caller's first
  std::vector<std::thread> workers_;
  alignas(64) std::atomic<uint32_t> generation_{0};
  std::atomic<bool> stop_{false};
  alignas(64) std::atomic<int> completed_{0};  // items finished in the current region
  Fn fn_ = nullptr;
  const void* ctx_ = nullptr;
};

}  // namespace dpmt::engine
