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
  X(float, lost_xproj) X(float, public_est) X(float, public_pred)

struct SessionPlan {
  int window = 0, horizon = 0, threads = 1;
  BlockPlan block[Limits::kMaxBlocks];
  // run_window batches the last conv block, when its kernel stacks slices, and the input
  // projection over the window's slices, so their weights are read once per window instead of
  // per slice: batch_in holds the last block's inputs, batch_out its outputs, batch_xb the bf16
  // features.
  static constexpr int kWindowBatch = 10;  // slices per batch (bounds the batch buffers)
  bool batch_last_block = false;
  int precision = DPMT_PRECISION_FP32;  // the session's dpmt_precision
  // bf16 convolutions and products (the blocks' bf16 kernels, the matrices' bf16 pairs)
  bool bf16() const { return precision == DPMT_PRECISION_BF16; }
  bool correct = true;  // published outputs through the model's correction (dpmt_session_config.raw_outputs 0)
  // Publish (and correct) only the newest estimate: a tracker's session, whose result's older
  // estimates are never read (they are left as they were).
  bool newest_only = false;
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

// One matrix-vector product y = W x + bias in the session's precision, on the stored form of W
// that Compute::stored picked: fp32, bf16 pairs (x converted into the session's xb once, by
// Compute::product or the caller), or bf16- or int8-stored with fp32 arithmetic.
struct Product {
  enum class Form { fp32, bf16, w16, w8 };
  Form form = Form::fp32;
  const void* W = nullptr;         // the matrix in `form`: float, uint32_t pairs, uint16_t or int8_t
  const float* scale = nullptr;    // w8: its rows' scales
  int cols = 0;
  const float* x = nullptr;
  const uint32_t* xb = nullptr;    // bf16: x converted
  const float* bias = nullptr;
  // Rows [r0, r1) of y (see matvec_*: `reverse` visits them from the last; same results).
  void rows(const kernels::Ops& ops, float* y, int r0, int r1, bool reverse = false) const {
    switch (form) {
      case Form::bf16: return ops.matvec_bf16(static_cast<const uint32_t*>(W), cols, xb, bias, y, r0, r1, reverse);
      case Form::w16: return ops.matvec_w16(static_cast<const uint16_t*>(W), cols, x, bias, y, r0, r1, reverse);
      case Form::w8: return ops.matvec_w8(static_cast<const int8_t*>(W), scale, cols, x, bias, y, r0, r1, reverse);
      case Form::fp32: return ops.matvec(static_cast<const float*>(W), cols, x, bias, y, r0, r1, reverse);
    }
  }
  // Rows [r0, r1) of nx products at once, W read once: Y[j] = W X[j] + bias, X[j] at X + j * ldx
  // (bf16: converted at XB + j * ldxb words), Y[j] at Y + j * ldy; each bit-identical to rows().
  void many(const kernels::Ops& ops, const float* X, size_t ldx, const uint32_t* XB, size_t ldxb, int nx, float* Y,
            size_t ldy, int r0, int r1) const {
    switch (form) {
      case Form::bf16: return ops.matmat_bf16(static_cast<const uint32_t*>(W), cols, XB, ldxb, nx, bias, Y, ldy, r0, r1);
      case Form::w16: return ops.matmat_w16(static_cast<const uint16_t*>(W), cols, X, ldx, nx, bias, Y, ldy, r0, r1);
      case Form::w8:
        return ops.matmat_w8(static_cast<const int8_t*>(W), scale, cols, X, ldx, nx, bias, Y, ldy, r0, r1);
      case Form::fp32: return ops.matmat(static_cast<const float*>(W), cols, X, ldx, nx, bias, Y, ldy, r0, r1);
    }
  }
};

// What the three phases share: the model, the plan, the pool and the products' scratch
// buffers (one LSTM step's gates and new h, the split heads' hidden layers, a product input in
// bf16), with the arithmetic they all use (engine/recurrent.cpp). Each phase is a Compute over
// the same shared buffers plus its own slice of the memory plan.
struct Compute {
  const Model* model = nullptr;
  const SessionPlan* plan = nullptr;
  SpinPool* pool = nullptr;  // non-null when threads > 1
  uint32_t* xb = nullptr;    // one product's input in bf16 (Product)
  float* gates = nullptr;    // an LSTM step's 4H gates (encoder and decoder)
  float* h_next = nullptr;   // its new h
  float* head_tmp = nullptr;  // the split heads' hidden layers

