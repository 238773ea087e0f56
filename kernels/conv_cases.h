// SPDX-License-Identifier: Apache-2.0
// The convolution cases that drive both the kernel tests (tests/cpp/test_kernels.cpp) and the
// kernel benchmarks (bench/bench_engine.cpp, BM_ConvKernel), and ConvKernelRun, which runs one
// table entry (kernels/conv_table.h) on one case the way the engine does. Test and benchmark
// code only: header-only, not part of the library.
#pragma once

#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "kernels/conv_table.h"
#include "kernels/kernels.h"

namespace dpmt::kernels {

struct ConvCase {
  int cin, size, cout, k, stride, pt, pb;  // square input and kernel; padding top/left, bottom/right
};

inline ConvShape conv_case_shape(const ConvCase& c) {
  ConvShape s{};
  s.in_channels = c.cin;
  s.in_h = s.in_w = c.size;
  s.out_channels = c.cout;
  s.kernel = c.k;
  s.stride = c.stride;
  s.pad_top = s.pad_left = c.pt;
  s.out_h = s.out_w = (c.size + c.pt + c.pb - c.k) / c.stride + 1;
  return s;
}

// The paper configuration's blocks (128 px) and odd shapes. Benchmarks run the first seven.
inline constexpr ConvCase kConvCases[] = {
    {1, 128, 32, 7, 2, 2, 3},   // paper block 1 (Keras same, stride 2)
    {32, 64, 32, 3, 1, 0, 0},   // block 2 (valid)
    {32, 31, 64, 3, 1, 1, 1},   // block 3
    {64, 15, 128, 3, 1, 1, 1},  // block 4
    {128, 7, 256, 3, 1, 1, 1},  // block 5
    {256, 3, 512, 3, 1, 1, 1},  // block 6
    {1, 64, 16, 7, 2, 2, 3},    // the 64 px models' block 1
    {1, 128, 32, 7, 2, 3, 3},   // PyTorch-style symmetric padding
    {3, 17, 5, 5, 3, 2, 1},     // odd sizes: channels not a multiple of 8, stride 3
    {8, 9, 13, 3, 2, 0, 2},
    {2, 5, 7, 1, 1, 0, 0},      // 1x1
    {3, 17, 13, 5, 1, 2, 1},    // odd channels (a half-empty bf16 pair), 5x5, asymmetric padding
    {5, 9, 7, 1, 1, 0, 0},
    {2, 6, 9, 3, 1, 2, 3},      // padding wider than the kernel reach
    {16, 5, 48, 3, 1, 1, 1},    // channel-major shapes
    {8, 11, 16, 3, 1, 0, 0},
    {4, 2, 32, 3, 1, 1, 1},
    {7, 4, 9, 3, 1, 1, 1},      // Winograd: 2 x 2 tiles
    {16, 3, 24, 3, 1, 0, 0},    // a single output pixel (one tile, three quarters padding)
    {4, 40, 3, 3, 1, 2, 0},     // 20 tiles per row: blocks of 32 start inside tile rows
    {3, 17, 13, 3, 1, 2, 0},    // odd size, asymmetric padding, odd channels (half-empty pairs)
    {5, 6, 32, 3, 1, 1, 1},     // 3 x 3 tiles, one channel chunk (channel vectors)
    {3, 9, 64, 3, 1, 0, 1},     // 8 x 8 outputs, 16 tiles, two chunks (channel vectors)
    {8, 2, 12, 3, 1, 1, 1},     // 4 pixels, less than half a panel of channels (few-pixel tiles)
    {2, 10, 32, 3, 1, 1, 2},    // 11 x 11 outputs: 36 tiles, 25 under the pool
};
inline constexpr int kBenchConvCases = 7;

// One table entry on one case: the input in the entry's layout (bf16 channel pairs for a padded
// bf16 entry), packed weights, per-thread scratch for two threads, the shared buffer; run()
// prepares and runs the work items in two halves (threads 0 and 1), as a two-thread session
// might split them; output() gives the compact result. Outputs start as NaN, so an unwritten
// element shows.
struct ConvKernelRun {
  const ConvKernel& k;
  ConvShape s;
  std::vector<uint32_t> in, packed;  // 4-byte words: floats or bf16 pairs
  std::vector<float> y, scratch, shared;
  ConvCall call;

  ConvKernelRun(const ConvKernel& kernel, const ConvShape& shape, const std::vector<float>& x,
                const std::vector<float>& weight, const float* bias, const float* slope)
      : k(kernel), s(shape) {
    call.s = s;
    // The input in the entry's layout (zero padding, slack after the last plane), as the
    // session plan lays it out.
    call.in = conv_input_layout(k, s);
    const size_t planes = call.in.pairs ? size_t(s.in_channels + 1) / 2 : size_t(s.in_channels);
    in.assign(planes * call.in.plane + call.in.offset + kConvDirectSlack, 0u);
    const Strided src{s.in_w, size_t(s.in_h) * s.in_w, 0, false};
    relayout_f32_ref(s.in_channels, s.in_h, s.in_w, false, x.data(), src, in.data(), call.in, 0, s.in_channels);
    y.assign(size_t(s.out_channels) * conv_output_layout(k, s).plane, std::numeric_limits<float>::quiet_NaN());
    packed.resize(k.packed_words(s));
    k.pack(s, weight.data(), packed.data());
    call.scratch_stride = k.scratch_floats(s) + 16;
    scratch.assign(2 * call.scratch_stride, 0.f);
    shared.assign(k.shared_floats(s, 1) + 16, 0.f);
    call.x = in.data();
    call.packed = packed.data();
    call.bias = bias;
    call.slope = slope;
    call.y = y.data();
    call.scratch = scratch.data();
    call.shared = shared.data();
  }

  void run() {
    if (k.prepare) {
      const int n = k.prepare_items(s);
      k.prepare(call, 0, n / 2);
      k.prepare(call, n / 2, n);
    }
    const int n = k.work_items(s, 1, false);
    k.run(call, 0, n / 2, 0);
    k.run(call, n / 2, n, 1);
  }

  // The output as compact planes (the valid pixels of wide rows).
  std::vector<float> output() const {
    const Strided l = conv_output_layout(k, s);
    std::vector<float> o(size_t(s.out_channels) * s.P());
    for (int n = 0; n < s.out_channels; ++n)
      for (int r = 0; r < s.out_h; ++r)
        for (int c = 0; c < s.out_w; ++c)
          o[(size_t(n) * s.out_h + r) * s.out_w + c] = y[n * l.plane + size_t(r) * l.row + c];
    return o;
  }
};

}  // namespace dpmt::kernels
