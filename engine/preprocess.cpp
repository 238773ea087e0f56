// SPDX-License-Identifier: Apache-2.0
// Preprocessing one acquired slice onto the model's canvas (docs/DESIGN.md, section 4): the
// checks, mask centring, the box-prefiltered resampling and the whitening.
#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstdio>
#include <cstring>

#include "engine/session.h"
#include "engine/status.h"

namespace dpmt::engine {

// Box-prefilter samples per canvas pixel and axis, at most (preprocess_slice).
constexpr int kMaxBoxSamples = 16;

namespace {

// The slice's arguments against the model: pointers, sizes, spacings, mask or centre.
dpmt_status check_slice(const Model& model, const dpmt_slice& sl) {
  if (!sl.pixels) return fail_status(DPMT_ERR_INVALID_ARGUMENT, "slice pixels pointer is null");
  if (reinterpret_cast<uintptr_t>(sl.pixels) % alignof(float) != 0)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "slice pixels pointer %p is not aligned to a float (4 bytes)",
                static_cast<const void*>(sl.pixels));
  if (sl.size_a < 1 || sl.size_b < 1 || sl.size_a > DPMT_MAX_SLICE_SIZE || sl.size_b > DPMT_MAX_SLICE_SIZE)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "slice size %d x %d is out of range [1, %d]",
                sl.size_a, sl.size_b, DPMT_MAX_SLICE_SIZE);
  // The range check keeps every later coordinate (mm / spacing) and sample count finite and
  // small enough for its int casts.
  auto spacing_ok = [](float s) { return s >= DPMT_MIN_SPACING_MM && s < DPMT_MAX_SPACING_MM; };
  if (!spacing_ok(sl.spacing_a_mm) || !spacing_ok(sl.spacing_b_mm))
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "slice pixel spacing (%g, %g) mm is outside the supported range "
                "[%g, %g) mm", double(sl.spacing_a_mm), double(sl.spacing_b_mm), double(DPMT_MIN_SPACING_MM),
                double(DPMT_MAX_SPACING_MM));
  const bool by_mask = model.slice_mask_centring;
  if (by_mask && !sl.mask)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT,
                "this model centres each slice on its brain mask (centring slice_mask): the slice "
                "needs its mask (dpmt_slice.mask; dpmt track --mask)");
  if (!by_mask && sl.mask)
    return fail_status(DPMT_ERR_INVALID_ARGUMENT,
                "this model was trained on slices centred on the brain centre (centring "
                "brain_centre): give centre_a_mm, centre_b_mm, not a mask");
  if (!by_mask && !(std::isfinite(sl.centre_a_mm) && std::isfinite(sl.centre_b_mm) &&
                    std::fabs(sl.centre_a_mm) < 1e4f && std::fabs(sl.centre_b_mm) < 1e4f))
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "slice brain centre (%g, %g) mm must be finite and within 10 m",
                double(sl.centre_a_mm), double(sl.centre_b_mm));
  return DPMT_OK;
}

// The mask's strides (the slice's when the mask gives none).
struct MaskStrides {
  ptrdiff_t a, b;
};

// Finiteness of every pixel; "all zero" and the mask's centroid (ca, cb: mm from the slice's
// centre) and area (mm^2; 0 without a mask) over the brain only.
dpmt_status scan_slice(const dpmt_slice& sl, bool by_mask, MaskStrides m, bool* all_zero, double* ca, double* cb,
                       double* area_mm2) {
  const ptrdiff_t msa = m.a, msb = m.b;
  double sa = 0.0, sb = 0.0;
  int64_t count = 0;
  for (int a = 0; a < sl.size_a; ++a) {
    for (int b = 0; b < sl.size_b; ++b) {
      const float v = sl.pixels[a * sl.stride_a + b * sl.stride_b];
      if (!std::isfinite(v))
        return fail_status(DPMT_ERR_BAD_INPUT, "slice pixel (%d, %d) is not finite", a, b);
      if (by_mask) {
        if (!sl.mask[a * msa + b * msb]) continue;
        sa += a, sb += b, ++count;
      }
      *all_zero = *all_zero && v == 0.f;
    }
  }
  if (by_mask && count > 0) {
    *ca = (sa / double(count) + 0.5 - sl.size_a / 2.0) * sl.spacing_a_mm;
    *cb = (sb / double(count) + 0.5 - sl.size_b / 2.0) * sl.spacing_b_mm;
  }
  *area_mm2 = double(count) * sl.spacing_a_mm * sl.spacing_b_mm;
  return DPMT_OK;
}

