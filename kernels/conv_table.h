// SPDX-License-Identifier: Apache-2.0
// The kernel tables: every convolution kernel as one entry (its name, when it applies, its
// packed weights, scratch, input layout, work items and run), one table per precision, and the
// function-pointer set for the other operations of each instruction set. The engine chooses
// one entry per block and one operation set at load (engine/prepare.cpp) and calls only
// through them; `dpmt info`, the benchmarks and the docs read the names from here.
//
// Adding a convolution kernel: write it (its own file, the contract of kernels.h), give it an
// entry in conv_table.cpp and one line in the table of its precision, ranked by preference.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "kernels/kernels.h"

namespace dpmt::kernels {

// How a kernel wants its input.
enum class ConvInput {
  compact,  // planes of in_h x in_w floats
  padded,   // the direct layout (conv_direct_geom): zero-padded planes, kConvDirectSlack after the
            // last; fp32, or in a bf16 session channel pairs (Strided::pairs). Output: wide rows.
};

// How a kernel computes the convolution.
enum class ConvAlgorithm {
  reference,  // the plain loops
  im2col,     // an im2col (pixel tiles or the whole layer) times packed weights
  direct,     // the taps read straight from a zero-padded input
  winograd,   // Winograd F(2x2, 3x3) transforms
};

// One call of a block's kernel.
struct ConvCall {
  ConvShape s{};          // the shape the kernel runs (one slice)
  int slices = 1;         // stacked slices (kernels with stacks_slices), their inputs x_slice floats apart
  size_t x_slice = 0;
  const void* x = nullptr;  // input in the kernel's layout: float, or uint32_t pairs (padded, bf16)
  Strided in{};           // the input's row and plane strides (kernels with any_input_stride read them)
  const void* packed = nullptr;  // weights packed by the entry's pack
  const float* bias = nullptr;
  const float* slope = nullptr;
  void* y = nullptr;      // conv output (compact planes, or wide rows for padded input; stacked
                          // slices: plane t * P .. of planes slices * P long)
  const Strided* pool = nullptr;  // fused 2x2 pool: the pooled output's layout (then y is that output)
  float* scratch = nullptr;       // per-thread scratch: thread t at scratch + t * scratch_stride
  size_t scratch_stride = 0;
  float* shared = nullptr;        // shared by the threads: an im2col or a transformed input
};

struct ConvKernel {
  const char* name;   // as `dpmt info` shows it; a kernel's bf16 variant has its fp32 name
  bool bf16;          // weights as bf16 pairs; runs only in bf16 sessions
  ConvInput input;
  bool fuses_pool;        // may write the block's 2x2 pool itself (ConvCall::pool)
  bool stacks_slices;     // one run covers several slices stacked along the pixels (run_window)
  bool any_input_stride;  // reads a padded input at the row and plane strides of ConvCall::in
  const char* phase_name; // non-null: may run a strided block's phase split (the split's stride-1
                          // shape), and is then called so ("direct-phase")
  // Applies to shape s and suits it (the choice of the first suitable entry of the table).
  // `direct_first`: the direct layouts wherever they apply (DPMT_KERNELS=direct-first).
  bool (*suits)(const ConvShape& s, bool direct_first);
  size_t (*packed_words)(const ConvShape& s);  // 4-byte words: floats or bf16 pairs
  void (*pack)(const ConvShape& s, const float* weight, void* packed);  // weight: [out][in][k][k]
  size_t (*scratch_floats)(const ConvShape& s);             // per thread
  size_t (*shared_floats)(const ConvShape& s, int slices);  // shared
  // The shared step before the work items (an im2col, an input transform), in items split over
  // the threads; null when there is none. One item runs on the calling thread.
  int (*prepare_items)(const ConvShape& s);
  void (*prepare)(const ConvCall& c, int begin, int end);
  int (*work_items)(const ConvShape& s, int slices, bool pooled);
  void (*run)(const ConvCall& c, int begin, int end, int thread);
  ConvAlgorithm algorithm;  // what DPMT_KERNELS filters on, and which reference the tests hold it to
};

// The layouts an entry reads its input in and writes its conv output in (before any pool):
// compact planes, or for a padded-input entry the direct layout of conv_direct_geom (the
// input's interior at the padding offset, bf16 channel pairs for a bf16 entry; wide output
// rows). The engine's session plan and the kernel tests' runner both take them from here.
inline Strided conv_input_layout(const ConvKernel& k, const ConvShape& s) {
  if (k.input != ConvInput::padded) return Strided{s.in_w, size_t(s.in_h) * size_t(s.in_w), 0, false};
  const DirectGeom g = conv_direct_geom(s);
  return Strided{g.Wp, g.in_plane, size_t(s.pad_top) * g.Wp + size_t(s.pad_left), k.bf16};
}
inline Strided conv_output_layout(const ConvKernel& k, const ConvShape& s) {
  if (k.input != ConvInput::padded) return Strided{s.out_w, size_t(s.out_h) * size_t(s.out_w), 0, false};
  const DirectGeom g = conv_direct_geom(s);
  return Strided{g.Wp, g.out_plane, 0, false};
}

extern const ConvKernel kConvReference;  // the plain reference (conv_reference_f32), any shape

// The other operations, chosen once per model (the contracts of kernels.h).
struct Ops {
  const char* name;  // "avx512" or "reference"
  void (*matvec)(const float* W, int cols, const float* x, const float* bias, float* y, int row_begin, int row_end,
                 bool reverse);
  void (*lstm_pointwise)(int n, int stride, const float* gates, Gate gate, float* c, float* h);
  void (*lstm_input_add)(int rows, int in, const float* w_t, const float* bias, const float* x, float* gates, int r0,
                         int r1);
  void (*tanh)(float* x, int n);
  void (*relayout)(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* y,
                   const Strided& ys, int c_begin, int c_end);
  long (*slice_copy_check)(const float* src, int rows, int cols, long row_stride, float* dst, bool* all_zero);
  void (*mean_sd)(const float* x, size_t n, double* mean, double* sd);
  void (*whiten)(float* x, size_t n, float mean, float inv);
  // Y[j] = bias + W X[j] for nx vectors, each bit-identical to this set's matvec of X[j].
  void (*matmat)(const float* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                 size_t ldy, int row_begin, int row_end);
  // The phase split of a strided block's input (space_to_depth_f32; plain C++ in every set).
  void (*space_to_depth)(const ConvShape& s, const float* x, void* y, const Strided& ys, int c_begin, int c_end);
  // bf16 sessions (sets whose Isa::bf16_supported says yes; null elsewhere): the bf16 products on
  // matvec_bf16_pack's weights and the conversion of their input vector.
  void (*matvec_bf16)(const uint32_t* Wb, int cols, const uint32_t* xb, const float* bias, float* y, int row_begin,
                      int row_end, bool reverse);
  void (*matmat_bf16)(const uint32_t* Wb, int cols, const uint32_t* XB, size_t ldx, int nx, const float* bias,
                      float* Y, size_t ldy, int row_begin, int row_end);
  void (*bf16_convert_x)(const float* x, int cols, uint32_t* xb);
  // DPMT_PRECISION_BF16_WEIGHTS (every set): products on matvec_w16_pack's bf16-stored weights.
  void (*matvec_w16)(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                     int row_end, bool reverse);
  void (*matmat_w16)(const uint16_t* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                     size_t ldy, int row_begin, int row_end);
  // DPMT_PRECISION_INT8_WEIGHTS (every set): products on matvec_w8_pack's int8 rows and scales.
  void (*matvec_w8)(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                    int row_begin, int row_end, bool reverse);
  void (*matmat_w8)(const int8_t* W, const float* scale, int cols, const float* X, size_t ldx, int nx,
                    const float* bias, float* Y, size_t ldy, int row_begin, int row_end);
};
extern const Ops kOpsReference;

// One instruction set: its operation set and convolution tables. The engine runs the first set
// of kIsas that this CPU supports and DPMT_ISA allows (engine/prepare.cpp). Adding an
// instruction set means its kernel files, an Isa (its tables) and one line in kIsas
// (kernels/conv_table.cpp); nothing in engine/ (docs/DESIGN.md, "Adding a kernel or an ISA").
struct Isa {
  const char* name;       // what DPMT_ISA names and `dpmt info` prints: avx512, avx2, neon, reference
  bool (*supported)();    // this CPU runs it
  const Ops* ops;
  const ConvKernel* const* conv_f32;  // best first; the last suits every shape
  int conv_f32_count;
  const ConvKernel* const* conv_bf16;  // the bf16 variants (bf16 sessions), or none
  int conv_bf16_count;
  bool (*bf16_supported)();  // this CPU runs the bf16 variants (null: never)
};
extern const Isa* const kIsas[];  // best first; the reference last
extern const int kIsaCount;
extern const Isa kIsaReference;
// The set called `name`, or null.
const Isa* isa_named(const char* name);
// What the engine runs here: a set, and whether its bf16 variants run (bf16 sessions).
struct IsaChoice {
  const Isa* isa;  // null: the cap names no level
  bool bf16;       // the set's bf16 variants run: this CPU has them and the cap allows them
};
// The best this CPU runs, at most `cap` (DPMT_ISA; null or empty: no cap). The levels, best first:
// for each set of kIsas that has bf16 variants, "<name>-bf16" (the set with them) and then
// "<name>" (the set without them, as on a CPU without AVX512-BF16: "avx512" runs what an Ice
// Lake runs); for every other set its name. isa is null when cap names no level.
IsaChoice select_isa(const char* cap);
// The level names, best first, comma separated (for error messages and docs).
std::string isa_level_names();
// Whether the bf16 variants of `isa` run here.
inline bool isa_runs_bf16(const Isa& isa) { return isa.conv_bf16_count > 0 && isa.bf16_supported && isa.bf16_supported(); }
// The bf16 entry of `isa` with the name of `fp32`, or null.
const ConvKernel* conv_bf16_variant(const Isa& isa, const ConvKernel& fp32);

}  // namespace dpmt::kernels
