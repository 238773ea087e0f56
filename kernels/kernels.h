// SPDX-License-Identifier: Apache-2.0
// dpmt kernels: each family has a plain scalar reference and optimised variants with the
// same signature. Kernels never allocate; every buffer comes from the caller.
//
// Naming: <operation>_<dtype>_<set>, e.g. matvec_w16_avx512. A convolution kernel has one name, its
// table entry's ("pixel-tiles", "channel-major", "direct", "winograd", "winograd-cv", "reference"),
// used for its file (conv_pixel_tiles_8x32_avx512.cpp: name, tile, set), its functions
// (conv_pixel_tiles_f32_avx512, conv_pixel_tiles_pack_weights, ...) and its table constant
// (kPixelTilesF32). A variant shares its family's file (winograd-cv: conv_winograd_2x2_3x3_*.cpp).
// The Highway set's kernels have the same file names with the set _hwy (conv_direct_8x32_hwy.cpp).
#pragma once

#include <cstddef>
#include <cstdint>
#include <limits>

namespace dpmt::kernels {

// ---------------------------------------------------------------- convolution + PReLU
// NCHW, batch 1, square kernel, per-side zero padding. Batch norm is already folded into
// weight/bias. y = prelu(conv(x) + bias) with one slope per output channel.
struct ConvShape {
  int in_channels, in_h, in_w;
  int out_channels, out_h, out_w;
  int kernel, stride;
  int pad_top, pad_left;  // bottom/right padding is implied by out_h/out_w
  int K() const { return in_channels * kernel * kernel; }
  int P() const { return out_h * out_w; }
};

// Weights as stored: [out][in][k][k].
void conv_reference_f32(const ConvShape& s, const float* x, const float* weight, const float* bias,
                    const float* slope, float* y);
// The same on bf16-rounded (nearest even) inputs and weights, fp32 accumulation: what every bf16
// convolution kernel computes up to the order of its sums (the Winograd one: below).
void conv_reference_bf16(const ConvShape& s, const float* x, const float* weight, const float* bias,
                     const float* slope, float* y);
// The bf16 Winograd F(2x2, 3x3) kernel's arithmetic, scalar: the fp32 transform of each 4x4
// patch of the bf16-rounded input, rounded to bf16; the transformed weights (double, then
// float) rounded to bf16; products summed in fp32; the output transform, bias and PReLU in fp32.
// 3x3 stride-1 shapes; compact output; scratch of conv_winograd_bf16_ref_scratch_floats.
size_t conv_winograd_bf16_ref_scratch_floats(const ConvShape& s);
void conv_winograd_bf16_ref(const ConvShape& s, const float* x, const float* weight, const float* bias,
                          const float* slope, float* y, float* scratch);

// Packed variant: output-channel panels of kConvPanelRows, weights [panel][K][rows].
constexpr int kConvPanelRows = 8;
// Pixels per im2col tile (a multiple of 32): wide tiles for the large early layers (fewer
// passes over the weights), narrow ones where a layer has few pixels. Measured per block with
// bench/dpmt_bench BM_ConvBlock.
inline int conv_tile_pixels(const ConvShape& s) { return s.P() >= 512 ? 128 : 64; }
size_t conv_pixel_tiles_packed_weight_floats(const ConvShape& s);
void conv_pixel_tiles_pack_weights(const ConvShape& s, const float* weight, float* packed);
// Scratch for one thread: K * conv_tile_pixels(s) floats.
size_t conv_pixel_tiles_f32_avx512_scratch_floats(const ConvShape& s);
// Work items are (pixel tile) ranges so a caller can split them across threads.
int conv_pixel_tiles_f32_avx512_work_items(const ConvShape& s);
void conv_pixel_tiles_f32_avx512(const ConvShape& s, const float* x, const float* packed,
                       const float* bias, const float* slope, float* y, float* scratch,
                       int item_begin, int item_end);

// Channel-vectorised variant for layers with few pixels (the deep blocks, P <= 64): a
// pixel-major im2col of the whole layer, then tiles of up to 12 pixels x 32 output channels.
// Weights [panel of 32 channels][K][32]; requires out_channels % 16 == 0 and kernel <= 32
// (the im2col keeps one pixel's tap offsets on the stack).
constexpr int kConvCmChannels = 32;
constexpr int kConvCmMaxPixels = 64;
constexpr int kConvCmMaxKernel = 32;
bool conv_channel_major_applicable(const ConvShape& s);
size_t conv_channel_major_packed_weight_floats(const ConvShape& s);
void conv_channel_major_pack_weights(const ConvShape& s, const float* weight, float* packed);
size_t conv_channel_major_col_floats(const ConvShape& s);  // P * K
void conv_channel_major_im2col(const ConvShape& s, const float* x, float* col);
// The same im2col in plain loops (the kernels of the other instruction sets).
void conv_channel_major_im2col_ref(const ConvShape& s, const float* x, float* col);
int conv_channel_major_f32_avx512_work_items(const ConvShape& s);  // channel panels
void conv_channel_major_f32_avx512(const ConvShape& s, const float* col, const float* packed, const float* bias,
                          const float* slope, float* y, int item_begin, int item_end);

// The fp32 im2col of one pixel tile: col[k][j], conv_tile_pixels(s) wide (shared by the bf16 path).
void conv_pixel_tiles_im2col_tile(const ConvShape& s, const float* x, int p0, float* col);

// ---------------------------------------------------------------- direct stride-1 convolution
// No im2col: the input holds the layer's zero padding explicitly, so the tap (ky, kx) of output
// pixel q = oy * Wp + ox is input element q + ky * Wp + kx of its channel plane. Outputs are
// computed for every column ox < Wp ("wide" rows); columns ox >= out_w are junk that the
// consumer skips. Input: x[ci * in_plane + r * Wp + c] for r < Hp, c < Wp, with
// kConvDirectSlack readable floats after the last plane. Output: y[n * out_plane + q] for
// q < out_h * Wp. Weights packed as conv_pixel_tiles_pack_weights. Work items: (32-pixel tile, panel chunk).
struct DirectGeom {
  int Wp, Hp;              // padded input width and height
  size_t in_plane, out_plane;  // floats per channel plane
};
constexpr int kConvDirectSlack = 64;
bool conv_direct_applicable(const ConvShape& s);  // stride 1, kernel <= 33
DirectGeom conv_direct_geom(const ConvShape& s);
int conv_direct_work_items(const ConvShape& s);
int conv_direct_chunks(const ConvShape& s);  // item = tile * chunks + chunk of output panels
void conv_direct_f32_avx512(const ConvShape& s, const float* x, const float* packed, const float* bias,
                              const float* slope, float* y, int item_begin, int item_end);

// Strided convolutions become direct ones by a phase split (space to depth): for stride s,
// phase channel (ci * s + a) * s + b holds x[ci][s * i + a - pad_top][s * j + b - pad_left]
// (zero outside the input) at pixel (i, j), and the kernel shrinks to ceil(k / s) taps per side.
// conv_phase_split_shape gives the equivalent stride-1 shape, conv_phase_split_weights its weights
// ([out][cin * s * s][kp][kp], zero where a tap falls outside the original kernel).
ConvShape conv_phase_split_shape(const ConvShape& s);
void conv_phase_split_weights(const ConvShape& s, const float* weight, float* phase_weight);
struct Strided;
// Writes phase channels [c_begin, c_end) of the split of compact x (s.in_channels x in_h x in_w)
// in layout ys (fp32, or bf16 pairs with even c_begin) for the direct kernel of the phase shape.
void space_to_depth_f32(const ConvShape& s, const float* x, void* y, const Strided& ys, int c_begin, int c_end);

// ---------------------------------------------------------------- relayout (copy or 2x2 pool)
// Element (c, r, col) of a strided activation lives at offset + c * plane + r * row + col.
// With pairs, it is the (c % 2) half of the 32-bit word at offset + (c / 2) * plane + r * row + col,
// holding bf16 values of channels c & ~1 and c | 1 (the bf16 direct kernel's input).
struct Strided {
  int row = 0;
  size_t plane = 0, offset = 0;
  bool pairs = false;
};
// Copies (pool == false) or 2x2/stride-2 max-pools (floor: out = in / 2) channels [c_begin, c_end) of an
// h x w activation from x to y. With y.pairs, c_begin and c_end must be even (or c_end the
// channel count) and a missing odd channel is written as zero.
void relayout_f32_ref(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* y,
                      const Strided& ys, int c_begin, int c_end);
void relayout_f32_avx512(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* y,
                         const Strided& ys, int c_begin, int c_end);
// The pairs case of relayout_f32_avx512 (AVX512-BF16), called by it.
void relayout_pairs_bf16_avx512(int channels, int h, int w, bool pool, const float* x, const Strided& xs,
                                uint32_t* y, const Strided& ys, int c_begin, int c_end);
// bf16 direct convolution: input as channel pairs (Strided::pairs, plane = in_plane words, same
// wide geometry and slack as fp32), weights [panel][ci/2][ky][kx][rows] as bf16 pairs along ci.
size_t conv_direct_bf16_packed_weight_words(const ConvShape& s);
void conv_direct_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed);
void conv_direct_bf16_avx512(const ConvShape& s, const uint32_t* x, const uint32_t* packed, const float* bias,
                               const float* slope, float* y, int item_begin, int item_end);

