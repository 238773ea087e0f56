// A tracker session: ring buffers for the last W slices, LSTM states, outputs. All memory is
// planned at create from (model, W, m) and lives in one arena; push never allocates, locks or
// makes a system call.
#pragma once

#include <cstddef>
#include <cstdint>

#include "dpmt/dpmt.h"
#include "engine/model.h"
#include "engine/thread_pool.h"

namespace dpmt::engine {

// Where one conv block reads its input and writes its conv output (before the pool).
struct BlockPlan {
  static constexpr size_t kNoBuffer = ~size_t(0);
  kernels::Strided in, out;
  size_t in_buffer = kNoBuffer;  // float offset of a dedicated zero-padded input buffer
};

struct SessionPlan {
  int window = 0, horizon = 0, threads = 1;
  BlockPlan block[Limits::kMaxBlocks];
  // run_window batches the last conv block, when it is channel-major, and the input projection
  // over the window's slices, so their weights are read once per window instead of per slice.
  static constexpr int kWindowBatch = 10;  // slices per batch (bounds the batch buffers)
  size_t batch_in = 0, batch_out = 0, batch_xb = 0;  // last block's inputs (W slices), its outputs, bf16 features
  bool bf16 = false;
  size_t header_bytes = 0;  // the Session object itself, rounded up
  size_t total_bytes = 0;   // header + buffers
  // Buffer offsets in floats from the buffer base; each 64-byte aligned.
  size_t canvas, act0, act1, scratch, scratch_per_thread, col, colb, xb, features, xproj, enc_h, enc_c, gates, prefix_h, prefix_c,
      prefix_rec, prefix_est, est, pred, dec_h, dec_c, h_next, head_tmp, lost_features, lost_xproj, buffer_floats;
};

// Validates (window, horizon, threads) and lays out the arena. Throws Error.
SessionPlan plan_session(const Model& model, int window, int horizon, int threads,
                         int precision = DPMT_PRECISION_FP32);

constexpr size_t kArenaAlignment = 64;

struct Session {
  static constexpr uint64_t kMagic = 0x44504d5453455353ull;  // "DPMTSESS"
  uint64_t magic;
  const Model* model;
  SessionPlan plan;
  void* owned_memory;  // non-null when create allocated the arena
  SpinPool* pool;      // non-null when threads > 1 (owned; started at create)
  int64_t pushed;      // slices pushed since create/reset
  bool prefix_ready;   // prefix_h/c/est describe the last min(pushed, W-1) slices
  bool rec_ready;      // prefix_rec = W_hh prefix_h (encoder), for the next push's step
  bool lost_cached;    // lost_features/lost_xproj hold the (constant) encoding of an all-zero slice
  bool newest_known;   // newest_centre/newest_lost describe the last push (not after run_window)
  bool newest_lost;
  float newest_centre[2];  // canvas centre of the last push, mm from the slice centre (a, b)
  uint32_t *colb, *xb;  // bf16 pairs: channel-major im2col, matrix-vector input
  char* buffer_base;  // the arena after the header (plan offsets count floats from here)
  float *canvas, *act0, *act1, *scratch, *col, *features, *xproj, *enc_h, *enc_c, *gates, *prefix_h,
      *prefix_c, *prefix_rec, *prefix_est, *est, *pred, *dec_h, *dec_c, *h_next, *head_tmp, *lost_features, *lost_xproj;

  // Places a session at the start of `memory` (aligned, plan.total_bytes long).
  static Session* create_in(const Model& model, const SessionPlan& plan, void* memory);
  void reset();
  void note_newest(const float centre[2], bool lost) {
    newest_centre[0] = centre[0];
    newest_centre[1] = centre[1];
    newest_lost = lost;
    newest_known = true;
  }

  // Push path (no allocation). `canvas` is the preprocessed slice; a null pointer means a lost
  // slice.
  // With `encoded`, slot (pushed % W) already holds the slice's features and projection.
  dpmt_status push_canvas(const float* canvas, int horizon, dpmt_result* result, bool encoded = false);
  // Brings the prefix (the window's W-1 older slices, encoded from zero state) up to date and
  // computes its recurrent product W_hh h (prefix_rec): all of the next push's encoder step
  // that does not depend on the new slice. Off the critical path when the host calls it
  // between slices (dpmt_session_advance); otherwise the push does it first.
  void advance_prefix();

  int window_count() const { return int(pushed < plan.window ? pushed : plan.window); }
  // Slices of the prefix the next push extends: all pushed so far while the window fills, then
  // the newest W - 1 (those the next window shares).
  int prefix_length() const { return window_count() < plan.window ? window_count() : plan.window - 1; }
  int slot_of(int64_t t) const { return int(t % plan.window); }

