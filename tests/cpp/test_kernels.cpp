// SPDX-License-Identifier: Apache-2.0
// Optimised kernels against their plain references, over the paper's shapes and odd ones.
// Outputs are pre-filled with NaN so an unwritten element fails.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <random>
#include <vector>

#include "kernels/bf16_scalar.h"
#include "kernels/conv_cases.h"
#include "kernels/conv_table.h"
#include "kernels/kernels.h"

using namespace dpmt::kernels;

namespace {

std::vector<float> randv(size_t n, std::mt19937& g, float lo = -1.f, float hi = 1.f) {
  std::uniform_real_distribution<float> d(lo, hi);
  std::vector<float> v(n);
  for (float& x : v) x = d(g);
  return v;
}

ConvShape shape_of(const ConvCase& c) { return conv_case_shape(c); }

// The instruction sets this CPU runs, from the one DPMT_ISA caps at (the best when unset) down to
// the reference: what a CPU without the higher sets would run.
std::vector<const Isa*> isas_under_test() {
  const Isa* top = select_isa(std::getenv("DPMT_ISA")).isa;
  std::vector<const Isa*> out;
  bool on = false;
  for (int i = 0; i < kIsaCount; ++i) {
    on = on || kIsas[i] == top;
    if (on && kIsas[i]->supported()) out.push_back(kIsas[i]);
  }
  return out;
}

// Whether `isa`'s bf16 variants are under test: they run here and DPMT_ISA allows them ("avx512"
// caps below AVX512-BF16, as on an Ice Lake).
bool bf16_under_test(const Isa* isa) {
  const IsaChoice top = select_isa(std::getenv("DPMT_ISA"));
  return isa == top.isa ? top.bf16 : isa_runs_bf16(*isa);
}

// Random input, weights, bias and PReLU slopes (some negative) for one layer.
struct ConvData {
  std::vector<float> x, w, b, sl;
};
ConvData random_conv(const ConvShape& s, std::mt19937& g) {
  ConvData d;
  d.x = randv(size_t(s.in_channels) * s.in_h * s.in_w, g);
  d.w = randv(size_t(s.out_channels) * s.K(), g, -0.3f, 0.3f);
  d.b = randv(size_t(s.out_channels), g);
  d.sl = randv(size_t(s.out_channels), g, -0.2f, 0.5f);
  return d;
}

// The scalar reference output of layer s on d; with bf16, on bf16-rounded inputs and weights
// (what the bf16 kernels must reproduce up to summation order).
std::vector<float> reference_conv(const ConvShape& s, const ConvData& d, bool bf16 = false) {
  std::vector<float> y(size_t(s.out_channels) * s.P(), std::numeric_limits<float>::quiet_NaN());
  (bf16 ? conv_reference_bf16 : conv_reference_f32)(s, d.x.data(), d.w.data(), d.b.data(), d.sl.data(), y.data());
  return y;
}

}  // namespace

#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, ConvAvx512MatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512: only the reference kernels run here";
  std::mt19937 g(1);
  for (const ConvCase& c : kConvCases) {
    const ConvShape s = shape_of(c);
    auto [x, w, b, sl] = random_conv(s, g);
    const size_t ny = size_t(s.out_channels) * s.P();
    std::vector<float> ref(ny, std::numeric_limits<float>::quiet_NaN()), opt = ref;
    conv_reference_f32(s, x.data(), w.data(), b.data(), sl.data(), ref.data());
    std::vector<float> packed(conv_pixel_tiles_packed_weight_floats(s));
    conv_pixel_tiles_pack_weights(s, w.data(), packed.data());
    std::vector<float> scratch(conv_pixel_tiles_f32_avx512_scratch_floats(s) + 16);
    const int items = conv_pixel_tiles_f32_avx512_work_items(s);
    // Split the work items in two, as two threads would.
    conv_pixel_tiles_f32_avx512(s, x.data(), packed.data(), b.data(), sl.data(), opt.data(), scratch.data(), 0,
                      items / 2);
    conv_pixel_tiles_f32_avx512(s, x.data(), packed.data(), b.data(), sl.data(), opt.data(), scratch.data(),
                      items / 2, items);
    for (size_t i = 0; i < ny; ++i) {
      ASSERT_TRUE(std::isfinite(opt[i])) << "element " << i << " not written, case cin=" << c.cin
                                         << " size=" << c.size << " cout=" << c.cout;
      ASSERT_NEAR(opt[i], ref[i], 1e-4f * (1.f + std::fabs(ref[i])))
          << "first difference at element " << i << " (channel " << i / s.P() << ", pixel "
          << i % s.P() << "), case cin=" << c.cin << " size=" << c.size << " cout=" << c.cout;
    }
  }
}
#endif

#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, ConvChannelMajorAvx512MatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(6);
  int covered = 0;
  for (const ConvCase& c : kConvCases) {
    const ConvShape s = shape_of(c);
    if (!conv_channel_major_applicable(s)) continue;
    ++covered;
    auto [x, w, b, sl] = random_conv(s, g);
    const size_t ny = size_t(s.out_channels) * s.P();
    std::vector<float> ref(ny, NAN), opt(ny, NAN);
    conv_reference_f32(s, x.data(), w.data(), b.data(), sl.data(), ref.data());
    std::vector<float> packed(conv_channel_major_packed_weight_floats(s)), col(conv_channel_major_col_floats(s));
    conv_channel_major_pack_weights(s, w.data(), packed.data());
    conv_channel_major_im2col(s, x.data(), col.data());
    const int items = conv_channel_major_f32_avx512_work_items(s);
    conv_channel_major_f32_avx512(s, col.data(), packed.data(), b.data(), sl.data(), opt.data(), 0, items / 2);
    conv_channel_major_f32_avx512(s, col.data(), packed.data(), b.data(), sl.data(), opt.data(), items / 2, items);
    for (size_t i = 0; i < ny; ++i)
      ASSERT_NEAR(opt[i], ref[i], 1e-4f * (1.f + std::fabs(ref[i])))
          << "first difference at element " << i << ", case cin=" << c.cin << " size=" << c.size << " cout=" << c.cout;
  }
  EXPECT_GE(covered, 4);  // blocks 5, 6 of the paper and the extra cases
}
#endif

// The channel-major im2col (16 channels per gather where the taps allow, the rest one by one)
// against its definition: value for value, zeros in the padding.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, ChannelMajorIm2colMatchesDefinition) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(13);
  // cin, size, cout, kernel, stride, pad top/left, pad bottom/right
  const ConvCase cases[] = {{256, 3, 512, 3, 1, 1, 1}, {20, 4, 16, 3, 1, 1, 1}, {33, 6, 16, 5, 2, 2, 1},
                            {17, 7, 16, 7, 1, 3, 3}, {5, 9, 16, 9, 1, 4, 4}, {16, 2, 16, 1, 1, 0, 0}};
  for (const ConvCase& c : cases) {
    const ConvShape s = shape_of(c);
    const auto x = randv(size_t(s.in_channels) * s.in_h * s.in_w, g);
    std::vector<float> col(conv_channel_major_col_floats(s), NAN);
    conv_channel_major_im2col(s, x.data(), col.data());
    size_t i = 0;
    for (int oy = 0; oy < s.out_h; ++oy)
      for (int ox = 0; ox < s.out_w; ++ox)
        for (int ci = 0; ci < s.in_channels; ++ci)
          for (int ky = 0; ky < s.kernel; ++ky)
            for (int kx = 0; kx < s.kernel; ++kx, ++i) {
              const int iy = oy * s.stride - s.pad_top + ky, ix = ox * s.stride - s.pad_left + kx;
              const bool in = iy >= 0 && iy < s.in_h && ix >= 0 && ix < s.in_w;
              const float want = in ? x[(size_t(ci) * s.in_h + iy) * s.in_w + ix] : 0.f;
              ASSERT_EQ(col[i], want) << "cin=" << c.cin << " k=" << c.k << " pixel " << oy << "," << ox
                                      << " channel " << ci << " tap " << ky << "," << kx;
            }
    ASSERT_EQ(i, col.size());
  }
}
#endif

TEST(Kernels, ConvReferenceKnownValues) {
  // 1 input channel 3x3 ones, 3x3 kernel of ones, pad 1: centre 9, corners 4, edges 6.
  ConvShape s = shape_of({1, 3, 1, 3, 1, 1, 1});
  std::vector<float> x(9, 1.f), w(9, 1.f), b{-5.f}, sl{0.5f}, y(9);
  conv_reference_f32(s, x.data(), w.data(), b.data(), sl.data(), y.data());
  EXPECT_FLOAT_EQ(y[4], 4.f);          // 9 - 5
  EXPECT_FLOAT_EQ(y[0], -0.5f);        // (4 - 5) * 0.5, PReLU on the negative side
  EXPECT_FLOAT_EQ(y[1], 1.f);          // 6 - 5
}

#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, MatvecAvx512MatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(2);
  for (int rows : {1, 3, 4, 7, 64, 2048}) {
    for (int cols : {1, 4, 15, 16, 17, 100, 512}) {
      auto W = randv(size_t(rows) * cols, g), x = randv(size_t(cols), g), b = randv(size_t(rows), g);
      std::vector<float> ref(size_t(rows), NAN), opt(size_t(rows), NAN);
      matvec_f32_ref(W.data(), cols, x.data(), b.data(), ref.data(), 0, rows);
      matvec_f32_avx512(W.data(), cols, x.data(), b.data(), opt.data(), 0, rows / 2);
      matvec_f32_avx512(W.data(), cols, x.data(), b.data(), opt.data(), rows / 2, rows);
      for (int r = 0; r < rows; ++r)
        ASSERT_NEAR(opt[r], ref[r], 1e-4f * (1.f + std::fabs(ref[r]))) << rows << "x" << cols << " row " << r;
    }
  }
}
#endif