// ---------------------------------------------------------------- Winograd F(2x2, 3x3)
// (kernels/conv_winograd_2x2_3x3_avx512.cpp) Stride-1 3x3 convolutions on the direct kernel's padded input:
// 16 products per input channel and 2x2 outputs instead of 36. Output: the direct
// kernel's wide rows (valid pixels only are written), or with `pool` the 2x2/stride-2 max pool
// (floor) of the PReLU output, written in layout *pool (fp32: not pairs) - the pool that would
// follow, fused. Work items: (block of up to 32 tiles, chunk of output panels), counted for the
// output asked for; each thread needs conv_winograd_scratch_floats of scratch. Its rounding
// differs from the direct kernel's (tested against the reference within 1e-4 relative).
bool conv_winograd_applicable(const ConvShape& s);
// Applicable and at least 32 tiles, a full block: with fewer, the products run half-empty
// vectors and lose to the direct kernel (bench/README.md; the paper's block 5 runs the
// channel-vector variant below).
bool conv_winograd_preferred(const ConvShape& s);
size_t conv_winograd_packed_weight_floats(const ConvShape& s);
void conv_winograd_pack_weights(const ConvShape& s, const float* weight, float* packed);
size_t conv_winograd_scratch_floats(const ConvShape& s);
int conv_winograd_work_items(const ConvShape& s, bool pooled);
// in_row, in_plane: the input's row and channel strides, conv_direct_geom's Wp and in_plane
// for its own padded buffer, or larger (another layout read in place: the previous block's
// wide rows); only the padded extent (Hp x Wp) is read.
void conv_winograd_f32_avx512(const ConvShape& s, const float* x, int in_row, size_t in_plane, const float* packed,
                            const float* bias, const float* slope, float* y, const Strided* pool, float* scratch,
                            int item_begin, int item_end);

