// SPDX-License-Identifier: Apache-2.0
// The other operations of the portable vector path (Google Highway, one static target per build:
// AVX2 + FMA on x86-64, NEON on aarch64): matrix-vector and matrix-several-vectors products, the
// LSTM pointwise update, its few-input term, tanh, the relayouts (copy and 2x2 pool, fp32) and
// the slice preprocessing. Called only through kOpsHwy (kernels/isa_hwy.cpp).
//
// Compiled with -ffp-contract=off: a multiply and an add fuse only where MulAdd says so, so the
// operations that promise the reference's bits (lstm_input_add, mean_sd's sums, whiten) keep them.
#include <hwy/cache_control.h>
#include <hwy/highway.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#include "conv_layout_inline.h"
#include "kernels.h"
#include "kernels/hwy_inline.h"
#include "kernels/hwy_kernels.h"

// Highway's target attributes for everything below (its ops are always_inline with them).
HWY_BEFORE_NAMESPACE();
namespace dpmt::kernels {
namespace {


inline float sum_lanes(V v) { return hn::GetLane(hn::SumOfLanes(D(), v)); }

// exp(x) = 2^n e^r, n = round(x / ln 2), |r| <= ln 2 / 2, the same degree-7 polynomial as the
// AVX-512 kernel; 2^n built in the exponent field (x clamped to +-88: n in [-127, 127]).
inline V exp_v(V x) {
  const D d;
  const hn::RebindToSigned<D> di;
  x = hn::Max(hn::Min(x, hn::Set(d, 88.0f)), hn::Set(d, -88.0f));
  const V n = hn::Round(hn::Mul(x, hn::Set(d, 1.44269504088896341f)));
  V r = hn::NegMulAdd(n, hn::Set(d, 0.693359375f), x);
  r = hn::NegMulAdd(n, hn::Set(d, -2.12194440e-4f), r);
  V p = hn::Set(d, 1.f / 5040.f);
  p = hn::MulAdd(p, r, hn::Set(d, 1.f / 720.f));
  p = hn::MulAdd(p, r, hn::Set(d, 1.f / 120.f));
  p = hn::MulAdd(p, r, hn::Set(d, 1.f / 24.f));
  p = hn::MulAdd(p, r, hn::Set(d, 1.f / 6.f));
  p = hn::MulAdd(p, r, hn::Set(d, 0.5f));
  p = hn::MulAdd(p, r, hn::Set(d, 1.f));
  p = hn::MulAdd(p, r, hn::Set(d, 1.f));
  const auto bits = hn::ShiftLeft<23>(hn::Add(hn::ConvertTo(di, n), hn::Set(di, 127)));
  return hn::Mul(p, hn::BitCast(d, bits));
}

inline V sigmoid_v(V x) {
  const D d;
  const V one = hn::Set(d, 1.f);
  return hn::Div(one, hn::Add(one, exp_v(hn::Neg(x))));
}

// tanh(x) = sign(x) (1 - e) / (1 + e), e = exp(-2 |x|), as the AVX-512 kernel.
inline V tanh_v(V x) {
  const D d;
  const V e = exp_v(hn::Mul(hn::Abs(x), hn::Set(d, -2.f)));
  const V one = hn::Set(d, 1.f);
  const V t = hn::Div(hn::Sub(one, e), hn::Add(one, e));
  return hn::IfThenElse(hn::Lt(x, hn::Zero(d)), hn::Neg(t), t);
}

inline V gate_v(V x, Gate g) {
  const D d;
  if (g == Gate::hard_sigmoid)
    return hn::Min(hn::Set(d, 1.f), hn::Max(hn::Zero(d), hn::MulAdd(x, hn::Set(d, 0.2f), hn::Set(d, 0.5f))));
  return sigmoid_v(x);
}

// n floats from p, zero past n (n < kL): no read past the end.
inline V load_partial(const float* p, size_t n) {
  const D d;
  alignas(64) float tmp[kL] = {};
  std::memcpy(tmp, p, n * sizeof(float));
  return hn::Load(d, tmp);
}

inline void store_partial(V v, float* p, size_t n) {
  alignas(64) float tmp[kL];
  hn::Store(v, D(), tmp);
  std::memcpy(p, tmp, n * sizeof(float));
}

// The weights as fp32 vectors: fp32 as stored, or bf16 (uint16) widened by a 16-bit shift.
inline V load_w(const float* p) { return hn::LoadU(D(), p); }
inline V load_w(const uint16_t* p) {
  const D d;
  const hn::RebindToUnsigned<D> du;
  const hn::Rebind<uint16_t, D> d16;
  return hn::BitCast(d, hn::ShiftLeft<16>(hn::PromoteTo(du, hn::LoadU(d16, p))));
}
template <typename T>
inline V load_w_partial(const T* p, size_t n) {  // n < kL elements, zero past them
  alignas(64) T tmp[kL] = {};
  std::memcpy(tmp, p, n * sizeof(T));
  return load_w(tmp);
}

// One product row: the same lanes and order wherever a row is computed (matvec's groups and
// singles, matmat), so all of them give the same bits.
template <typename T>
inline float row_dot(const T* w, const float* x, int cols) {
  const D d;
  const size_t full = size_t(cols) / kL * kL;
  V a = hn::Zero(d);
  for (size_t c = 0; c < full; c += kL) a = hn::MulAdd(load_w(w + c), hn::LoadU(d, x + c), a);
  if (full < size_t(cols)) a = hn::MulAdd(load_w_partial(w + full, cols - full), load_partial(x + full, cols - full), a);
  return sum_lanes(a);
}

// A row's sum to its output: plus its bias (if any).
inline float row_out(float sum, const float* bias, int r) { return sum + (bias ? bias[r] : 0.f); }

// y = W x + bias over rows [row_begin, row_end), four rows at a time (prefetching the same
// columns of the next group in this direction), for fp32 or bf16-stored W.
template <typename T>
void matvec_rows(const T* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                 int row_end, bool reverse) {
  const D d;
  const size_t full = size_t(cols) / kL * kL;
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(cols) * sizeof(T))) * (reverse ? -1 : 1);
  constexpr size_t kLine = 64 / sizeof(T);  // elements per cache line
  auto group = [&](int r) {
    const T* w0 = W + size_t(r) * cols;
    const T* w1 = w0 + cols;
    const T* w2 = w1 + cols;
    const T* w3 = w2 + cols;
    V a0 = hn::Zero(d), a1 = a0, a2 = a0, a3 = a0;
    for (size_t c = 0; c < full; c += kL) {
      if (c % kLine == 0) {  // one prefetch per cache line of each row
        hwy::Prefetch(reinterpret_cast<const char*>(w0 + c) + pf);
        hwy::Prefetch(reinterpret_cast<const char*>(w1 + c) + pf);
        hwy::Prefetch(reinterpret_cast<const char*>(w2 + c) + pf);
        hwy::Prefetch(reinterpret_cast<const char*>(w3 + c) + pf);
      }
      const V xv = hn::LoadU(d, x + c);
      a0 = hn::MulAdd(load_w(w0 + c), xv, a0);
      a1 = hn::MulAdd(load_w(w1 + c), xv, a1);
      a2 = hn::MulAdd(load_w(w2 + c), xv, a2);
      a3 = hn::MulAdd(load_w(w3 + c), xv, a3);
    }
    if (full < size_t(cols)) {
      const size_t t = cols - full;
      const V xv = load_partial(x + full, t);
      a0 = hn::MulAdd(load_w_partial(w0 + full, t), xv, a0);
      a1 = hn::MulAdd(load_w_partial(w1 + full, t), xv, a1);
      a2 = hn::MulAdd(load_w_partial(w2 + full, t), xv, a2);
      a3 = hn::MulAdd(load_w_partial(w3 + full, t), xv, a3);
    }
    y[r] = row_out(sum_lanes(a0), bias, r);
    y[r + 1] = row_out(sum_lanes(a1), bias, r + 1);
    y[r + 2] = row_out(sum_lanes(a2), bias, r + 2);
    y[r + 3] = row_out(sum_lanes(a3), bias, r + 3);
  };
  auto single = [&](int r) { y[r] = row_out(row_dot(W + size_t(r) * cols, x, cols), bias, r); };
  visit_rows(row_begin, row_end, reverse, group, single);
}

