// SPDX-License-Identifier: Apache-2.0
// A tracker session: ring buffers for the last W slices, LSTM states, outputs. All memory is
// planned at create from (model, W, m) and lives in one arena; push never allocates, locks or
// makes a system call.
#pragma once

#include <cstddef>
#include <cstdint>

#include <vector>

#include "dpmt/dpmt.h"
#include "engine/model.h"
#include "engine/thread_pool.h"

namespace dpmt::engine {

// Compact planes of h x w, and whether two layouts are the same.
inline kernels::Strided compact(int h, int w) { return kernels::Strided{w, size_t(h) * size_t(w), 0, false}; }
inline bool same(const kernels::Strided& x, const kernels::Strided& y) {
  return x.row == y.row && x.plane == y.plane && x.offset == y.offset && x.pairs == y.pairs;
}

// Words of one bf16 vector of `cols` floats (matvec_bf16_convert_x's output), with the slack the
// bf16 matrix-vector kernels may read past it.
inline size_t bf16_vector_words(size_t cols) { return cols / 2 + 16; }

// Where one conv block reads its input and writes its conv output (before the pool).
struct BlockPlan {
  static constexpr size_t kNoBuffer = ~size_t(0);
  kernels::Strided in, out;
  size_t in_buffer = kNoBuffer;  // float offset of a dedicated zero-padded input buffer
};

// The session's buffers, in arena order: type and name (SessionPlan holds each one's offset,
// Session its pointer; plan_session gives each its size).
#define DPMT_SESSION_BUFFERS(X)                                                                   \
  X(float, canvas) X(float, act0) X(float, act1) X(float, scratch) X(float, batch_in)           \
  X(float, batch_out) X(uint32_t, batch_xb) X(float, shared) X(uint32_t, xb) X(float, features) \
  X(float, xproj) X(float, enc_h) X(float, enc_c) X(float, gates) X(float, prefix_h)            \
  X(float, prefix_c) X(float, prefix_rec) X(float, prefix_est) X(float, est) X(float, pred)      \
  X(float, dec_h) X(float, dec_c) X(float, h_next) X(float, head_tmp) X(float, lost_features)    \
  X(float, lost_xproj)

struct SessionPlan {
  int window = 0, horizon = 0, threads = 1;
  BlockPlan block[Limits::kMaxBlocks];
  // run_window batches the last conv block, when its kernel stacks slices, and the input
  // projection over the window's slices, so their weights are read once per window instead of
  // per slice: batch_in holds the last block's inputs, batch_out its outputs, batch_xb the bf16
  // features.
  static constexpr int kWindowBatch = 10;  // slices per batch (bounds the batch buffers)
  bool batch_last_block = false;
  bool bf16 = false;
  bool w16 = false;  // DPMT_PRECISION_BF16_WEIGHTS: bf16-stored matrices, fp32 arithmetic
  size_t scratch_per_thread = 0;  // floats of conv scratch per thread
  size_t header_bytes = 0;  // the Session object itself, rounded up
  size_t total_bytes = 0;   // header + buffers
  // Buffer offsets in floats from the buffer base; each 64-byte aligned.
#define DPMT_OFFSET(T, name) size_t name = 0;
  DPMT_SESSION_BUFFERS(DPMT_OFFSET)
#undef DPMT_OFFSET
  size_t buffer_floats = 0;
};

// Validates (window, horizon, threads) and lays out the arena. Throws Error.
SessionPlan plan_session(const Model& model, int window, int horizon, int threads,
                         int precision = DPMT_PRECISION_FP32);

constexpr size_t kArenaAlignment = 64;

// One matrix-vector product y = W x + bias in the session's precision: bf16 when the session
// runs bf16 and the matrix has bf16 pairs (x converted into the session's xb once, by
// Session::product), else fp32 through the model's operation set.
struct Product {
  const float* W;
  const uint32_t* Wb;  // null: not bf16
  int cols;
  const float* x;
  const uint32_t* xb;
  const float* bias;
  const uint16_t* Wh = nullptr;  // bf16-stored W (DPMT_PRECISION_BF16_WEIGHTS), x in fp32
  // Rows [r0, r1) of y (see matvec_*: `reverse` visits them from the last; same results).
  void rows(const kernels::Ops& ops, float* y, int r0, int r1, bool reverse = false) const {
    if (Wb)
      ops.matvec_bf16(Wb, cols, xb, bias, y, r0, r1, reverse);
    else if (Wh)
      ops.matvec_w16(Wh, cols, x, bias, y, r0, r1, reverse);
    else
      ops.matvec(W, cols, x, bias, y, r0, r1, reverse);
  }
};

// The streaming state of one tracker. The phases live in their own files: the memory plan
// (engine/plan.cpp), the spatial encoder (engine/spatial_encoder.cpp), the recurrent part
// (engine/recurrent.cpp), preprocessing (engine/preprocess.cpp) and the state machine: create,
// push, advance, run_window (engine/session.cpp). Errors inside are thrown (Error) before a
// session exists and returned as a status after, their messages written by fail_status
// (engine/status.h).
struct Session {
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
  float newest_area_mm2;   // its brain mask's area (0: lost, or a model that centres without masks)
  char* buffer_base;  // the arena after the header (plan offsets count floats from here)
#define DPMT_POINTER(T, name) T* name;
  DPMT_SESSION_BUFFERS(DPMT_POINTER)
#undef DPMT_POINTER
  // Each block's kernel call with what does not change from push to push (shape, weights,
  // scratch, shared buffer, input strides), filled at create; conv_block sets the rest.
  kernels::ConvCall block_call[Limits::kMaxBlocks];

