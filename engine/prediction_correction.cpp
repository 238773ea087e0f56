// SPDX-License-Identifier: Apache-2.0
#include "engine/prediction_correction.h"

#include <algorithm>
#include <cmath>
#include <string>

#include "dpmt_generated.h"
#include "engine/rotation.h"

namespace dpmt::engine {
namespace {

using Eigen::Matrix3d;
using Eigen::Vector3d;

[[noreturn]] void bad(const std::string& msg) { throw Error(DPMT_ERR_BAD_MODEL, "prediction correction: " + msg); }

Vector3d rotvec(const float* pose) { return Vector3d(pose[0], pose[1], pose[2]); }

// Magnitude bound of a coefficient: a fitted map weighs rotations of at most a few radians, so
// anything larger is a corrupt file, not a fit.
constexpr float kMaxCoefficient = 1000.f;

}  // namespace

void read_prediction_correction(const dpmtfb::Model* file, Model& model) {
  const dpmtfb::PredictionCorrection* pc = file->prediction_correction();
  if (!pc) return;
  PredictionCorrectionW c;
  const int lim = PredictionCorrectionW::kMaxSize;
  if (pc->window() < 1 || pc->window() > lim || pc->horizon() < 1 || pc->horizon() > lim)
    bad("window " + std::to_string(pc->window()) + " and horizon " + std::to_string(pc->horizon()) +
        " must be in [1, " + std::to_string(lim) + "]");
  c.window = pc->window();
  c.horizon = pc->horizon();
  const size_t have = pc->coefficients() ? pc->coefficients()->size() : 0;
  if (have != c.size())
    bad(std::to_string(have) + " coefficients, a window of " + std::to_string(c.window) + " and a horizon of " +
        std::to_string(c.horizon) + " need " + std::to_string(c.size()));
  c.coef.assign(pc->coefficients()->begin(), pc->coefficients()->end());
  for (float v : c.coef)
    if (!(std::fabs(v) <= kMaxCoefficient)) bad("a coefficient is not a finite number within +-1000");
  if (pc->fit()) c.fit = pc->fit()->str();
  model.correction = std::move(c);
}

void correct_predictions(const PredictionCorrectionW& c, const float* est, int n, float* pred, int horizon) {
  if (n < 1 || n > c.window) return;
  const int m = std::min(horizon, c.horizon);
  // every rotation in the chart of the newest estimate's: log(R_i R^T)
  const Matrix3d R = rotation_of(rotvec(est + 4 * (n - 1)));
  const Matrix3d RT = R.transpose();
  Vector3d q[PredictionCorrectionW::kMaxSize], p[PredictionCorrectionW::kMaxSize];
  for (int i = 0; i + 1 < n; ++i) q[i] = rotvec_of(rotation_of(rotvec(est + 4 * i)) * RT);
  for (int j = 0; j < m; ++j) p[j] = rotvec_of(rotation_of(rotvec(pred + 4 * j)) * RT);
  for (int k = 0; k < m; ++k) {
    const float* a = c.coef.data() + c.offset(n, k);
    Vector3d v = Vector3d::Zero();
    for (int i = 0; i + 1 < n; ++i) v += double(a[i]) * q[i];
    for (int j = 0; j <= k; ++j) v += double(a[n - 1 + j]) * p[j];
    const Vector3d r = rotvec_of(rotation_of(v) * R);
    for (int d = 0; d < 3; ++d) pred[4 * k + d] = float(r[d]);
  }
}

}  // namespace dpmt::engine