template <typename T>
void matmat_rows(const T* W, int cols, const float* X, size_t ldx, int nx, const float* bias,
                 float* Y, size_t ldy, int row_begin, int row_end) {
  for (int r = row_begin; r < row_end; ++r) {
    const T* w = W + size_t(r) * cols;
    for (int j = 0; j < nx; ++j) Y[size_t(j) * ldy + r] = row_out(row_dot(w, X + size_t(j) * ldx, cols), bias, r);
  }
}

// ---- int8-stored products (kernels.h): x as int16, exact int32 sums, matvec_w8_ref's bits.
using D16 = hn::ScalableTag<int16_t>;
using D32 = hn::Repartition<int32_t, D16>;
using D8 = hn::Rebind<int8_t, D16>;

// matvec_w8_quantize_x's rule, kL lanes at a time (the same products and conversions).
inline float w8_quantize_x(const float* x, int cols, int16_t* xq) {
  const D d;
  const hn::RebindToSigned<D> di;
  const hn::Rebind<int16_t, D> dh;
  const size_t full = size_t(cols) / kL * kL, padded = (size_t(cols) + 31) / 32 * 32;
  V m = hn::Zero(d), bad = hn::Zero(d);  // bad: the sum of x * 0, NaN iff some x is not finite
  for (size_t c = 0; c < full; c += kL) {
    const V v = hn::LoadU(d, x + c);
    m = hn::Max(m, hn::Abs(v));
    bad = hn::Add(bad, hn::Mul(v, hn::Zero(d)));
  }
  float mx = hn::GetLane(hn::MaxOfLanes(d, m));
  bool finite = !std::isnan(sum_lanes(bad));
  for (size_t c = full; c < size_t(cols); ++c) {
    if (!std::isfinite(x[c])) finite = false;
    else mx = std::max(mx, std::fabs(x[c]));
  }
  if (!finite || !(mx >= std::numeric_limits<float>::min())) {  // zero, or denormal: as zero
    std::memset(xq, 0, padded * sizeof(int16_t));
    return finite ? 0.f : std::numeric_limits<float>::quiet_NaN();
  }
  const int X = matvec_w8_x_range(cols);
  const float inv = float(X) / mx;
  const V iv = hn::Set(d, inv);
  const auto hi = hn::Set(di, X), lo = hn::Set(di, -X);
  for (size_t c = 0; c < full; c += kL)
    hn::StoreU(hn::DemoteTo(dh, hn::Min(hi, hn::Max(lo, hn::NearestInt(hn::Mul(hn::LoadU(d, x + c), iv))))), dh,
               xq + c);
  for (size_t c = full; c < size_t(cols); ++c)
    xq[c] = int16_t(std::min<long>(X, std::max<long>(-X, std::lrint(x[c] * inv))));
  std::memset(xq + cols, 0, (padded - size_t(cols)) * sizeof(int16_t));
  return mx / float(X);
}

