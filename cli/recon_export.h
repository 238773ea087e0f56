// SPDX-License-Identifier: Apache-2.0
// Per-slice rigid transforms for slice-to-volume reconstruction tools (cli/README.md,
// "Reconstruction hand-off"), in the conventions their readers expect:
//   - ITK Euler3DTransform text files (.tfm), as NiftyMIC's --dir-input-mc reads them;
//   - MIRTK rigid transformation files (.dof, binary), as SVRTK's -transformations reads them.
// Each maps a point of the acquired slice (world mm) to where that anatomy lay at the
// reference pose: T(x) = c + D^T (x - c), D = W_slice W_ref^T, about the brain centre c.
#pragma once

#include <string>

namespace dpmt::cli {

// Euler angles (radians) of a rotation in ITK Euler3DTransform's default order
// R = Rz Rx Ry (ComputeZYX off).
void itk_euler_zxy(const double R[9], double angles[3]);

// The text of an ITK Euler3DTransform_double_3_3 file: rotation R (row-major) about `centre`,
// then `translation` (ITK's physical space, LPS).
std::string itk_euler_tfm(const double R[9], const double centre[3], const double translation[3]);

// MIRTK rigid parameters (tx, ty, tz, rx, ry, rz; angles in degrees) of x -> R x + t, with
// MIRTK's rotation (Rz Ry Rx)^T.
void mirtk_rigid_parameters(const double R[9], const double t[3], double params[6]);

// The bytes of a MIRTK rigid .dof file (big-endian: magic 815007, type 2 = rigid, 6 DOFs, the
// six doubles).
std::string mirtk_rigid_dof(const double params[6]);

}  // namespace dpmt::cli
