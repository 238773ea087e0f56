// SPDX-License-Identifier: Apache-2.0
// Slice preprocessing, reference (preprocess_avx512.cpp optimised).
// Plain scalar reference: slow on purpose, the ground truth for the optimised kernels, and what
// runs where no vector instruction set does (or with DPMT_ISA=reference, DPMT_KERNELS=reference).
#include <algorithm>
#include <cmath>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

long slice_copy_check_f32_ref(const float* src, int rows, int cols, long row_stride, float* dst, bool* all_zero) {
  bool zero = true;
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c) {
      const float v = src[r * row_stride + c];
      if (!std::isfinite(v)) {
        *all_zero = false;
        return long(r) * cols + c;
      }
      zero = zero && v == 0.f;
      dst[size_t(r) * cols + c] = v;
    }
  *all_zero = zero;
  return -1;
}

namespace {
double combine8(const double (&ps)[8]) {
  return ((ps[0] + ps[1]) + (ps[2] + ps[3])) + ((ps[4] + ps[5]) + (ps[6] + ps[7]));
}
}  // namespace

void mean_sd_f64_ref(const float* x, size_t n, double* mean, double* sd) {
  double ps[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  size_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int k = 0; k < 8; ++k) ps[k] += x[i + size_t(k)];
  for (; i < n; ++i) ps[0] += x[i];
  const double m = combine8(ps) / double(n);
  for (double& v : ps) v = 0.0;
  for (i = 0; i + 8 <= n; i += 8)
    for (int k = 0; k < 8; ++k) {
      const double d = double(x[i + size_t(k)]) - m;
      ps[k] += d * d;
    }
  for (; i < n; ++i) ps[0] += (double(x[i]) - m) * (double(x[i]) - m);
  *mean = m;
  *sd = std::sqrt(combine8(ps) / double(n));
}

void whiten_f32_ref(float* x, size_t n, float mean, float inv) {
  for (size_t i = 0; i < n; ++i) x[i] = (x[i] - mean) * inv;
}

}  // namespace dpmt::kernels