// (sum * sx) * s[r] + bias[r], each step rounded (this file is compiled without contraction).
inline float w8_out(int32_t sum, float sx, const float* scale, const float* bias, int r) {
  return float(sum) * sx * scale[r] + (bias ? bias[r] : 0.f);
}

inline int32_t w8_lanes(hn::Vec<D32> a, hn::Vec<D32> b) { return hn::GetLane(hn::SumOfLanes(D32(), hn::Add(a, b))); }

// One row's exact sum of q x (xq zero-padded to a multiple of 32).
inline int32_t w8_dot(const int8_t* w, int cols, const int16_t* xq) {
  const D16 d16;
  const D32 d32;
  const D8 d8;
  const size_t n = hn::Lanes(d16), full = size_t(cols) / n * n;
  auto a = hn::Zero(d32), b = a;
  for (size_t c = 0; c < full; c += n)
    a = hn::ReorderWidenMulAccumulate(d32, hn::PromoteTo(d16, hn::LoadU(d8, w + c)), hn::LoadU(d16, xq + c), a, b);
  int32_t s = w8_lanes(a, b);
  for (size_t c = full; c < size_t(cols); ++c) s += int32_t(w[c]) * xq[c];
  return s;
}

// Four consecutive rows from w0 at once (one prefetch per cache line of each, pf bytes ahead).
inline void w8_dot4(const int8_t* w0, int cols, const int16_t* xq, ptrdiff_t pf, int32_t (&out)[4]) {
  const D16 d16;
  const D32 d32;
  const D8 d8;
  const int8_t* w1 = w0 + cols;
  const int8_t* w2 = w1 + cols;
  const int8_t* w3 = w2 + cols;
  const size_t n = hn::Lanes(d16), full = size_t(cols) / n * n;
  auto a0 = hn::Zero(d32), b0 = a0, a1 = a0, b1 = a0, a2 = a0, b2 = a0, a3 = a0, b3 = a0;
  for (size_t c = 0; c < full; c += n) {
    if (c % 64 == 0) {
      hwy::Prefetch(reinterpret_cast<const char*>(w0 + c) + pf);
      hwy::Prefetch(reinterpret_cast<const char*>(w1 + c) + pf);
      hwy::Prefetch(reinterpret_cast<const char*>(w2 + c) + pf);
      hwy::Prefetch(reinterpret_cast<const char*>(w3 + c) + pf);
    }
    const auto xv = hn::LoadU(d16, xq + c);
    a0 = hn::ReorderWidenMulAccumulate(d32, hn::PromoteTo(d16, hn::LoadU(d8, w0 + c)), xv, a0, b0);
    a1 = hn::ReorderWidenMulAccumulate(d32, hn::PromoteTo(d16, hn::LoadU(d8, w1 + c)), xv, a1, b1);
    a2 = hn::ReorderWidenMulAccumulate(d32, hn::PromoteTo(d16, hn::LoadU(d8, w2 + c)), xv, a2, b2);
    a3 = hn::ReorderWidenMulAccumulate(d32, hn::PromoteTo(d16, hn::LoadU(d8, w3 + c)), xv, a3, b3);
  }
  out[0] = w8_lanes(a0, b0), out[1] = w8_lanes(a1, b1), out[2] = w8_lanes(a2, b2), out[3] = w8_lanes(a3, b3);
  for (size_t c = full; c < size_t(cols); ++c) {
    out[0] += int32_t(w0[c]) * xq[c], out[1] += int32_t(w1[c]) * xq[c];
    out[2] += int32_t(w2[c]) * xq[c], out[3] += int32_t(w3[c]) * xq[c];
  }
}

}  // namespace

