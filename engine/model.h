// SPDX-License-Identifier: Apache-2.0
// Loaded, verified model: architecture, folded and packed weights, self-test vectors.
// Read-only after load; any number of sessions share it.
#pragma once

#include <atomic>
#include <cstdint>
#include <map>
#include <memory>
#include <new>
#include <stdexcept>
#include <string>
#include <vector>

#include "dpmt/dpmt.h"
#include "kernels/conv_table.h"
#include "kernels/kernels.h"

namespace dpmt::engine {

// Thrown only while loading or creating (never on the push path); turned into a status at the
// C boundary.
struct Error : std::runtime_error {
  dpmt_status status;
  Error(dpmt_status s, const std::string& msg) : std::runtime_error(msg), status(s) {}
};

// Weights live in 64-byte aligned storage (a cache line, one AVX-512 vector), so rows whose
// length is a multiple of 64 bytes start on a line and a kernel's full-width loads never straddle
// two, whatever the heap held before. Plain std::vector data is only 16-byte aligned, at an offset
// that shifts with every earlier allocation: measured, the paper configuration's encoder steps at
// 2 threads ran up to 13 % slower or faster between two builds that differed only in where the
// heap placed the same matrices (docs/DESIGN.md, section 9, "Weight storage").
template <typename T>
struct CacheAligned {
  using value_type = T;
  static constexpr std::align_val_t kAlign{64};
  CacheAligned() = default;
  template <typename U>
  CacheAligned(const CacheAligned<U>&) {}
  T* allocate(size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), kAlign)); }
  void deallocate(T* p, size_t) { ::operator delete(p, kAlign); }
  template <typename U>
  bool operator==(const CacheAligned<U>&) const { return true; }
  template <typename U>
  bool operator!=(const CacheAligned<U>&) const { return false; }
};
template <typename T>
using Weights = std::vector<T, CacheAligned<T>>;

// Limits that bound every size read from a file before anything is allocated.
struct Limits {
  static constexpr int kMaxInputSize = 1024;
  static constexpr int kMaxBlocks = 16;
  static constexpr int kMaxKernel = 15;
  static constexpr int kMaxStride = 4;
  static constexpr int kMaxChannels = 4096;
  static constexpr int kMaxHidden = 4096;
  static constexpr int kMaxFeature = 1 << 20;
  static constexpr int kMaxWindow = DPMT_MAX_WINDOW;
  static constexpr int kMaxHorizon = DPMT_MAX_HORIZON;
  static constexpr size_t kMaxFileBytes = size_t(2) << 30;
};

struct ConvBlockW {
  kernels::ConvShape shape;
  int pad_bottom, pad_right;
  bool pool;
  float bn_epsilon;
  int out_h, out_w;         // after the optional pool
  Weights<float> weight;  // folded, [out][in][k][k]
  // Chosen at load (engine/prepare.cpp): the kernel that runs the block in fp32 sessions and its
  // bf16 variant (null without AVX512-BF16), their packed weights, and whether the block runs
  // as a stride-1 convolution over the phase split of its input (space to depth).
  const kernels::ConvKernel* kernel = nullptr;
  const kernels::ConvKernel* kernel_bf16 = nullptr;
  bool phase = false;
  kernels::ConvShape run_shape{};  // the shape the kernel runs: shape (odd rows a pool skips
                                   // left out), or the phase split's
  Weights<float> packed;         // for `kernel`
  Weights<uint32_t> packed_bf16;  // for `kernel_bf16`
  const kernels::ConvKernel& kernel_for(bool bf16) const { return bf16 ? *kernel_bf16 : *kernel; }
  // The kernel's name, or its phase_name for a phase split (dpmt_model_block_kernel).
  const char* kernel_name() const { return phase ? kernel->phase_name : kernel->name; }
  const void* packed_for(bool bf16) const {
    return bf16 ? static_cast<const void*>(packed_bf16.data()) : static_cast<const void*>(packed.data());
  }
  Weights<float> bias;    // folded
  Weights<float> slope;   // PReLU
  int64_t macs() const { return int64_t(shape.K()) * shape.out_channels * shape.P(); }
};

// The reduced stored forms of one LSTM or head matrix (fp32 stays in its owner's vector), packed
// at load (engine/prepare.cpp) for the session precisions that multiply with them. Matrices with
// few inputs keep only fp32 (their forms are empty).
struct StoredForms {
  Weights<uint32_t> bf16;   // bf16 pairs along each row (DPMT_PRECISION_BF16, where the CPU runs it)
  Weights<uint16_t> w16;    // bf16-stored, one per element (DPMT_PRECISION_BF16_WEIGHTS)
  Weights<int8_t> w8;       // int8-stored rows (DPMT_PRECISION_INT8_WEIGHTS; the decoder's only) ...
  Weights<float> w8_scale;  // ... and their scales (matvec_w8_pack)
};

struct LstmW {
  static constexpr int kSmallInput = 16;  // up to this many inputs w_ih_t is kept
  int input, hidden;
  kernels::Gate gate;
  Weights<float> w_ih;  // [4H][input]
  Weights<float> w_ih_t;  // [input][4H] (w_ih transposed; kept for the decoder's few inputs)
  Weights<float> w_hh;  // [4H][H]
  Weights<float> bias;  // b_ih + b_hh, [4H]
  StoredForms w_ih_s, w_hh_s;  // reduced forms (w_ih's only when input >= 64)
};