// Walking the rows backwards (the decoder's alternating sweeps) gives the same bits, over any
// row range (group tails at either end), fp32 and bf16, and writes no row outside the range.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, MatvecReverseEqualsForwardBitForBit) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(21);
  for (int cols : {4, 17, 512}) {
    const int rows = 43;
    auto W = randv(size_t(rows) * cols, g), x = randv(size_t(cols), g), b = randv(size_t(rows), g);
    const size_t w2 = matvec_bf16_row_words(cols);
    std::vector<uint32_t> Wb(size_t(rows) * w2), xb(w2 + 16, 0u);
    if (cpu_has_avx512_bf16()) {  // the packing is compiled for AVX512-BF16 (SIGILL without it)
      matvec_bf16_pack(W.data(), rows, cols, Wb.data());
      matvec_bf16_convert_x(x.data(), cols, xb.data());
    }
    for (auto [r0, r1] : {std::pair{0, 43}, std::pair{3, 40}, std::pair{5, 6}, std::pair{8, 16}}) {
      for (int bf16 = 0; bf16 < (cpu_has_avx512_bf16() ? 2 : 1); ++bf16) {
        std::vector<float> fwd(size_t(rows), NAN), rev(size_t(rows), NAN);
        if (bf16) {
          matvec_bf16_avx512(Wb.data(), cols, xb.data(), b.data(), fwd.data(), r0, r1, false);
          matvec_bf16_avx512(Wb.data(), cols, xb.data(), b.data(), rev.data(), r0, r1, true);
        } else {
          matvec_f32_avx512(W.data(), cols, x.data(), b.data(), fwd.data(), r0, r1, false);
          matvec_f32_avx512(W.data(), cols, x.data(), b.data(), rev.data(), r0, r1, true);
        }
        for (int r = 0; r < rows; ++r) {
          const bool inside = r >= r0 && r < r1;
          ASSERT_EQ(inside, !std::isnan(rev[size_t(r)])) << "row " << r << " of [" << r0 << ", " << r1 << ")";
          if (inside) {
            ASSERT_EQ(0, std::memcmp(&fwd[size_t(r)], &rev[size_t(r)], sizeof(float)))
                << (bf16 ? "bf16" : "fp32") << " cols=" << cols << " row " << r;
          }
        }
      }
    }
  }
}
#endif

TEST(Kernels, MaxPoolFloor) {
  // 5x5 input -> 2x2 output; the last row/column is dropped (floor).
  std::vector<float> x(25);
  for (int i = 0; i < 25; ++i) x[i] = float(i);
  std::vector<float> y(4, NAN);
  relayout_f32_ref(1, 5, 5, true, x.data(), Strided{5, 25, 0, false}, y.data(), Strided{2, 4, 0, false}, 0, 1);
  EXPECT_EQ(y[0], 6.f);
  EXPECT_EQ(y[1], 8.f);
  EXPECT_EQ(y[2], 16.f);
  EXPECT_EQ(y[3], 18.f);
}

TEST(Kernels, LstmPointwiseGates) {
  const int H = 3;
  std::vector<float> gates = {0, 10, -10, /*f*/ 0, 0, 0, /*g*/ 0.5f, 0.5f, 0.5f, /*o*/ 0, 0, 0};
  std::vector<float> c(H, 1.f), h(H, 0.f);
  lstm_pointwise_f32_ref(H, H, gates.data(), Gate::hard_sigmoid, c.data(), h.data());
  // hard_sigmoid(0) = 0.5, hard_sigmoid(10) = 1, hard_sigmoid(-10) = 0
  EXPECT_NEAR(c[0], 0.5f * 1 + 0.5f * std::tanh(0.5f), 1e-6);
  EXPECT_NEAR(c[1], 0.5f * 1 + 1.0f * std::tanh(0.5f), 1e-6);
  EXPECT_NEAR(c[2], 0.5f * 1 + 0.0f, 1e-6);
  EXPECT_NEAR(h[2], 0.5f * std::tanh(0.5f), 1e-6);
  std::vector<float> c2(H, 1.f), h2(H, 0.f);
  lstm_pointwise_f32_ref(H, H, gates.data(), Gate::sigmoid, c2.data(), h2.data());
  EXPECT_NEAR(c2[1], 0.5f + (1.f / (1.f + std::exp(-10.f))) * std::tanh(0.5f), 1e-6);
}

#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, PointwiseAvx512MatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(4);
  for (int H : {1, 15, 16, 33, 512}) {
    for (Gate gate : {Gate::sigmoid, Gate::hard_sigmoid}) {
      auto gates = randv(size_t(4 * H), g, -12.f, 12.f);
      gates[0] = 0.f;
      if (H > 1) gates[1] = -100.f;
      auto c0 = randv(size_t(H), g, -3.f, 3.f);
      std::vector<float> c1 = c0, c2 = c0, h1(size_t(H), NAN), h2(size_t(H), NAN);
      lstm_pointwise_f32_ref(H, H, gates.data(), gate, c1.data(), h1.data());
      // In two unit ranges, as two threads run it (the first a multiple of 16 units).
      const int u = H >= 32 ? 16 : H;
      lstm_pointwise_f32_avx512(u, H, gates.data(), gate, c2.data(), h2.data());
      lstm_pointwise_f32_avx512(H - u, H, gates.data() + u, gate, c2.data() + u, h2.data() + u);
      for (int j = 0; j < H; ++j) {
        ASSERT_NEAR(c2[j], c1[j], 1e-6f * (1 + std::fabs(c1[j]))) << "H=" << H << " j=" << j;
        ASSERT_NEAR(h2[j], h1[j], 1e-6f) << "H=" << H << " j=" << j;
      }
    }
  }
  std::vector<float> x;
  for (float v = -20.f; v <= 20.f; v += 0.01f) x.push_back(v);
  x.push_back(1e-8f);
  x.push_back(-90.f);
  std::vector<float> a = x, b = x;
  tanh_f32_ref(a.data(), int(a.size()));
  tanh_f32_avx512(b.data(), int(b.size()));
  for (size_t i = 0; i < x.size(); ++i) ASSERT_NEAR(b[i], a[i], 2e-7f) << "x=" << x[i];
}
#endif

// The decoder's input term, gates += bias + W x over a few inputs: bit for bit (the same
// rounded products and sums), over whole and partial row ranges, nothing outside written; and
// the reference against double precision.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, LstmInputAddMatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(12);
  for (int rows : {1, 16, 37, 2048}) {
    for (int in : {1, 4, 5}) {
      auto w_t = randv(size_t(rows) * in, g), bias = randv(size_t(rows), g), x = randv(size_t(in), g, -3.f, 3.f);
      auto gates = randv(size_t(rows), g, -5.f, 5.f);
      for (auto [r0, r1] : {std::pair{0, rows}, std::pair{rows / 3, rows - rows / 5}}) {
        std::vector<float> a = gates, b = gates;
        lstm_input_add_f32_ref(rows, in, w_t.data(), bias.data(), x.data(), a.data(), r0, r1);
        lstm_input_add_f32_avx512(rows, in, w_t.data(), bias.data(), x.data(), b.data(), r0, r1);
        for (int r = 0; r < rows; ++r) {
          ASSERT_EQ(std::memcmp(&a[r], &b[r], sizeof(float)), 0) << "rows=" << rows << " in=" << in << " r=" << r;
          if (r < r0 || r >= r1) {
            ASSERT_EQ(a[r], gates[r]) << "written outside [r0, r1): r=" << r;
            continue;
          }
          double e = bias[size_t(r)];
          for (int i = 0; i < in; ++i) e += double(w_t[size_t(i) * rows + r]) * x[size_t(i)];
          ASSERT_NEAR(a[r], gates[r] + e, 1e-5 * (1 + std::fabs(gates[r] + e))) << "r=" << r;
        }
      }
    }
  }
}
#endif

// bf16 kernels against the fp32 reference run on bf16-rounded weights and inputs: only the
// summation order may differ, so the tolerance stays tight and a wrong pairing fails.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, Bf16ConvAndMatvecMatchRoundedReference) {
  if (!cpu_has_avx512_bf16()) GTEST_SKIP() << "CPU has no AVX512-BF16";
  std::mt19937 g(7);
  int cm_cases = 0;
  for (const ConvCase& c : kConvCases) {
    const ConvShape s = shape_of(c);
    const ConvData d = random_conv(s, g);
    // (named references, not a structured binding: clang 14 cannot capture those in lambdas)
    const std::vector<float>&x = d.x, &w = d.w, &b = d.b, &sl = d.sl;
    const size_t ny = size_t(s.out_channels) * s.P();
    const std::vector<float> ref = reference_conv(s, d, true);
    std::vector<float> opt(ny, NAN);
    std::vector<uint32_t> packed(conv_pixel_tiles_bf16_packed_weight_words(s));
    conv_pixel_tiles_bf16_pack_weights(s, w.data(), packed.data());
    std::vector<float> scratch(conv_pixel_tiles_bf16_scratch_floats(s));
    const int items = conv_pixel_tiles_f32_avx512_work_items(s);
    conv_pixel_tiles_bf16_avx512(s, x.data(), packed.data(), b.data(), sl.data(), opt.data(), scratch.data(), 0, items);
    for (size_t i = 0; i < ny; ++i)
      ASSERT_NEAR(opt[i], ref[i], 1e-4f * (1.f + std::fabs(ref[i]))) << "pixel-tile bf16, element " << i
                                                                       << ", case cin=" << c.cin << " cout=" << c.cout;
    if (!conv_channel_major_applicable(s)) continue;
    ++cm_cases;
    std::vector<uint32_t> cmp(conv_channel_major_bf16_packed_weight_words(s)), colb(conv_channel_major_bf16_col_words(s));
    std::vector<float> col(conv_channel_major_col_floats(s)), opt2(ny, NAN);
    conv_channel_major_bf16_pack_weights(s, w.data(), cmp.data());
    conv_channel_major_im2col(s, x.data(), col.data());
    conv_channel_major_bf16_convert_col(s, col.data(), colb.data());
    conv_channel_major_bf16_avx512(s, colb.data(), cmp.data(), b.data(), sl.data(), opt2.data(), 0,
                          conv_channel_major_f32_avx512_work_items(s));
    for (size_t i = 0; i < ny; ++i)
      ASSERT_NEAR(opt2[i], ref[i], 1e-4f * (1.f + std::fabs(ref[i]))) << "channel-major bf16, element " << i;
  }
  EXPECT_GE(cm_cases, 2);
  for (int rows : {1, 5, 64, 2048}) {
    for (int cols : {1, 4, 31, 32, 33, 512}) {
      auto W = randv(size_t(rows) * cols, g), x = randv(size_t(cols), g), b = randv(size_t(rows), g);
      std::vector<float> ref(size_t(rows), NAN), opt(size_t(rows), NAN);
      matvec_bf16_ref(W.data(), cols, x.data(), b.data(), ref.data(), 0, rows);
      std::vector<uint32_t> Wb(size_t(rows) * matvec_bf16_row_words(cols)), xb(matvec_bf16_row_words(cols) + 16);
      matvec_bf16_pack(W.data(), rows, cols, Wb.data());
      matvec_bf16_convert_x(x.data(), cols, xb.data());
      matvec_bf16_avx512(Wb.data(), cols, xb.data(), b.data(), opt.data(), 0, rows);
      for (int r = 0; r < rows; ++r)
        ASSERT_NEAR(opt[r], ref[r], 1e-4f * (1.f + std::fabs(ref[r]))) << rows << "x" << cols << " row " << r;
    }
  }
}
#endif

