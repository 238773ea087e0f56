// SPDX-License-Identifier: Apache-2.0
// The portable vector path's kernels (Google Highway, kernels/*_hwy.cpp): the contracts of
// kernels.h, compiled for AVX2 + FMA on x86-64 and NEON on aarch64. Reached through the entries
// and the operation set of kernels/isa_hwy.cpp; never call them on an x86-64 CPU without AVX2.
#pragma once

#include <cstddef>

#include "kernels/kernels.h"

namespace dpmt::kernels {

void conv_direct_f32_hwy(const ConvShape& s, const float* x, const float* packed, const float* bias,
                           const float* slope, float* y, int item_begin, int item_end);
size_t conv_pixel_tiles_f32_hwy_scratch_floats(const ConvShape& s);
int conv_pixel_tiles_f32_hwy_work_items(const ConvShape& s);
void conv_pixel_tiles_f32_hwy(const ConvShape& s, const float* x, const float* packed, const float* bias, const float* slope,
                    float* y, float* scratch, int item_begin, int item_end);
int conv_channel_major_f32_hwy_work_items(const ConvShape& s);
void conv_channel_major_f32_hwy(const ConvShape& s, const float* col, const float* packed, const float* bias,
                       const float* slope, float* y, int item_begin, int item_end);

// Winograd F(2x2, 3x3) (conv_winograd_2x2_3x3_hwy.cpp): the AVX-512 kernel's contract
// (kernels.h, conv_winograd_*) with its own packed weights, on the padded input at any row and
// plane stride.
bool conv_winograd_hwy_preferred(const ConvShape& s);
size_t conv_winograd_hwy_packed_weight_floats(const ConvShape& s);
void conv_winograd_hwy_pack_weights(const ConvShape& s, const float* weight, float* packed);
size_t conv_winograd_hwy_scratch_floats(const ConvShape& s);
int conv_winograd_hwy_work_items(const ConvShape& s, bool pooled);
void conv_winograd_f32_hwy(const ConvShape& s, const float* x, int in_row, size_t in_plane, const float* packed,
                         const float* bias, const float* slope, float* y, const Strided* pool, float* scratch,
                         int item_begin, int item_end);

void matvec_f32_hwy(const float* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                    int row_end, bool reverse);
void matmat_f32_hwy(const float* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                    size_t ldy, int row_begin, int row_end);
void lstm_pointwise_f32_hwy(int n, int stride, const float* gates, Gate gate, float* c, float* h);
void lstm_input_add_f32_hwy(int rows, int in, const float* w_t, const float* bias, const float* x, float* gates,
                            int r0, int r1);
void tanh_f32_hwy(float* x, int n);
void relayout_f32_hwy(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* y,
                      const Strided& ys, int c_begin, int c_end);
long slice_copy_check_f32_hwy(const float* src, int rows, int cols, long row_stride, float* dst, bool* all_zero);
void mean_sd_f64_hwy(const float* x, size_t n, double* mean, double* sd);
void whiten_f32_hwy(float* x, size_t n, float mean, float inv);
void matvec_w16_hwy(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                    int row_end, bool reverse);
void matmat_w16_hwy(const uint16_t* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                    size_t ldy, int row_begin, int row_end);
void matvec_w8_hwy(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                   int row_begin, int row_end, bool reverse);
void matmat_w8_hwy(const int8_t* W, const float* scale, int cols, const float* X, size_t ldx, int nx,
                   const float* bias, float* Y, size_t ldy, int row_begin, int row_end);

}  // namespace dpmt::kernels
