// SPDX-License-Identifier: Apache-2.0
// Reading an image series from an ISMRMRD file (HDF5, libismrmrd 1.8): the images of one image
// variable of a dataset group, each with its header's geometry (cli/README.md, "ISMRMRD input").
#pragma once

#include <cstdint>
#include <string>

#include "cli/error.h"
#include <vector>

namespace dpmt::cli {

struct IsmrmrdImage {
  uint32_t index = 0;           // position in the file's image variable
  uint32_t time_stamp = 0;      // acquisition_time_stamp
  int nx = 0, ny = 0;           // matrix_size[0] (read, fastest), matrix_size[1] (phase)
  float fov_mm[3] = {0, 0, 0};  // field_of_view
  float position[3] = {0, 0, 0}, read_dir[3] = {0, 0, 0}, phase_dir[3] = {0, 0, 0}, slice_dir[3] = {0, 0, 0};
  std::string data_type;        // "float", "cxfloat", ...
  std::vector<float> pixels;    // nx * ny, x fastest; magnitude for complex data
  // Voxel (x, y, 0, 1) -> patient mm (ISMRMRD/DICOM LPS), row-major 4 x 4: columns
  // fov/matrix * read_dir, phase_dir, slice_dir (thickness fov[2]), and the image centre at
  // `position` (pixel centres at (i + 0.5 - n / 2) spacing from it).
  double affine[16] = {};
  std::string where;  // "FILE image N of 'group/variable'", for messages
};

struct IsmrmrdSeries {
  std::string group, variable;  // e.g. "dataset", "image_0"
  std::vector<IsmrmrdImage> images;  // in the file's order
};


// True when the file starts with the HDF5 signature.
bool is_hdf5_file(const std::string& path);

// The image variables of `group` (children holding "header" and "data" datasets).
std::vector<std::string> ismrmrd_image_variables(const std::string& path, const std::string& group);

// Reads every image of `variable` (empty: the group's only image variable) and checks what
// reading needs: 2-D (matrix_size[2] = 1), one channel, matrix sizes 1..8192 matching the
// data, a known data type. Throws Error (cli/error.h) naming the file, the image and the field.
IsmrmrdSeries read_ismrmrd(const std::string& path, const std::string& group, const std::string& variable);

// What tracking needs of an image's geometry: a positive field of view, unit and mutually
// orthogonal read/phase/slice directions, a finite position. Throws Error (cli/error.h) naming the
// image and the field.
void check_geometry(const IsmrmrdImage& image);

}  // namespace dpmt::cli