  // The product W x + bias in this session's precision (see Product; converts x when bf16).
  Product product(const StoredForms& s, const float* W, int cols, const float* x, const float* bias) const;
  // The same without the bf16 conversion of x (done by the caller): W's stored form in this
  // session's precision where the model packed one (matrices with few inputs have none), else fp32.
  // An int8w session takes the int8 form where there is one (the decoder's), else the bf16-stored.
  Product stored(const StoredForms& s, const float* W, int cols, const float* x, const float* bias) const;
  // All `rows` rows of a product, split across the pool's threads when it is worth it.
  void multiply(const Product& p, float* y, int rows) const;
  // One LSTM step split over the pool by hidden units: each thread computes the four gate rows
  // of its units (base + W_hh h, base: the step's input projection) and their c and h, so no
  // gate vector crosses threads. With `rec` (W_hh h computed earlier, exactly as the
  // matrix-vector kernel would here), only base + rec and the pointwise update remain.
  void lstm_step(const LstmW& L, const float* base, float* h, float* c, const float* rec = nullptr) const;
  void heads(const HeadsW& w, const float* h, float* out) const;
  // The heads' output layers (and activations) from h and, for split heads, the hidden layers
  // already in head_tmp.
  void head_outputs(const HeadsW& w, const float* h, float* out) const;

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

// Phase 1, the spatial encoder (engine/spatial_encoder.cpp): a canvas through the conv blocks
// and the input projection, into a window slot's features and projection. Owns the
// activation, scratch and batch buffers and each block's kernel call.
struct SpatialEncoder : Compute {
  char* buffer_base = nullptr;  // the arena after the header (block input buffers are offsets from it)
  float *act0 = nullptr, *act1 = nullptr, *scratch = nullptr, *shared = nullptr;
  float *batch_in = nullptr, *batch_out = nullptr;  // the last block batched over a window
  uint32_t* batch_xb = nullptr;                     // its features in bf16
  // Each block's kernel call with what does not change from push to push (shape, weights,
  // scratch, shared buffer, input strides), filled at create; conv_block sets the rest.
  kernels::ConvCall block_call[Limits::kMaxBlocks];

  void init_calls();  // block_call from the model and the plan
  // One canvas into `features` (feature_size floats) and `xproj` (4H: W_ih features + bias).
  void encode(const float* canvas, float* features, float* xproj);
  // n canvases into n consecutive features and projections (run_window): slice by slice, or
  // the last conv block and the input projection batched over them when the plan says so.
  void encode_many(const float* canvases, int n, float* features, float* xproj);
  void encode_batch(const float* canvases, int n, float* features, float* xproj);
  // Runs conv blocks [0, count) on `input`; with count == all blocks the result lands compact in
  // `out`, else the return value is block `count`'s input in its layout (compact, in an act buffer).
  const void* run_blocks(const float* input, int count, float* out);
  void* block_input(int bi) const;  // block bi's dedicated padded input buffer, or null
  const kernels::ConvKernel& block_kernel(int bi) const { return model->blocks[size_t(bi)].kernel_for(plan->bf16()); }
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
};

// Phase 2, the encoder window (engine/window.cpp): the ring of the last W slices' features and
// input projections, the prefix (the W - 1 slices the next window shares, encoded from zero
// state) with its flags, the encoder step and the estimates of the window.
struct EncoderWindow : Compute {
  float *features = nullptr, *xproj = nullptr;  // ring: W slots
  float *enc_h = nullptr, *enc_c = nullptr;     // the encoder state after the newest slice
  float *prefix_h = nullptr, *prefix_c = nullptr, *prefix_rec = nullptr, *prefix_est = nullptr;
  float* est = nullptr;  // the window's estimates, oldest first
  float *lost_features = nullptr, *lost_xproj = nullptr;  // the (constant) encoding of an all-zero slice
  int64_t pushed = 0;        // slices pushed since create/reset
  int64_t last_lost = -1;    // the push index of the newest lost slice (-1: none since create/reset)
  bool prefix_ready = true;  // prefix_h/c/est describe the last min(pushed, W-1) slices
  bool rec_ready = false;    // prefix_rec = W_hh prefix_h (encoder), for the next push's step
  bool lost_cached = false;  // lost_features/lost_xproj hold the encoding of an all-zero slice