void matvec_f32_hwy(const float* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                    int row_end, bool reverse) {
  matvec_rows(W, cols, x, bias, y, row_begin, row_end, reverse);
}
void matmat_f32_hwy(const float* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                    size_t ldy, int row_begin, int row_end) {
  matmat_rows(W, cols, X, ldx, nx, bias, Y, ldy, row_begin, row_end);
}
void matvec_w16_hwy(const uint16_t* W, int cols, const float* x, const float* bias, float* y, int row_begin,
                    int row_end, bool reverse) {
  matvec_rows(W, cols, x, bias, y, row_begin, row_end, reverse);
}
void matmat_w16_hwy(const uint16_t* W, int cols, const float* X, size_t ldx, int nx, const float* bias, float* Y,
                    size_t ldy, int row_begin, int row_end) {
  matmat_rows(W, cols, X, ldx, nx, bias, Y, ldy, row_begin, row_end);
}

void matvec_w8_hwy(const int8_t* W, const float* scale, int cols, const float* x, const float* bias, float* y,
                   int row_begin, int row_end, bool reverse) {
  if (matvec_w8_too_wide(cols, y, row_begin, row_end)) return;
  alignas(64) int16_t xq[kMatvecW8MaxCols + 32];
  const float sx = w8_quantize_x(x, cols, xq);
  const ptrdiff_t pf = ptrdiff_t(row_group_prefetch_bytes(size_t(cols))) * (reverse ? -1 : 1);
  auto group = [&](int r) {
    const int8_t* w0 = W + size_t(r) * cols;
    int32_t s4[4];
    w8_dot4(w0, cols, xq, pf, s4);
    for (int i = 0; i < 4; ++i) y[r + i] = w8_out(s4[i], sx, scale, bias, r + i);
  };
  auto single = [&](int r) { y[r] = w8_out(w8_dot(W + size_t(r) * cols, cols, xq), sx, scale, bias, r); };
  visit_rows(row_begin, row_end, reverse, group, single);
}
// Each vector on its own through matvec_w8_hwy (so each column gives the matvec's bits).
void matmat_w8_hwy(const int8_t* W, const float* scale, int cols, const float* X, size_t ldx, int nx,
                   const float* bias, float* Y, size_t ldy, int row_begin, int row_end) {
  for (int j = 0; j < nx; ++j)
    matvec_w8_hwy(W, scale, cols, X + size_t(j) * ldx, bias, Y + size_t(j) * ldy, row_begin, row_end, false);
}