// Canvas pixels from a slice of another size or spacing (docs/DESIGN.md section 4).
void resample_onto_canvas(const Model& model, const dpmt_slice& sl, bool by_mask, MaskStrides m, double ca,
                          double cb, float* canvas) {
  const ptrdiff_t msa = m.a, msb = m.b;
  const int S = model.input_size;
  const float d = model.fov_mm / float(S);
  // Canvas pixel (i, j) covers [u - d/2, u + d/2] x [v - d/2, v + d/2] around its centre
  // (u, v) = ((i + 0.5 - S/2) d + ca, (j + 0.5 - S/2) d + cb); it is the mean of ka x kb
  // bilinear samples at the centres of an even ka x kb grid over that footprint (ka = 1 when
  // the slice's pixels are as coarse as the canvas's or coarser: plain bilinear), of the
  // slice with its pixels outside the mask zeroed; zero outside the slice. With a mask, the
  // same mean of the mask's bilinear samples (0 or 1 per pixel) must reach 0.5, else the
  // canvas pixel is outside the brain and 0. The reference is
  // dpmt_ref.preprocess.preprocess_slice.
  // At most kMaxBoxSamples per axis: a slice of absurdly fine pixels costs a bounded time
  // (and the ratio never reaches an int cast out of range).
  auto samples = [&](float spacing) {
    const double r = double(d) / spacing;
    return r >= kMaxBoxSamples ? kMaxBoxSamples : std::max(1, int(std::ceil(r - 1e-3)));
  };
  const int ka = samples(sl.spacing_a_mm), kb = samples(sl.spacing_b_mm);
  auto px = [&](int a, int b) -> float {
    if (a < 0 || b < 0 || a >= sl.size_a || b >= sl.size_b) return 0.f;
    if (by_mask && !sl.mask[a * msa + b * msb]) return 0.f;
    return sl.pixels[a * sl.stride_a + b * sl.stride_b];
  };
  auto mk = [&](int a, int b) -> float {
    if (a < 0 || b < 0 || a >= sl.size_a || b >= sl.size_b) return 0.f;
    return sl.mask[a * msa + b * msb] ? 1.f : 0.f;
  };
  // Sample coordinates in slice pixels, clamped far outside so the int casts stay defined.
  auto coord = [](double mm, double spacing, int n) {
    const double f = mm / spacing + n / 2.0 - 0.5;
    return std::min(std::max(f, -4.0), double(n) + 4.0);
  };
  const float inv_k = 1.f / float(ka * kb);
  // Row by row: a row's ka sample rows (their coordinate along a) are computed once, and each
  // pixel of the row accumulates its samples in the same order (qa, then qb) as one pixel at a
  // time would. acc/macc hold the row's sums (S <= Limits::kMaxInputSize).
  float acc[Limits::kMaxInputSize], macc[Limits::kMaxInputSize];
  for (int i = 0; i < S; ++i) {
    std::fill(acc, acc + S, 0.f);
    std::fill(macc, macc + S, 0.f);
    for (int qa = 0; qa < ka; ++qa) {
      const double u = (i + 0.5 - S / 2.0) * d + ca + ((qa + 0.5) / ka - 0.5) * d;
      const double fa = coord(u, sl.spacing_a_mm, sl.size_a);
      const int a0 = int(std::floor(fa));
      const float wa = float(fa - a0);
      for (int j = 0; j < S; ++j) {
        for (int qb = 0; qb < kb; ++qb) {
          const double v = (j + 0.5 - S / 2.0) * d + cb + ((qb + 0.5) / kb - 0.5) * d;
          const double fb = coord(v, sl.spacing_b_mm, sl.size_b);
          const int b0 = int(std::floor(fb));
          const float wb = float(fb - b0);
          acc[j] += (1 - wa) * ((1 - wb) * px(a0, b0) + wb * px(a0, b0 + 1)) +
                    wa * ((1 - wb) * px(a0 + 1, b0) + wb * px(a0 + 1, b0 + 1));
          if (by_mask)
            macc[j] += (1 - wa) * ((1 - wb) * mk(a0, b0) + wb * mk(a0, b0 + 1)) +
                       wa * ((1 - wb) * mk(a0 + 1, b0) + wb * mk(a0 + 1, b0 + 1));
        }
      }
    }
    for (int j = 0; j < S; ++j) canvas[i * S + j] = by_mask && macc[j] * inv_k < 0.5f ? 0.f : acc[j] * inv_k;
  }
}