// Layers of few tiles (at most 24, e.g. the paper's block 5: 3 x 3 tiles under its pool) run a
// channel-vector variant: output channels in chunks of 32 along the vector lanes and the tiles
// broadcast, so the products are full vectors however few the tiles. Two steps, each split
// over threads: the input transform of input channels [ci_begin, ci_end) into a shared V
// (conv_winograd_cv_v_floats), then the products and output transform of output-channel chunks
// (work items; per-thread scratch conv_winograd_cv_scratch_floats). Needs out_channels % 32 == 0.
bool conv_winograd_cv_applicable(const ConvShape& s);
size_t conv_winograd_cv_packed_weight_floats(const ConvShape& s);
void conv_winograd_cv_pack_weights(const ConvShape& s, const float* weight, float* packed);
size_t conv_winograd_cv_v_floats(const ConvShape& s);
size_t conv_winograd_cv_scratch_floats(const ConvShape& s);
int conv_winograd_cv_work_items(const ConvShape& s);
void conv_winograd_cv_input_f32_avx512(const ConvShape& s, const float* x, bool pooled, float* V, int ci_begin,
                                     int ci_end);
void conv_winograd_cv_f32_avx512(const ConvShape& s, const float* V, const float* packed, const float* bias,
                               const float* slope, float* y, const Strided* pool, float* scratch, int item_begin,
                               int item_end);