  // ------------------------------------------------------------ state machine (session.cpp)
  // Creates a session in `memory` (aligned, plan.total_bytes long; `owned`: the same memory when
  // the library allocated it, to be freed after destroy), starts its pool and warms it up (one
  // lost-slice pass touches every weight and buffer, then the session starts empty). Throws Error.
  static Session* create(const Model& model, const SessionPlan& plan, void* memory, void* owned);
  // Arena memory for a plan (kArenaAlignment-aligned, plan.total_bytes), or null; free it with
  // std::free, or let destroy do it for a session created with it as `owned`.
  static void* allocate(const SessionPlan& plan);
  // Stops the pool and frees owned_memory (the session itself lives there: do not touch it after).
  void destroy();
  void reset();
  void note_newest(const float centre[2], float area_mm2, bool lost) {
    newest_centre[0] = centre[0];
    newest_centre[1] = centre[1];
    newest_area_mm2 = area_mm2;
    newest_lost = lost;
    newest_known = true;
  }
  // Push path (no allocation). `canvas` is the preprocessed slice; a null pointer means a lost
  // slice. With `encoded`, slot (pushed % W) already holds the slice's features and projection.
  dpmt_status push_canvas(const float* canvas, int horizon, dpmt_result* result, bool encoded = false);
  // Preprocesses and pushes one acquired slice (an error's message: engine/status.h).
  dpmt_status push_slice(const dpmt_slice& slice, dpmt_result* result);
  // A lost slice: the same push with no pixels (zero features), bookkept as lost.
  dpmt_status push_lost(dpmt_result* result);
  // The whole window from preprocessed canvases: estimates (n x 4) and predictions (horizon x 4).
  dpmt_status run_window(const float* slices, int n, int horizon, float* estimates, float* predictions);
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

