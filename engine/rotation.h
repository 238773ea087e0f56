// SPDX-License-Identifier: Apache-2.0
// Angle-axis vectors and rotation matrices (Eigen), shared by the world geometry
// (engine/geometry.cpp) and the output correction (engine/correction.cpp).
#pragma once

#include <Eigen/Geometry>

namespace dpmt::engine {

// Angle-axis vector of a rotation matrix, angle in [0, pi].
inline Eigen::Vector3d rotvec_of(const Eigen::Matrix3d& R) {
  const Eigen::AngleAxisd aa(R);
  return aa.angle() * aa.axis();
}

inline Eigen::Matrix3d rotation_of(const Eigen::Vector3d& r) {
  const double theta = r.norm();
  if (theta == 0.0) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(theta, r / theta).toRotationMatrix();
}

}  // namespace dpmt::engine
