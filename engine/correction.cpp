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
  const int W = c.window, M = c.horizon;
  c.est_identity.assign(size_t(W) * size_t(W), 0);
  c.pred_identity.assign(size_t(W) * size_t(M), 0);
  for (int n = 1; n <= W; ++n) {
    for (int i = 0; i < n; ++i) {
      const float* a = c.est.data() + CorrectionW::est_offset(n, i);
      c.est_identity[size_t(n - 1) * W + i] = std::all_of(a, a + n - 1, [](float v) { return v == 0.f; });
    }
    for (int k = 0; k < M; ++k) {
      const float* b = c.pred.data() + c.pred_offset(n, k);
      bool id = true;
      for (int f = 0; f < n + k; ++f) id = id && b[f] == (f == n - 1 + k ? 1.f : 0.f);
      c.pred_identity[size_t(n - 1) * M + k] = id;
    }
  }
  model.correction = std::move(c);
}

void correct_outputs(const CorrectionW& c, float* est, int n, float* pred, int horizon) {
  if (n < 1 || n > c.window) return;
  const int m = std::min(horizon, c.horizon);
  Matrix3d E[CorrectionW::kMaxSize];  // the network's estimates, read before any is rewritten
  for (int i = 0; i < n; ++i) E[i] = rotation_of(rotvec(est + 4 * i));
  // predictions: everything in the chart of the newest estimate, log(R R_newest^T)
  const Matrix3d& R = E[n - 1];
  Vector3d q[CorrectionW::kMaxSize], p[CorrectionW::kMaxSize];
  for (int i = 0; i + 1 < n; ++i) q[i] = rotvec_of(E[i] * R.transpose());
  for (int j = 0; j < m; ++j) p[j] = rotvec_of(rotation_of(rotvec(pred + 4 * j)) * R.transpose());
  for (int k = 0; k < m; ++k) {
    if (c.pred_identity[size_t(n - 1) * c.horizon + k]) continue;  // the network's own, bit for bit
    const float* b = c.pred.data() + c.pred_offset(n, k);
    Vector3d v = Vector3d::Zero();
    for (int i = 0; i + 1 < n; ++i) v += double(b[i]) * q[i];
    for (int j = 0; j <= k; ++j) v += double(b[n - 1 + j]) * p[j];
    put(rotvec_of(rotation_of(v) * R), pred + 4 * k);
  }
  // estimates: each in its own chart, from the others, log(E_j E_i^T)
  for (int i = 0; i < n; ++i) {
    if (c.est_identity[size_t(n - 1) * c.window + i]) continue;
    const float* a = c.est.data() + CorrectionW::est_offset(n, i);
    Vector3d v = Vector3d::Zero();
    for (int j = 0, f = 0; j < n; ++j)
      if (j != i) v += double(a[f++]) * rotvec_of(E[j] * E[i].transpose());
    put(rotvec_of(rotation_of(v) * E[i]), est + 4 * i);
  }
}

}  // namespace dpmt::engine
