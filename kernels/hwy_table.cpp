// SPDX-License-Identifier: Apache-2.0
// The portable vector path's set (Google Highway, kernels/*_hwy.cpp): "avx2" on x86-64 (AVX2 +
// FMA, checked at run time), "neon" on aarch64. Its convolution table has the AVX-512 table's
// Winograd (tile blocks, with its own packed weights), direct, channel-major and pixel-tiles
// entries; the channel-vector Winograd and the bf16 variants are AVX-512 only (bf16 needs
// AVX512-BF16). Compiled without instruction-set flags: it only names the kernels.
#include <cstring>

#include "kernels/conv_table.h"
#include "kernels/conv_table_inline.h"
#include "kernels/hwy_kernels.h"

namespace dpmt::kernels {

namespace {

int tiles_items(const ConvShape& s, int, bool) { return conv_pixel_tiles_f32_hwy_work_items(s); }
void tiles_run(const ConvCall& c, int b, int e, int t) {
  conv_pixel_tiles_f32_hwy(c.s, fx(c), fp(c), c.bias, c.slope, fy(c), tile(c, t), b, e);
}

void cm_prepare(const ConvCall& c, int begin, int end) { cm_im2col_slices(c, begin, end, conv_channel_major_im2col_ref); }
int cm_items(const ConvShape& s, int slices, bool) { return conv_channel_major_f32_hwy_work_items(stacked(s, slices)); }
void cm_run(const ConvCall& c, int b, int e, int) {
  conv_channel_major_f32_hwy(stacked(c.s, c.slices), c.shared, fp(c), c.bias, c.slope, fy(c), b, e);
}

void direct_run(const ConvCall& c, int b, int e, int) {
  conv_direct_f32_hwy(c.s, fx(c), fp(c), c.bias, c.slope, fy(c), b, e);
}

bool wino_suits(const ConvShape& s, bool direct_first) { return direct_suits(s, direct_first) && conv_winograd_hwy_preferred(s); }
size_t wino_packed(const ConvShape& s) { return conv_winograd_hwy_packed_weight_floats(s); }
void wino_pack(const ConvShape& s, const float* w, void* p) { conv_winograd_hwy_pack_weights(s, w, static_cast<float*>(p)); }
int wino_items(const ConvShape& s, int, bool pooled) { return conv_winograd_hwy_work_items(s, pooled); }
void wino_run(const ConvCall& c, int b, int e, int t) {
  conv_winograd_f32_hwy(c.s, fx(c), c.in.row, c.in.plane, fp(c), c.bias, c.slope, fy(c), c.pool, tile(c, t), b, e);
}

constexpr ConvInput C = ConvInput::compact, P = ConvInput::padded;
// name, bf16, input, fuses_pool, stacks_slices, any_input_stride, phase_name,
// suits, packed_words, pack, scratch_floats, shared_floats, prepare_items, prepare, work_items, run, algorithm
const ConvKernel kPixelTiles = {"pixel-tiles", false, C, false, false, false, nullptr, always, tiles_packed, tiles_pack,
                           conv_pixel_tiles_f32_hwy_scratch_floats, no_shared, nullptr, nullptr, tiles_items, tiles_run,
                           ConvAlgorithm::im2col};
const ConvKernel kChannelMajor = {"channel-major", false, C, false, true, false, nullptr, cm_suits, cm_packed, cm_pack, none,
                        cm_shared, one_prepare_item, cm_prepare, cm_items, cm_run, ConvAlgorithm::im2col};
const ConvKernel kDirect = {"direct", false, P, false, false, false, "direct-phase", direct_suits, tiles_packed,
                            tiles_pack, none, no_shared, nullptr, nullptr, direct_items, direct_run,
                            ConvAlgorithm::direct};
const ConvKernel kWinograd = {"winograd", false, P, true, false, true, nullptr, wino_suits, wino_packed, wino_pack,
                          conv_winograd_hwy_scratch_floats, no_shared, nullptr, nullptr, wino_items, wino_run,
                          ConvAlgorithm::winograd};
const ConvKernel* const kConvHwy[] = {&kWinograd, &kDirect, &kChannelMajor, &kPixelTiles};

const Ops kOpsHwy = {
#if defined(__x86_64__)
    "avx2",
#else
    "neon",
#endif
    matvec_f32_hwy,    lstm_pointwise_f32_hwy,   lstm_input_add_f32_hwy, tanh_f32_hwy,   relayout_f32_hwy,
    slice_copy_check_f32_hwy, mean_sd_f64_hwy, whiten_f32_hwy,         matmat_f32_hwy,
    space_to_depth_f32,       nullptr,         nullptr,                nullptr,  // no bf16 sessions
    matvec_w16_hwy,           matmat_w16_hwy,
    matvec_w8_hwy,            matmat_w8_hwy};

}  // namespace

extern const Isa kIsaHwy;
const Isa kIsaHwy = {kOpsHwy.name, cpu_has_avx2, &kOpsHwy, kConvHwy, int(sizeof kConvHwy / sizeof kConvHwy[0]),
                     nullptr, 0, nullptr};

}  // namespace dpmt::kernels
