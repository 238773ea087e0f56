// SPDX-License-Identifier: Apache-2.0
// The prediction correction (docs/DESIGN.md, "Prediction correction"): a linear map, fitted on
// validation acquisitions, from the window's estimates and the decoder's predictions to better
// predictions, all rotations in the chart of the newest estimate.
#pragma once

#include "engine/model.h"

namespace dpmtfb {
struct Model;
}

namespace dpmt::engine {

// Reads the file's PredictionCorrection, if any, into model.correction (sizes, count and
// values checked). Throws Error (DPMT_ERR_BAD_MODEL).
void read_prediction_correction(const dpmtfb::Model* file, Model& model);

// Corrects predictions [0, min(horizon, c.horizon)) in place (poses of 4: rotation vector, z;
// z is left alone) from the window's `n` estimates, oldest first. Nothing when n is 0 or
// beyond c.window. No allocation.
void correct_predictions(const PredictionCorrectionW& c, const float* estimates, int n, float* predictions,
                         int horizon);

}  // namespace dpmt::engine
