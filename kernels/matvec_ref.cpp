// SPDX-License-Identifier: Apache-2.0
// Matrix-vector product, reference (matvec_avx512*.cpp optimised).
// Plain scalar reference: slow on purpose, the ground truth for the optimised kernels, and what
// runs where no vector instruction set does (or with DPMT_ISA=reference, DPMT_KERNELS=reference).
#include <algorithm>
#include <cmath>
#include <cstring>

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

void matvec_w8_ref(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                   int row_begin, int row_end) {
  for (int r = row_begin; r < row_end; ++r) {
    const int8_t* w = W + static_cast<size_t>(r) * cols;
    float acc = 0.f;
    for (int c = 0; c < cols; ++c) acc += float(w[c]) * x[c];
    acc *= scale[r];
    y[r] = acc + (bias ? bias[r] : 0.f);
  }
}

}  // namespace dpmt::kernels
