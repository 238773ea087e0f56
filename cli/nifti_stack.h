// SPDX-License-Identifier: Apache-2.0
// Reading a stack of slices from NIfTI-1, NIfTI-2 or ANALYZE 7.5 (cli/README.md, "Formats").
//
// Every header field dpmt uses is read from the file's own bytes and checked against the file
// before anything is allocated; nothing that libnifti would repair silently (dim 0 or negative,
// pixdim 0 or NaN, vox_offset inside the header) passes; gzip streams are inflated with zlib to
// their end, so a bad CRC, a wrong length or a truncated stream is an error.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "cli/error.h"
#include <vector>

namespace dpmt::cli {

struct Stack {
  int64_t nx = 0, ny = 0, nz = 0;
  std::vector<float> data;  // nx * ny * nz, a fastest (NIfTI order)
  float spacing_a = 1.f, spacing_b = 1.f, spacing_slice = 0.f;
  std::string format;    // "NIfTI-1", "NIfTI-2", "ANALYZE 7.5"
  std::string datatype;  // NIfTI name, e.g. "INT16"
  int slice_code = 0;
  int64_t slice_start = 0, slice_end = 0;
  int slice_dim = 0;
  double slice_duration_s = 0;  // the header's slice_duration in seconds; 0 when unset
  // Voxel (i, j, k, 1) -> world mm (NIfTI RAS+), row-major 4 x 4: the sform when its code is
  // set, else the qform, else diag(pixdim) ("pixdim": no orientation in the header).
  double affine[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  std::string affine_source = "pixdim";
  const float* slice(int64_t k) const { return data.data() + k * nx * ny; }
};

// What a stack file must not exceed (checked before allocation).
struct StackLimits {
  static constexpr int64_t kMaxInPlane = 8192;            // pixels per axis of a slice
  static constexpr int64_t kMaxSlices = 65536;
  static constexpr uint64_t kMaxVoxelBytes = uint64_t(4) << 30;  // 4 GiB of stored voxels
};

// Reads `path` (.nii, .nii.gz, or the .hdr of a .hdr/.img pair, gzipped or not). A problem
// with the file throws Error (cli/error.h): one line, naming the file.
Stack read_stack(const std::string& path);

// The same checks and conversion for a single-file image held in memory (plain or gzipped);
// `name` is used in messages. For the fuzzer and tests.
Stack read_stack_memory(const uint8_t* data, size_t size, const std::string& name);

}  // namespace dpmt::cli
