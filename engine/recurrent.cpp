// SPDX-License-Identifier: Apache-2.0
// The recurrent part: the encoder LSTM step, the pose heads, the prefix of the next window and
// the free-running decoder. Matrix-vector products go through Product (fp32 or bf16).
#include <algorithm>
#include <cmath>
#include <cstring>

#include "engine/session.h"

namespace dpmt::engine {

namespace {

constexpr float kPi = 3.14159265358979323846f;

Product fp32(const float* W, int cols, const float* x, const float* bias) { return Product{W, nullptr, cols, x, nullptr, bias}; }

}  // namespace

Product Session::product(const std::vector<uint32_t>& Wb, const std::vector<uint16_t>& Wh, const float* W, int cols,
                         const float* x, const float* bias) const {
  const bool b16 = plan.bf16 && !Wb.empty();
  if (b16) model->ops->bf16_convert_x(x, cols, xb);
  return Product{W, b16 ? Wb.data() : nullptr, cols, x, xb, bias, w16(Wh)};
}

void Session::multiply(const Product& p, float* y, int rows) const {
  parallel_macs(int64_t(rows) * p.cols, rows, [&](int r0, int r1, int) { p.rows(*model->ops, y, r0, r1); });
}

void Session::lstm_step(const LstmW& L, const float* base, float* h, float* c, const float* rec) {
  const Model& m = *model;
  const int H = L.hidden;
  Product hh{};  // with rec the product is known already: no pass over W_hh, no bf16 conversion of h
  if (!rec) hh = product(L.w_hh_bf16, L.w_hh_w16, L.w_hh.data(), H, h, base);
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

void Session::encoder_step(int slot, float* h, float* c, const float* rec) {
  lstm_step(model->encoder, xproj + size_t(slot) * 4 * model->hidden(), h, c, rec);
}

void Session::heads(const HeadsW& w, const float* h, float* out) const {
  const Model& m = *model;
  const int H = m.hidden();
  if (w.split) {
    // Both hidden layers in one pass, each thread applying tanh to its own rows.
    const Product hid = product(w.hidden_w_bf16, w.hidden_w_w16, w.hidden_w.data(), H, h, w.hidden_b.data());
    parallel_macs(int64_t(2) * H * H, (2 * H + 15) / 16, [&](int u0, int u1, int) {
      const int r0 = u0 * 16, r1 = std::min(2 * H, u1 * 16);
      hid.rows(*m.ops, head_tmp, r0, r1);
      m.ops->tanh(head_tmp + r0, r1 - r0);
    });
  }
  head_outputs(w, h, out);
}

void Session::head_outputs(const HeadsW& w, const float* h, float* out) const {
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

void Session::advance_prefix() {
  if (prefix_ready && rec_ready) return;
  const LstmW& E = model->encoder;
  const int H = E.hidden;
  const int k = prefix_length();
  // The zero state's recurrent product W_hh 0 is zero: the first step of a prefix, and the
  // step after an empty one (the first slice after create or reset), need no pass over W_hh.
  std::memset(prefix_rec, 0, 4 * size_t(H) * sizeof(float));
  if (!prefix_ready) {
    // The next window's prefix, encoded again from zero state as in training.
    std::memset(prefix_h, 0, size_t(H) * sizeof(float));
    std::memset(prefix_c, 0, size_t(H) * sizeof(float));
    for (int i = 0; i < k; ++i) {
      const int64_t t = pushed - k + i;
      encoder_step(slot_of(t), prefix_h, prefix_c, i == 0 ? prefix_rec : nullptr);
      heads(model->enc_heads, prefix_h, prefix_est + size_t(i) * DPMT_POSE_SIZE);
    }
    prefix_ready = true;
  }
  // The recurrent half of the next push's encoder step depends on the prefix alone.
  if (k > 0) {  // else the prefix is empty: zero state
    const Product hh = product(E.w_hh_bf16, E.w_hh_w16, E.w_hh.data(), H, prefix_h, nullptr);
    parallel_macs(int64_t(4) * H * H, (4 * H + 15) / 16, [&](int u0, int u1, int) {
      hh.rows(*model->ops, prefix_rec, u0 * 16, std::min(4 * H, u1 * 16));
    });
  }
  rec_ready = true;
}

void Session::decode(int horizon) {
  const Model& m = *model;
  const LstmW& L = m.decoder;
  const HeadsW& hw = m.dec_heads;
  const int H = m.hidden(), in = L.input;
  std::memcpy(dec_h, enc_h, size_t(H) * sizeof(float));
  std::memcpy(dec_c, enc_c, size_t(H) * sizeof(float));
  const float* x = est + size_t(window_count() - 1) * DPMT_POSE_SIZE;
  // Pass k multiplies h_k by the recurrent matrix (the gates of step k, for k < horizon) and by
  // the heads' hidden layers (prediction k, for k > 0) in one sweep over both matrices, since
  // both read the same h. Each thread keeps the same rows from pass to pass (SpinPool shares)
  // and walks them in the opposite direction every other pass, so a pass starts with the rows
  // the previous one left in that core's L2 (about 1 MB of its 3 MB in the paper
  // configuration). The results do not depend on the order.
  const int G = 4 * H, HR = hw.split ? 2 * H : 0;
  for (int k = 0; k <= horizon; ++k) {
    const int g_rows = k < horizon ? G : 0, h_rows = k > 0 ? HR : 0, rows = g_rows + h_rows;
    if (rows > 0) {
      // Both matrices multiply dec_h: one bf16 conversion serves the pass.
      const bool b16g = g_rows > 0 && plan.bf16 && !L.w_hh_bf16.empty();
      const bool b16h = h_rows > 0 && plan.bf16 && !hw.hidden_w_bf16.empty();
      if (b16g || b16h) m.ops->bf16_convert_x(dec_h, H, xb);
      const Product gate_p{L.w_hh.data(), b16g ? L.w_hh_bf16.data() : nullptr, H, dec_h, xb, nullptr,
                           w16(L.w_hh_w16)};
      const Product head_p{hw.hidden_w.data(), b16h ? hw.hidden_w_bf16.data() : nullptr, H, dec_h, xb,
                           hw.hidden_b.data(), w16(hw.hidden_w_w16)};
      const bool reverse = (k & 1) != 0;
      const int items = (rows + 15) / 16;
      const int64_t macs = int64_t(rows) * H;
      const int T = pool && macs >= kParallelMacs ? pool->threads() : 1;
      auto sweep = [&](int i0, int i1, int) {
        if (reverse) SpinPool::mirror_in_share(items, T, &i0, &i1);
        const int r0 = i0 * 16, r1 = std::min(rows, i1 * 16);
        auto gate_part = [&] {
          if (r0 < g_rows)
            gate_p.rows(*m.ops, gates, r0, std::min(r1, g_rows), reverse);
        };
        auto head_part = [&] {
          if (r1 <= g_rows) return;
          const int q0 = std::max(r0, g_rows) - g_rows, q1 = r1 - g_rows;
          head_p.rows(*m.ops, head_tmp, q0, q1, reverse);
          m.ops->tanh(head_tmp + q0, q1 - q0);
        };
        if (reverse) {
          head_part();
          gate_part();
        } else {
          gate_part();
          head_part();
        }
      };
      parallel_macs(macs, items, sweep);
    }
    if (k > 0) {
      float* y = pred + size_t(k - 1) * DPMT_POSE_SIZE;
      head_outputs(hw, dec_h, y);
      if (m.decoder_residual)  // the heads give the increment from the decoder's input
        for (int j = 0; j < DPMT_POSE_SIZE; ++j) y[j] = x[j] + y[j];
      x = y;
    }
    if (k == horizon) break;
    // Step k: gates += W_ih x + b, then the pointwise update. A few thousand operations, so on
    // this thread: handing them to the pool took longer than they do (BM_Decoder/10, bench/README.md).
    m.ops->lstm_input_add(G, in, L.w_ih_t.data(), L.bias.data(), x, gates, 0, G);
    m.ops->lstm_pointwise(H, H, gates, L.gate, dec_c, h_next);
    std::memcpy(dec_h, h_next, size_t(H) * sizeof(float));
  }
}

}  // namespace dpmt::engine
