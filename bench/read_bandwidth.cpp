// SPDX-License-Identifier: Apache-2.0
// Read bandwidth of this machine for a working set of a given size per thread: each thread
// sums its own buffer (64-byte aligned, AVX-512 loads) over and over. Used by dpmt_latency for
// the memory term of the roofline: the LSTM and head matrices are read once per step, so their
// time is bounded by this rate, not by the FLOP peak.
#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdlib>
#include <thread>
#include <vector>

namespace dpmt_bench {

namespace {
__attribute__((target("avx512f"))) float sum_avx512(const float* p, size_t n) {
  __m512 a = _mm512_setzero_ps(), b = a, c = a, d = a;
  for (size_t i = 0; i + 64 <= n; i += 64) {
    a = _mm512_add_ps(a, _mm512_load_ps(p + i));
    b = _mm512_add_ps(b, _mm512_load_ps(p + i + 16));
    c = _mm512_add_ps(c, _mm512_load_ps(p + i + 32));
    d = _mm512_add_ps(d, _mm512_load_ps(p + i + 48));
  }
  alignas(64) float lanes[16];
  _mm512_store_ps(lanes, _mm512_add_ps(_mm512_add_ps(a, b), _mm512_add_ps(c, d)));
  float s = 0.f;
  for (float v : lanes) s += v;
  return s;
}

float sum_plain(const float* p, size_t n) {
  float s[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  for (size_t i = 0; i + 8 <= n; i += 8)
    for (int k = 0; k < 8; ++k) s[k] += p[i + size_t(k)];
  return s[0] + s[1] + s[2] + s[3] + s[4] + s[5] + s[6] + s[7];
}
}  // namespace

float read_sum(const float* p, size_t n) {  // n a multiple of 64, p 64-byte aligned
  static const bool avx = __builtin_cpu_supports("avx512f");
  return avx ? sum_avx512(p, n) : sum_plain(p, n);
}

// Total GB/s over `threads` threads, median of several rounds of ~20 ms each.
double read_gbps(size_t bytes_per_thread, int threads) {
  const size_t n = std::max<size_t>(bytes_per_thread / sizeof(float) / 64 * 64, 64);
  const int reps = int(std::max<size_t>(1, size_t(20e6) / (n * sizeof(float))));
  std::vector<double> rates;
  std::atomic<float> sink{0.f};
  for (int round = 0; round < 7; ++round) {
    std::vector<double> secs(static_cast<size_t>(threads), 0.0);
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t)
      pool.emplace_back([&, t] {
        float* buf = static_cast<float*>(std::aligned_alloc(64, n * sizeof(float)));
        for (size_t i = 0; i < n; ++i) buf[i] = 1.f;
        float s = read_sum(buf, n);  // warm the caches
        const auto t0 = std::chrono::steady_clock::now();
        for (int r = 0; r < reps; ++r) s += read_sum(buf, n);
        secs[size_t(t)] = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
        sink.store(s);
        std::free(buf);
      });
    for (auto& th : pool) th.join();
    double total = 0;
    for (double s : secs) total += double(n * sizeof(float)) * reps / s / 1e9;
    rates.push_back(total);
  }
  std::sort(rates.begin(), rates.end());
  return rates[rates.size() / 2];
}

}  // namespace dpmt_bench
