// SPDX-License-Identifier: Apache-2.0
// Phase 3, the decoder (engine/session.h, Decoder): the free-running LSTM decoder and its heads,
// each prediction fed back as the next step's input.
#include <algorithm>
#include <cstring>

#include "engine/session.h"

namespace dpmt::engine {

void Decoder::decode(const float* h, const float* c, const float* x0, int horizon) {
  const Model& m = *model;
  const LstmW& L = m.decoder;
  const HeadsW& hw = m.dec_heads;
  const int H = m.hidden(), in = L.input;
  std::memcpy(dec_h, h, size_t(H) * sizeof(float));
  std::memcpy(dec_c, c, size_t(H) * sizeof(float));
  const float* x = x0;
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
      const Product gate_p = stored(L.w_hh_s, L.w_hh.data(), H, dec_h, nullptr);
      const Product head_p = stored(hw.hidden_w_s, hw.hidden_w.data(), H, dec_h, hw.hidden_b.data());
      const auto bf16 = Product::Form::bf16;
      if ((g_rows > 0 && gate_p.form == bf16) || (h_rows > 0 && head_p.form == bf16)) m.ops->bf16_convert_x(dec_h, H, xb);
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