void lstm_pointwise_f32_hwy(int n, int stride, const float* gates, Gate gate, float* c, float* h) {
  const D d;
  int j = 0;
  // gate pre-activations i, f, g, o of units j .., cnt of them
  auto unit = [&](V i, V f, V g, V o, V cv, float* cj, float* hj, size_t cnt) {
    const V cn = hn::MulAdd(gate_v(f, gate), cv, hn::Mul(gate_v(i, gate), tanh_v(g)));
    const V hv = hn::Mul(gate_v(o, gate), tanh_v(cn));
    if (cnt == kL) {
      hn::StoreU(cn, d, cj);
      hn::StoreU(hv, d, hj);
    } else {
      store_partial(cn, cj, cnt);
      store_partial(hv, hj, cnt);
    }
  };
  for (; j + int(kL) <= n; j += int(kL))
    unit(hn::LoadU(d, gates + j), hn::LoadU(d, gates + stride + j), hn::LoadU(d, gates + 2 * stride + j),
         hn::LoadU(d, gates + 3 * stride + j), hn::LoadU(d, c + j), c + j, h + j, kL);
  if (j < n) {
    const size_t t = size_t(n - j);
    unit(load_partial(gates + j, t), load_partial(gates + stride + j, t),
         load_partial(gates + 2 * stride + j, t), load_partial(gates + 3 * stride + j, t), load_partial(c + j, t),
         c + j, h + j, t);
  }
}

void lstm_input_add_f32_hwy(int rows, int in, const float* w_t, const float* bias, const float* x, float* gates,
                            int r0, int r1) {
  const D d;
  int r = r0;
  for (; r + int(kL) <= r1; r += int(kL)) {
    V acc = hn::LoadU(d, bias + r);
    for (int i = 0; i < in; ++i) acc = hn::Add(acc, hn::Mul(hn::LoadU(d, w_t + size_t(i) * rows + r), hn::Set(d, x[i])));
    hn::StoreU(hn::Add(hn::LoadU(d, gates + r), acc), d, gates + r);
  }
  if (r < r1) lstm_input_add_f32_ref(rows, in, w_t, bias, x, gates, r, r1);  // same operations, same bits
}

void tanh_f32_hwy(float* x, int n) {
  const D d;
  int j = 0;
  for (; j + int(kL) <= n; j += int(kL)) hn::StoreU(tanh_v(hn::LoadU(d, x + j)), d, x + j);
  if (j < n) store_partial(tanh_v(load_partial(x + j, size_t(n - j))), x + j, size_t(n - j));
}

// fp32 layouts only: channel pairs (Strided::pairs) exist in bf16 sessions, which this path has not.
void relayout_f32_hwy(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* yv,
                      const Strided& ys, int c_begin, int c_end) {
  if (ys.pairs) {
    relayout_f32_ref(channels, h, w, pool, x, xs, yv, ys, c_begin, c_end);
    return;
  }
  const D d;
  float* y = static_cast<float*>(yv);
  const int oh = pool ? h / 2 : h, ow = pool ? w / 2 : w;
  for (int c = c_begin; c < c_end; ++c) {
    float* yc = y + ys.offset + size_t(c) * ys.plane;
    if (c >= channels) {
      for (int oy = 0; oy < oh; ++oy) std::memset(yc + size_t(oy) * ys.row, 0, sizeof(float) * size_t(ow));
      continue;
    }
    const float* xc = x + xs.offset + size_t(c) * xs.plane;
    for (int oy = 0; oy < oh; ++oy) {
      float* yr = yc + size_t(oy) * ys.row;
      if (!pool) {
        std::memcpy(yr, xc + size_t(oy) * xs.row, sizeof(float) * size_t(ow));
        continue;
      }
      const float* a = xc + size_t(2 * oy) * xs.row;
      const float* b = a + xs.row;
      int ox = 0;
      for (; ox + int(kL) <= ow; ox += int(kL)) {
        const V lo = hn::Max(hn::LoadU(d, a + 2 * ox), hn::LoadU(d, b + 2 * ox));
        const V hi = hn::Max(hn::LoadU(d, a + 2 * ox + kL), hn::LoadU(d, b + 2 * ox + kL));
        hn::StoreU(hn::Max(hn::ConcatEven(d, hi, lo), hn::ConcatOdd(d, hi, lo)), d, yr + ox);
      }
      for (; ox < ow; ++ox) {
        const float m0 = a[2 * ox] > a[2 * ox + 1] ? a[2 * ox] : a[2 * ox + 1];
        const float m1 = b[2 * ox] > b[2 * ox + 1] ? b[2 * ox] : b[2 * ox + 1];
        yr[ox] = m0 > m1 ? m0 : m1;
      }
    }
  }
}

