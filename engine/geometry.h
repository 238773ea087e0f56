// SPDX-License-Identifier: Apache-2.0
// Slice geometry in world coordinates (docs/DESIGN.md, "Poses, frames and world coordinates"):
// the stack layout that shows the model its training orientation, and world poses. Eigen does
// the linear algebra; the C API (c_api.cpp) only checks arguments and translates.
#pragma once

#include "dpmt/dpmt.h"

namespace dpmt::engine {

// The canvas axes (e_u, e_v) of slices of orientation `normal` (dpmt_slice_normal) in the
// world frame `world` (dpmt_world_frame).
void training_axes(int normal, int world, double e_u[3], double e_v[3]);

// dpmt_stack_layout_from_affine without the handle checks. On an error returns the status and
// writes the message (engine/status.h).
dpmt_status stack_layout(int training_normal, int world, const double affine[16], int size_i, int size_j,
                         dpmt_stack_layout* layout);

// dpmt_pose_to_world (arguments already checked for null).
dpmt_status pose_to_world(const dpmt_slice_frame& frame, const float canvas_centre_mm[2],
                          const float pose[4], double rotation_world[3], double brain_centre_mm[3]);

// dpmt_prescribe (arguments already checked for null).
dpmt_status prescribe(const dpmt_slice_frame& planned, const double reference_rotation[3],
                      const double predicted_rotation[3], const double centre[3], dpmt_slice_frame* excite);

// dpmt_slice_to_reference (arguments already checked for null).
dpmt_status slice_to_reference(const double reference_rotation[3], const double slice_rotation[3],
                               const double centre[3], double rotation[9], double translation[3]);

// The frame's checks of dpmt_pose_to_world (finite, right-handed orthonormal) alone.
dpmt_status check_frame(const dpmt_slice_frame& frame);

// The angle (degrees, [0, 180]) of the rotation between two world rotations (angle-axis).
dpmt_status rotation_between_deg(const double a[3], const double b[3], double* deg);

// The rotation a fraction w (0..1) of the way from world rotation a to b along the shortest
// path: exp(w log(B A^T)) A, as angle-axis (w = 1 gives b, w = 0 gives a).
dpmt_status rotation_part_way(const double a[3], const double b[3], double w, double out[3]);

}  // namespace dpmt::engine
