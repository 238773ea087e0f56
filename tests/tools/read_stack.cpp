// SPDX-License-Identifier: Apache-2.0
// Test tool: reads a stack with dpmt's NIfTI reader (the one `dpmt track` uses) and reports it.
//   dpmt_read_stack STACK [VOXELS.f32]
// On success: one JSON line on stdout (dimensions, spacing, format, datatype) and, when asked,
// the voxels as raw float32 (a fastest). On a refused file: the message on stderr, exit 1.
#include <cstdio>
#include <string>

#include "cli/nifti_stack.h"

int main(int argc, char** argv) {
  if (argc < 2 || argc > 3) {
    std::fprintf(stderr, "usage: dpmt_read_stack STACK [VOXELS.f32]\n");
    return 2;
  }
  try {
    const dpmt::cli::Stack s = dpmt::cli::read_stack(argv[1]);
    std::printf("{\"size\": [%lld, %lld, %lld], \"spacing_mm\": [%.9g, %.9g, %.9g], \"format\": \"%s\", "
                "\"datatype\": \"%s\", \"slice_code\": %d, \"slice_dim\": %d}\n",
                (long long)s.nx, (long long)s.ny, (long long)s.nz, double(s.spacing_a), double(s.spacing_b),
                double(s.spacing_slice), s.format.c_str(), s.datatype.c_str(), s.slice_code, s.slice_dim);
    if (argc == 3) {
      std::FILE* f = std::fopen(argv[2], "wb");
      if (!f || std::fwrite(s.data.data(), sizeof(float), s.data.size(), f) != s.data.size()) {
        std::fprintf(stderr, "cannot write %s\n", argv[2]);
        return 3;
      }
      std::fclose(f);
    }
    return 0;
  } catch (const dpmt::cli::Error& e) {
    std::fprintf(stderr, "error: %s\n", e.message.c_str());
    return 1;
  }
}
