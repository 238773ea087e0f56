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

// Flush-to-zero and denormals-are-zero for the scope of one engine call, so denormal
// activations never take the slow microcode path (a latency spike); the caller's floating-point
// mode is restored on exit. Worker threads run with it permanently.
class FlushDenormals {
 public:
  FlushDenormals();
  ~FlushDenormals();
  FlushDenormals(const FlushDenormals&) = delete;
  FlushDenormals& operator=(const FlushDenormals&) = delete;

 private:
  unsigned saved_;
};

class SpinPool {
 public:
  using Fn = void (*)(const void* ctx, int begin, int end, int thread);

  explicit SpinPool(int threads);  // threads - 1 workers; the caller is thread 0
  ~SpinPool();
  SpinPool(const SpinPool&) = delete;
  SpinPool& operator=(const SpinPool&) = delete;

  int threads() const { return threads_; }

  // Splits [0, n) into `threads` contiguous chunks (the same split every time, so results do
  // not depend on timing) and runs fn on each; returns when all are done.
  void run(Fn fn, const void* ctx, int n);

  template <typename F>
  void parallel_for(int n, const F& f) {
    run([](const void* c, int b, int e, int t) { (*static_cast<const F*>(c))(b, e, t); }, &f, n);
  }

 private:
  struct alignas(64) Slot {
    std::atomic<uint64_t> go{0};
    std::atomic<uint64_t> done{0};
    int begin = 0, end = 0;
  };
  void worker(int index);

  int threads_;
  std::vector<Slot> slots_;  // one per worker
  std::vector<std::thread> workers_;
  std::atomic<bool> stop_{false};
  Fn fn_ = nullptr;
  const void* ctx_ = nullptr;
  uint64_t generation_ = 0;
};

}  // namespace dpmt::engine