// ---------------------------------------------------------------- direct stride-1 convolution
namespace {
// The cases the direct kernel (and the Winograd kernels on its layouts) can run.
std::vector<ConvCase> direct_cases() {
  std::vector<ConvCase> v;
  for (const ConvCase& c : kConvCases)
    if (conv_direct_applicable(conv_case_shape(c))) v.push_back(c);
  return v;
}

// Zero-padded direct-kernel input built from a compact one with the reference relayout; the
// slack after the last plane holds a large finite value that no valid output may see.
std::vector<float> padded_input(const ConvShape& s, const std::vector<float>& x) {
  const DirectGeom g = conv_direct_geom(s);
  std::vector<float> xp(size_t(s.in_channels) * g.in_plane + kConvDirectSlack, 0.f);
  for (size_t i = size_t(s.in_channels) * g.in_plane; i < xp.size(); ++i) xp[i] = 1e30f;
  Strided src{s.in_w, size_t(s.in_h) * s.in_w, 0, false};
  Strided dst{g.Wp, g.in_plane, size_t(s.pad_top) * g.Wp + s.pad_left, false};
  relayout_f32_ref(s.in_channels, s.in_h, s.in_w, false, x.data(), src, xp.data(), dst, 0, s.in_channels);
  return xp;
}

// The same as bf16 channel pairs (the bf16 direct and Winograd kernels' input); zero slack.
std::vector<uint32_t> padded_pairs_input(const ConvShape& s, const std::vector<float>& x) {
  const DirectGeom g = conv_direct_geom(s);
  std::vector<uint32_t> xb(size_t((s.in_channels + 1) / 2) * g.in_plane + kConvDirectSlack, 0u);
  Strided src{s.in_w, size_t(s.in_h) * s.in_w, 0, false};
  Strided dst{g.Wp, g.in_plane, size_t(s.pad_top) * g.Wp + s.pad_left, true};
  relayout_f32_ref(s.in_channels, s.in_h, s.in_w, false, x.data(), src, xb.data(), dst, 0, s.in_channels);
  return xb;
}

// Valid outputs of a wide result equal the reference; the plane tails are never written.
void expect_wide_matches(const ConvShape& s, const std::vector<float>& wide, const std::vector<float>& ref,
                         const char* what) {
  const DirectGeom g = conv_direct_geom(s);
  for (int n = 0; n < s.out_channels; ++n) {
    for (int oy = 0; oy < s.out_h; ++oy)
      for (int ox = 0; ox < s.out_w; ++ox) {
        const float r = ref[(size_t(n) * s.out_h + oy) * s.out_w + ox];
        const float o = wide[n * g.out_plane + size_t(oy) * g.Wp + ox];
        ASSERT_NEAR(o, r, 1e-4f * (1.f + std::fabs(r)))
            << what << ": channel " << n << " pixel (" << oy << ", " << ox << "), case cin=" << s.in_channels
            << " size=" << s.in_h << " cout=" << s.out_channels << " k=" << s.kernel;
      }
    for (size_t q = size_t(s.out_h) * g.Wp; q < g.out_plane; ++q)
      ASSERT_TRUE(std::isnan(wide[n * g.out_plane + q])) << what << ": wrote past the wide rows of channel " << n;
  }
}
}  // namespace

#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, DirectConvMatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(11);
  for (const ConvCase& c : direct_cases()) {
    const ConvShape s = shape_of(c);
    const ConvData d = random_conv(s, g);
    // (named references, not a structured binding: clang 14 cannot capture those in lambdas)
    const std::vector<float>&x = d.x, &w = d.w, &b = d.b, &sl = d.sl;
    std::vector<float> ref = reference_conv(s, d);
    const std::vector<float> xp = padded_input(s, x);
    std::vector<float> packed(conv_pixel_tiles_packed_weight_floats(s));
    conv_pixel_tiles_pack_weights(s, w.data(), packed.data());
    const DirectGeom geom = conv_direct_geom(s);
    std::vector<float> wide(size_t(s.out_channels) * geom.out_plane, NAN);
    const int items = conv_direct_work_items(s);
    conv_direct_f32_avx512(s, xp.data(), packed.data(), b.data(), sl.data(), wide.data(), 0, items / 3);
    conv_direct_f32_avx512(s, xp.data(), packed.data(), b.data(), sl.data(), wide.data(), items / 3, items);
    expect_wide_matches(s, wide, ref, "fp32 direct");
  }
  ConvShape strided = shape_of({8, 9, 13, 3, 2, 0, 2});
  EXPECT_FALSE(conv_direct_applicable(strided));
}
#endif

// Winograd F(2x2, 3x3) on the direct kernel's layouts: every 3x3 direct case (odd and even
// output sizes, valid and padded), the work split anywhere, the plane tails never written.
// The fused pool's output checked against the 2x2/stride-2 max (floor) of the reference: pooled
// holds layout pl (fp32), and nothing outside its pixels may be written (pre-filled with NaN).
void expect_pooled_matches(const ConvShape& s, const std::vector<float>& pooled, const Strided& pl,
                           const std::vector<float>& ref, const char* what) {
  std::vector<bool> written(pooled.size(), false);
  for (int n = 0; n < s.out_channels; ++n)
    for (int py = 0; py < s.out_h / 2; ++py)
      for (int px = 0; px < s.out_w / 2; ++px) {
        float r = -INFINITY;
        for (int a = 0; a < 2; ++a)
          for (int c = 0; c < 2; ++c) r = std::max(r, ref[(size_t(n) * s.out_h + 2 * py + a) * s.out_w + 2 * px + c]);
        const size_t at = pl.offset + n * pl.plane + size_t(py) * pl.row + px;
        written[at] = true;
        ASSERT_NEAR(pooled[at], r, 1e-4f * (1.f + std::fabs(r)))
            << what << ": channel " << n << " pixel (" << py << ", " << px << "), case cin=" << s.in_channels
            << " size=" << s.in_h;
      }
  for (size_t i = 0; i < pooled.size(); ++i)
    if (!written[i]) {
      ASSERT_TRUE(std::isnan(pooled[i])) << what << " wrote outside its pixels at " << i;
    }
}

