// SPDX-License-Identifier: Apache-2.0
// The machine's own latency spread, measured beside the engine: a synthetic push of fixed work
// split over a spin pool the way a push is. Each repetition reads as many weight bytes as a push,
// from a working set as large as the model's weights: a buffer of all but one decoder step's
// worth, read once (the convolutions, the input projection, the estimation heads), then a
// buffer of one decoder step's matrices read once per decoder step, split over the threads as
// the decoder splits its rows. The rest of the engine's p50 is filled with a dependent chain of
// arithmetic. No allocation, no system call, no
// data-dependent branch: every repetition does exactly the same, so whatever spread its times
// show (p99 / p50, the maximum) comes from the machine: the scheduler or the hypervisor taking
// a core away, interrupts, a neighbour's use of the shared caches and memory. That is the floor
// under the engine's own spread on this machine, and what the jitter targets are read against.
#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdlib>
#include <vector>

#include "engine/thread_pool.h"

namespace dpmt_bench {

float read_sum(const float* p, size_t n);

namespace {

using Clock = std::chrono::steady_clock;

constexpr int kItems = 16;  // per region, shared out and stolen by the pool

struct ProbeCtx {
  const float* buf;  // the buffer being read, n floats (a multiple of 64 * kItems)
  size_t n;
  int64_t iters;     // multiply-adds per arithmetic item, one dependent chain
  float* out;        // one slot per item, so the work cannot be optimised away
};

double chain(int64_t iters, double x) {
  for (int64_t i = 0; i < iters; ++i) x = x * 0.999999999 + 1e-9;
  return x;
}

void read_items(const void* c, int begin, int end, int) {
  const auto* ctx = static_cast<const ProbeCtx*>(c);
  const size_t per = ctx->n / kItems;
  for (int i = begin; i < end; ++i) ctx->out[i] += read_sum(ctx->buf + size_t(i) * per, per);
}

void arith_items(const void* c, int begin, int end, int) {
  const auto* ctx = static_cast<const ProbeCtx*>(c);
  for (int i = begin; i < end; ++i) ctx->out[i] += float(chain(ctx->iters, 1.0 + i));
}

void run(dpmt::engine::SpinPool* pool, dpmt::engine::SpinPool::Fn fn, ProbeCtx* ctx) {
  if (pool) pool->run(fn, ctx, kItems);
  else fn(ctx, 0, kItems, 0);
}

struct Buffers {
  const float* once;
  size_t once_n;
  const float* step;
  size_t step_n;
  int passes;
};

// One repetition: the once-buffer, then `passes` reads of the step buffer, each read followed
// by an arithmetic region (a pass and a hand-off per decoder step, roughly).
double one_rep(dpmt::engine::SpinPool* pool, ProbeCtx* ctx, const Buffers& b) {
  auto t0 = Clock::now();
  for (int r = -1; r < b.passes; ++r) {
    ctx->buf = r < 0 ? b.once : b.step;
    ctx->n = r < 0 ? b.once_n : b.step_n;
    if (ctx->n) run(pool, read_items, ctx);
    run(pool, arith_items, ctx);
  }
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

float* filled(size_t n) {
  float* p = static_cast<float*>(std::aligned_alloc(64, std::max<size_t>(n, 16) * sizeof(float)));
  for (size_t i = 0; i < n; ++i) p[i] = 1e-3f * float(i % 97);
  return p;
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

}  // namespace

// Times `reps` repetitions on `threads` threads, each reading `once_bytes` once and then
// `step_bytes` `passes` times, calibrated to take about target_ms in all; *read_ms gets the
// median time of the reads alone (with the hand-offs, no arithmetic).
std::vector<double> jitter_probe(int threads, double target_ms, int reps, size_t once_bytes, size_t step_bytes,
                                 int passes, double* read_ms_out) {
  const size_t unit = 64 * kItems;
  Buffers b{};
  b.once_n = once_bytes / sizeof(float) / unit * unit;
  b.step_n = std::max(unit, step_bytes / sizeof(float) / unit * unit);
  b.passes = std::max(1, passes);
  float* once = filled(b.once_n);
  float* step = filled(b.step_n);
  b.once = once;
  b.step = step;
  std::vector<float> slots(kItems, 0.f);
  ProbeCtx ctx{step, b.step_n, 1, slots.data()};
  dpmt::engine::SpinPool* pool = threads > 1 ? new dpmt::engine::SpinPool(threads) : nullptr;
  // The reads alone, then the chain length that fills the rest (twice: a guess, a correction).
  std::vector<double> t;
  for (int i = 0; i < 21; ++i) t.push_back(one_rep(pool, &ctx, b));
  const double read_ms = median(t);
  *read_ms_out = read_ms;
  ctx.iters = 1000;
  for (int pass = 0; pass < 2; ++pass) {
    t.clear();
    for (int i = 0; i < 21; ++i) t.push_back(one_rep(pool, &ctx, b));
    const double arith_ms = std::max(1e-3, median(t) - read_ms);
    const double want = std::max(0.0, target_ms - read_ms);
    ctx.iters = std::max<int64_t>(1, int64_t(double(ctx.iters) * want / arith_ms));
  }
  std::vector<double> times;
  times.reserve(size_t(reps));
  for (int i = 0; i < reps; ++i) times.push_back(one_rep(pool, &ctx, b));
  delete pool;
  std::free(once);
  std::free(step);
  return times;
}

}  // namespace dpmt_bench