  // ------------------------------------------------------------ spatial encoder (spatial_encoder.cpp)
  // Public for the per-stage benchmarks.
  void encode_slice(const float* canvas, int slot);
  // Runs conv blocks [0, count) on `input`; with count == all blocks the result lands compact in
  // `out`, else the return value is block `count`'s input in its layout (compact, in an act buffer).
  const void* run_blocks(const float* input, int count, float* out);
  // The spatial encoder and input projection of n canvases into slots 0..n-1 (full window).
  void encode_window(const float* canvases, int n);
  void encode_batch(const float* canvases, int slot0, int n);  // slots slot0 .. slot0 + n - 1
  void* block_input(int bi) const;  // block bi's dedicated padded input buffer, or null
  const kernels::ConvKernel& block_kernel(int bi) const { return model->blocks[size_t(bi)].kernel_for(plan.bf16); }
  // conv + bias + PReLU of block `bi` through its kernel: input in plan.block[bi].in layout,
  // output in .out layout. With `pooled`, the block's 2x2 pool is fused into the convolution and
  // `out` receives the pooled output in that layout (only where fuses_pool(bi); bf16 channel
  // pairs when pooled->pairs, though `out` is typed float*). `slices` > 1: stacked inputs
  // (kernels that stack slices), x_slice floats apart.
  void conv_block(int bi, const void* in, float* out, const kernels::Strided* pooled = nullptr, int slices = 1,
                  size_t x_slice = 0);
  bool fuses_pool(int bi) const { return model->blocks[size_t(bi)].pool && block_kernel(bi).fuses_pool; }
  // Copy or pool channels of an h x w activation between layouts, split across the pool.
  void relayout(int channels, int h, int w, bool pool, const float* x, const kernels::Strided& xs, void* y,
                const kernels::Strided& ys) const;

  // ------------------------------------------------------------ recurrent part (recurrent.cpp)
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
  void decode(int horizon);
  // The product W x + bias in this session's precision (see Product; converts x when bf16).
  Product product(const std::vector<uint32_t>& Wb, const std::vector<uint16_t>& Wh, const float* W, int cols,
                  const float* x, const float* bias) const;
  // The bf16-stored form of a matrix when this session runs DPMT_PRECISION_BF16_WEIGHTS and the
  // model packed one (matrices with few inputs have none), else null: fp32.
  const uint16_t* w16(const std::vector<uint16_t>& Wh) const { return plan.w16 && !Wh.empty() ? Wh.data() : nullptr; }
  // All `rows` rows of a product, split across the pool's threads when it is worth it.
  void multiply(const Product& p, float* y, int rows) const;

  // ------------------------------------------------------------ splitting work over the pool
  // Runs f(begin, end, thread) over [0, n): split across the pool, or on this thread (one item
  // always runs here). With the pool, f is called for several sub-ranges per thread, and which
  // thread runs which depends on timing (SpinPool::run), so an item's result must not depend on
  // either.
  template <typename F>
  void parallel(int n, const F& f) const {
    if (pool && n > 1)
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
  // Below this many multiply-adds handing a matrix-vector product to the pool costs more than
  // it saves.
  static constexpr int64_t kParallelMacs = 65536;
};

// Runs the model's embedded self-test `index` (its window through a fresh fp32 session, one
// thread) and compares the outputs with the reference's. Throws Error (bad index, no memory).
// Self-test `index` in a session of `precision`, held to that precision's tolerance.
dpmt_self_test_result run_self_test(const Model& model, int index, int precision = DPMT_PRECISION_FP32);

// Resamples one acquired slice onto the model's canvas and whitens it (docs/DESIGN.md section 4).
// Returns DPMT_OK, or DPMT_ERR_INVALID_ARGUMENT / DPMT_ERR_BAD_INPUT with its message written
// (engine/status.h). `centre` (optional): where the canvas was centred, mm from the slice
// centre along a and b; `mask_area_mm2` (optional): the area of the slice's brain mask (0 when
// the model centres without masks, or the slice is lost).
dpmt_status preprocess_slice(const Model& model, const dpmt_slice& slice, float* canvas, bool* lost,
                             float* centre = nullptr, float* mask_area_mm2 = nullptr);

}  // namespace dpmt::engine