// Winograd F(2x2, 3x3) on the direct kernel's layouts, both variants (tile blocks; channel
// vectors for few tiles): every 3x3 direct case (odd and even output sizes, valid and padded),
// the work split anywhere, wide output (plane tails never written) and the fused pool.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, WinogradConvMatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(13);
  int cases = 0, cv_cases = 0;
  const std::vector<ConvCase> all = direct_cases();
  for (const ConvCase& c : all) {
    const ConvShape s = shape_of(c);
    if (!conv_winograd_applicable(s)) {
      EXPECT_NE(s.kernel, 3) << "a stride-1 3x3 case the Winograd kernel refuses";
      continue;
    }
    ++cases;
    const ConvData d = random_conv(s, g);
    // (named references, not a structured binding: clang 14 cannot capture those in lambdas)
    const std::vector<float>&x = d.x, &w = d.w, &b = d.b, &sl = d.sl;
    std::vector<float> ref = reference_conv(s, d);
    const std::vector<float> xp = padded_input(s, x);
    const DirectGeom geom = conv_direct_geom(s);
    const int ph = s.out_h / 2, pw = s.out_w / 2;
    // pooled output: a padded layout (row 3 wider, one pixel of offset)
    const Strided pl{pw + 3, size_t(ph + 2) * size_t(pw + 3), size_t(pw + 3) + 1, false};
    // Runs a variant with its work split in uneven pieces, as a thread pool would hand them out.
    auto run = [&](int items, int step, const auto& part) {
      for (int i0 = 0; i0 < items;) {
        const int i1 = std::min(items, i0 + 1 + i0 % step);
        part(i0, i1);
        i0 = i1;
      }
    };
    {
      std::vector<float> packed(conv_winograd_packed_weight_floats(s));
      conv_winograd_pack_weights(s, w.data(), packed.data());
      // Scratch pre-filled with NaN: no valid output may depend on a lane the kernel did not write.
      std::vector<float> scratch(conv_winograd_scratch_floats(s), NAN);
      std::vector<float> wide(size_t(s.out_channels) * geom.out_plane, NAN);
      run(conv_winograd_work_items(s, false), 3, [&](int i0, int i1) {
        conv_winograd_f32_avx512(s, xp.data(), geom.Wp, geom.in_plane, packed.data(), b.data(), sl.data(), wide.data(),
                               nullptr, scratch.data(), i0, i1);
      });
      expect_wide_matches(s, wide, ref, "fp32 winograd");
      // The same input in a wider layout (rows 3 floats longer, a larger plane, junk around the
      // padded extent), as when a block reads the previous block's wide rows in place: the
      // same bits.
      const int row2 = geom.Wp + 3;
      const size_t plane2 = size_t(geom.Hp + 1) * row2 + 5;
      std::vector<float> x2(size_t(s.in_channels) * plane2 + 64, 1e30f);
      for (int ci = 0; ci < s.in_channels; ++ci)
        for (int r = 0; r < geom.Hp; ++r)
          for (int q = 0; q < geom.Wp; ++q) x2[ci * plane2 + size_t(r) * row2 + q] = xp[ci * geom.in_plane + size_t(r) * geom.Wp + q];
      std::vector<float> wide2(wide.size(), NAN);
      run(conv_winograd_work_items(s, false), 2, [&](int i0, int i1) {
        conv_winograd_f32_avx512(s, x2.data(), row2, plane2, packed.data(), b.data(), sl.data(), wide2.data(), nullptr,
                               scratch.data(), i0, i1);
      });
      for (size_t i = 0; i < wide.size(); ++i)
        if (!std::isnan(wide[i])) {
          ASSERT_EQ(wide2[i], wide[i]) << "fp32 winograd with a wider input layout, element " << i;
        }
      if (ph > 0 && pw > 0) {
        std::vector<float> pooled(size_t(s.out_channels) * pl.plane + 64, NAN);
        run(conv_winograd_work_items(s, true), 2, [&](int i0, int i1) {
          conv_winograd_f32_avx512(s, xp.data(), geom.Wp, geom.in_plane, packed.data(), b.data(), sl.data(),
                                 pooled.data(), &pl, scratch.data(), i0, i1);
        });
        expect_pooled_matches(s, pooled, pl, ref, "fp32 winograd, fused pool");
      }
    }
    if (!conv_winograd_cv_applicable(s)) continue;
    ++cv_cases;
    std::vector<float> packed(conv_winograd_cv_packed_weight_floats(s));
    conv_winograd_cv_pack_weights(s, w.data(), packed.data());
    std::vector<float> V(conv_winograd_cv_v_floats(s), NAN), scratch(conv_winograd_cv_scratch_floats(s), NAN);
    for (const bool pooled_out : {false, true}) {
      if (pooled_out && (ph == 0 || pw == 0)) continue;
      run(s.in_channels, 2, [&](int c0, int c1) {
        conv_winograd_cv_input_f32_avx512(s, xp.data(), pooled_out, V.data(), c0, c1);
      });
      std::vector<float> out(pooled_out ? size_t(s.out_channels) * pl.plane + 64 : size_t(s.out_channels) * geom.out_plane,
                             NAN);
      run(conv_winograd_cv_work_items(s), 1, [&](int i0, int i1) {
        conv_winograd_cv_f32_avx512(s, V.data(), packed.data(), b.data(), sl.data(), out.data(),
                                  pooled_out ? &pl : nullptr, scratch.data(), i0, i1);
      });
      if (pooled_out)
        expect_pooled_matches(s, out, pl, ref, "fp32 winograd (channel vectors), fused pool");
      else
        expect_wide_matches(s, out, ref, "fp32 winograd (channel vectors)");
    }
  }
  EXPECT_GE(cases, 10);
  EXPECT_GE(cv_cases, 3);
  EXPECT_FALSE(conv_winograd_applicable(shape_of({8, 9, 13, 3, 2, 0, 2})));  // strided
  EXPECT_FALSE(conv_winograd_applicable(shape_of({5, 9, 7, 1, 1, 0, 0})));   // 1x1
}
#endif

// The bf16 Winograd kernel's scalar model (conv_winograd_bf16_ref, kernels/conv_reference.cpp), with
// reference_conv's indexing (out_h x out_w planes).
std::vector<float> wino_bf16_model(const ConvShape& s, const ConvData& d) {
  std::vector<float> y(size_t(s.out_channels) * s.out_h * s.out_w), scratch(conv_winograd_bf16_ref_scratch_floats(s));
  conv_winograd_bf16_ref(s, d.x.data(), d.w.data(), d.b.data(), d.sl.data(), y.data(), scratch.data());
  return y;
}

// The bf16 Winograd kernel equals its scalar model (wide output and the fused pool written as
// bf16 pairs), and stays near the fp32 convolution.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, Bf16WinogradConvMatchesRoundedModel) {
  if (!cpu_has_avx512_bf16()) GTEST_SKIP() << "CPU has no AVX512-BF16";
  std::mt19937 g(14);
  const std::vector<ConvCase> all = direct_cases();
  int cases = 0, cv_cases = 0;
  for (const ConvCase& c : all) {
    const ConvShape s = shape_of(c);
    if (!conv_winograd_applicable(s)) continue;
    ++cases;
    const ConvData d = random_conv(s, g);
    // (named references, not a structured binding: clang 14 cannot capture those in lambdas)
    const std::vector<float>&x = d.x, &w = d.w, &b = d.b, &sl = d.sl;
    const std::vector<float> model = wino_bf16_model(s, d), exact = reference_conv(s, d);
    const DirectGeom geom = conv_direct_geom(s);
    const int C2 = (s.in_channels + 1) / 2;
    const std::vector<uint32_t> xb = padded_pairs_input(s, x);
    std::vector<uint32_t> packed(conv_winograd_bf16_packed_weight_words(s));
    conv_winograd_bf16_pack_weights(s, w.data(), packed.data());
    std::vector<float> scratch(conv_winograd_bf16_scratch_floats(s), NAN);
    std::vector<float> wide(size_t(s.out_channels) * geom.out_plane, NAN);
    const int items = conv_winograd_work_items(s, false);
    conv_winograd_bf16_avx512(s, xb.data(), packed.data(), b.data(), sl.data(), wide.data(), nullptr, scratch.data(), 0,
                            items / 2);
    conv_winograd_bf16_avx512(s, xb.data(), packed.data(), b.data(), sl.data(), wide.data(), nullptr, scratch.data(),
                            items / 2, items);
    expect_wide_matches(s, wide, model, "bf16 winograd");
    for (int n = 0; n < s.out_channels; ++n)  // bf16 rounding of activations and weights: ~1 %
      for (int q = 0; q < s.out_h * s.out_w; ++q) {
        const float e = exact[size_t(n) * s.out_h * s.out_w + q];
        const float o = wide[n * geom.out_plane + size_t(q / s.out_w) * geom.Wp + q % s.out_w];
        ASSERT_NEAR(o, e, 0.05f * (1.f + std::fabs(e))) << "bf16 winograd far from fp32, channel " << n;
      }
    // Fused pool into bf16 pairs: pixel (py, px) of pair p is the word at offset + p * plane + py * row + px.
    const int ph = s.out_h / 2, pw = s.out_w / 2;
    const Strided pl{pw + 2, size_t(ph + 2) * size_t(pw + 2), size_t(pw + 2) + 1, true};
    const int P2 = (s.out_channels + 1) / 2;
    auto expect_pairs = [&](const std::vector<uint32_t>& pooled, const char* what) {
      std::vector<bool> written(pooled.size(), false);
      for (int n = 0; n < 2 * P2; ++n)
        for (int py = 0; py < ph; ++py)
          for (int px = 0; px < pw; ++px) {
            float r = 0.f;  // a missing odd channel is zero
            if (n < s.out_channels) {
              r = -INFINITY;
              for (int a = 0; a < 2; ++a)
                for (int c = 0; c < 2; ++c)
                  r = std::max(r, model[(size_t(n) * s.out_h + 2 * py + a) * s.out_w + 2 * px + c]);
            }
            const size_t at = pl.offset + size_t(n / 2) * pl.plane + size_t(py) * pl.row + px;
            written[at] = true;
            const uint32_t bits = (n % 2 ? pooled[at] & 0xFFFF0000u : pooled[at] << 16);
            float o;
            std::memcpy(&o, &bits, 4);
            ASSERT_NEAR(o, round_to_bf16(r), 1e-2f * (1.f + std::fabs(r)))
                << what << ": channel " << n << " pixel (" << py << ", " << px << ")";
          }
      for (size_t i = 0; i < pooled.size(); ++i)
        if (!written[i]) {
          ASSERT_EQ(pooled[i], 0xFFFFFFFFu) << what << " wrote outside its pixels at " << i;
        }
    };
    if (ph > 0 && pw > 0) {
      std::vector<uint32_t> pooled(size_t(P2) * pl.plane + 64, 0xFFFFFFFFu);
      conv_winograd_bf16_avx512(s, xb.data(), packed.data(), b.data(), sl.data(), pooled.data(), &pl, scratch.data(), 0,
                              conv_winograd_work_items(s, true));
      expect_pairs(pooled, "bf16 winograd, fused pool");
    }
    if (!conv_winograd_cv_applicable(s)) continue;
    ++cv_cases;  // the channel-vector variant: the same rounding, so the same model
    std::vector<uint32_t> cvw(conv_winograd_cv_bf16_packed_weight_words(s)), V(conv_winograd_cv_v_floats(s), 0u);
    conv_winograd_cv_bf16_pack_weights(s, w.data(), cvw.data());
    std::vector<float> cvs(conv_winograd_cv_scratch_floats(s), NAN);
    for (const bool pooled_out : {false, true}) {
      if (pooled_out && (ph == 0 || pw == 0)) continue;
      conv_winograd_cv_input_bf16_avx512(s, xb.data(), pooled_out, V.data(), 0, C2 / 2);
      conv_winograd_cv_input_bf16_avx512(s, xb.data(), pooled_out, V.data(), C2 / 2, C2);
      const int items = conv_winograd_cv_work_items(s);
      if (pooled_out) {
        std::vector<uint32_t> pooled(size_t(P2) * pl.plane + 64, 0xFFFFFFFFu);
        conv_winograd_cv_bf16_avx512(s, V.data(), cvw.data(), b.data(), sl.data(), pooled.data(), &pl, cvs.data(), 0,
                                   items);
        expect_pairs(pooled, "bf16 winograd (channel vectors), fused pool");
      } else {
        std::vector<float> cwide(size_t(s.out_channels) * geom.out_plane, NAN);
        conv_winograd_cv_bf16_avx512(s, V.data(), cvw.data(), b.data(), sl.data(), cwide.data(), nullptr, cvs.data(), 0,
                                   items / 2);
        conv_winograd_cv_bf16_avx512(s, V.data(), cvw.data(), b.data(), sl.data(), cwide.data(), nullptr, cvs.data(),
                                   items / 2, items);
        expect_wide_matches(s, cwide, model, "bf16 winograd (channel vectors)");
      }
    }
  }
  EXPECT_GE(cv_cases, 1);
  EXPECT_GE(cases, 6);
}
#endif