// Whitening: zero mean, unit standard deviation over the canvas.
dpmt_status whiten_canvas(const Model& model, float* canvas, size_t S2) {
  // Mean and standard deviation in double, over 8 interleaved partial sums so the adds do not
  // wait on each other (bench/README.md, "Preprocessing").
  double mean = 0.0, sd = 0.0;
  model.ops->mean_sd(canvas, S2, &mean, &sd);
  // Intensities near FLT_MAX overflow the resampling's float sums (a NaN or infinite canvas), or
  // make 1 / sd a float below FLT_MIN that the engine's flush-to-zero mode turns into 0 (an
  // all-zero canvas): refused, never tracked as garbage.
  if (!std::isfinite(mean) || !std::isfinite(sd) || sd * double(FLT_MIN) > 1.0)
    return fail_status(DPMT_ERR_BAD_INPUT,
                "slice intensities too large to normalise in float (canvas mean %g, standard deviation %g; "
                "at most %g): rescale the image",
                mean, sd, 1.0 / double(FLT_MIN));
  const float inv = sd > 0.0 ? float(1.0 / sd) : 0.f;
  model.ops->whiten(canvas, S2, float(mean), inv);
  return DPMT_OK;
}

}  // namespace

dpmt_status preprocess_slice(const Model& model, const dpmt_slice& sl, float* canvas, bool* lost, float* centre,
                             float* mask_area_mm2) {
  const dpmt_status checked = check_slice(model, sl);
  if (checked != DPMT_OK) return checked;
  const bool by_mask = model.slice_mask_centring;
  const MaskStrides ms{sl.mask_stride_a || sl.mask_stride_b ? sl.mask_stride_a : sl.stride_a,
                       sl.mask_stride_a || sl.mask_stride_b ? sl.mask_stride_b : sl.stride_b};
  const int S = model.input_size;
  const size_t S2 = size_t(S) * S;
  const float d = model.fov_mm / float(S);
  const bool canvas_sized = sl.size_a == S && sl.size_b == S && sl.spacing_a_mm == d && sl.spacing_b_mm == d &&
                            !by_mask && sl.centre_a_mm == 0.f && sl.centre_b_mm == 0.f;
  // The common case (canvas-sized with contiguous rows): checked and copied onto the canvas in
  // one pass.
  const bool direct = canvas_sized && sl.stride_b == 1;
  bool all_zero = true;
  double ca = sl.centre_a_mm, cb = sl.centre_b_mm;  // canvas centre, mm from the slice's centre
  double area = 0.0;                                // the mask's area, mm^2 (0: no mask)
  if (direct) {
    const long bad = model.ops->slice_copy_check(sl.pixels, S, S, sl.stride_a, canvas, &all_zero);
    if (bad >= 0)
      return fail_status(DPMT_ERR_BAD_INPUT, "slice pixel (%d, %d) is not finite", int(bad / S), int(bad % S));
  } else {
    const dpmt_status scanned = scan_slice(sl, by_mask, ms, &all_zero, &ca, &cb, &area);
    if (scanned != DPMT_OK) return scanned;
  }
  *lost = all_zero;
  if (centre) {
    centre[0] = all_zero ? 0.f : float(ca);
    centre[1] = all_zero ? 0.f : float(cb);
  }
  if (mask_area_mm2) *mask_area_mm2 = all_zero ? 0.f : float(area);
  if (all_zero) {
    std::memset(canvas, 0, S2 * sizeof(float));
    return DPMT_OK;
  }
  if (canvas_sized && !direct) {
    for (int a = 0; a < S; ++a)
      for (int b = 0; b < S; ++b) canvas[a * S + b] = sl.pixels[a * sl.stride_a + b * sl.stride_b];
  } else if (!canvas_sized) {
    resample_onto_canvas(model, sl, by_mask, ms, ca, cb, canvas);
  }
  return whiten_canvas(model, canvas, S2);
}

}  // namespace dpmt::engine
