// SPDX-License-Identifier: Apache-2.0
// Direct stride-1 convolution (no im2col) over a zero-padded input: 8 output channels x 32
// pixels of wide rows per step, fp32. See kernels.h for the layouts.
// Compiled with AVX-512 flags; called only after cpu_has_avx512() (through kernels/conv_table.h).
#include <immintrin.h>

#include <cstring>

#include "avx512_inline.h"
#include "conv_tiles_inline.h"
#include "kernels.h"

namespace dpmt::kernels {


void conv_direct_f32_avx512(const ConvShape& s, const float* x, const float* packed, const float* bias,
                              const float* slope, float* y, int item_begin, int item_end) {
  direct_run<MaccF32>(s, x, packed, bias, slope, y, item_begin, item_end);
}

}  // namespace dpmt::kernels