  // Stages of a push, public for the per-stage benchmarks.
  void encode_slice(const float* canvas, int slot);
  // Runs conv blocks [0, count) on `input`; with count == all blocks the result lands compact in
  // `out`, else the return value is block `count`'s input in its layout (compact, in an act buffer).
  const void* run_blocks(const float* input, int count, float* out);
  // The spatial encoder and input projection of n canvases into slots 0..n-1 (full window).
  void encode_window(const float* canvases, int n);
  void encode_batch(const float* canvases, int slot0, int n);  // slots slot0 .. slot0 + n - 1
  void* block_input(int bi) const;  // block bi's dedicated padded input buffer, or null
  // conv + bias + PReLU of block `bi`: input in plan.block[bi].in layout, output in .out layout
  // With `pooled`, the block's 2x2 pool is fused into the convolution and `out` receives the
  // pooled output in that layout (only where fuses_pool(bi); bf16 channel pairs when
  // pooled->pairs, though `out` is typed float*).
  void conv_block(int bi, const void* in, float* out, const kernels::Strided* pooled = nullptr);
  bool fuses_pool(int bi) const;
  // Copy or pool channels of an h x w activation between layouts, split across the pool.
  void relayout(int channels, int h, int w, bool pool, const float* x, const kernels::Strided& xs, void* y,
                const kernels::Strided& ys) const;
  // rec: W_hh h already computed (prefix_rec), see lstm_step.
  void encoder_step(int slot, float* h, float* c, const float* rec = nullptr);
  // One encoder LSTM step split over the pool by hidden units: each thread computes the four
  // gate rows of its units (base + W_hh h, base: the slice's input projection) and their c and
  // h, so no gate vector crosses threads. (The decoder runs its own fused passes: decode.)
  // With `rec` (W_hh h computed earlier, exactly as the matrix-vector kernel would here), only
  // base + rec and the pointwise update remain: the same values, on this thread.
  void lstm_step(const LstmW& L, const float* base, float* h, float* c, const float* rec = nullptr);
  void heads(const HeadsW& w, const float* h, float* out) const;
  // The heads' output layers (and activations) from h and, for split heads, the hidden layers
  // already in head_tmp.
  void head_outputs(const HeadsW& w, const float* h, float* out) const;
  // Runs f(begin, end, thread) over [0, n): split across the pool, or on this thread. With the
  // pool, f is called for several sub-ranges per thread, and which thread runs which depends on
  // timing (SpinPool::run), so an item's result must not depend on either.
  template <typename F>
  void parallel(int n, const F& f) const {
    if (pool)
      pool->parallel_for(n, f);
    else if (n > 0)
      f(0, n, 0);
  }
  // The same for a matrix-vector-sized job of `macs` multiply-adds: on this thread when it is
  // too small to pay for the hand-off (kParallelMacs).
  template <typename F>
  void parallel_macs(int64_t macs, int n, const F& f) const {
    if (macs >= kParallelMacs)
      parallel(n, f);
    else if (n > 0)
      f(0, n, 0);
  }
  // Channel-major conv of block b from the im2col already in `col` (shape S, possibly a
  // stacked window), bf16 or fp32 per the plan.
  void conv_cm_from_col(const kernels::ConvShape& S, const ConvBlockW& b, float* dst);
  // Below this many multiply-adds handing a matrix-vector product to the pool costs more than
  // it saves.
  static constexpr int64_t kParallelMacs = 65536;
  // y = W x + bias over `rows`, split across the pool's threads when it is worth it.
  void mv(const float* W, int cols, const float* x, const float* bias, float* y, int rows) const;
  // True (and x converted into xb) when this session runs bf16 and Wb is packed.
  bool use_bf16(const std::vector<uint32_t>& Wb, const float* x, int cols) const;
  // Rows [r0, r1) of W x + bias: bf16 from xb when b16, else fp32 from x.
  void mv_rows(bool b16, const std::vector<uint32_t>& Wb, const float* W, int cols, const float* x,
               const float* bias, float* y, int r0, int r1, bool reverse = false) const;
  // The same in bf16 when this session runs bf16 and Wb is packed, else fp32 with W.
  void mvb(const std::vector<uint32_t>& Wb, const float* W, int cols, const float* x, const float* bias,
           float* y, int rows) const;
  void decode(int horizon);
};

// Resamples one acquired slice onto the model's canvas and whitens it (docs/DESIGN.md section 4).
// Returns DPMT_OK, or DPMT_ERR_INVALID_ARGUMENT / DPMT_ERR_BAD_INPUT with `message` filled.
// `centre` (optional): where the canvas was centred, mm from the slice centre along a and b.
dpmt_status preprocess_slice(const Model& model, const dpmt_slice& slice, float* canvas,
                             bool* lost, char* message, size_t message_size, float* centre = nullptr);

}  // namespace dpmt::engine