  int window() const { return plan->window; }
  int count() const { return int(pushed < window() ? pushed : window()); }
  // Slices of the prefix the next push extends: all pushed so far while the window fills, then
  // the newest W - 1 (those the next window shares).
  int prefix_length() const { return count() < window() ? count() : window() - 1; }
  int slot_of(int64_t t) const { return int(t % window()); }
  int next_slot() const { return slot_of(pushed); }
  float* features_of(int slot) const { return features + size_t(slot) * size_t(model->feature_size); }
  float* xproj_of(int slot) const { return xproj + size_t(slot) * 4 * size_t(model->hidden()); }
  const float* newest() const { return est + size_t(count() - 1) * DPMT_POSE_SIZE; }  // after a push
  // After a push: a slice of the window is lost (the output correction is fitted on whole windows).
  bool holds_lost() const { return last_lost >= 0 && pushed - last_lost <= int64_t(count()); }

  void reset();
  // The next slot holds the all-zero slice's encoding (copied once it is cached); false when
  // it is not cached yet (the caller encodes a zero canvas there, then keep_lost()).
  bool place_lost();
  void keep_lost();
  // Brings the prefix up to date and computes its recurrent product W_hh h (prefix_rec): all of
  // the next push's encoder step that does not depend on the new slice. Off the critical path
  // when the host calls it between slices (dpmt_session_advance); otherwise the push does it.
  void advance_prefix();
  // The push of the slot next_slot() holds: the prefix (if not advanced), the encoder step and
  // heads into est; then the prefix bookkeeping for the next push. Returns the window's count.
  int push();
  void encoder_step(int slot, float* h, float* c, const float* rec = nullptr) const;
};

// Phase 3, the decoder (engine/decoder.cpp): `horizon` poses from the encoder state, each fed
// back as the next step's input.
struct Decoder : Compute {
  float *pred = nullptr, *dec_h = nullptr, *dec_c = nullptr;
  // Predictions pred[0 .. horizon) from the encoder state (h, c) and the newest estimate x0.
  void decode(const float* h, const float* c, const float* x0, int horizon);
};

// The streaming state of one tracker: the three phases, run one way by the state machine
// (engine/session.cpp): preprocess -> spatial encoder -> encoder window -> decoder. The memory
// plan is engine/plan.cpp, preprocessing engine/preprocess.cpp. Errors inside are thrown (Error)
// before a session exists and returned as a status after, their messages written by
// fail_status (engine/status.h).
struct Session {
  const Model* model;
  SessionPlan plan;
  void* owned_memory;  // non-null when create allocated the arena
  SpinPool* pool;      // non-null when threads > 1 (owned; started at create)
  float* canvas;       // the preprocessed slice
  // The result's poses: the window's estimates and the predictions with z as the plain offset
  // from the brain centre in mm (the trained heads' z less model->z_offset_mm; the phases keep
  // the model's convention, since each pose feeds the next decoder step).
  float *public_est, *public_pred;
  SpatialEncoder encoder;
  EncoderWindow window;
  Decoder decoder;
  bool newest_known;   // newest_centre/newest_lost describe the last push (not after run_window)
  bool newest_lost;
  float newest_centre[2];  // canvas centre of the last push, mm from the slice centre (a, b)
  float newest_area_mm2;   // its brain mask's area (0: lost, or a model that centres without masks)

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
  int64_t pushed() const { return window.pushed; }
  void note_newest(const float centre[2], float area_mm2, bool lost) {
    newest_centre[0] = centre[0];
    newest_centre[1] = centre[1];
    newest_area_mm2 = area_mm2;
    newest_lost = lost;
    newest_known = true;
  }
  // Push path (no allocation). `canvas` is the preprocessed slice; a null pointer means a lost
  // slice. With `encoded`, the window's next slot already holds the slice's features and projection.
  dpmt_status push_canvas(const float* canvas, int horizon, dpmt_result* result, bool encoded = false);
  // Preprocesses and pushes one acquired slice (an error's message: engine/status.h).
  dpmt_status push_slice(const dpmt_slice& slice, dpmt_result* result);
  // A lost slice: the same push with no pixels (zero features), bookkept as lost.
  dpmt_status push_lost(dpmt_result* result);
  // The whole window from preprocessed canvases: estimates (n x 4) and predictions (horizon x 4).
  dpmt_status run_window(const float* slices, int n, int horizon, float* estimates, float* predictions);
  // Copies `count` estimates and `horizon` predictions to public_est/public_pred, z in plain mm,
  // both through the model's output correction when the plan says so.
  void publish(int count, int horizon);
  // The idle time between slices (dpmt_session_advance): the window's prefix.
  void advance_prefix() { window.advance_prefix(); }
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
