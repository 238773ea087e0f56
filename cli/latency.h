// SPDX-License-Identifier: Apache-2.0
// Latency percentiles of the tracking loop's timed calls.
#pragma once
#include <algorithm>
#include <cmath>
#include <vector>

namespace dpmt::cli {

struct Latency {
  double p50 = 0, p99 = 0, max = 0, mean = 0;
};

// Nearest-rank percentiles, the maximum and the mean of `ms` (all 0 when empty).
inline Latency latency(std::vector<double> ms) {
  Latency l;
  if (ms.empty()) return l;
  std::sort(ms.begin(), ms.end());
  auto rank = [&](double p) {
    const size_t k = size_t(std::ceil(p * double(ms.size())));
    return ms[std::min(ms.size(), std::max<size_t>(k, 1)) - 1];
  };
  l.p50 = rank(0.50);
  l.p99 = rank(0.99);
  l.max = ms.back();
  double sum = 0;
  for (double v : ms) sum += v;
  l.mean = sum / double(ms.size());
  return l;
}

}  // namespace dpmt::cli
