// SPDX-License-Identifier: Apache-2.0
// The kernel tables (conv_table.h): each entry adapts one kernel's functions (kernels.h) to the
// common call; the tables rank them.
#include "kernels/conv_table.h"
#include "kernels/conv_table_inline.h"

#include <cstring>

namespace dpmt::kernels {

namespace {

// ---------------------------------------------------------------- reference (any shape)
size_t ref_packed(const ConvShape& s) { return size_t(s.out_channels) * size_t(s.K()); }
void ref_pack(const ConvShape& s, const float* w, void* packed) {
  std::memcpy(packed, w, ref_packed(s) * sizeof(float));
}
void ref_run(const ConvCall& c, int, int, int) { conv_reference_f32(c.s, fx(c), fp(c), c.bias, c.slope, fy(c)); }

}  // namespace

const ConvKernel kConvReference = {"reference", false, ConvInput::compact, false, false, false, nullptr, always,
                                   ref_packed, ref_pack, none, no_shared, nullptr, nullptr, one_item, ref_run,
                                   ConvAlgorithm::reference};

#if defined(__x86_64__)
namespace {
// ---------------------------------------------------------------- im2col pixel tiles
int tiles_items(const ConvShape& s, int, bool) { return conv_pixel_tiles_f32_avx512_work_items(s); }
void tiles_run(const ConvCall& c, int b, int e, int t) {
  conv_pixel_tiles_f32_avx512(c.s, fx(c), fp(c), c.bias, c.slope, fy(c), tile(c, t), b, e);
}
size_t tiles_bf16_packed(const ConvShape& s) { return conv_pixel_tiles_bf16_packed_weight_words(s); }
void tiles_bf16_pack(const ConvShape& s, const float* w, void* p) {
  conv_pixel_tiles_bf16_pack_weights(s, w, static_cast<uint32_t*>(p));
}
void tiles_bf16_run(const ConvCall& c, int b, int e, int t) {
  conv_pixel_tiles_bf16_avx512(c.s, fx(c), wp(c), c.bias, c.slope, fy(c), tile(c, t), b, e);
}

// ---------------------------------------------------------------- channel-major (few pixels)
// One pixel-major im2col per slice, one after the other: the stacked slices' im2col.
void cm_prepare(const ConvCall& c, int begin, int end) { cm_im2col_slices(c, begin, end, conv_channel_major_im2col); }
int cm_items(const ConvShape& s, int slices, bool) { return conv_channel_major_f32_avx512_work_items(stacked(s, slices)); }
void cm_run(const ConvCall& c, int b, int e, int) {
  conv_channel_major_f32_avx512(stacked(c.s, c.slices), c.shared, fp(c), c.bias, c.slope, fy(c), b, e);
}
// bf16: the fp32 im2col, then its bf16 pairs after it in the shared buffer.
size_t cm_bf16_packed(const ConvShape& s) { return conv_channel_major_bf16_packed_weight_words(s); }
void cm_bf16_pack(const ConvShape& s, const float* w, void* p) {
  conv_channel_major_bf16_pack_weights(s, w, static_cast<uint32_t*>(p));
}
size_t cm_bf16_shared(const ConvShape& s, int slices) {
  return align16(cm_shared(s, slices)) + conv_channel_major_bf16_col_words(stacked(s, slices));
}
uint32_t* cm_bf16_col(const ConvCall& c) {
  return reinterpret_cast<uint32_t*>(c.shared + align16(cm_shared(c.s, c.slices)));
}
void cm_bf16_prepare(const ConvCall& c, int b, int e) {
  if (b >= e) return;
  cm_prepare(c, b, e);
  conv_channel_major_bf16_convert_col(stacked(c.s, c.slices), c.shared, cm_bf16_col(c));
}
void cm_bf16_run(const ConvCall& c, int b, int e, int) {
  conv_channel_major_bf16_avx512(stacked(c.s, c.slices), cm_bf16_col(c), wp(c), c.bias, c.slope, fy(c), b, e);
}

// ---------------------------------------------------------------- direct (stride 1, padded input)
void direct_run(const ConvCall& c, int b, int e, int) {
  conv_direct_f32_avx512(c.s, fx(c), fp(c), c.bias, c.slope, fy(c), b, e);
}
size_t direct_bf16_packed(const ConvShape& s) { return conv_direct_bf16_packed_weight_words(s); }
void direct_bf16_pack(const ConvShape& s, const float* w, void* p) {
  conv_direct_bf16_pack_weights(s, w, static_cast<uint32_t*>(p));
}
void direct_bf16_run(const ConvCall& c, int b, int e, int) {
  conv_direct_bf16_avx512(c.s, wx(c), wp(c), c.bias, c.slope, fy(c), b, e);
}

// ---------------------------------------------------------------- Winograd F(2x2, 3x3), tile blocks
bool wino_suits(const ConvShape& s, bool direct_first) { return direct_suits(s, direct_first) && conv_winograd_preferred(s); }
size_t wino_packed(const ConvShape& s) { return conv_winograd_packed_weight_floats(s); }
void wino_pack(const ConvShape& s, const float* w, void* p) { conv_winograd_pack_weights(s, w, static_cast<float*>(p)); }
int wino_items(const ConvShape& s, int, bool pooled) { return conv_winograd_work_items(s, pooled); }
void wino_run(const ConvCall& c, int b, int e, int t) {
  conv_winograd_f32_avx512(c.s, fx(c), c.in.row, c.in.plane, fp(c), c.bias, c.slope, fy(c), c.pool, tile(c, t), b, e);
}
size_t wino_bf16_packed(const ConvShape& s) { return conv_winograd_bf16_packed_weight_words(s); }
void wino_bf16_pack(const ConvShape& s, const float* w, void* p) {
  conv_winograd_bf16_pack_weights(s, w, static_cast<uint32_t*>(p));
}
void wino_bf16_run(const ConvCall& c, int b, int e, int t) {
  conv_winograd_bf16_avx512(c.s, wx(c), wp(c), c.bias, c.slope, c.y, c.pool, tile(c, t), b, e);
}

// ---------------------------------------------------------------- Winograd, channel-vector (few tiles)
bool wino_cv_suits(const ConvShape& s, bool direct_first) {
  return direct_suits(s, direct_first) && conv_winograd_cv_applicable(s);
}
size_t wino_cv_packed(const ConvShape& s) { return conv_winograd_cv_packed_weight_floats(s); }
void wino_cv_pack(const ConvShape& s, const float* w, void* p) {
  conv_winograd_cv_pack_weights(s, w, static_cast<float*>(p));
}
size_t wino_cv_shared(const ConvShape& s, int) { return conv_winograd_cv_v_floats(s); }
int wino_cv_prepare_items(const ConvShape& s) { return s.in_channels; }
void wino_cv_prepare(const ConvCall& c, int b, int e) {
  conv_winograd_cv_input_f32_avx512(c.s, fx(c), c.pool != nullptr, c.shared, b, e);
}
int wino_cv_items(const ConvShape& s, int, bool) { return conv_winograd_cv_work_items(s); }
void wino_cv_run(const ConvCall& c, int b, int e, int t) {
  conv_winograd_cv_f32_avx512(c.s, c.shared, fp(c), c.bias, c.slope, fy(c), c.pool, tile(c, t), b, e);
}
size_t wino_cv_bf16_packed(const ConvShape& s) { return conv_winograd_cv_bf16_packed_weight_words(s); }
void wino_cv_bf16_pack(const ConvShape& s, const float* w, void* p) {
  conv_winograd_cv_bf16_pack_weights(s, w, static_cast<uint32_t*>(p));
}
int wino_cv_bf16_prepare_items(const ConvShape& s) { return (s.in_channels + 1) / 2; }  // channel pairs
void wino_cv_bf16_prepare(const ConvCall& c, int b, int e) {
  conv_winograd_cv_input_bf16_avx512(c.s, wx(c), c.pool != nullptr, reinterpret_cast<uint32_t*>(c.shared), b, e);
}
void wino_cv_bf16_run(const ConvCall& c, int b, int e, int t) {
  conv_winograd_cv_bf16_avx512(c.s, reinterpret_cast<const uint32_t*>(c.shared), wp(c), c.bias, c.slope, c.y, c.pool,
                             tile(c, t), b, e);
}

// name, bf16, input, fuses_pool, stacks_slices, any_input_stride, phase_name,
// suits, packed_words, pack, scratch_floats, shared_floats, prepare_items, prepare, work_items, run, algorithm
constexpr ConvInput C = ConvInput::compact, P = ConvInput::padded;
const ConvKernel kPixelTilesF32 = {"pixel-tiles", false, C, false, false, false, nullptr, always, tiles_packed, tiles_pack,
                              conv_pixel_tiles_f32_avx512_scratch_floats, no_shared, nullptr, nullptr, tiles_items, tiles_run, ConvAlgorithm::im2col};
const ConvKernel kPixelTilesBf16 = {"pixel-tiles", true, C, false, false, false, nullptr, always, tiles_bf16_packed,
                               tiles_bf16_pack, conv_pixel_tiles_bf16_scratch_floats, no_shared, nullptr, nullptr, tiles_items,
                               tiles_bf16_run, ConvAlgorithm::im2col};
const ConvKernel kChannelMajorF32 = {"channel-major", false, C, false, true, false, nullptr, cm_suits, cm_packed, cm_pack, none,
                           cm_shared, one_prepare_item, cm_prepare, cm_items, cm_run, ConvAlgorithm::im2col};
const ConvKernel kChannelMajorBf16 = {"channel-major", true, C, false, true, false, nullptr, cm_suits, cm_bf16_packed,
                            cm_bf16_pack, none, cm_bf16_shared, one_prepare_item, cm_bf16_prepare, cm_items,
                            cm_bf16_run, ConvAlgorithm::im2col};
const ConvKernel kDirectF32 = {"direct", false, P, false, false, false, "direct-phase", direct_suits, tiles_packed, tiles_pack,
                               none, no_shared, nullptr, nullptr, direct_items, direct_run, ConvAlgorithm::direct};
const ConvKernel kDirectBf16 = {"direct", true, P, false, false, false, "direct-phase", direct_suits, direct_bf16_packed,
                                direct_bf16_pack, none, no_shared, nullptr, nullptr, direct_items, direct_bf16_run, ConvAlgorithm::direct};
const ConvKernel kWinogradF32 = {"winograd", false, P, true, false, true, nullptr, wino_suits, wino_packed, wino_pack,
                             conv_winograd_scratch_floats, no_shared, nullptr, nullptr, wino_items, wino_run, ConvAlgorithm::winograd};
const ConvKernel kWinogradBf16 = {"winograd", true, P, true, false, false, nullptr, wino_suits, wino_bf16_packed,
                              wino_bf16_pack, conv_winograd_bf16_scratch_floats, no_shared, nullptr, nullptr, wino_items,
                              wino_bf16_run, ConvAlgorithm::winograd};
const ConvKernel kWinogradCvF32 = {"winograd-cv", false, P, true, false, false, nullptr, wino_cv_suits, wino_cv_packed,
                               wino_cv_pack, conv_winograd_cv_scratch_floats, wino_cv_shared, wino_cv_prepare_items,
                               wino_cv_prepare, wino_cv_items, wino_cv_run, ConvAlgorithm::winograd};
const ConvKernel kWinogradCvBf16 = {"winograd-cv", true, P, true, false, false, nullptr, wino_cv_suits,
                                wino_cv_bf16_packed, wino_cv_bf16_pack, conv_winograd_cv_scratch_floats,
                                wino_cv_shared, wino_cv_bf16_prepare_items, wino_cv_bf16_prepare, wino_cv_items,
                                wino_cv_bf16_run, ConvAlgorithm::winograd};

// Best first: the first entry that suits a block's shape runs it.
const ConvKernel* const kConvF32[] = {&kWinogradF32, &kWinogradCvF32, &kDirectF32, &kChannelMajorF32, &kPixelTilesF32};
const ConvKernel* const kConvBf16[] = {&kWinogradBf16, &kWinogradCvBf16, &kDirectBf16, &kChannelMajorBf16, &kPixelTilesBf16};

const Ops kOpsAvx512 = {"avx512",
                        matvec_f32_avx512,
                        lstm_pointwise_f32_avx512,
                        lstm_input_add_f32_avx512,
                        tanh_f32_avx512,
                        relayout_f32_avx512,
                        slice_copy_check_f32_avx512,
                        mean_sd_f64_avx512,
                        whiten_f32_avx512,
                        matmat_f32_avx512,
                        space_to_depth_f32,
                        matvec_bf16_avx512,
                        matmat_bf16_avx512,
                        matvec_bf16_convert_x,
                        matvec_w16_avx512,
                        matmat_w16_avx512,
                        matvec_w8_avx512,
                        matmat_w8_avx512};

}  // namespace

const Isa kIsaAvx512 = {"avx512", cpu_has_avx512, &kOpsAvx512, kConvF32, int(sizeof kConvF32 / sizeof kConvF32[0]),
                        kConvBf16, int(sizeof kConvBf16 / sizeof kConvBf16[0]), cpu_has_avx512_bf16};
#endif  // __x86_64__

// ---------------------------------------------------------------- the reference set
namespace {
void matvec_ref(const float* W, int cols, const float* x, const float* bias, float* y, int r0, int r1, bool) {
  matvec_f32_ref(W, cols, x, bias, y, r0, r1);  // the order of the rows does not change them
}
void matmat_ref(const float* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y, size_t ldy,
                int r0, int r1) {
  for (int j = 0; j < nx; ++j) matvec_f32_ref(W, cols, X + size_t(j) * ldx, bias, Y + size_t(j) * ldy, r0, r1);
}
void matvec_w16_ref_rows(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int r0, int r1, bool) {
  matvec_w16_ref(W, cols, x, bias, y, r0, r1);
}
void matmat_w16_ref(const uint16_t* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                    size_t ldy, int r0, int r1) {
  for (int j = 0; j < nx; ++j) matvec_w16_ref(W, cols, X + size_t(j) * ldx, bias, Y + size_t(j) * ldy, r0, r1);
}
void matvec_w8_ref_rows(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                        int r0, int r1, bool) {
  matvec_w8_ref(W, scale, cols, x, bias, y, r0, r1);
}
void matmat_w8_ref(const int8_t* W, const float* scale, int cols, const float* X, size_t ldx, int nx,
                   const float* bias, float* Y, size_t ldy, int r0, int r1) {
  for (int j = 0; j < nx; ++j) matvec_w8_ref(W, scale, cols, X + size_t(j) * ldx, bias, Y + size_t(j) * ldy, r0, r1);
}
bool always_supported() { return true; }
const ConvKernel* const kConvReferenceTable[] = {&kConvReference};
}  // namespace

const Ops kOpsReference = {"reference",         matvec_ref,         lstm_pointwise_f32_ref,
                           lstm_input_add_f32_ref, tanh_f32_ref,    relayout_f32_ref,
                           slice_copy_check_f32_ref, mean_sd_f64_ref, whiten_f32_ref, matmat_ref,
                           space_to_depth_f32,       nullptr,         nullptr,        nullptr,
                           matvec_w16_ref_rows,      matmat_w16_ref,
                           matvec_w8_ref_rows,       matmat_w8_ref};
const Isa kIsaReference = {"reference", always_supported, &kOpsReference, kConvReferenceTable, 1, nullptr, 0, nullptr};

// ---------------------------------------------------------------- the sets, best first
extern const Isa kIsaHwy;  // kernels/hwy_table.cpp: avx2 on x86-64, neon on aarch64

const Isa* const kIsas[] = {
#if defined(__x86_64__)
    &kIsaAvx512,
#endif
    &kIsaHwy, &kIsaReference};
const int kIsaCount = int(sizeof kIsas / sizeof kIsas[0]);

const Isa* isa_named(const char* name) {
  for (int i = 0; i < kIsaCount; ++i)
    if (name && std::strcmp(kIsas[i]->name, name) == 0) return kIsas[i];
  return nullptr;
}

namespace {
constexpr char kBf16Suffix[] = "-bf16";
bool has_bf16_variants(const Isa& isa) { return isa.conv_bf16_count > 0 && isa.bf16_supported; }
}  // namespace

IsaChoice select_isa(const char* cap) {
  int first = 0;
  bool bf16_at_first = true;  // uncapped, or capped at "<name>-bf16"
  if (cap && *cap) {
    const size_t n = std::strlen(cap), k = sizeof kBf16Suffix - 1;
    const bool bf16 = n > k && std::strcmp(cap + n - k, kBf16Suffix) == 0;
    const Isa* c = isa_named(bf16 ? std::string(cap, n - k).c_str() : cap);
    if (!c || (bf16 && !has_bf16_variants(*c))) return {nullptr, false};
    while (kIsas[first] != c) ++first;
    bf16_at_first = bf16;
  }
  for (int i = first; i < kIsaCount; ++i)
    if (kIsas[i]->supported()) return {kIsas[i], (i > first || bf16_at_first) && isa_runs_bf16(*kIsas[i])};
  return {&kIsaReference, false};
}

std::string isa_level_names() {
  std::string out;
  for (int i = 0; i < kIsaCount; ++i) {
    if (has_bf16_variants(*kIsas[i])) out += std::string(kIsas[i]->name) + kBf16Suffix + ", ";
    out += std::string(kIsas[i]->name) + (i + 1 < kIsaCount ? ", " : "");
  }
  return out;
}

const ConvKernel* conv_bf16_variant(const Isa& isa, const ConvKernel& fp32) {
  for (int i = 0; i < isa.conv_bf16_count; ++i)
    if (std::strcmp(isa.conv_bf16[i]->name, fp32.name) == 0) return isa.conv_bf16[i];
  return nullptr;
}

}  // namespace dpmt::kernels