#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, Bf16DirectConvMatchesRoundedReference) {
  if (!cpu_has_avx512_bf16()) GTEST_SKIP() << "CPU has no AVX512-BF16";
  std::mt19937 g(12);
  for (const ConvCase& c : direct_cases()) {
    const ConvShape s = shape_of(c);
    const ConvData d = random_conv(s, g);
    // (named references, not a structured binding: clang 14 cannot capture those in lambdas)
    const std::vector<float>&x = d.x, &w = d.w, &b = d.b, &sl = d.sl;
    const std::vector<float> ref = reference_conv(s, d, true);
    const DirectGeom geom = conv_direct_geom(s);
    const std::vector<uint32_t> xb = padded_pairs_input(s, x);
    std::vector<uint32_t> packed(conv_direct_bf16_packed_weight_words(s));
    conv_direct_bf16_pack_weights(s, w.data(), packed.data());
    std::vector<float> wide(size_t(s.out_channels) * geom.out_plane, NAN);
    const int items = conv_direct_work_items(s);
    conv_direct_bf16_avx512(s, xb.data(), packed.data(), b.data(), sl.data(), wide.data(), 0, items / 2);
    conv_direct_bf16_avx512(s, xb.data(), packed.data(), b.data(), sl.data(), wide.data(), items / 2, items);
    expect_wide_matches(s, wide, ref, "bf16 direct");
  }
}
#endif

// Copy and 2x2 pool between strided layouts (fp32 and bf16 pairs): the AVX-512 version is
// bit-identical to the reference, a channel split changes nothing, and nothing outside the
// destination's rows is written.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, RelayoutMatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(13);
  struct Case { int c, h, w; bool pool, pairs; };
  const Case cases[] = {{32, 62, 62, true, false}, {3, 7, 7, true, false}, {5, 33, 40, false, false},
                        {64, 31, 31, true, true},  {3, 9, 5, false, true}, {7, 15, 15, true, true}};
  for (const Case& k : cases) {
    if (k.pairs && !cpu_has_avx512_bf16()) continue;
    const int oh = k.pool ? k.h / 2 : k.h, ow = k.pool ? k.w / 2 : k.w;
    Strided xs{k.w + 3, size_t(k.h * (k.w + 3) + 5), 7, false};
    Strided ys{ow + 2, size_t((oh + 2) * (ow + 2) + 1), size_t(ow + 3), k.pairs};
    const std::vector<float> x = randv(xs.offset + size_t(k.c) * xs.plane, g, -3.f, 3.f);
    const int planes = k.pairs ? (k.c + 1) / 2 : k.c;
    const size_t ny = ys.offset + size_t(planes) * ys.plane;
    std::vector<uint32_t> ref(ny, 0xDEADBEEFu), opt(ny, 0xDEADBEEFu);
    relayout_f32_ref(k.c, k.h, k.w, k.pool, x.data(), xs, ref.data(), ys, 0, k.c);
    const int split = k.pairs ? (k.c / 2) & ~1 : k.c / 2;
    relayout_f32_avx512(k.c, k.h, k.w, k.pool, x.data(), xs, opt.data(), ys, 0, split);
    relayout_f32_avx512(k.c, k.h, k.w, k.pool, x.data(), xs, opt.data(), ys, split, k.c);
    ASSERT_EQ(ref, opt) << "case c=" << k.c << " h=" << k.h << " w=" << k.w << " pool=" << k.pool
                        << " pairs=" << k.pairs;
    size_t written = 0;
    for (uint32_t v : ref) written += v != 0xDEADBEEFu;
    EXPECT_EQ(written, size_t(planes) * oh * ow) << "exactly the destination pixels are written";
  }
  // The pooled value is the maximum of its 2x2 window.
  const float x4[16] = {1, 5, 2, 0, -1, 3, 9, 4, 0, 0, 0, 0, 0, 0, 0, 0};
  float y[2] = {NAN, NAN};
  relayout_f32_avx512(1, 2, 4, true, x4, Strided{4, 8, 0, false}, y, Strided{2, 2, 0, false}, 0, 1);
  EXPECT_EQ(y[0], 5.f);
  EXPECT_EQ(y[1], 9.f);
}
#endif

// A strided convolution equals the direct stride-1 convolution of its phase split, in fp32 and
// in bf16 pairs (Keras "same" 7x7/2, symmetric padding, stride 3, odd channel counts).
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, PhaseSplitConvMatchesStridedReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(14);
  const ConvCase cases[] = {{1, 128, 32, 7, 2, 2, 3}, {1, 128, 32, 7, 2, 3, 3}, {3, 17, 5, 5, 3, 2, 1},
                            {8, 9, 13, 3, 2, 0, 2}};
  for (const ConvCase& c : cases) {
    const ConvShape s = shape_of(c);
    const ConvData d = random_conv(s, g);
    // (named references, not a structured binding: clang 14 cannot capture those in lambdas)
    const std::vector<float>&x = d.x, &w = d.w, &b = d.b, &sl = d.sl;
    std::vector<float> ref = reference_conv(s, d);
    const ConvShape p = conv_phase_split_shape(s);
    ASSERT_TRUE(conv_direct_applicable(p));
    std::vector<float> pw(size_t(p.out_channels) * p.K());
    conv_phase_split_weights(s, w.data(), pw.data());
    const DirectGeom geom = conv_direct_geom(p);
    ASSERT_EQ(geom.Wp, p.in_w);
    std::vector<float> xp(size_t(p.in_channels) * geom.in_plane + kConvDirectSlack, 0.f);
    Strided ys{geom.Wp, geom.in_plane, 0, false};
    space_to_depth_f32(s, x.data(), xp.data(), ys, 0, p.in_channels / 2);
    space_to_depth_f32(s, x.data(), xp.data(), ys, p.in_channels / 2, p.in_channels);
    std::vector<float> packed(conv_pixel_tiles_packed_weight_floats(p));
    conv_pixel_tiles_pack_weights(p, pw.data(), packed.data());
    std::vector<float> wide(size_t(p.out_channels) * geom.out_plane, NAN);
    conv_direct_f32_avx512(p, xp.data(), packed.data(), b.data(), sl.data(), wide.data(), 0,
                             conv_direct_work_items(p));
    expect_wide_matches(p, wide, ref, "phase split fp32");
    if (!cpu_has_avx512_bf16()) continue;
    ref = reference_conv(s, d, true);
    std::vector<uint32_t> xb(size_t(p.in_channels + 1) / 2 * geom.in_plane + kConvDirectSlack, 0u);
    space_to_depth_f32(s, x.data(), xb.data(), Strided{geom.Wp, geom.in_plane, 0, true}, 0, p.in_channels);
    std::vector<uint32_t> pb(conv_direct_bf16_packed_weight_words(p));
    conv_direct_bf16_pack_weights(p, pw.data(), pb.data());
    std::fill(wide.begin(), wide.end(), NAN);
    conv_direct_bf16_avx512(p, xb.data(), pb.data(), b.data(), sl.data(), wide.data(), 0, conv_direct_work_items(p));
    expect_wide_matches(p, wide, ref, "phase split bf16");
  }
}
#endif

// Several vectors against one matrix: bit-identical to one matrix-vector product each (the
// batched run_window relies on it), fp32 and bf16, with column tails and more than 8 vectors.
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, MatmatEqualsMatvecBitForBit) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(15);
  for (int cols : {4, 31, 512}) {
    const int rows = 37, nx = 11;
    auto W = randv(size_t(rows) * cols, g), X = randv(size_t(nx) * cols, g), b = randv(size_t(rows), g);
    std::vector<float> one(size_t(nx) * rows, NAN), many(size_t(nx) * rows, NAN);
    for (int j = 0; j < nx; ++j)
      matvec_f32_avx512(W.data(), cols, X.data() + size_t(j) * cols, b.data(), one.data() + size_t(j) * rows, 0, rows);
    matmat_f32_avx512(W.data(), cols, X.data(), size_t(cols), nx, b.data(), many.data(), size_t(rows), 0, 20);
    matmat_f32_avx512(W.data(), cols, X.data(), size_t(cols), nx, b.data(), many.data(), size_t(rows), 20, rows);
    ASSERT_EQ(0, std::memcmp(one.data(), many.data(), one.size() * sizeof(float))) << "fp32, cols=" << cols;
    if (!cpu_has_avx512_bf16()) continue;
    const size_t w2 = matvec_bf16_row_words(cols), ld = w2 + 16;
    std::vector<uint32_t> Wb(size_t(rows) * w2), XB(size_t(nx) * ld, 0u);
    matvec_bf16_pack(W.data(), rows, cols, Wb.data());
    for (int j = 0; j < nx; ++j) matvec_bf16_convert_x(X.data() + size_t(j) * cols, cols, XB.data() + size_t(j) * ld);
    std::fill(one.begin(), one.end(), NAN);
    std::fill(many.begin(), many.end(), NAN);
    for (int j = 0; j < nx; ++j)
      matvec_bf16_avx512(Wb.data(), cols, XB.data() + size_t(j) * ld, b.data(), one.data() + size_t(j) * rows, 0, rows);
    matmat_bf16_avx512(Wb.data(), cols, XB.data(), ld, nx, b.data(), many.data(), size_t(rows), 0, rows);
    ASSERT_EQ(0, std::memcmp(one.data(), many.data(), one.size() * sizeof(float))) << "bf16, cols=" << cols;
  }
}
#endif

