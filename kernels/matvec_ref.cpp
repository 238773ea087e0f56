// SPDX-License-Identifier: Apache-2.0
// Matrix-vector product, reference (matvec_avx512*.cpp optimised).
// Plain scalar reference: slow on purpose, the ground truth for the optimised kernels, and what
// runs where no vector instruction set does (or with DPMT_ISA=reference, DPMT_KERNELS=reference).
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

void matvec_f32_ref(const float* W, int cols, const float* x, const float* bias, float* y,
                    int row_begin, int row_end) {
  for (int r = row_begin; r < row_end; ++r) {
    const float* w = W + static_cast<size_t>(r) * cols;
    float acc = 0.f;
    for (int c = 0; c < cols; ++c) acc += w[c] * x[c];
    y[r] = acc + (bias ? bias[r] : 0.f);
  }
}

void matvec_bf16_ref(const float* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                     int row_end) {
  for (int r = row_begin; r < row_end; ++r) {
    const float* w = W + static_cast<size_t>(r) * cols;
    float acc = 0.f;
    for (int c = 0; c < cols; ++c) acc += round_to_bf16(w[c]) * round_to_bf16(x[c]);
    y[r] = acc + (bias ? bias[r] : 0.f);
  }
}

void matvec_w16_ref(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                    int row_end) {
  for (int r = row_begin; r < row_end; ++r) {
    const uint16_t* w = W + static_cast<size_t>(r) * cols;
    float acc = 0.f;
    for (int c = 0; c < cols; ++c) {
      const uint32_t u = uint32_t(w[c]) << 16;
      float wf;
      std::memcpy(&wf, &u, 4);
      acc += wf * x[c];
    }
    y[r] = acc + (bias ? bias[r] : 0.f);
  }
}

float matvec_w8_quantize_x(const float* x, int cols, int16_t* xq) {
  const int padded = (cols + 31) / 32 * 32;
  float m = 0.f;
  bool finite = true;
  for (int c = 0; c < cols; ++c) {
    if (!std::isfinite(x[c])) finite = false;
    else m = std::max(m, std::fabs(x[c]));
  }
  if (!finite || !(m >= std::numeric_limits<float>::min())) {  // zero, or denormal: as zero
    std::fill(xq, xq + padded, int16_t(0));
    return finite ? 0.f : std::numeric_limits<float>::quiet_NaN();
  }
  const int X = matvec_w8_x_range(cols);
  const float inv = float(X) / m;
  for (int c = 0; c < cols; ++c) {
    const long q = std::lrint(x[c] * inv);  // nearest, ties to even (the default rounding mode)
    xq[c] = int16_t(std::min<long>(X, std::max<long>(-X, q)));
  }
  std::fill(xq + cols, xq + padded, int16_t(0));
  return m / float(X);
}

void matvec_w8_ref(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                   int row_begin, int row_end) {
  if (matvec_w8_too_wide(cols, y, row_begin, row_end)) return;
  int16_t xq[kMatvecW8MaxCols + 32];
  const float sx = matvec_w8_quantize_x(x, cols, xq);
  for (int r = row_begin; r < row_end; ++r) {
    const int8_t* w = W + static_cast<size_t>(r) * cols;
    int32_t acc = 0;  // exact: |acc| <= 127 X cols < 2^31 (matvec_w8_x_range)
    for (int c = 0; c < cols; ++c) acc += int32_t(w[c]) * xq[c];
    y[r] = float(acc) * sx * scale[r] + (bias ? bias[r] : 0.f);
  }
}

}  // namespace dpmt::kernels
