// SPDX-License-Identifier: Apache-2.0
// The arithmetic the phases share (engine/session.h, Compute): the products in the session's
// precision, an LSTM step and the pose heads. Matrix-vector products go through Product (fp32
// bf16, or fp32 arithmetic on bf16- or int8-stored weights).
#include <algorithm>
#include <cmath>
#include <cstring>

#include "engine/session.h"

namespace dpmt::engine {

namespace {

constexpr float kPi = 3.14159265358979323846f;

Product fp32(const float* W, int cols, const float* x, const float* bias) {
  return Product{Product::Form::fp32, W, nullptr, cols, x, nullptr, bias};
}

}  // namespace

Product Compute::stored(const StoredForms& s, const float* W, int cols, const float* x, const float* bias) const {
  using F = Product::Form;
  const int precision = plan->precision;
  if (precision == DPMT_PRECISION_BF16 && !s.bf16.empty()) return Product{F::bf16, s.bf16.data(), nullptr, cols, x, xb, bias};
  if (precision == DPMT_PRECISION_INT8_WEIGHTS && !s.w8.empty())
    return Product{F::w8, s.w8.data(), s.w8_scale.data(), cols, x, nullptr, bias};
  if ((precision == DPMT_PRECISION_BF16_WEIGHTS || precision == DPMT_PRECISION_INT8_WEIGHTS) && !s.w16.empty())
    return Product{F::w16, s.w16.data(), nullptr, cols, x, nullptr, bias};
  return fp32(W, cols, x, bias);
}

Product Compute::product(const StoredForms& s, const float* W, int cols, const float* x, const float* bias) const {
  const Product p = stored(s, W, cols, x, bias);
  if (p.form == Product::Form::bf16) model->ops->bf16_convert_x(x, cols, xb);
  return p;
}

void Compute::multiply(const Product& p, float* y, int rows) const {
  parallel_macs(int64_t(rows) * p.cols, rows, [&](int r0, int r1, int) { p.rows(*model->ops, y, r0, r1); });
}

void Compute::lstm_step(const LstmW& L, const float* base, float* h, float* c, const float* rec) const {
  const Model& m = *model;
  const int H = L.hidden;
  Product hh{};  // with rec the product is known already: no pass over W_hh, no bf16 conversion of h
  if (!rec) hh = product(L.w_hh_s, L.w_hh.data(), H, h, base);
  auto run = [&](int u0, int u1, int) {
    const int j0 = u0 * 16, j1 = std::min(H, u1 * 16);
    for (int g = 0; g < 4; ++g) {
      const int r0 = g * H + j0, r1 = g * H + j1;
      if (rec) {  // the kernel's dot product + bias, with the dot product from before
        for (int r = r0; r < r1; ++r) gates[r] = rec[r] + base[r];
      } else {
        hh.rows(*m.ops, gates, r0, r1);
      }
    }
    m.ops->lstm_pointwise(j1 - j0, H, gates + j0, L.gate, c + j0, h_next + j0);
  };
  if (rec)  // 4H additions and H pointwise updates: less than a hand-off to the pool costs
    run(0, (H + 15) / 16, 0);
  else
    parallel_macs(int64_t(4) * H * H, (H + 15) / 16, run);
  std::memcpy(h, h_next, size_t(H) * sizeof(float));
}

void Compute::heads(const HeadsW& w, const float* h, float* out) const {
  const Model& m = *model;
  const int H = m.hidden();
  if (w.split) {
    // Both hidden layers in one pass, each thread applying tanh to its own rows.
    const Product hid = product(w.hidden_w_s, w.hidden_w.data(), H, h, w.hidden_b.data());
    parallel_macs(int64_t(2) * H * H, (2 * H + 15) / 16, [&](int u0, int u1, int) {
      const int r0 = u0 * 16, r1 = std::min(2 * H, u1 * 16);
      hid.rows(*m.ops, head_tmp, r0, r1);
      m.ops->tanh(head_tmp + r0, r1 - r0);
    });
  }
  head_outputs(w, h, out);
}

void Compute::head_outputs(const HeadsW& w, const float* h, float* out) const {
  const int H = model->hidden();
  if (w.split) {
    multiply(fp32(w.xy_w.data(), H, head_tmp, w.xy_b.data()), out, 2);
    multiply(fp32(w.z_w.data(), H, head_tmp + H, w.z_b.data()), out + 2, 1);
  } else {
    multiply(fp32(w.rot_w.data(), H, h, w.rot_b.data()), out, 3);
  }
  for (int j = 0; j < 3; ++j) out[j] = kPi * std::tanh(out[j]);
  multiply(fp32(w.pos_w.data(), H, h, w.pos_b.data()), out + 3, 1);
  if (w.z_relu) out[3] = out[3] > 0.f ? out[3] : 0.f;
}

}  // namespace dpmt::engine
