// SPDX-License-Identifier: Apache-2.0
// libFuzzer target: dpmt's NIfTI reader (the one `dpmt track` uses) on a single-file image
// held in memory, plain or gzipped. A clear dpmt::cli::Error is the expected outcome for most
// inputs; a crash, sanitizer report, leak, hang or runaway allocation is a finding.
#include <cstddef>
#include <cstdint>

#include "cli/nifti_stack.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    const dpmt::cli::Stack s = dpmt::cli::read_stack_memory(data, size, "fuzz.nii");
    // Touch the result as the tracker does.
    volatile float sum = 0.f;
    for (float v : s.data) sum = sum + v;
    (void)sum;
  } catch (const dpmt::cli::Error&) {
  }
  return 0;
}
