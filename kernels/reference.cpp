// Plain scalar reference kernels: slow on purpose, the ground truth for the optimised ones.
#include <algorithm>
#include <cmath>

#include "bf16_scalar.h"
#include "kernels.h"

namespace dpmt::kernels {

void conv2d_f32_ref(const ConvShape& s, const float* x, const float* weight, const float* bias,
                    const float* slope, float* y) {
  const int k = s.kernel;
  for (int n = 0; n < s.out_channels; ++n) {
    for (int oy = 0; oy < s.out_h; ++oy) {
      for (int ox = 0; ox < s.out_w; ++ox) {
        float acc = 0.f;
        for (int ci = 0; ci < s.in_channels; ++ci) {
          for (int ky = 0; ky < k; ++ky) {
            const int iy = oy * s.stride - s.pad_top + ky;
            if (iy < 0 || iy >= s.in_h) continue;
            for (int kx = 0; kx < k; ++kx) {
              const int ix = ox * s.stride - s.pad_left + kx;
              if (ix < 0 || ix >= s.in_w) continue;
              acc += weight[((n * s.in_channels + ci) * k + ky) * k + kx] *
                     x[(ci * s.in_h + iy) * s.in_w + ix];
            }
          }
        }
        acc += bias[n];
        y[(n * s.out_h + oy) * s.out_w + ox] = acc >= 0.f ? acc : acc * slope[n];
      }
    }
  }
}

void relayout_f32_ref(int channels, int h, int w, bool pool, const float* x, const Strided& xs, void* yv,
                      const Strided& ys, int c_begin, int c_end) {
  const int oh = pool ? h / 2 : h, ow = pool ? w / 2 : w;
  auto at = [&](int c, int r, int col) { return x[xs.offset + size_t(c) * xs.plane + size_t(r) * xs.row + col]; };
  auto value = [&](int c, int oy, int ox) -> float {
    if (c >= channels) return 0.f;
    if (!pool) return at(c, oy, ox);
    return std::max(std::max(at(c, 2 * oy, 2 * ox), at(c, 2 * oy, 2 * ox + 1)),
                    std::max(at(c, 2 * oy + 1, 2 * ox), at(c, 2 * oy + 1, 2 * ox + 1)));
  };
  for (int c = ys.pairs ? (c_begin & ~1) : c_begin; c < c_end; c += ys.pairs ? 2 : 1)
    for (int oy = 0; oy < oh; ++oy)
      for (int ox = 0; ox < ow; ++ox) {
        if (ys.pairs) {
          uint32_t* y = static_cast<uint32_t*>(yv);
          y[ys.offset + size_t(c / 2) * ys.plane + size_t(oy) * ys.row + ox] =
              bf16_pair(value(c, oy, ox), value(c + 1, oy, ox));
        } else {
          static_cast<float*>(yv)[ys.offset + size_t(c) * ys.plane + size_t(oy) * ys.row + ox] = value(c, oy, ox);
        }
      }
}

ConvShape conv2d_phase_shape(const ConvShape& s) {
  ConvShape p = s;
  const int kp = (s.kernel + s.stride - 1) / s.stride;
  p.in_channels = s.in_channels * s.stride * s.stride;
  p.kernel = kp;
  p.stride = 1;
  p.pad_top = p.pad_left = 0;
  p.in_h = s.out_h + kp - 1;
  p.in_w = s.out_w + kp - 1;
  return p;
}

void conv2d_phase_weights(const ConvShape& s, const float* weight, float* pw) {
  const int st = s.stride, k = s.kernel, kp = (k + st - 1) / st, cp = s.in_channels * st * st;
  for (int n = 0; n < s.out_channels; ++n)
    for (int ci = 0; ci < s.in_channels; ++ci)
      for (int a = 0; a < st; ++a)
        for (int b = 0; b < st; ++b)
          for (int u = 0; u < kp; ++u)
            for (int v = 0; v < kp; ++v) {
              const int ky = st * u + a, kx = st * v + b, c = (ci * st + a) * st + b;
              pw[((size_t(n) * cp + c) * kp + u) * kp + v] =
                  (ky < k && kx < k) ? weight[((size_t(n) * s.in_channels + ci) * k + ky) * k + kx] : 0.f;
            }
}

void space_to_depth_f32(const ConvShape& s, const float* x, void* yv, const Strided& ys, int c_begin, int c_end) {
  const ConvShape p = conv2d_phase_shape(s);
  const int st = s.stride;
  // One output row of phase channel c into row[0, p.in_w).
  auto phase_row = [&](int c, int i, float* row) {
    const int ci = c / (st * st), a = (c / st) % st, b = c % st;
    const int r = st * i + a - s.pad_top;
    if (c >= p.in_channels || r < 0 || r >= s.in_h) {
      for (int j = 0; j < p.in_w; ++j) row[j] = 0.f;
      return;
    }
    const float* src = x + (size_t(ci) * s.in_h + r) * s.in_w;
    for (int j = 0; j < p.in_w; ++j) {
      const int col = st * j + b - s.pad_left;
      row[j] = (col >= 0 && col < s.in_w) ? src[col] : 0.f;
    }
  };
  if (!ys.pairs) {
    float* y = static_cast<float*>(yv);
    for (int c = c_begin; c < c_end; ++c)
      for (int i = 0; i < p.in_h; ++i) phase_row(c, i, y + ys.offset + size_t(c) * ys.plane + size_t(i) * ys.row);
    return;
  }
  uint32_t* y = static_cast<uint32_t*>(yv);
  float lo[1024], hi[1024];  // p.in_w <= Limits::kMaxInputSize / 1 + kernel
  for (int c = c_begin & ~1; c < c_end; c += 2)
    for (int i = 0; i < p.in_h; ++i) {
      phase_row(c, i, lo);
      phase_row(c + 1, i, hi);
      uint32_t* dst = y + ys.offset + size_t(c / 2) * ys.plane + size_t(i) * ys.row;
      for (int j = 0; j < p.in_w; ++j) dst[j] = bf16_pair(lo[j], hi[j]);
    }
}

void matvec_f32_ref(const float* W, int cols, const float* x, const float* bias, float* y,
                    int row_begin, int row_end) {
  for (int r = row_begin; r < row_end; ++r) {
    const float* w = W + static_cast<size_t>(r) * cols;
    float acc = 0.f;
    for (int c = 0; c < cols; ++c) acc += w[c] * x[c];
    y[r] = acc + (bias ? bias[r] : 0.f);
  }
}

static inline float gate_fn(float v, Gate g) {
  if (g == Gate::hard_sigmoid) return std::min(1.f, std::max(0.f, 0.2f * v + 0.5f));
  return 1.f / (1.f + std::exp(-v));
}

void lstm_input_add_f32_ref(int rows, int in, const float* w_t, const float* bias, const float* x, float* gates,
                            int r0, int r1) {
  for (int r = r0; r < r1; ++r) {
    float acc = bias[r];
    for (int i = 0; i < in; ++i) {
      const float p = w_t[size_t(i) * rows + r] * x[i];
      acc = acc + p;
    }
    gates[r] = gates[r] + acc;
  }
}

void lstm_pointwise_f32_ref(int n, int stride, const float* gates, Gate gate, float* c, float* h) {
  const float* gi = gates;
  const float* gf = gates + stride;
  const float* gg = gates + 2 * stride;
  const float* go = gates + 3 * stride;
  for (int j = 0; j < n; ++j) {
    const float i = gate_fn(gi[j], gate);
    const float f = gate_fn(gf[j], gate);
    const float g = std::tanh(gg[j]);
    const float o = gate_fn(go[j], gate);
    c[j] = f * c[j] + i * g;
    h[j] = o * std::tanh(c[j]);
  }
}

void tanh_f32_ref(float* x, int n) {
  for (int i = 0; i < n; ++i) x[i] = std::tanh(x[i]);
}

bool cpu_has_avx512_bf16() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_cpu_init();
  return cpu_has_avx512() && __builtin_cpu_supports("avx512bf16");
#else
  return false;
#endif
}

