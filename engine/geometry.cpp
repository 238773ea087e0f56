// SPDX-License-Identifier: Apache-2.0
#include "engine/geometry.h"

#include "engine/status.h"

#include <cmath>
#include <cstdio>

#include <Eigen/Geometry>

#include "engine/rotation.h"

namespace dpmt::engine {
namespace {

using Eigen::Matrix3d;
using Eigen::Vector3d;

template <typename... A>
dpmt_status fail(const char* fmt, A... args) {
  return fail_status(DPMT_ERR_BAD_INPUT, fmt, args...);
}

Vector3d vec(const double v[3]) { return Vector3d(v[0], v[1], v[2]); }
void put(const Vector3d& v, double out[3]) {
  for (int i = 0; i < 3; ++i) out[i] = v[i];
}

// F = [e_u, e_n, e_v] of a frame, checked: finite, orthonormal and right-handed.
dpmt_status frame_matrix(const dpmt_slice_frame& frame, Matrix3d* out) {
  Matrix3d F;
  F.col(0) = vec(frame.e_u);
  F.col(1) = vec(frame.e_n);
  F.col(2) = vec(frame.e_v);
  if (!F.allFinite() || !vec(frame.centre_mm).allFinite())
    return fail("slice frame has a non-finite entry");
  const double off = (F.transpose() * F - Matrix3d::Identity()).cwiseAbs().maxCoeff();
  if (off > 1e-6 || F.determinant() < 0.0)
    return fail(
                "slice frame (e_u, e_n, e_v) is not a right-handed orthonormal frame (|F^T F - I| = %.3g, "
                "det %.3g); e_n must be e_v x e_u", off, F.determinant());
  *out = F;
  return DPMT_OK;
}

// A finite angle-axis vector of angle at most pi (plus rounding) as a matrix.
dpmt_status rotation_arg(const double r[3], const char* what, Matrix3d* out) {
  const Vector3d v = vec(r);
  if (!v.allFinite()) return fail("%s rotation has a non-finite component", what);
  if (v.norm() > M_PI + 1e-6)
    return fail("%s rotation's angle %.9g rad is beyond pi", what, v.norm());
  *out = rotation_of(v);
  return DPMT_OK;
}

}  // namespace

void training_axes(int normal, int world, double e_u[3], double e_v[3]) {
  // (e_u, e_v) per dpmt_slice_normal in RAS: coronal (x, z), axial (x, y), sagittal (y, z);
  // LPS negates x and y
  static const int kAxes[3][2] = {{0, 2}, {0, 1}, {1, 2}};
  const int n = normal >= 0 && normal < 3 ? normal : 0;
  for (int i = 0; i < 3; ++i) {
    const double sign = world == DPMT_WORLD_LPS && i < 2 ? -1.0 : 1.0;
    e_u[i] = i == kAxes[n][0] ? sign : 0.0;
    e_v[i] = i == kAxes[n][1] ? sign : 0.0;
  }
}

namespace {

// The affine's checks (last row, finite, non-singular, orthogonal axes, voxel sizes in range)
// and its parts: M (the 3 x 3 block), origin, the column lengths and the unit columns U.
dpmt_status read_affine(int world, const double affine[16], int size_i, int size_j, Matrix3d& M, Vector3d& origin,
                        Vector3d& len, Matrix3d& U) {
  auto bad = [&](const char* fmt, auto... args) { return fail(fmt, args...); };
  if (world != DPMT_WORLD_RAS && world != DPMT_WORLD_LPS) {
    return fail_status(DPMT_ERR_INVALID_ARGUMENT, "world frame %d is neither DPMT_WORLD_RAS nor DPMT_WORLD_LPS", world);
  }
  if (size_i < 1 || size_j < 1 || size_i > DPMT_MAX_SLICE_SIZE || size_j > DPMT_MAX_SLICE_SIZE)
    return bad("slice size %d x %d is out of range [1, %d]", size_i, size_j, DPMT_MAX_SLICE_SIZE);
  for (int e = 0; e < 16; ++e)
    if (!std::isfinite(affine[e])) return bad("affine entry (%d, %d) is not finite", e / 4, e % 4);
  if (affine[12] != 0.0 || affine[13] != 0.0 || affine[14] != 0.0 || affine[15] != 1.0)
    return bad("affine's last row is (%g, %g, %g, %g), not (0, 0, 0, 1)", affine[12], affine[13], affine[14],
               affine[15]);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) M(r, c) = affine[4 * r + c];
    origin[r] = affine[4 * r + 3];
  }
  len = M.colwise().norm().transpose();
  for (int c = 0; c < 3; ++c)
    if (!(len[c] > 0.0)) return bad("affine is singular: column %d (voxel axis %c) is zero", c, "ijk"[c]);
  U = M * len.cwiseInverse().asDiagonal();  // unit columns
  for (int c = 0; c < 3; ++c)
    for (int d = c + 1; d < 3; ++d) {
      const double cosine = U.col(c).dot(U.col(d));
      if (std::fabs(cosine) > DPMT_AFFINE_ORTHOGONALITY_TOLERANCE)
        return bad("affine's voxel axes %c and %c are not orthogonal (cosine %.3g, angle %.3f degrees; "
                   "the cosine may be at most %g): a sheared stack cannot be tracked", "ijk"[c], "ijk"[d], cosine,
                   std::acos(std::fmax(-1.0, std::fmin(1.0, cosine))) * 180.0 / M_PI,
                   DPMT_AFFINE_ORTHOGONALITY_TOLERANCE);
    }
  for (int c = 0; c < 3; ++c)
    if (!(len[c] >= DPMT_MIN_SPACING_MM && len[c] < DPMT_MAX_SPACING_MM))
      return bad("affine's voxel size along %c is %g mm, outside [%g, %g) mm", "ijk"[c], len[c],
                 double(DPMT_MIN_SPACING_MM), double(DPMT_MAX_SPACING_MM));
  return DPMT_OK;
}

}  // namespace

