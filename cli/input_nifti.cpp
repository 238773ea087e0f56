// SPDX-License-Identifier: Apache-2.0
// NIfTI-1, NIfTI-2 and ANALYZE 7.5 stacks as an acquisition (cli/acquisition.h): the stack
// reader (cli/nifti_stack.h), the mask on the same grid, the stack's layout and its order.
#include <cinttypes>
#include <cmath>
#include <memory>

#include "cli/acquisition.h"
#include "cli/error.h"
#include "cli/nifti_stack.h"
#include "cli/slice_order.h"

namespace dpmt::cli {
namespace {

struct NiftiStorage {
  Stack stack;
  std::vector<uint8_t> mask;  // 0/1 per voxel
};

// The header's pixel sizes must be the affine's (pixdim[1], pixdim[2] against the lengths of
// its first two columns).
void check_pixel_sizes(const Stack& s, const dpmt_stack_layout& L, const std::string& path) {
  const double along_i = L.swap_ij ? L.spacing_b_mm : L.spacing_a_mm;
  const double along_j = L.swap_ij ? L.spacing_a_mm : L.spacing_b_mm;
  const double header[2] = {s.spacing_a, s.spacing_b}, affine[2] = {along_i, along_j};
  for (int i = 0; i < 2; ++i)
    if (std::fabs(header[i] - affine[i]) > 1e-3 * affine[i])
      fail(kExitFailure, "%s: pixdim[%d] is %g mm but the %s affine's voxel size along axis %c is %g mm; the "
           "header contradicts itself", path.c_str(), i + 1, header[i], s.affine_source.c_str(), "ij"[i], affine[i]);
}

std::vector<uint8_t> read_mask(const InputRequest& r, const Stack& stack) {
  const Stack ms = read_stack(r.mask);
  if (ms.nx != stack.nx || ms.ny != stack.ny || ms.nz != stack.nz)
    fail(kExitFailure, "mask %s is %" PRId64 " x %" PRId64 " x %" PRId64 ", the input %s is %" PRId64 " x %" PRId64
         " x %" PRId64 ": they must be on the same grid", r.mask.c_str(), ms.nx, ms.ny, ms.nz, r.input.c_str(),
         stack.nx, stack.ny, stack.nz);
  const double worst = affine_difference(ms.affine, stack.affine);
  if (!(worst <= kMaskAffineToleranceMm))
    fail(kExitFailure, "mask %s and input %s have different affines (an entry differs by %g mm; at most %g allowed): "
         "they must be on the same grid", r.mask.c_str(), r.input.c_str(), worst, kMaskAffineToleranceMm);
  return binarise(ms.data, r.mask);
}

bool any_file(const std::string&) { return true; }  // the reader names what a file lacks

void read_nifti(const InputRequest& r, Acquisition* a) {
  auto store = std::make_shared<NiftiStorage>();
  store->stack = read_stack(r.input);
  const Stack& stack = store->stack;
  const dpmt_stack_layout layout =
      layout_from_affine(r.model, stack.affine, World::ras, int(stack.nx), int(stack.ny),
                         r.input + ": its " + stack.affine_source + " affine cannot place the slices");
  check_pixel_sizes(stack, layout, r.input);
  const bool masked = r.by_mask && !r.mask.empty();  // (a missing mask is reported after the input is read)
  if (masked) store->mask = read_mask(r, stack);
  a->format = stack.format;
  a->datatype = stack.datatype;
  a->world = World::ras;
  a->world_desc = "NIfTI RAS+ (x to the right, y anterior, z superior), mm";
  a->affine_source = stack.affine_source;
  a->size[0] = stack.nx, a->size[1] = stack.ny, a->size[2] = stack.nz;
  a->slice_duration_s = stack.slice_duration_s;
  a->order = acquisition_order(r.order, r.quiet, stack, &a->order_desc);
  const size_t plane = size_t(stack.nx) * size_t(stack.ny);
  for (int64_t k = 0; k < stack.nz; ++k) {
    a->pixels.push_back(stack.slice(k));
    if (masked) a->masks.push_back(store->mask.data() + size_t(k) * plane);
    a->layouts.push_back(layout);
    a->layout_k.push_back(int(k));
  }
  a->storage = store;
}

}  // namespace

extern const InputFormat kNiftiInput = {"NIfTI", any_file, read_nifti};

}  // namespace dpmt::cli
