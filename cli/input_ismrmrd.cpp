// SPDX-License-Identifier: Apache-2.0
// ISMRMRD image series as an acquisition (cli/acquisition.h): the reader (cli/ismrmrd_stack.h),
// each image's own geometry, a mask series of the same images, and the order of the
// acquisition time stamps.
#include <algorithm>
#include <memory>

#include "cli/acquisition.h"
#include "cli/error.h"
#include "cli/ismrmrd_stack.h"

namespace dpmt::cli {
namespace {

struct IsmrmrdStorage {
  IsmrmrdSeries series;
  std::vector<uint8_t> mask;  // 0/1 per pixel, image after image
};

// Mask images, each on its input image's geometry, binarised one after the other; returns
// where each image's mask starts.
std::vector<size_t> read_masks(const InputRequest& r, const IsmrmrdSeries& in, const std::string& where,
                               std::vector<uint8_t>* ms) {
  if (!is_hdf5_file(r.mask))
    fail(kExitFailure, "--mask %s: for ISMRMRD input the mask is an ISMRMRD file of the same images (this is not "
         "an HDF5 file)", r.mask.c_str());
  const IsmrmrdSeries mseries = read_ismrmrd(r.mask, r.ismrmrd_group, r.ismrmrd_images);
  const auto& images = in.images;
  if (mseries.images.size() != images.size())
    fail(kExitFailure, "mask %s has %zu images, the input %s has %zu", r.mask.c_str(), mseries.images.size(),
         where.c_str(), images.size());
  std::vector<size_t> at;
  for (size_t i = 0; i < images.size(); ++i) {
    const auto& a = images[i];
    const auto& b = mseries.images[i];
    if (a.nx != b.nx || a.ny != b.ny || !(affine_difference(a.affine, b.affine) <= kMaskAffineToleranceMm))
      fail(kExitFailure, "mask image %zu (%d x %d) does not have the geometry of input image %zu (%d x %d; matrix, "
           "position and directions must agree)", i, b.nx, b.ny, i, a.nx, a.ny);
    at.push_back(ms->size());
    const std::vector<uint8_t> bin = binarise(b.pixels, r.mask);
    ms->insert(ms->end(), bin.begin(), bin.end());
  }
  return at;
}

// Image ids by acquisition time stamp (missing or repeated stamps leave the order undefined).
std::vector<int> time_stamp_order(const std::vector<IsmrmrdImage>& images, const std::string& where) {
  std::vector<int> order(images.size());
  for (size_t i = 0; i < images.size(); ++i) {
    if (images[i].time_stamp == 0)
      fail(kExitFailure, "%s image %zu: acquisition_time_stamp is 0 (missing); the acquisition order is taken from "
           "the time stamps", where.c_str(), i);
    order[i] = int(i);
  }
  std::stable_sort(order.begin(), order.end(),
                   [&](int a, int b) { return images[size_t(a)].time_stamp < images[size_t(b)].time_stamp; });
  for (size_t t = 1; t < order.size(); ++t)
    if (images[size_t(order[t])].time_stamp == images[size_t(order[t - 1])].time_stamp)
      fail(kExitFailure, "%s images %d and %d have the same acquisition_time_stamp %u; the acquisition order is "
           "undefined", where.c_str(), order[t - 1], order[t], images[size_t(order[t])].time_stamp);
  return order;
}

void read_series(const InputRequest& r, Acquisition* a) {
  if (!r.order.empty())
    fail(kExitUsage, "--order does not apply to ISMRMRD input: its images are tracked in the order of their "
         "acquisition_time_stamp");
  auto store = std::make_shared<IsmrmrdStorage>();
  store->series = read_ismrmrd(r.input, r.ismrmrd_group, r.ismrmrd_images);
  const auto& images = store->series.images;
  for (const auto& im : images) check_geometry(im);
  const std::string where = r.input + " '" + store->series.group + "/" + store->series.variable + "'";
  std::vector<size_t> mask_at;
  const bool masked = r.by_mask && !r.mask.empty();  // (a missing mask is reported after the input is read)
  if (masked) mask_at = read_masks(r, store->series, where, &store->mask);
  for (size_t i = 0; i < images.size(); ++i) {
    const auto& im = images[i];
    a->layouts.push_back(layout_from_affine(r.model, im.affine, World::lps, im.nx, im.ny,
                                            where + " image " + std::to_string(i) +
                                                ": its geometry cannot place the slice"));
    a->pixels.push_back(im.pixels.data());
    if (masked) a->masks.push_back(store->mask.data() + mask_at[i]);
    a->layout_k.push_back(0);
  }
  a->order = time_stamp_order(images, where);
  a->order_desc = "acquisition_time_stamp";
  a->format = "ISMRMRD";
  a->datatype = images[0].data_type;
  a->world = World::lps;
  a->world_desc = "ISMRMRD patient coordinates, DICOM LPS (x to the patient's left, y posterior, z superior), mm";
  a->affine_source = "ISMRMRD image headers (position, read_dir, phase_dir, slice_dir, field_of_view)";
  a->size[0] = images[0].nx, a->size[1] = images[0].ny, a->size[2] = int64_t(images.size());
  a->storage = store;
}

}  // namespace

extern const InputFormat kIsmrmrdInput = {"ISMRMRD", is_hdf5_file, read_series};

}  // namespace dpmt::cli
