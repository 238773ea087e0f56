// SPDX-License-Identifier: Apache-2.0
// Preparing a read model for this CPU: the operation set, one convolution kernel per block from
// the tables (kernels/conv_table.h), the phase split of strided blocks, and the weights packed in
// the layouts of the chosen kernels. Runs once at load; nothing here runs on the push path.
#include <cstdlib>
#include <cstring>
#include <string>

#include "engine/model.h"

namespace dpmt::engine {

namespace {

// DPMT_KERNELS, for A/B measurements: which table entries may run. Unset or empty: all.
struct KernelPolicy {
  bool reference = false;      // "reference": the plain scalar kernels only
  bool only_tiles = false;     // "pixel-tiles": im2col pixel tiles everywhere
  bool allow_padded = true;    // "no-direct": no kernel on the direct (padded) layouts
  bool allow_winograd = true;  // "no-winograd"
  bool direct_first = false;   // "direct-first": the direct layouts wherever they apply

  bool allows(const kernels::ConvKernel& k) const {
    if (only_tiles) return std::strcmp(k.name, "pixel-tiles") == 0;
    if (!allow_padded && k.input == kernels::ConvInput::padded) return false;
    if (!allow_winograd && k.algorithm == kernels::ConvAlgorithm::winograd) return false;
    return true;
  }
};

KernelPolicy kernel_policy() {
  const char* v = std::getenv("DPMT_KERNELS");
  KernelPolicy p;
  if (!v || !*v) return p;
  const std::string s = v;
  if (s == "reference")
    p.reference = true;
  else if (s == "pixel-tiles")
    p.only_tiles = true;
  else if (s == "no-direct")
    p.allow_padded = false;
  else if (s == "no-winograd")
    p.allow_winograd = false;
  else if (s == "direct-first")
    p.direct_first = true;
  else
    throw Error(DPMT_ERR_INVALID_ARGUMENT, "DPMT_KERNELS=" + s +
                                               " is not one of reference, pixel-tiles, no-direct, direct-first, "
                                               "no-winograd (unset it for the default choice)");
  return p;
}

// The first entry of the fp32 table that the policy allows and that suits S (and, for a phase
// split, takes one); null when none does.
const kernels::ConvKernel* choose(const kernels::Isa& isa, const KernelPolicy& policy, const kernels::ConvShape& S,
                                  bool phase_split) {
  for (int i = 0; i < isa.conv_f32_count; ++i) {
    const kernels::ConvKernel* k = isa.conv_f32[i];
    if (policy.allows(*k) && (!phase_split || k->phase_name) && k->suits(S, policy.direct_first)) return k;
  }
  return nullptr;
}

template <typename T>
void pack(const kernels::ConvKernel& k, const kernels::ConvShape& S, const Weights<float>& W,
          Weights<T>& out) {
  out.resize(k.packed_words(S));
  k.pack(S, W.data(), out.data());
}

// DPMT_ISA: the highest level the engine may use (as on a CPU without the higher ones: "avx512"
// is AVX-512 without its bf16 variants); unset or empty: the best this CPU runs.
// DPMT_KERNELS=reference means the reference set.
kernels::IsaChoice instruction_set(const KernelPolicy& policy) {
  if (policy.reference) return {&kernels::kIsaReference, false};
  const char* cap = std::getenv("DPMT_ISA");
  const kernels::IsaChoice c = kernels::select_isa(cap);
  if (!c.isa)
    throw Error(DPMT_ERR_INVALID_ARGUMENT, std::string("DPMT_ISA=") + cap + " is not one of " +
                                               kernels::isa_level_names() + " (unset it for the best this CPU runs)");
  return c;
}

}  // namespace

void prepare_model(Model& model) {
  const KernelPolicy policy = kernel_policy();
  const kernels::IsaChoice choice = instruction_set(policy);
  const kernels::Isa& isa = *choice.isa;
  model.ops = isa.ops;
  model.bf16 = choice.bf16;
  for (ConvBlockW& b : model.blocks) {
    // A 2x2 pool (floor) never reads an odd last output row or column, so the convolution does
    // not compute them: the paper's block 6 computes 2 x 2 of its 3 x 3 outputs, block 5 6 x 6
    // of 7 x 7. (A phase-split block computes its full shape.)
    b.run_shape = b.shape;
    if (b.pool && b.shape.out_h >= 2 && b.shape.out_w >= 2) {
      b.run_shape.out_h = b.shape.out_h / 2 * 2;
      b.run_shape.out_w = b.shape.out_w / 2 * 2;
    }
    b.phase = false;
    if (&isa == &kernels::kIsaReference) {
      b.kernel = &kernels::kConvReference;
      b.kernel_bf16 = nullptr;
      pack(*b.kernel, b.run_shape, b.weight, b.packed);
      continue;
    }
    // A strided block runs as a stride-1 kernel over the phase split of its input (space to
    // depth) when the split wastes little (ceil(k/s)^2 s^2 taps against k^2: 64 against 49 for
    // the paper's 7x7/2 block 1) and a kernel that takes a split suits the split's shape;
    // otherwise it keeps its own shape and weights.
    Weights<float> phase_w;
    const kernels::ConvKernel* k = nullptr;
    if (b.shape.stride > 1) {
      const kernels::ConvShape P = kernels::conv_phase_split_shape(b.shape);
      const int kp = P.kernel, st = b.shape.stride, kk = b.shape.kernel;
      if (2 * (kp * st) * (kp * st) <= 3 * kk * kk && P.in_w <= 1024) k = choose(isa, policy, P, true);
      if (k) {
        b.phase = true;
        b.run_shape = P;
        phase_w.resize(size_t(P.out_channels) * P.K());
        kernels::conv_phase_split_weights(b.shape, b.weight.data(), phase_w.data());
      }
    }
    if (!k) k = choose(isa, policy, b.run_shape, false);
    if (!k) throw Error(DPMT_ERR_INTERNAL, "no convolution kernel suits a block");  // the tables end with one that suits all
    b.kernel = k;
    const Weights<float>& W = b.phase ? phase_w : b.weight;
    pack(*k, b.run_shape, W, b.packed);
    b.kernel_bf16 = model.bf16 ? kernels::conv_bf16_variant(isa, *k) : nullptr;
    if (b.kernel_bf16) pack(*b.kernel_bf16, b.run_shape, W, b.packed_bf16);
  }
  // A bf16 session needs every block's bf16 variant.
  for (const ConvBlockW& b : model.blocks)
    if (!b.kernel_bf16) model.bf16 = false;
  // The large matrices' reduced forms: bf16-stored (DPMT_PRECISION_BF16_WEIGHTS and the
  // encoder's in _INT8_WEIGHTS, any CPU), int8-stored for the decoder's alone, and bf16 pairs
  // where the CPU runs bf16 sessions. int8 for the decoder's alone: they are read `horizon` times
  // per push (int8 makes the paper configuration's fit the cores' L2), while the encoder's, read
  // once per push, carry most of int8's error into every output (measured: docs/DESIGN.md,
  // "Stored weights").
  for_each_large_matrix(model, [&](const Weights<float>& W, int rows, int cols, bool decoder, StoredForms& out) {
    out.w16.resize(W.size());
    kernels::matvec_w16_pack(W.data(), W.size(), out.w16.data());
    if (decoder) {
      static_assert(Limits::kMaxHidden <= kernels::kMatvecW8MaxCols, "the int8 products' x buffer must hold a row");
      out.w8.resize(W.size());
      out.w8_scale.resize(size_t(rows));
      kernels::matvec_w8_pack(W.data(), rows, cols, out.w8.data(), out.w8_scale.data());
    }
    if (model.bf16) {
      out.bf16.resize(size_t(rows) * kernels::matvec_bf16_row_words(cols));
      kernels::matvec_bf16_pack(W.data(), rows, cols, out.bf16.data());
    }
  });
}

}  // namespace dpmt::engine