// ---------------------------------------------------------------- slice preprocessing
#if defined(__x86_64__)  // the AVX-512 kernels by name (x86-64 builds only)
TEST(Kernels, SlicePreprocessMatchesReference) {
  if (!cpu_has_avx512()) GTEST_SKIP() << "CPU has no AVX-512";
  std::mt19937 g(21);
  std::normal_distribution<float> nd(3.f, 2.f);
  struct Case { int rows, cols; long stride; };
  for (const Case& c : {Case{128, 128, 128}, Case{64, 64, 80}, Case{37, 53, 53}, Case{5, 3, 7}}) {
    std::vector<float> src(size_t(c.rows) * c.stride + 16);
    for (float& v : src) v = nd(g);
    std::vector<float> ref(size_t(c.rows) * c.cols, NAN), opt(size_t(c.rows) * c.cols, NAN);
    bool zr = true, zo = true;
    ASSERT_EQ(slice_copy_check_f32_ref(src.data(), c.rows, c.cols, c.stride, ref.data(), &zr), -1);
    ASSERT_EQ(slice_copy_check_f32_avx512(src.data(), c.rows, c.cols, c.stride, opt.data(), &zo), -1);
    ASSERT_EQ(ref, opt);
    EXPECT_FALSE(zr);
    EXPECT_FALSE(zo);
    double mr, sr, mo, so;
    mean_sd_f64_ref(ref.data(), ref.size(), &mr, &sr);
    mean_sd_f64_avx512(opt.data(), opt.size(), &mo, &so);
    EXPECT_EQ(mr, mo) << "same partial sums in the same order";
    EXPECT_NEAR(so, sr, 1e-12 * sr);
    std::vector<float> wr = ref, wo = opt;
    whiten_f32_ref(wr.data(), wr.size(), float(mr), float(1.0 / sr));
    whiten_f32_avx512(wo.data(), wo.size(), float(mr), float(1.0 / sr));
    EXPECT_EQ(wr, wo);
    // Non-finite pixels, wherever they are, are reported at their first position.
    for (float badv : {NAN, INFINITY, -INFINITY}) {
      for (size_t at : {size_t(0), ref.size() / 2 + 1, ref.size() - 1}) {
        std::vector<float> s2 = src;
        const int r = int(at / c.cols), col = int(at % c.cols);
        s2[size_t(r) * c.stride + col] = badv;
        if (at + 7 < ref.size()) s2[size_t((at + 7) / c.cols) * c.stride + (at + 7) % c.cols] = NAN;  // a later one
        EXPECT_EQ(slice_copy_check_f32_ref(s2.data(), c.rows, c.cols, c.stride, ref.data(), &zr), long(at));
        EXPECT_EQ(slice_copy_check_f32_avx512(s2.data(), c.rows, c.cols, c.stride, opt.data(), &zo), long(at));
      }
    }
    // All zero, including negative zeros; a single tiny value is not zero.
    std::vector<float> zeros(src.size(), 0.f);
    zeros[1] = -0.f;
    EXPECT_EQ(slice_copy_check_f32_avx512(zeros.data(), c.rows, c.cols, c.stride, opt.data(), &zo), -1);
    EXPECT_TRUE(zo);
    zeros[size_t(c.rows - 1) * c.stride + c.cols - 1] = 1e-30f;
    EXPECT_EQ(slice_copy_check_f32_avx512(zeros.data(), c.rows, c.cols, c.stride, opt.data(), &zo), -1);
    EXPECT_FALSE(zo);
  }
}
#endif

// ---------------------------------------------------------------- every table entry
// Every entry of both kernel tables (kernels/conv_table.h) on every case it can run (its `suits`
// with direct_first, i.e. wherever it applies), through the same call the engine makes
// (ConvKernelRun: the entry's input layout, packing, scratch, shared buffer, prepare and work
// items split over two threads), against the reference with the same arithmetic: fp32 entries
// against conv_reference_f32, bf16 ones against conv_reference_bf16 (bf16-rounded inputs and weights) or,
// for the Winograd family, conv_winograd_bf16_ref; only the order of the sums may differ (1e-4
// relative). A new table entry is tested here without a line of its own.
TEST(Kernels, EveryTableEntryMatchesReference) {
  std::mt19937 g(21);
  int runs = 0;
  std::vector<const ConvKernel*> entries;
  for (const Isa* isa : isas_under_test()) {
    if (isa == &kIsaReference) continue;
    entries.insert(entries.end(), isa->conv_f32, isa->conv_f32 + isa->conv_f32_count);
    if (bf16_under_test(isa)) entries.insert(entries.end(), isa->conv_bf16, isa->conv_bf16 + isa->conv_bf16_count);
  }
  if (entries.empty()) GTEST_SKIP() << "no vector instruction set runs here: only the reference table entry";
  entries.push_back(&kConvReference);
  for (const ConvKernel* k : entries) {
    int cases = 0;
    for (const ConvCase& c : kConvCases) {
      const ConvShape s = shape_of(c);
      if (!k->suits(s, true)) continue;
      const ConvData d = random_conv(s, g);
      const bool winograd = k->algorithm == ConvAlgorithm::winograd;
      const std::vector<float> ref = k->bf16 && winograd ? wino_bf16_model(s, d) : reference_conv(s, d, k->bf16);
      ConvKernelRun r(*k, s, d.x, d.w, d.b.data(), d.sl.data());
      r.run();
      const std::vector<float> out = r.output();
      for (size_t i = 0; i < out.size(); ++i)
        ASSERT_NEAR(out[i], ref[i], 1e-4f * (1.f + std::fabs(ref[i])))
            << k->name << (k->bf16 ? " (bf16)" : "") << ": element " << i << " (channel " << i / s.P()
            << "), case cin=" << c.cin << " size=" << c.size << " cout=" << c.cout << " k=" << c.k
            << " stride=" << c.stride;
      ++cases;
      ++runs;
    }
    EXPECT_GE(cases, 1) << k->name << (k->bf16 ? " (bf16)" : "") << " ran on no case of the list";
  }
  EXPECT_GE(runs, 20);
}

// The tables themselves: each optimised fp32 entry has a bf16 variant of the same name, the
// last fp32 entry suits every shape (so every block gets a kernel), and the names are unique.
TEST(Kernels, KernelTablesAreComplete) {
  ASSERT_GE(kIsaCount, 2);
  EXPECT_EQ(kIsas[kIsaCount - 1], &kIsaReference) << "the reference set comes last";
  for (int n = 0; n < kIsaCount; ++n) {
    const Isa& isa = *kIsas[n];
    EXPECT_STREQ(isa.ops->name, isa.name);
    EXPECT_EQ(isa_named(isa.name), &isa);
    for (int m = 0; m < n; ++m) EXPECT_STRNE(kIsas[m]->name, isa.name);
    ASSERT_GE(isa.conv_f32_count, 1) << isa.name;
    for (int i = 0; i < isa.conv_f32_count; ++i) {
      const ConvKernel& k = *isa.conv_f32[i];
      EXPECT_FALSE(k.bf16) << isa.name << " " << k.name;
      for (int j = 0; j < i; ++j) EXPECT_STRNE(isa.conv_f32[j]->name, k.name) << isa.name;
      if (isa.conv_bf16_count == 0) continue;
      const ConvKernel* b = conv_bf16_variant(isa, k);
      ASSERT_NE(b, nullptr) << isa.name << " " << k.name << " has no bf16 variant";
      EXPECT_TRUE(b->bf16);
      EXPECT_EQ(b->input, k.input) << k.name << ": the bf16 variant reads another layout";
      EXPECT_EQ(b->algorithm, k.algorithm) << k.name;
    }
    for (const ConvCase& c : kConvCases)
      EXPECT_TRUE(isa.conv_f32[isa.conv_f32_count - 1]->suits(shape_of(c), false)) << isa.name;
    const Ops& o = *isa.ops;  // the products every precision but bf16 needs, in every set
    for (const void* f : {(const void*)o.matvec, (const void*)o.matmat, (const void*)o.matvec_w16,
                          (const void*)o.matmat_w16, (const void*)o.matvec_w8, (const void*)o.matmat_w8})
      EXPECT_NE(f, nullptr) << isa.name;
    if (isa.conv_bf16_count) {
      EXPECT_EQ(isa.conv_bf16_count, isa.conv_f32_count) << isa.name;
    }
  }
  // The levels DPMT_ISA names: each set, and "<name>-bf16" above a set with bf16 variants.
  EXPECT_EQ(select_isa("no-such-set").isa, nullptr);
  EXPECT_EQ(select_isa("reference-bf16").isa, nullptr) << "the reference set has no bf16 variants";
  EXPECT_EQ(select_isa("-bf16").isa, nullptr);
  EXPECT_EQ(select_isa("reference").isa, &kIsaReference);
  EXPECT_FALSE(select_isa("reference").bf16);
  const IsaChoice best = select_isa(nullptr);
  ASSERT_NE(best.isa, nullptr);
  EXPECT_TRUE(best.isa->supported());
  EXPECT_EQ(best.bf16, isa_runs_bf16(*best.isa)) << "uncapped, bf16 runs wherever the CPU has it";
  const std::string levels = isa_level_names();
  for (int n = 0; n < kIsaCount; ++n) {
    const Isa& isa = *kIsas[n];
    EXPECT_NE(levels.find(isa.name), std::string::npos) << levels;
    if (!isa.supported()) continue;
    const IsaChoice plain = select_isa(isa.name);
    EXPECT_EQ(plain.isa, &isa);
    EXPECT_FALSE(plain.bf16) << isa.name << " caps below its bf16 variants, as on a CPU without them";
    if (isa.conv_bf16_count == 0) continue;
    const std::string with = std::string(isa.name) + "-bf16";
    EXPECT_NE(levels.find(with), std::string::npos) << levels;
    const IsaChoice b = select_isa(with.c_str());
    EXPECT_EQ(b.isa, &isa);
    EXPECT_EQ(b.bf16, isa_runs_bf16(isa));
  }
}