dpmt_status stack_layout(int training_normal, int world, const double affine[16], int size_i, int size_j,
                         dpmt_stack_layout* layout) {
  Matrix3d M = Matrix3d::Zero(), U = Matrix3d::Zero();
  Vector3d origin = Vector3d::Zero(), len = Vector3d::Zero();
  const dpmt_status checked = read_affine(world, affine, size_i, size_j, M, origin, len, U);
  if (checked != DPMT_OK) return checked;
  double tu[3], tv[3];
  training_axes(training_normal, world, tu, tv);
  const Vector3d Tu = vec(tu), Tv = vec(tv);
  // Of the eight in-plane storages (swap, flip a, flip b), the one whose axes are closest to
  // the training axes; ties go to the first in this order (no swap, no flips first).
  int best_swap = 0, best_fa = 0, best_fb = 0;
  double best = -1e300;
  for (int swap = 0; swap < 2; ++swap)
    for (int fa = 0; fa < 2; ++fa)
      for (int fb = 0; fb < 2; ++fb) {
        const Vector3d eu = (fa ? -1.0 : 1.0) * U.col(swap ? 1 : 0);
        const Vector3d ev = (fb ? -1.0 : 1.0) * U.col(swap ? 0 : 1);
        const double score = eu.dot(Tu) + ev.dot(Tv);
        if (score > best + 1e-12) best = score, best_swap = swap, best_fa = fa, best_fb = fb;
      }
  Vector3d eu = (best_fa ? -1.0 : 1.0) * U.col(best_swap ? 1 : 0);
  Vector3d ev = (best_fb ? -1.0 : 1.0) * U.col(best_swap ? 0 : 1);
  ev = (ev - ev.dot(eu) * eu).normalized();  // exactly orthonormal (within the tolerance before)
  const Vector3d en = ev.cross(eu);

  dpmt_stack_layout L{};
  L.swap_ij = best_swap;
  L.flip_a = best_fa;
  L.flip_b = best_fb;
  const ptrdiff_t si = 1, sj = size_i;  // element strides of the storage axes i, j
  const ptrdiff_t ni = size_i, nj = size_j;
  const ptrdiff_t step_a = best_swap ? sj : si, step_b = best_swap ? si : sj;
  const ptrdiff_t n_a = best_swap ? nj : ni, n_b = best_swap ? ni : nj;
  L.size_a = int(n_a);
  L.size_b = int(n_b);
  L.stride_a = best_fa ? -step_a : step_a;
  L.stride_b = best_fb ? -step_b : step_b;
  L.offset = (best_fa ? (n_a - 1) * step_a : 0) + (best_fb ? (n_b - 1) * step_b : 0);
  L.spacing_a_mm = float(len[best_swap ? 1 : 0]);
  L.spacing_b_mm = float(len[best_swap ? 0 : 1]);
  L.slice_spacing_mm = float(len[2]);
  put(M.col(2), L.slice_step_mm);
  const Vector3d Tn = Tv.cross(Tu);
  L.normal_angle_deg = std::acos(std::fmax(-1.0, std::fmin(1.0, en.dot(Tn)))) * 180.0 / M_PI;
  // slice 0's centre: voxel ((size_i - 1) / 2, (size_j - 1) / 2, 0)
  const Vector3d centre = origin + M.col(0) * (0.5 * (size_i - 1)) + M.col(1) * (0.5 * (size_j - 1));
  put(centre, L.slice0.centre_mm);
  put(eu, L.slice0.e_u);
  put(en, L.slice0.e_n);
  put(ev, L.slice0.e_v);
  *layout = L;
  return DPMT_OK;
}

