// SPDX-License-Identifier: Apache-2.0
// The acquisition order of a NIfTI stack's slices (cli/README.md, "Acquisition order"):
// stored, interleaved, the header's slice_code, or an index file.
#pragma once
#include <string>
#include <vector>

#include "cli/nifti_stack.h"

namespace dpmt::cli {

// The stack's slice indices in acquisition order for the --order value `order` (empty: not
// given, so the header's slice_code when it sets one, else stored), and how it was chosen in
// `description`. Notes go to stderr unless `quiet`. Throws Error.
std::vector<int> acquisition_order(const std::string& order, bool quiet, const Stack& s, std::string* description);

}  // namespace dpmt::cli
