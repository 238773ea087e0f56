// SPDX-License-Identifier: Apache-2.0
#include "engine/correction.h"

#include <algorithm>
#include <cmath>
#include <string>

#include "dpmt_generated.h"
#include "engine/rotation.h"

namespace dpmt::engine {
namespace {

using Eigen::Matrix3d;
using Eigen::Vector3d;

[[noreturn]] void bad(const std::string& msg) { throw Error(DPMT_ERR_BAD_MODEL, "output correction: " + msg); }

Vector3d rotvec(const float* pose) { return Vector3d(pose[0], pose[1], pose[2]); }
void put(const Vector3d& r, float* pose) {
  for (int d = 0; d < 3; ++d) pose[d] = float(r[d]);
}

// A map that leaves its output as it is: coefficient `own` 1 (-1: none) and every other 0.
bool is_identity(const float* a, int count, int own) {
  for (int f = 0; f < count; ++f)
    if (a[f] != (f == own ? 1.f : 0.f)) return false;
  return true;
}

// Magnitude bound of a coefficient: a fitted map weighs rotations of at most a few radians, so
// anything larger is a corrupt file, not a fit.
constexpr float kMaxCoefficient = 1000.f;

void read_coefficients(const flatbuffers::Vector<float>* v, size_t want, const char* what, std::vector<float>& out) {
  const size_t have = v ? v->size() : 0;
  if (have != want)
    bad(std::to_string(have) + " " + what + " coefficients, its window and horizon need " + std::to_string(want));
  if (v) out.assign(v->begin(), v->end());
  for (float x : out)
    if (!(std::fabs(x) <= kMaxCoefficient))
      bad(std::string("an ") + what + " coefficient is not a finite number within +-1000");
}

}  // namespace

void read_correction(const dpmtfb::Model* file, Model& model) {
  const dpmtfb::Correction* fc = file->correction();
  if (!fc) return;
  CorrectionW c;
  const int lim = CorrectionW::kMaxSize;
  if (fc->window() < 1 || fc->window() > lim || fc->horizon() < 1 || fc->horizon() > lim)
    bad("window " + std::to_string(fc->window()) + " and horizon " + std::to_string(fc->horizon()) +
        " must be in [1, " + std::to_string(lim) + "]");
  c.window = fc->window();
  c.horizon = fc->horizon();
  read_coefficients(fc->estimates(), c.est_size(), "estimate", c.est);
  read_coefficients(fc->predictions(), c.pred_size(), "prediction", c.pred);
  if (fc->fit()) c.fit = fc->fit()->str();
  model.correction = std::move(c);
}

void correct_outputs(const CorrectionW& c, const float* network_est, int n, int first, float* est, float* pred,
                     int horizon) {
  if (n < 1 || n > c.window) return;
  const int m = std::min(horizon, c.horizon);
  Matrix3d E[CorrectionW::kMaxSize];  // the network's estimates: every map reads these
  for (int i = 0; i < n; ++i) E[i] = rotation_of(rotvec(network_est + 4 * i));
  // predictions: everything in the chart of the newest estimate, log(R R_newest^T); `pred` holds
  // the network's until each is rewritten, and map k reads predictions 0..k only
  const Matrix3d& R = E[n - 1];
  Vector3d q[CorrectionW::kMaxSize], p[CorrectionW::kMaxSize];
  bool charted = false;
  for (int k = 0; k < m; ++k) {
    const float* b = c.pred.data() + c.pred_offset(n, k);
    if (is_identity(b, n + k, n - 1 + k)) continue;  // the network's own, bit for bit
    if (!charted) {
      for (int i = 0; i + 1 < n; ++i) q[i] = rotvec_of(E[i] * R.transpose());
      for (int j = 0; j < m; ++j) p[j] = rotvec_of(rotation_of(rotvec(pred + 4 * j)) * R.transpose());
      charted = true;
    }
    Vector3d v = Vector3d::Zero();
    for (int i = 0; i + 1 < n; ++i) v += double(b[i]) * q[i];
    for (int j = 0; j <= k; ++j) v += double(b[n - 1 + j]) * p[j];
    put(rotvec_of(rotation_of(v) * R), pred + 4 * k);
  }
  // estimates first..n-1: each in its own chart, from the others, log(E_j E_i^T)
  for (int i = first; i < n; ++i) {
    const float* a = c.est.data() + CorrectionW::est_offset(n, i);
    if (is_identity(a, n - 1, -1)) continue;
    Vector3d v = Vector3d::Zero();
    for (int j = 0, f = 0; j < n; ++j)
      if (j != i) v += double(a[f++]) * rotvec_of(E[j] * E[i].transpose());
    put(rotvec_of(rotation_of(v) * E[i]), est + 4 * i);
  }
}

}  // namespace dpmt::engine
