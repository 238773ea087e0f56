// SPDX-License-Identifier: Apache-2.0
// Phase 2, the encoder window (engine/session.h, EncoderWindow): the ring of the last W slices,
// the prefix the next window shares (its state and flags), the encoder step and heads of a
// push, and the cached encoding of a lost slice.
#include <algorithm>
#include <cstring>

#include "engine/session.h"

namespace dpmt::engine {

void EncoderWindow::reset() {
  pushed = 0;
  last_lost = -1;
  prefix_ready = true;  // the empty prefix: zero state
  rec_ready = false;
  const size_t H = size_t(model->hidden());
  std::memset(prefix_h, 0, H * sizeof(float));
  std::memset(prefix_c, 0, H * sizeof(float));
}

bool EncoderWindow::place_lost() {
  if (!lost_cached) return false;
  // An all-zero slice always encodes the same: computed once (at create), copied since.
  const int slot = next_slot();
  std::memcpy(features_of(slot), lost_features, size_t(model->feature_size) * sizeof(float));
  std::memcpy(xproj_of(slot), lost_xproj, 4 * size_t(model->hidden()) * sizeof(float));
  return true;
}

void EncoderWindow::keep_lost() {
  const int slot = next_slot();
  std::memcpy(lost_features, features_of(slot), size_t(model->feature_size) * sizeof(float));
  std::memcpy(lost_xproj, xproj_of(slot), 4 * size_t(model->hidden()) * sizeof(float));
  lost_cached = true;
}

void EncoderWindow::encoder_step(int slot, float* h, float* c, const float* rec) const {
  lstm_step(model->encoder, xproj_of(slot), h, c, rec);
}

int EncoderWindow::push() {
  const int H = model->hidden();
  const int k = prefix_length();
  const int slot = next_slot();
  // The prefix (a no-op when the host advanced it between slices; the new slice's slot is not
  // one of the prefix's), then the encoder step and heads of the new slice.
  advance_prefix();
  std::memcpy(enc_h, prefix_h, size_t(H) * sizeof(float));
  std::memcpy(enc_c, prefix_c, size_t(H) * sizeof(float));
  encoder_step(slot, enc_h, enc_c, prefix_rec);
  std::memcpy(est, prefix_est, size_t(k) * DPMT_POSE_SIZE * sizeof(float));
  heads(model->enc_heads, enc_h, est + size_t(k) * DPMT_POSE_SIZE);
  ++pushed;
  if (pushed < window()) {
    // The window is not full yet: the next window extends this one, so its prefix is the
    // state just computed.
    std::memcpy(prefix_h, enc_h, size_t(H) * sizeof(float));
    std::memcpy(prefix_c, enc_c, size_t(H) * sizeof(float));
    std::memcpy(prefix_est, est, size_t(k + 1) * DPMT_POSE_SIZE * sizeof(float));
    prefix_ready = true;
  } else {
    prefix_ready = false;
  }
  rec_ready = false;
  return k + 1;
}

void EncoderWindow::advance_prefix() {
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
    const Product hh = product(E.w_hh_s, E.w_hh.data(), H, prefix_h, nullptr);
    parallel_macs(int64_t(4) * H * H, (4 * H + 15) / 16, [&](int u0, int u1, int) {
      hh.rows(*model->ops, prefix_rec, u0 * 16, std::min(4 * H, u1 * 16));
    });
  }
  rec_ready = true;
}

}  // namespace dpmt::engine