// int8 rows: each row's scale is its largest magnitude over 127, every weight its nearest step
// (the largest exactly +-127), a zero row all zero with scale 0, one outlier sets its row's scale alone.
TEST(Kernels, Int8PackRoundsEachRowToItsScale) {
  std::mt19937 g(5);
  const int rows = 6, cols = 37;
  auto W = randv(size_t(rows) * cols, g);
  for (int c = 0; c < cols; ++c) W[size_t(2) * cols + c] = 0.f;   // a zero row
  W[size_t(3) * cols + 5] = 40.f;                                  // an outlier
  W[size_t(4) * cols + 7] = -3.f;                                  // a negative maximum
  std::vector<int8_t> q(W.size(), 99);
  std::vector<float> s(size_t(rows), NAN);
  matvec_w8_pack(W.data(), rows, cols, q.data(), s.data());
  for (int r = 0; r < rows; ++r) {
    float m = 0.f;
    for (int c = 0; c < cols; ++c) m = std::max(m, std::fabs(W[size_t(r) * cols + c]));
    EXPECT_EQ(s[size_t(r)], m / 127.f) << "row " << r;
    int qmax = 0;
    for (int c = 0; c < cols; ++c) {
      const int v = q[size_t(r) * cols + c];
      ASSERT_GE(v, -127);
      ASSERT_LE(v, 127);
      qmax = std::max(qmax, std::abs(v));
      EXPECT_LE(std::fabs(float(v) * s[size_t(r)] - W[size_t(r) * cols + c]), 0.5f * s[size_t(r)] * (1.f + 1e-5f))
          << "row " << r << " col " << c;
    }
    EXPECT_EQ(qmax, r == 2 ? 0 : 127) << "row " << r;
  }
  EXPECT_EQ(q[size_t(4) * cols + 7], -127);
  EXPECT_EQ(s[2], 0.f);
}

// The int8-stored products' x (kernels.h: matvec_w8_quantize_x): the range X by width (no int32
// sum can overflow), the largest |x| exactly at +-X, nearest with ties to even, zero and
// non-finite x, and the widest rows at full scale: every set this CPU runs gives the
// reference's bits, and wider rows than the buffer give NaN rather than an overrun.
TEST(Kernels, Int8ProductsQuantiseXByTheRule) {
  EXPECT_EQ(matvec_w8_x_range(512), 32767);
  EXPECT_EQ(matvec_w8_x_range(516), 32767);
  EXPECT_LT(matvec_w8_x_range(517), 32767);
  EXPECT_EQ(matvec_w8_x_range(kMatvecW8MaxCols), 4128);
  EXPECT_LE(int64_t(127) * matvec_w8_x_range(kMatvecW8MaxCols) * kMatvecW8MaxCols, int64_t(2147483647));
  std::vector<int16_t> xq(64, 7);
  // m = 3: x * (32767 / 3) rounded, the extremes exactly +-32767
  const float x3[5] = {-3.f, 1.5f, 0.75f, 1e-9f, 3.f};
  const float sx = matvec_w8_quantize_x(x3, 5, xq.data());
  EXPECT_EQ(sx, 3.f / 32767.f);
  EXPECT_EQ(xq[0], -32767);
  EXPECT_EQ(xq[4], 32767);
  for (int c = 0; c < 5; ++c) EXPECT_EQ(xq[size_t(c)], int16_t(std::nearbyint(x3[c] * (32767.f / 3.f)))) << c;
  for (int c = 5; c < 32; ++c) EXPECT_EQ(xq[size_t(c)], 0) << "padding " << c;
  const float ties[3] = {32767.f, 0.5f, 1.5f};  // inv = 1: 0.5 -> 0, 1.5 -> 2 (ties to even)
  EXPECT_EQ(matvec_w8_quantize_x(ties, 3, xq.data()), 1.f);
  EXPECT_EQ(xq[1], 0);
  EXPECT_EQ(xq[2], 2);
  const float zeros[3] = {0.f, -0.f, 0.f};
  EXPECT_EQ(matvec_w8_quantize_x(zeros, 3, xq.data()), 0.f);
  const float tiny[3] = {1e-39f, -2e-39f, 0.f};  // denormal: as zero (the engine runs with DAZ)
  xq[0] = 9;
  EXPECT_EQ(matvec_w8_quantize_x(tiny, 3, xq.data()), 0.f);
  EXPECT_EQ(xq[0], 0);
  const float bad[3] = {1.f, INFINITY, 2.f};
  EXPECT_TRUE(std::isnan(matvec_w8_quantize_x(bad, 3, xq.data())));
  const float nan[3] = {1.f, 2.f, NAN};
  EXPECT_TRUE(std::isnan(matvec_w8_quantize_x(nan, 3, xq.data())));

  for (const Isa* isa : isas_under_test()) {
    const Ops& O = *isa->ops;
    SCOPED_TRACE(isa->name);
    // the widest rows at full scale (every q = +-127, every |x| the maximum): the largest sums
    const int cols = kMatvecW8MaxCols, rows = 5;
    std::vector<int8_t> Wq(size_t(rows) * cols, int8_t(127));
    for (int c = 0; c < cols; ++c) Wq[size_t(1) * cols + c] = int8_t(-127);
    for (int c = 0; c < cols; c += 2) Wq[size_t(2) * cols + c] = int8_t(-127);
    std::vector<float> sc(size_t(rows), 0.01f), xw(size_t(cols), 2.5f), b(size_t(rows), 1.f);
    std::vector<float> yr(size_t(rows), NAN), yo(size_t(rows), NAN);
    matvec_w8_ref(Wq.data(), sc.data(), cols, xw.data(), b.data(), yr.data(), 0, rows);
    O.matvec_w8(Wq.data(), sc.data(), cols, xw.data(), b.data(), yo.data(), 0, rows, false);
    EXPECT_EQ(0, std::memcmp(yr.data(), yo.data(), yr.size() * sizeof(float)));
    EXPECT_NEAR(yr[0], 127 * 0.01f * 2.5f * cols + 1.f, 1e-3f * yr[0]);
    EXPECT_NEAR(yr[1], -127 * 0.01f * 2.5f * cols + 1.f, 1e-3f * -yr[1]);
    EXPECT_NEAR(yr[2], 1.f, 1e-3f);
    // a zero or denormal x gives the bias; a non-finite one NaN everywhere (never silent numbers)
    std::fill(xw.begin(), xw.end(), 0.f);
    O.matvec_w8(Wq.data(), sc.data(), cols, xw.data(), b.data(), yo.data(), 0, rows, false);
    for (float v : yo) EXPECT_EQ(v, 1.f);
    xw[3] = -3e-39f;
    O.matvec_w8(Wq.data(), sc.data(), cols, xw.data(), b.data(), yo.data(), 0, rows, false);
    for (float v : yo) EXPECT_EQ(v, 1.f);
    xw[17] = NAN;
    O.matvec_w8(Wq.data(), sc.data(), cols, xw.data(), b.data(), yo.data(), 0, rows, true);
    for (float v : yo) EXPECT_TRUE(std::isnan(v));
    // wider than the quantised x's buffer: NaN, no write outside the rows
    std::vector<int8_t> Wwide(size_t(2) * (cols + 1), int8_t(1));
    std::vector<float> xwide(size_t(cols + 1), 1.f), yw(4, 5.f), sw(2, 1.f);
    O.matvec_w8(Wwide.data(), sw.data(), cols + 1, xwide.data(), nullptr, yw.data() + 1, 0, 2, false);
    EXPECT_EQ(yw[0], 5.f);
    EXPECT_TRUE(std::isnan(yw[1]) && std::isnan(yw[2]));
    EXPECT_EQ(yw[3], 5.f);
  }
}