dpmt_status pose_to_world(const dpmt_slice_frame& frame, const float canvas_centre_mm[2], const float pose[4],
                          double rotation_world[3], double brain_centre_mm[3]) {
  auto bad = [&](const char* fmt, auto... args) { return fail(fmt, args...); };
  for (int i = 0; i < 4; ++i)
    if (!std::isfinite(pose[i])) return bad("pose component %d is not finite", i);
  for (int i = 0; i < 2; ++i)
    if (!std::isfinite(canvas_centre_mm[i])) return bad("canvas centre component %d is not finite", i);
  Matrix3d F;
  const dpmt_status fs = frame_matrix(frame, &F);
  if (fs != DPMT_OK) return fs;
  const Vector3d c = vec(frame.centre_mm);
  const Vector3d r(pose[0], pose[1], pose[2]);
  if (rotation_world) put(rotvec_of(F * rotation_of(r)), rotation_world);
  if (brain_centre_mm) {
    const Vector3d canvas = c + double(canvas_centre_mm[0]) * F.col(0) + double(canvas_centre_mm[1]) * F.col(2);
    put(canvas - double(pose[3]) * F.col(1), brain_centre_mm);
  }
  return DPMT_OK;
}

dpmt_status prescribe(const dpmt_slice_frame& planned, const double reference_rotation[3],
                      const double predicted_rotation[3], const double centre[3], dpmt_slice_frame* excite) {
  Matrix3d F, Wref, Wpred;
  dpmt_status st = frame_matrix(planned, &F);
  if (st == DPMT_OK) st = rotation_arg(reference_rotation, "reference", &Wref);
  if (st == DPMT_OK) st = rotation_arg(predicted_rotation, "predicted", &Wpred);
  if (st != DPMT_OK) return st;
  const Vector3d c = vec(centre);
  if (!c.allFinite()) return fail("brain centre has a non-finite component");
  const Matrix3d D = Wpred * Wref.transpose();
  const Matrix3d E = D * F;
  dpmt_slice_frame out{};
  put(c + D * (vec(planned.centre_mm) - c), out.centre_mm);
  put(E.col(0), out.e_u);
  put(E.col(1), out.e_n);
  put(E.col(2), out.e_v);
  *excite = out;
  return DPMT_OK;
}

dpmt_status check_frame(const dpmt_slice_frame& frame) {
  Matrix3d F;
  return frame_matrix(frame, &F);
}

dpmt_status rotation_between_deg(const double a[3], const double b[3], double* deg) {
  Matrix3d A, B;
  dpmt_status st = rotation_arg(a, "first", &A);
  if (st == DPMT_OK) st = rotation_arg(b, "second", &B);
  if (st != DPMT_OK) return st;
  // from the trace, clamped: the same rotation twice gives exactly 0
  const double c = ((B * A.transpose()).trace() - 1.0) / 2.0;
  *deg = std::acos(std::fmax(-1.0, std::fmin(1.0, c))) * 180.0 / M_PI;
  return DPMT_OK;
}

dpmt_status rotation_part_way(const double a[3], const double b[3], double w, double out[3]) {
  Matrix3d A, B;
  dpmt_status st = rotation_arg(a, "first", &A);
  if (st == DPMT_OK) st = rotation_arg(b, "second", &B);
  if (st != DPMT_OK) return st;
  put(rotvec_of(rotation_of(w * rotvec_of(B * A.transpose())) * A), out);
  return DPMT_OK;
}

dpmt_status slice_to_reference(const double reference_rotation[3], const double slice_rotation[3],
                               const double centre[3], double rotation[9], double translation[3]) {
  Matrix3d Wref, W;
  dpmt_status st = rotation_arg(reference_rotation, "reference", &Wref);
  if (st == DPMT_OK) st = rotation_arg(slice_rotation, "slice", &W);
  if (st != DPMT_OK) return st;
  const Vector3d c = vec(centre);
  if (!c.allFinite()) return fail("brain centre has a non-finite component");
  const Matrix3d R = (W * Wref.transpose()).transpose();
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) rotation[3 * i + j] = R(i, j);
  put(c - R * c, translation);
  return DPMT_OK;
}

}  // namespace dpmt::engine
