// SPDX-License-Identifier: Apache-2.0
// An acquisition as `dpmt track` tracks it, whichever file format it came from, and the
// registry of input formats that read one (cli/README.md, "Input" and "ISMRMRD input").
//
// Slice `id` (a stack index, or an image's position in an ISMRMRD variable) has its pixels, its
// mask (mask models) and a layout: NIfTI slices share the stack's (slice k's frame moves by k
// slice steps), ISMRMRD images each have their own (k = 0).
#pragma once
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "dpmt/dpmt.h"

namespace dpmt::cli {

enum class World { ras, lps };  // NIfTI RAS+, or ISMRMRD/DICOM patient LPS

struct Acquisition {
  std::string format, datatype;
  World world = World::ras;
  std::string world_desc, affine_source;
  int64_t size[3] = {0, 0, 0};  // in-plane size of slice 0, number of slices
  double slice_duration_s = 0;  // 0: unknown
  std::vector<int> order;       // ids in acquisition order
  std::string order_desc;
  std::vector<const float*> pixels;
  std::vector<const uint8_t*> masks;  // empty without a mask
  std::vector<dpmt_stack_layout> layouts;
  std::vector<int> layout_k;
  std::shared_ptr<const void> storage;  // the reader's storage the pointers point into

  size_t slices() const { return pixels.size(); }
  dpmt_slice_frame frame(int id) const;
  // Slice id as the engine takes it: in the model's orientation (in-plane flips and swaps by
  // strides, no resampling), with its mask when there is one.
  dpmt_slice slice(int id) const;
};

// What a reader needs besides the file.
struct InputRequest {
  std::string input, mask, order;           // order: empty when not given
  std::string ismrmrd_group, ismrmrd_images;
  bool by_mask = false;                     // the model centres slices on their masks
  bool quiet = false;
  dpmt_model* model = nullptr;              // for the slice layouts
};

// A file format: sniff(path) says whether the file is one; read fills the acquisition or throws
// Error naming the file and what is wrong.
struct InputFormat {
  const char* name;
  bool (*sniff)(const std::string& path);
  void (*read)(const InputRequest& request, Acquisition* out);
};

// The formats this build reads, tried in order (the last, NIfTI, takes any file its reader
// does not refuse).
const std::vector<InputFormat>& input_formats();

// The acquisition in `request.input`, read by the first format that claims it.
Acquisition read_acquisition(const InputRequest& request);

// ---- shared by the readers
// The mask's affine may differ from the image's by this much (mm, any entry).
constexpr double kMaskAffineToleranceMm = 1e-3;
// The largest absolute difference between two affines' entries; NaN when any entry is NaN.
double affine_difference(const double a[16], const double b[16]);
// 0/1 per voxel (> 0.5 is brain); a non-finite voxel is an Error naming `path`.
std::vector<uint8_t> binarise(const std::vector<float>& v, const std::string& path);
// The layout of a slice from its affine (voxel to world, row-major), or an Error naming `what`.
dpmt_stack_layout layout_from_affine(dpmt_model* model, const double affine[16], World world, int nx, int ny,
                                     const std::string& what);

// ---- what the tracking loop and the outputs read off an acquisition
// "coronal", "axial", "sagittal" for a dpmt_slice_normal ("unknown" otherwise).
const char* normal_name(int normal);

// Median distance along the slice normal between consecutive acquisitions (0 for one slice).
double acquisition_step_mm(const Acquisition& a);
// Whether the slices do not share one orientation.
bool frames_vary(const Acquisition& a);

}  // namespace dpmt::cli