// The bf16 variant (kernels/conv_winograd_2x2_3x3_avx512_bf16.cpp, AVX512-BF16): input as bf16 channel pairs
// (the direct bf16 kernel's input), the transformed patches and weights rounded to bf16 pairs,
// fp32 accumulation and output transform. y is float* except for a pooled output with
// pool->pairs (uint32_t*, the next bf16 block's input). Same work items as fp32.
size_t conv_winograd_bf16_packed_weight_words(const ConvShape& s);
void conv_winograd_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed);
size_t conv_winograd_bf16_scratch_floats(const ConvShape& s);
void conv_winograd_bf16_avx512(const ConvShape& s, const uint32_t* x, const uint32_t* packed, const float* bias,
                             const float* slope, void* y, const Strided* pool, float* scratch, int item_begin,
                             int item_end);

// Its channel-vector variant (few tiles), input transform split over input-channel pairs into a
// shared V (at most conv_winograd_cv_v_floats floats' worth of words).
size_t conv_winograd_cv_bf16_packed_weight_words(const ConvShape& s);
void conv_winograd_cv_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed);
void conv_winograd_cv_input_bf16_avx512(const ConvShape& s, const uint32_t* x, bool pooled, uint32_t* V,
                                      int pair_begin, int pair_end);
void conv_winograd_cv_bf16_avx512(const ConvShape& s, const uint32_t* V, const uint32_t* packed, const float* bias,
                                const float* slope, void* y, const Strided* pool, float* scratch, int item_begin,
                                int item_end);

// ---------------------------------------------------------------- bf16 variants
// Weights as bf16 pairs along K (one uint32 = elements k, k+1); activations rounded to bf16
// before each dot product; fp32 accumulation, bias and PReLU. Same work items as fp32.
size_t conv_pixel_tiles_bf16_packed_weight_words(const ConvShape& s);
void conv_pixel_tiles_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed);
size_t conv_pixel_tiles_bf16_scratch_floats(const ConvShape& s);  // per thread
void conv_pixel_tiles_bf16_avx512(const ConvShape& s, const float* x, const uint32_t* packed, const float* bias,
                        const float* slope, float* y, float* scratch, int item_begin, int item_end);
size_t conv_channel_major_bf16_packed_weight_words(const ConvShape& s);
void conv_channel_major_bf16_pack_weights(const ConvShape& s, const float* weight, uint32_t* packed);
size_t conv_channel_major_bf16_col_words(const ConvShape& s);
void conv_channel_major_bf16_convert_col(const ConvShape& s, const float* col, uint32_t* colb);
void conv_channel_major_bf16_avx512(const ConvShape& s, const uint32_t* colb, const uint32_t* packed, const float* bias,
                           const float* slope, float* y, int item_begin, int item_end);
size_t matvec_bf16_row_words(int cols);
void matvec_bf16_pack(const float* W, int rows, int cols, uint32_t* packed);
void matvec_bf16_convert_x(const float* x, int cols, uint32_t* xb);
void matvec_bf16_avx512(const uint32_t* Wb, int cols, const uint32_t* xb, const float* bias, float* y,
                        int row_begin, int row_end, bool reverse = false);
// Its reference: matvec_f32_ref's sums of bf16-rounded (nearest even) weights and inputs, from the
// fp32 W and x (the optimised kernel agrees up to the order of its sums).
void matvec_bf16_ref(const float* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                     int row_end);

// ---------------------------------------------------------------- matrix-vector
// y[r] = bias[r] + sum_c W[r][c] x[c] for r in [row_begin, row_end); W row-major [rows][cols].
// bias may be null. `reverse` visits the rows from row_end - 1 down (same results): a caller
// that streams the same rows again right after can then start with the ones still in cache.
void matvec_f32_ref(const float* W, int cols, const float* x, const float* bias, float* y,
                    int row_begin, int row_end);