struct HeadsW {
  bool split;
  // split: both hidden layers stacked, one matrix-vector pass: rows [0,H) rot_xy, [H,2H) rot_z
  Weights<float> hidden_w, hidden_b;  // [2H][H], [2H]
  Weights<float> xy_w, xy_b;          // [2][H]
  Weights<float> z_w, z_b;            // [1][H]
  Weights<float> rot_w, rot_b;        // single variant: [3][H]
  Weights<float> pos_w, pos_b;        // [1][H]
  StoredForms hidden_w_s;                 // reduced forms of hidden_w
  bool z_relu = true;                     // false for a residual decoder's increments
  int64_t macs(int H) const { return split ? int64_t(2) * H * H + 4 * H : int64_t(4) * H; }
};

struct SelfTestData {
  int window, horizon;
  std::vector<float> slices, estimates, predictions;
  std::vector<int> lost;
  float tolerance;
};

// The output correction (schema Correction; engine/correction.cpp). window 0: none.
struct CorrectionW {
  static constexpr int kMaxSize = 64;  // window and horizon of a correction at most this
  int window = 0, horizon = 0;
  std::vector<float> est;   // for n = 1..window, i = 0..n-1: n - 1 floats
  std::vector<float> pred;  // for n = 1..window, k = 0..horizon-1: n - 1 + k + 1 floats
  std::string fit;          // JSON, as stored
  // Where the map of estimate i / prediction k in a window of n slices starts.
  static size_t est_offset(int n, int i) {
    const size_t a = size_t(n - 1);
    return (a * (a + 1) * (2 * a + 1) / 6 - a * (a + 1) / 2) + size_t(i) * a;  // sum_{n' < n} n' (n' - 1)
  }
  size_t pred_offset(int n, int k) const {
    const size_t m = size_t(horizon), a = size_t(n - 1);
    return m * a * (a + 1) / 2 + a * m * (m - 1) / 2 + size_t(k) * size_t(n) + size_t(k) * size_t(k - 1) / 2;
  }
  size_t est_size() const { return est_offset(window + 1, 0); }
  size_t pred_size() const { return pred_offset(window + 1, 0); }
};

struct Model {
  int input_size = 0;
  float fov_mm = 128.f;
  int feature_size = 0;
  int training_window = 10;
  bool decoder_residual = false;     // predictions = decoder input + heads (schema 2)
  bool slice_mask_centring = false;  // pushes carry the slice's brain mask (schema 2)
  int training_slice_normal = 0;     // dpmt_slice_normal of the training slices
  float training_gap_mm = 5.f;       // offset between consecutive training acquisitions
  float z_offset_mm = 64.f;          // the trained heads' z = slice offset (mm) + this; public poses are plain mm
  std::vector<ConvBlockW> blocks;
  LstmW encoder, decoder;
  HeadsW enc_heads, dec_heads;
  std::vector<SelfTestData> self_tests;
  CorrectionW correction;
  std::map<std::string, std::string> provenance;
  int64_t parameters = 0;
  const kernels::Ops* ops = nullptr;  // the operation set of the instruction set in use (engine/prepare.cpp)
  bool bf16 = false;  // bf16 weights packed; sessions may choose DPMT_PRECISION_BF16
  mutable std::atomic<int> live_sessions{0};

  // Reads and verifies a model file (engine/model_file.cpp), then prepares it for this CPU
  // (prepare_model). Throws Error.
  static std::unique_ptr<Model> load(const uint8_t* data, size_t size);
  static std::unique_ptr<Model> load_file(const char* path);  // the same from a file (messages name it)
  int hidden() const { return encoder.hidden; }
  int64_t conv_macs() const;
  int64_t encoder_step_macs() const;
  int64_t decoder_step_macs() const;
  // Bytes of the weights in every form the model keeps (fp32, folded and packed for the kernels,
  // and the matrices' bf16-stored, int8-stored and bf16-pair forms), shared by its sessions.
  size_t weight_bytes() const;
};

// Calls f(W, rows, cols, decoder, forms) for each LSTM and head matrix large enough to have
// reduced stored forms (engine/prepare.cpp packs them; Model::weight_bytes counts them): the
// LSTMs' recurrent matrices, their input projections with at least 64 inputs, and the split
// heads' hidden layers. `decoder`: the decoder's (read `horizon` times per push). M is Model or
// const Model.
template <typename M, typename F>
void for_each_large_matrix(M& model, F&& f) {
  for (auto* l : {&model.encoder, &model.decoder}) {
    const bool dec = l == &model.decoder;
    if (l->input >= 64) f(l->w_ih, 4 * l->hidden, l->input, dec, l->w_ih_s);
    f(l->w_hh, 4 * l->hidden, l->hidden, dec, l->w_hh_s);
  }
  const int H = model.hidden();
  for (auto* h : {&model.enc_heads, &model.dec_heads})
    if (h->split) f(h->hidden_w, 2 * H, H, h == &model.dec_heads, h->hidden_w_s);
}

// Chooses the operation set and each block's kernel (DPMT_KERNELS may restrict the choice, for
// A/B measurements) and packs the weights for them (engine/prepare.cpp). Throws Error.
void prepare_model(Model& model);

}  // namespace dpmt::engine
