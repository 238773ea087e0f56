// SPDX-License-Identifier: Apache-2.0
// The output correction (docs/DESIGN.md, "Output correction"): linear maps, fitted on validation
// acquisitions, from the network's estimates and predictions of a window to better rotations
// (schema Correction).
#pragma once

#include "engine/model.h"

namespace dpmtfb {
struct Model;
}

namespace dpmt::engine {

// Reads the file's Correction, if any, into model.correction (sizes, counts and values checked).
// Throws Error (DPMT_ERR_BAD_MODEL).
void read_correction(const dpmtfb::Model* file, Model& model);

// Corrects the published outputs of a window of `n` slices from the network's own estimates
// (`network_estimates`, oldest first): estimates [first, n) written to `estimates`, predictions
// [0, min(horizon, c.horizon)) rewritten in place (they hold the network's; poses of 4: rotation
// vector, z; z is left alone). Identity maps are skipped, so their outputs pass bit for bit.
// Nothing when n is 0 or beyond c.window. No allocation.
void correct_outputs(const CorrectionW& c, const float* network_estimates, int n, int first, float* estimates,
                     float* predictions, int horizon);

}  // namespace dpmt::engine