void matvec_f32_avx512(const float* W, int cols, const float* x, const float* bias, float* y,
                       int row_begin, int row_end, bool reverse = false);

// Several vectors at once: Y[j][r] = bias[r] + sum_c W[r][c] X[j][c] for j < nx, reading W once.
// X[j] at X + j * ldx, Y[j] at Y + j * ldy. Each product is computed exactly as matvec_*_avx512
// computes it (same lanes, same order), so results are bit-identical to nx matvec calls.
void matmat_f32_avx512(const float* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                       size_t ldy, int row_begin, int row_end);
void matmat_bf16_avx512(const uint32_t* Wb, int cols, const uint32_t* XB, size_t ldx, int nx, const float* bias,
                        float* Y, size_t ldy, int row_begin, int row_end);  // ldx in words

// ---------------------------------------------------------------- bf16-stored weights, fp32 arithmetic
// DPMT_PRECISION_BF16_WEIGHTS: matrices stored as bf16 (nearest even, one uint16 per element,
// row-major like W), widened to fp32 in registers (a 16-bit shift), multiplied with an fp32 x and
// summed in fp32: half the bytes of fp32 on any CPU. y[r] = bias[r] + sum_c bf16(W[r][c]) x[c].
void matvec_w16_pack(const float* W, size_t n, uint16_t* packed);
void matvec_w16_ref(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                    int row_end);
// Each optimised set's products agree with matvec_w16_ref up to the order of the sums; its matmat
// gives the same bits as its matvec, and `reverse` the same as forward (as for fp32).
void matvec_w16_avx512(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                       int row_end, bool reverse);
void matmat_w16_avx512(const uint16_t* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                       size_t ldy, int row_begin, int row_end);

// ---------------------------------------------------------------- int8-stored weights, integer sums
// DPMT_PRECISION_INT8_WEIGHTS: each row r of a matrix stored as int8 q[r][c] in [-127, 127] with
// one fp32 scale s[r] = max_c |W[r][c]| / 127 (q = W / s rounded to nearest, ties to even; a zero
// row has s = 0): a quarter of the bytes of fp32 on any CPU. The vector x is quantised once per
// product to int16 (matvec_w8_quantize_x), and each row's sum of q x is an exact int32, so every
// set gives the same bits in any order and any split of the rows:
//   y[r] = (float(sum_c q[r][c] xq[c]) * sx) * s[r] + bias[r], each product and the sum rounded.
// (x's own rounding, at most half of max|x| / X, is below a hundredth of the weights'.)
constexpr int kMatvecW8MaxCols = 4096;  // the products' widest rows (the engine's largest hidden size)
// The largest |xq|: 32767, or less where 127 X cols would not fit an int32 (cols > 516).
inline int matvec_w8_x_range(int cols) {
  const int fit = int(2147483647 / (127 * int64_t(cols > 0 ? cols : 1)));
  return fit < 32767 ? fit : 32767;
}
// xq[c] = x[c] * (X / m) rounded to nearest, ties to even (m = max_c |x[c]|, X =
// matvec_w8_x_range(cols)); xq zero past cols up to a multiple of 32. Returns sx = m / X: 0 (and xq
// all zero) when m is below the smallest normal float (x zero or denormal, which the engine's
// denormals-are-zero mode would turn into an infinite X / m), NaN (and xq all zero) when x holds
// a non-finite value, so the outputs are NaN.
// The rule every set follows bit for bit.
float matvec_w8_quantize_x(const float* x, int cols, int16_t* xq);
// Rows wider than kMatvecW8MaxCols (more than the quantised x's buffer holds): every product sets
// its outputs to NaN and returns, never overrunning it. True when cols is too wide.
inline bool matvec_w8_too_wide(int cols, float* y, int row_begin, int row_end) {
  if (cols <= kMatvecW8MaxCols) return false;
  for (int r = row_begin; r < row_end; ++r) y[r] = std::numeric_limits<float>::quiet_NaN();
  return true;
}
void matvec_w8_pack(const float* W, int rows, int cols, int8_t* q, float* scale);
void matvec_w8_ref(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                   int row_begin, int row_end);
// Each set gives matvec_w8_ref's bits, forward or `reverse`, and its matmat its matvec's.
// matvec_w8_avx512 sums with AVX512-VNNI's vpdpwssd where the CPU has it (matvec_w8_avx512_vnni.cpp),
// else with AVX512-BW's vpmaddwd (matvec_w8_avx512_bw, kept callable for the tests).
void matvec_w8_avx512(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                      int row_begin, int row_end, bool reverse);
void matmat_w8_avx512(const int8_t* W, const float* scale, int cols, const float* X, size_t ldx, int nx,
                      const float* bias, float* Y, size_t ldy, int row_begin, int row_end);