// ---------------------------------------------------------------- every operation set
// Each instruction set's operations (kernels/conv_table.h Ops) against the reference set, for every
// set this CPU runs (at most DPMT_ISA): the products within rounding, and bit for bit where the
// contract says so (reverse rows, several vectors, the decoder's few-input term, the mean and
// whitening); every kernel writes exactly its range.
TEST(Kernels, EveryOperationSetMatchesReference) {
  std::mt19937 g(33);
  const Ops& R = kOpsReference;
  int sets = 0;
  for (const Isa* isa : isas_under_test()) {
    const Ops& O = *isa->ops;
    ++sets;
    SCOPED_TRACE(isa->name);
    for (int rows : {1, 3, 4, 7, 43, 256}) {
      for (int cols : {1, 4, 7, 8, 17, 100, 512}) {
        auto W = randv(size_t(rows) * cols, g), x = randv(size_t(cols), g), b = randv(size_t(rows), g);
        std::vector<float> ref(size_t(rows), NAN), fwd(size_t(rows), NAN), rev(size_t(rows), NAN);
        R.matvec(W.data(), cols, x.data(), b.data(), ref.data(), 0, rows, false);
        O.matvec(W.data(), cols, x.data(), b.data(), fwd.data(), 0, rows / 2, false);
        O.matvec(W.data(), cols, x.data(), b.data(), fwd.data(), rows / 2, rows, false);
        O.matvec(W.data(), cols, x.data(), b.data(), rev.data(), 0, rows, true);
        for (int r = 0; r < rows; ++r) {
          ASSERT_NEAR(fwd[r], ref[r], 1e-4f * (1.f + std::fabs(ref[r]))) << rows << "x" << cols << " row " << r;
          ASSERT_EQ(0, std::memcmp(&fwd[r], &rev[r], sizeof(float))) << "reverse, " << rows << "x" << cols;
        }
        const int nx = 5;
        auto X = randv(size_t(nx) * cols, g);
        std::vector<float> one(size_t(nx) * rows, NAN), many(size_t(nx) * rows, NAN);
        for (int j = 0; j < nx; ++j)
          O.matvec(W.data(), cols, X.data() + size_t(j) * cols, b.data(), one.data() + size_t(j) * rows, 0, rows, false);
        O.matmat(W.data(), cols, X.data(), size_t(cols), nx, b.data(), many.data(), size_t(rows), 0, rows / 2);
        O.matmat(W.data(), cols, X.data(), size_t(cols), nx, b.data(), many.data(), size_t(rows), rows / 2, rows);
        ASSERT_EQ(0, std::memcmp(one.data(), many.data(), one.size() * sizeof(float))) << "matmat " << rows << "x" << cols;
        // bf16-stored weights: against the reference on the same weights, reverse and matmat exact
        std::vector<uint16_t> Wh(W.size());
        matvec_w16_pack(W.data(), W.size(), Wh.data());
        std::vector<float> hr(size_t(rows), NAN), hf(size_t(rows), NAN), hv(size_t(rows), NAN);
        matvec_w16_ref(Wh.data(), cols, x.data(), b.data(), hr.data(), 0, rows);
        O.matvec_w16(Wh.data(), cols, x.data(), b.data(), hf.data(), 0, rows, false);
        O.matvec_w16(Wh.data(), cols, x.data(), b.data(), hv.data(), 0, rows, true);
        for (int r = 0; r < rows; ++r) {
          ASSERT_NEAR(hf[r], hr[r], 1e-4f * (1.f + std::fabs(hr[r]))) << "w16 " << rows << "x" << cols << " row " << r;
          ASSERT_EQ(0, std::memcmp(&hf[r], &hv[r], sizeof(float))) << "w16 reverse, " << rows << "x" << cols;
          float mag = 0.f;  // bf16 rounds each weight by at most 2^-9 of it
          for (int c = 0; c < cols; ++c) mag += std::fabs(W[size_t(r) * cols + c] * x[size_t(c)]);
          ASSERT_NEAR(hr[r], ref[r], mag / 256.f + 1e-5f) << "w16 further from fp32 than bf16 rounding allows";
        }
        std::fill(one.begin(), one.end(), NAN);
        std::fill(many.begin(), many.end(), NAN);
        for (int j = 0; j < nx; ++j)
          O.matvec_w16(Wh.data(), cols, X.data() + size_t(j) * cols, b.data(), one.data() + size_t(j) * rows, 0, rows,
                       false);
        O.matmat_w16(Wh.data(), cols, X.data(), size_t(cols), nx, b.data(), many.data(), size_t(rows), 0, rows);
        ASSERT_EQ(0, std::memcmp(one.data(), many.data(), one.size() * sizeof(float))) << "w16 matmat " << rows << "x" << cols;
        // int8-stored weights with per-row scales: the same checks, and the reference within the
        // int8 rounding of fp32 (half a step of each row's scale per weight)
        std::vector<int8_t> Wq(W.size());
        std::vector<float> qs(static_cast<size_t>(rows));
        matvec_w8_pack(W.data(), rows, cols, Wq.data(), qs.data());
        std::vector<float> qr(size_t(rows), NAN), qf(size_t(rows), NAN), qv(size_t(rows), NAN);
        matvec_w8_ref(Wq.data(), qs.data(), cols, x.data(), b.data(), qr.data(), 0, rows);
        O.matvec_w8(Wq.data(), qs.data(), cols, x.data(), b.data(), qf.data(), 0, rows / 2, false);
        O.matvec_w8(Wq.data(), qs.data(), cols, x.data(), b.data(), qf.data(), rows / 2, rows, false);
        O.matvec_w8(Wq.data(), qs.data(), cols, x.data(), b.data(), qv.data(), 0, rows, true);
        float xm = 0.f, xs = 0.f;
        for (int c = 0; c < cols; ++c) xm = std::max(xm, std::fabs(x[size_t(c)])), xs += std::fabs(x[size_t(c)]);
        for (int r = 0; r < rows; ++r) {
          // exact integer sums: every set gives the reference's bits, in any split and order
          ASSERT_EQ(0, std::memcmp(&qf[r], &qr[r], sizeof(float))) << "w8 " << rows << "x" << cols << " row " << r;
          ASSERT_EQ(0, std::memcmp(&qf[r], &qv[r], sizeof(float))) << "w8 reverse, " << rows << "x" << cols;
          // within the rounding of the weights (half a step of the row's scale each) and of x (half
          // of max|x| / X each) of fp32
          float qa = 0.f;
          for (int c = 0; c < cols; ++c) qa += std::fabs(float(Wq[size_t(r) * cols + c]));
          const float x_step = xm / float(matvec_w8_x_range(cols));
          ASSERT_NEAR(qr[r], ref[r], (0.5f * qs[size_t(r)] * xs + 0.5f * x_step * qa * qs[size_t(r)]) * (1.f + 1e-5f) + 1e-5f)
              << "w8 further from fp32 than int8 weights and int16 x allow";
        }
#if defined(__x86_64__)
        if (isa->ops == kIsas[0]->ops && cpu_has_avx512()) {  // both AVX-512 sums, whichever this CPU runs
          std::vector<float> qb(size_t(rows), NAN), qn(size_t(rows), NAN);
          matvec_w8_avx512_bw(Wq.data(), qs.data(), cols, x.data(), b.data(), qb.data(), 0, rows, false);
          ASSERT_EQ(0, std::memcmp(qb.data(), qr.data(), qr.size() * sizeof(float))) << "w8 AVX512-BW";
          if (cpu_has_avx512_vnni()) {
            matvec_w8_avx512_vnni(Wq.data(), qs.data(), cols, x.data(), b.data(), qn.data(), 0, rows, true);
            ASSERT_EQ(0, std::memcmp(qn.data(), qr.data(), qr.size() * sizeof(float))) << "w8 AVX512-VNNI";
          }
        }
#endif
        std::fill(one.begin(), one.end(), NAN);
        std::fill(many.begin(), many.end(), NAN);
        for (int j = 0; j < nx; ++j)
          O.matvec_w8(Wq.data(), qs.data(), cols, X.data() + size_t(j) * cols, b.data(), one.data() + size_t(j) * rows,
                      0, rows, false);
        O.matmat_w8(Wq.data(), qs.data(), cols, X.data(), size_t(cols), nx, b.data(), many.data(), size_t(rows), 0,
                    rows);
        ASSERT_EQ(0, std::memcmp(one.data(), many.data(), one.size() * sizeof(float))) << "w8 matmat " << rows << "x" << cols;
      }
    }
    // LSTM pointwise (both gates), tanh, the few-input term
    for (Gate gate : {Gate::sigmoid, Gate::hard_sigmoid}) {
      for (int n : {1, 7, 8, 33, 256}) {
        auto gates = randv(size_t(4) * n, g, -6.f, 6.f), c0 = randv(size_t(n), g, -2.f, 2.f);
        std::vector<float> cr = c0, co = c0, hr(size_t(n), NAN), ho(size_t(n), NAN);
        R.lstm_pointwise(n, n, gates.data(), gate, cr.data(), hr.data());
        O.lstm_pointwise(n, n, gates.data(), gate, co.data(), ho.data());
        for (int j = 0; j < n; ++j) {
          ASSERT_NEAR(co[j], cr[j], 2e-6f * (1.f + std::fabs(cr[j]))) << "c, n=" << n;
          ASSERT_NEAR(ho[j], hr[j], 2e-6f) << "h, n=" << n;
        }
        auto t = randv(size_t(n), g, -9.f, 9.f), tr = t;
        R.tanh(tr.data(), n);
        O.tanh(t.data(), n);
        for (int j = 0; j < n; ++j) ASSERT_NEAR(t[j], tr[j], 2e-6f);
      }
    }
    for (int rows : {4, 20, 1024}) {
      const int in = 4;
      auto wt = randv(size_t(in) * rows, g), bias = randv(size_t(rows), g), xin = randv(size_t(in), g);
      auto gr = randv(size_t(rows), g), go = gr;
      R.lstm_input_add(rows, in, wt.data(), bias.data(), xin.data(), gr.data(), 1, rows - 1);
      O.lstm_input_add(rows, in, wt.data(), bias.data(), xin.data(), go.data(), 1, rows - 1);
      ASSERT_EQ(0, std::memcmp(gr.data(), go.data(), gr.size() * sizeof(float))) << "input add, rows=" << rows;
    }
    // relayouts: copy and 2x2 pool between strided fp32 layouts, channel ranges
    for (bool pool : {false, true}) {
      const int ch = 5, h = 13, w = 19;
      const Strided xs{w + 3, size_t(h) * (w + 3) + 7, 5, false};
      auto x = randv(xs.offset + ch * xs.plane, g);
      const int oh = pool ? h / 2 : h, ow = pool ? w / 2 : w;
      const Strided ys{ow + 2, size_t(oh) * (ow + 2) + 3, 2, false};
      std::vector<float> yr(ys.offset + ch * ys.plane, -7.f), yo = yr;
      R.relayout(ch, h, w, pool, x.data(), xs, yr.data(), ys, 1, ch);
      O.relayout(ch, h, w, pool, x.data(), xs, yo.data(), ys, 1, ch);
      ASSERT_EQ(yr, yo) << (pool ? "pool" : "copy");
    }
    // preprocessing: checked copy, mean and sd (the same sums), whitening
    for (int n : {5, 64, 1000}) {
      auto src = randv(size_t(n) * 3, g, -2.f, 5.f);
      std::vector<float> dr(size_t(n) * 2, NAN), dopt(size_t(n) * 2, NAN);
      bool zr = true, zo = true;
      ASSERT_EQ(R.slice_copy_check(src.data(), n, 2, 3, dr.data(), &zr), -1);
      ASSERT_EQ(O.slice_copy_check(src.data(), n, 2, 3, dopt.data(), &zo), -1);
      ASSERT_EQ(dr, dopt);
      EXPECT_EQ(zr, zo);
      auto bad = src;
      bad[size_t(n / 2) * 3 + 1] = NAN;
      EXPECT_EQ(O.slice_copy_check(bad.data(), n, 2, 3, dopt.data(), &zo), long(n / 2) * 2 + 1);
      std::vector<float> zeros(size_t(n) * 3, 0.f), zout(size_t(n) * 2);
      EXPECT_EQ(O.slice_copy_check(zeros.data(), n, 2, 3, zout.data(), &zo), -1);
      EXPECT_TRUE(zo);
      double mr, sr, mo, so;
      R.mean_sd(dr.data(), dr.size(), &mr, &sr);
      O.mean_sd(dopt.data(), dopt.size(), &mo, &so);
      EXPECT_EQ(mr, mo) << "same partial sums in the same order";
      EXPECT_NEAR(so, sr, 1e-12 * sr);
      std::vector<float> wr = dr, wo = dopt;
      R.whiten(wr.data(), wr.size(), float(mr), float(1.0 / sr));
      O.whiten(wo.data(), wo.size(), float(mr), float(1.0 / sr));
      EXPECT_EQ(wr, wo);
    }
  }
  EXPECT_GE(sets, 1);
}
