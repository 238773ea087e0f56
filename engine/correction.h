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

// Corrects, in place, the window's `n` estimates (oldest first) and predictions
// [0, min(horizon, c.horizon)) (poses of 4: rotation vector, z; z is left alone), every map
// reading the network's own outputs. Nothing when n is 0 or beyond c.window. No allocation.
void correct_outputs(const CorrectionW& c, float* estimates, int n, float* predictions, int horizon);

}  // namespace dpmt::engine