void matvec_w8_avx512_bw(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                         int row_begin, int row_end, bool reverse);
void matvec_w8_avx512_vnni(const int8_t* W, const float* scale, int cols, const float* x, const float* bias,
                           float* y, int row_begin, int row_end, bool reverse);

// ---------------------------------------------------------------- LSTM pointwise
// gates [4H] in order i, f, g, o (pre-activation). Updates c and h in place.
enum class Gate { sigmoid, hard_sigmoid };
// Units [0, n) of a layer whose four gate blocks are `stride` apart (stride = H for a whole
// layer; a thread passes its unit range with gates + u0, c + u0, h + u0).
void lstm_pointwise_f32_ref(int n, int stride, const float* gates, Gate gate, float* c, float* h);
// Vectorised exp-based sigmoid/tanh (polynomial exp, relative error ~2e-7).
void lstm_pointwise_f32_avx512(int n, int stride, const float* gates, Gate gate, float* c, float* h);

// Rows [r0, r1) of gates += bias + W x for an LSTM with few inputs (the decoder's 4), from W
// transposed (w_t [in][rows]): acc = bias[r], then acc = acc + w_t[i][r] * x[i] for i = 0 .. in-1,
// each product and sum rounded (no fused multiply-add), then gates[r] = gates[r] + acc. The
// AVX-512 version vectorises over rows with the same operations, so both give the same bits.
void lstm_input_add_f32_ref(int rows, int in, const float* w_t, const float* bias, const float* x, float* gates,
                            int r0, int r1);
void lstm_input_add_f32_avx512(int rows, int in, const float* w_t, const float* bias, const float* x,
                               float* gates, int r0, int r1);

// ---------------------------------------------------------------- tanh in place
void tanh_f32_ref(float* x, int n);
void tanh_f32_avx512(float* x, int n);

// ---------------------------------------------------------------- slice preprocessing
// Copies a rows x cols slice with unit column stride (row r at src + r * row_stride) to dst
// (compact), stopping at the first non-finite pixel: returns its index r * cols + c, or -1.
// *all_zero says whether every pixel compared equal to zero.
long slice_copy_check_f32_ref(const float* src, int rows, int cols, long row_stride, float* dst, bool* all_zero);
long slice_copy_check_f32_avx512(const float* src, int rows, int cols, long row_stride, float* dst, bool* all_zero);
// Mean and standard deviation (population) of x in double: eight partial sums, x[i] into sum
// i % 8 (and n % 8 leftovers into sum 0), combined as ((0+1)+(2+3))+((4+5)+(6+7)); the same
// for the squared deviations. Both variants add in that order; the AVX-512 one may fuse the
// deviations' multiply and add, so they agree within rounding.
void mean_sd_f64_ref(const float* x, size_t n, double* mean, double* sd);
void mean_sd_f64_avx512(const float* x, size_t n, double* mean, double* sd);
// x = (x - mean) * inv, in float.
void whiten_f32_ref(float* x, size_t n, float mean, float inv);
void whiten_f32_avx512(float* x, size_t n, float mean, float inv);

// ---------------------------------------------------------------- dispatch
bool cpu_has_avx512();
// AVX2 + FMA (+ F16C, BMI1/2, LZCNT, AES, PCLMUL: Highway's AVX2 target) on x86-64: the Highway path's target; always true on aarch64 (NEON).
bool cpu_has_avx2();
bool cpu_has_avx512_bf16();
bool cpu_has_avx512_vnni();

}  // namespace dpmt::kernels