long slice_copy_check_f32_hwy(const float* src, int rows, int cols, long row_stride, float* dst, bool* all_zero) {
  const D d;
  auto nonzero = hn::Lt(hn::Zero(d), hn::Zero(d));  // all false
  for (int r = 0; r < rows; ++r) {
    const float* s = src + r * row_stride;
    float* o = dst + size_t(r) * cols;
    int c = 0;
    for (; c + int(kL) <= cols; c += int(kL)) {
      const V v = hn::LoadU(d, s + c);
      if (!hn::AllTrue(d, hn::IsFinite(v))) {
        *all_zero = false;
        return long(r) * cols + c + long(hn::FindFirstTrue(d, hn::Not(hn::IsFinite(v))));
      }
      nonzero = hn::Or(nonzero, hn::Ne(v, hn::Zero(d)));
      hn::StoreU(v, d, o + c);
    }
    for (; c < cols; ++c) {
      const float v = s[c];
      if (!std::isfinite(v)) {
        *all_zero = false;
        return long(r) * cols + c;
      }
      if (v != 0.f) nonzero = hn::Or(nonzero, hn::Eq(hn::Zero(d), hn::Zero(d)));
      o[c] = v;
    }
  }
  *all_zero = hn::AllFalse(d, nonzero);
  return -1;
}

namespace {
// The reference's eight partial sums: sum k takes x[i + k] for each full block of 8, in order.
using DD = hn::ScalableTag<double>;
constexpr size_t kLD = hn::MaxLanes(DD());
static_assert(8 % kLD == 0, "eight partial sums must fill whole double vectors");
constexpr int kParts = int(8 / kLD);
using DF = hn::Rebind<float, DD>;

inline double combine8(const hn::Vec<DD> (&ps)[kParts], double tail) {
  alignas(64) double p[8];
  for (int k = 0; k < kParts; ++k) hn::Store(ps[k], DD(), p + k * kLD);
  p[0] += tail;
  return ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7]));
}
}  // namespace

void mean_sd_f64_hwy(const float* x, size_t n, double* mean, double* sd) {
  const DD dd;
  const DF df;
  hn::Vec<DD> ps[kParts];
  for (auto& v : ps) v = hn::Zero(dd);
  size_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int k = 0; k < kParts; ++k) ps[k] = hn::Add(ps[k], hn::PromoteTo(dd, hn::LoadU(df, x + i + k * kLD)));
  // the leftovers go into sum 0 one by one, after its block sums (as the reference adds them)
  alignas(64) double p0[kLD];
  hn::Store(ps[0], dd, p0);
  for (size_t j = i; j < n; ++j) p0[0] += x[j];
  ps[0] = hn::Load(dd, p0);
  const double m = combine8(ps, 0.0) / double(n);
  const hn::Vec<DD> mv = hn::Set(dd, m);
  for (auto& v : ps) v = hn::Zero(dd);
  for (i = 0; i + 8 <= n; i += 8)
    for (int k = 0; k < kParts; ++k) {
      const hn::Vec<DD> dv = hn::Sub(hn::PromoteTo(dd, hn::LoadU(df, x + i + k * kLD)), mv);
      ps[k] = hn::Add(ps[k], hn::Mul(dv, dv));
    }
  hn::Store(ps[0], dd, p0);
  for (size_t j = i; j < n; ++j) p0[0] += (double(x[j]) - m) * (double(x[j]) - m);
  ps[0] = hn::Load(dd, p0);
  *mean = m;
  *sd = std::sqrt(combine8(ps, 0.0) / double(n));
}

void whiten_f32_hwy(float* x, size_t n, float mean, float inv) {
  const D d;
  const V m = hn::Set(d, mean), s = hn::Set(d, inv);
  size_t i = 0;
  for (; i + kL <= n; i += kL) hn::StoreU(hn::Mul(hn::Sub(hn::LoadU(d, x + i), m), s), d, x + i);
  for (; i < n; ++i) x[i] = (x[i] - mean) * inv;
}

}  // namespace dpmt::kernels
HWY_AFTER_NAMESPACE();
