// SPDX-License-Identifier: Apache-2.0
// LSTM pointwise update, the few-input term and tanh, reference (lstm_avx512.cpp optimised).
// Plain scalar reference: slow on purpose, the ground truth for the optimised kernels, and what
// runs where no vector instruction set does (or with DPMT_ISA=reference, DPMT_KERNELS=reference).
#include <algorithm>
#include <cmath>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

static inline float gate_fn(float v, Gate g) {
  if (g == Gate::hard_sigmoid) return std::min(1.f, std::max(0.f, 0.2f * v + 0.5f));
  return 1.f / (1.f + std::exp(-v));
}

void lstm_input_add_f32_ref(int rows, int in, const float* w_t, const float* bias, const float* x, float* gates,
                            int r0, int r1) {
  for (int r = r0; r < r1; ++r) {
    float acc = bias[r];
    for (int i = 0; i < in; ++i) {
      const float p = w_t[size_t(i) * rows + r] * x[i];
      acc = acc + p;
    }
    gates[r] = gates[r] + acc;
  }
}

void lstm_pointwise_f32_ref(int n, int stride, const float* gates, Gate gate, float* c, float* h) {
  const float* gi = gates;
  const float* gf = gates + stride;
  const float* gg = gates + 2 * stride;
  const float* go = gates + 3 * stride;
  for (int j = 0; j < n; ++j) {
    const float i = gate_fn(gi[j], gate);
    const float f = gate_fn(gf[j], gate);
    const float g = std::tanh(gg[j]);
    const float o = gate_fn(go[j], gate);
    c[j] = f * c[j] + i * g;
    h[j] = o * std::tanh(c[j]);
  }
}

void tanh_f32_ref(float* x, int n) {
  for (int i = 0; i < n; ++i) x[i] = std::tanh(x[i]);
}

}  // namespace dpmt::kernels