bool cpu_has_avx512() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq");
#else
  return false;
#endif
}

// ---------------------------------------------------------------- slice preprocessing
long slice_copy_check_f32_ref(const float* src, int rows, int cols, long row_stride, float* dst, bool* all_zero) {
  bool zero = true;
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c) {
      const float v = src[r * row_stride + c];
      if (!std::isfinite(v)) {
        *all_zero = false;
        return long(r) * cols + c;
      }
      zero = zero && v == 0.f;
      dst[size_t(r) * cols + c] = v;
    }
  *all_zero = zero;
  return -1;
}

namespace {
double combine8(const double (&ps)[8]) {
  return ((ps[0] + ps[1]) + (ps[2] + ps[3])) + ((ps[4] + ps[5]) + (ps[6] + ps[7]));
}
}  // namespace

void mean_sd_f64_ref(const float* x, size_t n, double* mean, double* sd) {
  double ps[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  size_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int k = 0; k < 8; ++k) ps[k] += x[i + size_t(k)];
  for (; i < n; ++i) ps[0] += x[i];
  const double m = combine8(ps) / double(n);
  for (double& v : ps) v = 0.0;
  for (i = 0; i + 8 <= n; i += 8)
    for (int k = 0; k < 8; ++k) {
      const double d = double(x[i + size_t(k)]) - m;
      ps[k] += d * d;
    }
  for (; i < n; ++i) ps[0] += (double(x[i]) - m) * (double(x[i]) - m);
  *mean = m;
  *sd = std::sqrt(combine8(ps) / double(n));
}

void whiten_f32_ref(float* x, size_t n, float mean, float inv) {
  for (size_t i = 0; i < n; ++i) x[i] = (x[i] - mean) * inv;
}

}  // namespace dpmt::kernels
