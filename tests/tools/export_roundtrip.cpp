// SPDX-License-Identifier: Apache-2.0
// Test tool: writes the .tfm and .dof files of one rigid transform through cli/recon_export.
//   dpmt_export_roundtrip DIR NAME R00 .. R22 C0 C1 C2 T0 T1 T2
// -> DIR/NAME.tfm (rotation R about C, then translation T) and DIR/NAME.dof (x -> R x + T).
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <string>

#include "cli/recon_export.h"

int main(int argc, char** argv) {
  if (argc != 3 + 15) {
    std::fprintf(stderr, "usage: dpmt_export_roundtrip DIR NAME R00..R22 C0 C1 C2 T0 T1 T2\n");
    return 2;
  }
  double v[15];
  for (int i = 0; i < 15; ++i) v[i] = std::strtod(argv[3 + i], nullptr);
  const std::string base = std::string(argv[1]) + "/" + argv[2];
  std::ofstream(base + ".tfm") << dpmt::cli::itk_euler_tfm(v, v + 9, v + 12);
  double p[6];
  dpmt::cli::mirtk_rigid_parameters(v, v + 12, p);
  std::ofstream(base + ".dof", std::ios::binary) << dpmt::cli::mirtk_rigid_dof(p);
  return 0;
}
