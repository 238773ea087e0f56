// The machine's own latency jitter, measured beside the engine: a fixed amount of pure
// arithmetic (no memory traffic, no allocation, no system call) split over the engine's spin
// pool the way a push is, repeated as often as the engine's pushes and timed the same way.
// Every repetition does exactly the same work, so whatever spread its times show (p99 / p50,
// the maximum) comes from the machine: the guest scheduler or the hypervisor taking a core
// away, interrupts, frequency changes. That is the floor under the engine's own spread on
// this machine, and it is what the jitter targets are compared against.
#include <algorithm>
#include <chrono>
#include <cstdint>
#include <vector>

#include "engine/thread_pool.h"

namespace dpmt_bench {

namespace {

using Clock = std::chrono::steady_clock;

// Regions per repetition and items per region: about as many pool hand-offs as a push makes
// (six conv blocks, the encoder step and heads, two per decoder step), each split into items
// that the pool shares out and steals.
constexpr int kRegions = 24;
constexpr int kItems = 8;

struct ProbeCtx {
  int64_t iters;   // multiply-adds per item, one dependent chain
  double* out;     // one slot per item, so the work cannot be optimised away
};

// A dependent chain: each step needs the one before, so the time is latency-bound and the
// same on every run (no caches, no memory, no branches that depend on data).
double chain(int64_t iters, double x) {
  for (int64_t i = 0; i < iters; ++i) x = x * 0.999999999 + 1e-9;
  return x;
}

void run_items(const void* c, int begin, int end, int /*thread*/) {
  const auto* ctx = static_cast<const ProbeCtx*>(c);
  for (int i = begin; i < end; ++i) ctx->out[i] = chain(ctx->iters, 1.0 + i);
}

double one_rep(dpmt::engine::SpinPool* pool, ProbeCtx* ctx) {
  auto t0 = Clock::now();
  for (int r = 0; r < kRegions; ++r) {
    if (pool) pool->run(run_items, ctx, kItems);
    else run_items(ctx, 0, kItems, 0);
  }
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

}  // namespace

// Times `reps` repetitions on `threads` threads, each calibrated to take about target_ms.
std::vector<double> jitter_probe(int threads, double target_ms, int reps) {
  std::vector<double> slots(kItems);
  ProbeCtx ctx{1000, slots.data()};
  dpmt::engine::SpinPool* pool = threads > 1 ? new dpmt::engine::SpinPool(threads) : nullptr;
  // Calibrate twice: a first guess from a short run, then a correction at the real size.
  for (int pass = 0; pass < 2; ++pass) {
    std::vector<double> t;
    for (int i = 0; i < 21; ++i) t.push_back(one_rep(pool, &ctx));
    const double scale = target_ms / std::max(1e-6, median(t));
    ctx.iters = std::max<int64_t>(1, int64_t(double(ctx.iters) * scale));
  }
  std::vector<double> times;
  times.reserve(size_t(reps));
  for (int i = 0; i < reps; ++i) times.push_back(one_rep(pool, &ctx));
  delete pool;
  return times;
}

}  // namespace dpmt_bench
