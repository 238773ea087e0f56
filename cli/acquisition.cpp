// SPDX-License-Identifier: Apache-2.0
// The acquisition type and the input-format registry (cli/acquisition.h).
#include "cli/acquisition.h"

#include <algorithm>
#include <cmath>
#include <cstring>

#include "cli/atomic_output.h"
#include "cli/error.h"

namespace dpmt::cli {

#if DPMT_HAVE_ISMRMRD
extern const InputFormat kIsmrmrdInput;  // cli/input_ismrmrd.cpp
#endif
#if DPMT_HAVE_NIFTI
extern const InputFormat kNiftiInput;  // cli/input_nifti.cpp
#endif

const std::vector<InputFormat>& input_formats() {
  static const std::vector<InputFormat> formats = {
#if DPMT_HAVE_ISMRMRD
      kIsmrmrdInput,
#endif
#if DPMT_HAVE_NIFTI
      kNiftiInput,
#endif
  };
  return formats;
}

Acquisition read_acquisition(const InputRequest& request) {
  const std::string& path = request.input;
  for (const InputFormat& f : input_formats())
    if (f.sniff(path)) {
      Acquisition a;
      f.read(request, &a);
      return a;
    }
  const bool h5 = path.size() > 3 && path.compare(path.size() - 3, 3, ".h5") == 0;
  if (h5 && !DPMT_HAVE_ISMRMRD)
    fail(kExitFailure, "this dpmt was built without ISMRMRD support (libismrmrd-dev was not found at configure "
         "time); cannot read %s", path.c_str());
  if (!DPMT_HAVE_NIFTI)
    fail(kExitFailure, "this dpmt was built without NIfTI support (libnifti2-dev, libznz-dev and zlib1g-dev "
         "were not found at configure time); cannot read %s", path.c_str());
  fail(kExitFailure, "%s is not a file dpmt reads", path.c_str());
}

dpmt_slice_frame Acquisition::frame(int id) const {
  dpmt_slice_frame f{};
  const dpmt_status st = dpmt_stack_layout_slice_frame(&layouts[size_t(id)], double(layout_k[size_t(id)]), &f);
  if (st) fail(kExitFailure, "cannot place slice %d: %s", id, engine_error(st).c_str());
  return f;
}

dpmt_slice Acquisition::slice(int id) const {
  const dpmt_stack_layout& L = layouts[size_t(id)];
  dpmt_slice sl{};
  sl.pixels = pixels[size_t(id)] + L.offset;
  sl.size_a = L.size_a;
  sl.size_b = L.size_b;
  sl.stride_a = L.stride_a;
  sl.stride_b = L.stride_b;
  sl.spacing_a_mm = L.spacing_a_mm;
  sl.spacing_b_mm = L.spacing_b_mm;
  if (!masks.empty()) {
    sl.mask = masks[size_t(id)] + L.offset;
    sl.mask_stride_a = L.stride_a;  // one byte per voxel: the same element strides
    sl.mask_stride_b = L.stride_b;
  }
  return sl;
}

const char* normal_name(int normal) {
  switch (normal) {
    case DPMT_SLICE_NORMAL_CORONAL: return "coronal";
    case DPMT_SLICE_NORMAL_AXIAL: return "axial";
    case DPMT_SLICE_NORMAL_SAGITTAL: return "sagittal";
    default: return "unknown";
  }
}

double affine_difference(const double a[16], const double b[16]) {
  double worst = 0.0;
  for (int e = 0; e < 16; ++e) {  // a NaN difference keeps worst NaN (std::fmax would skip it)
    const double d = std::fabs(a[e] - b[e]);
    worst = std::isnan(d) || std::isnan(worst) ? d + worst : std::max(worst, d);
  }
  return worst;
}

std::vector<uint8_t> binarise(const std::vector<float>& v, const std::string& path) {
  std::vector<uint8_t> out(v.size());
  for (size_t i = 0; i < v.size(); ++i) {
    if (!std::isfinite(v[i])) fail(kExitFailure, "mask %s has a non-finite voxel", path.c_str());
    out[i] = v[i] > 0.5f ? 1 : 0;
  }
  return out;
}

dpmt_stack_layout layout_from_affine(dpmt_model* model, const double affine[16], World world, int nx, int ny,
                                     const std::string& what) {
  dpmt_stack_layout L{};
  const dpmt_status st = dpmt_stack_layout_from_affine(model, affine, world == World::lps ? DPMT_WORLD_LPS
                                                                                          : DPMT_WORLD_RAS,
                                                       nx, ny, &L);
  if (st) fail(kExitFailure, "%s: %s", what.c_str(), engine_error(st).c_str());
  return L;
}

double acquisition_step_mm(const Acquisition& a) {
  std::vector<double> d;
  for (size_t t = 1; t < a.order.size(); ++t) {
    const dpmt_slice_frame f0 = a.frame(a.order[t - 1]), f1 = a.frame(a.order[t]);
    double along = 0.0;
    for (int i = 0; i < 3; ++i) along += (f1.centre_mm[i] - f0.centre_mm[i]) * f0.e_n[i];
    d.push_back(std::fabs(along));
  }
  if (d.empty()) return 0.0;
  std::nth_element(d.begin(), d.begin() + ptrdiff_t(d.size() / 2), d.end());
  return d[d.size() / 2];
}

bool frames_vary(const Acquisition& a) {
  const dpmt_stack_layout& first = a.layouts[size_t(a.order[0])];
  for (int id : a.order)
    for (int i = 0; i < 3; ++i)
      if (std::fabs(a.layouts[size_t(id)].slice0.e_n[i] - first.slice0.e_n[i]) > 1e-6) return true;
  return false;
}

}  // namespace dpmt::cli
