// SPDX-License-Identifier: Apache-2.0
#include "cli/recon_export.h"

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>

namespace dpmt::cli {

void itk_euler_zxy(const double R[9], double a[3]) {
  // R = Rz(az) Rx(ax) Ry(ay): R[2][1] = sin ax, R[2][0] = -cos ax sin ay, R[2][2] = cos ax cos ay,
  // R[0][1] = -cos ax sin az, R[1][1] = cos ax cos az.
  auto r = [&](int i, int j) { return R[3 * i + j]; };
  const double sx = std::fmax(-1.0, std::fmin(1.0, r(2, 1)));
  a[0] = std::asin(sx);
  const double cx = std::cos(a[0]);
  if (std::fabs(cx) > 1e-9) {
    a[1] = std::atan2(-r(2, 0), r(2, 2));
    a[2] = std::atan2(-r(0, 1), r(1, 1));
  } else {  // ax = +-90 degrees: only az +- ay is defined; az = 0, then R = Rx(+-90) Ry(ay) has
            // R[0][0] = cos ay and R[1][0] = sin(ax) sin ay
    a[2] = 0.0;
    a[1] = std::atan2(sx * r(1, 0), r(0, 0));
  }
}

std::string itk_euler_tfm(const double R[9], const double centre[3], const double translation[3]) {
  double a[3];
  itk_euler_zxy(R, a);
  char buf[640];
  std::snprintf(buf, sizeof buf,
                "#Insight Transform File V1.0\n#Transform 0\nTransform: Euler3DTransform_double_3_3\n"
                "Parameters: %.17g %.17g %.17g %.17g %.17g %.17g\nFixedParameters: %.17g %.17g %.17g 0\n",
                a[0], a[1], a[2], translation[0], translation[1], translation[2], centre[0], centre[1], centre[2]);
  return buf;
}

void mirtk_rigid_parameters(const double R[9], const double t[3], double p[6]) {
  // MIRTK (Modules/Numerics/src/Matrix.cc, RigidParametersToMatrix): m00 = cy cz, m01 = cy sz,
  // m02 = -sy, m12 = sx cy, m22 = cx cy, m10 = sx sy cz - cx sz, m11 = sx sy sz + cx cz.
  auto m = [&](int i, int j) { return R[3 * i + j]; };
  const double sy = std::fmax(-1.0, std::fmin(1.0, -m(0, 2)));
  double rx, ry = std::asin(sy), rz;
  const double cy = std::cos(ry);
  if (std::fabs(cy) > 1e-9) {
    rx = std::atan2(m(1, 2), m(2, 2));
    rz = std::atan2(m(0, 1), m(0, 0));
  } else {  // ry = +-90 degrees: rz = 0, m10 = sx sy, m11 = cx
    rz = 0.0;
    rx = std::atan2(m(1, 0) * sy, m(1, 1));
  }
  const double deg = 180.0 / M_PI;
  p[0] = t[0], p[1] = t[1], p[2] = t[2];
  p[3] = rx * deg, p[4] = ry * deg, p[5] = rz * deg;
}

std::string mirtk_rigid_dof(const double params[6]) {
  std::string out;
  auto put32 = [&](uint32_t v) {
    for (int s = 24; s >= 0; s -= 8) out.push_back(char((v >> s) & 0xff));
  };
  auto put64 = [&](double d) {
    uint64_t v;
    std::memcpy(&v, &d, 8);
    for (int s = 56; s >= 0; s -= 8) out.push_back(char((v >> s) & 0xff));
  };
  put32(815007);  // TRANSFORMATION_MAGIC
  put32(2);       // TRANSFORMATION_RIGID
  put32(6);
  for (int i = 0; i < 6; ++i) put64(params[i]);
  return out;
}

}  // namespace dpmt::cli
