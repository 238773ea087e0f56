// SPDX-License-Identifier: Apache-2.0
// The CSV columns of `dpmt track` (cli/columns.h).
#include "cli/columns.h"

#include <algorithm>
#include <cstring>

namespace dpmt::cli {

const std::vector<Column>& csv_columns() {
  static const std::vector<Column> columns = {
      {"t", "acquisition index, 0 = the first slice pushed", ""},
      {"slice", "stack index (third axis) of acquisition t's slice, in every row of t", ""},
      {"horizon", "0: the estimate for acquisition t; h >= 1: the prediction made after t for acquisition t + h", ""},
      {"target_slice", "stack index of acquisition t + horizon (the slice the pose is for); empty beyond the last "
                       "acquisition", ""},
      {"lost", "1 when acquisition t's slice was lost (all zero, or no nonzero pixel inside its mask)", ""},
      {"time_s", "time of acquisition t + horizon after the first acquisition: (t + horizon) x the header's "
                 "slice_duration (its time unit; unknown = seconds); empty when the header has none", "s"},
      {"rx,ry,rz", "rotation of the brain, angle-axis vector in the slice frame F = [e_u, e_n, e_v] (the model's "
                   "output)", "rad"},
      {"z", "slice position: offset of the slice plane from the brain centre along the slice normal e_n",
       "mm"},
      {"wrx,wry,wrz", "rotation of the brain from its canonical (atlas) frame to the world frame, F R, angle-axis; "
                      "every row", "rad"},
      {"cx,cy,cz", "brain centre in world coordinates: the target acquisition's plane at the in-plane position of "
                   "acquisition t's canvas centre (its mask centroid), minus z e_n; empty beyond the last "
                   "acquisition", "mm"},
      {"px,py,pz", "h = 1 rows made at or after the reference acquisition: centre of the plane the tracker "
                   "(dpmt_tracker_next_plane) gives for acquisition t + 1 from its planned plane: moved so that it "
                   "images the anatomical slice the planned plane held at the reference pose when the tracker "
                   "steers, the planned plane itself when its gate holds; empty otherwise", "mm"},
      {"nx,ny,nz", "that plane's unit normal", ""},
      {"ux,uy,uz", "that plane's read direction (the stack's voxel axis i, or the image's read_dir, moved with the "
                   "plane)", ""},
      {"steered", "on the rows with a plane: 1 when the tracker steered it (moved it from the planned plane), 0 "
                  "when its gate kept the planned plane", ""},
  };
  return columns;
}

std::string csv_header() {
  std::string h;
  for (const Column& c : csv_columns()) h += (h.empty() ? "" : ",") + std::string(c.names);
  return h;
}

std::string columns_help(int width) {
  std::string out;
  for (const Column& c : csv_columns()) {
    std::string text = c.meaning;
    if (c.unit[0]) text += std::string(" [") + c.unit + "]";
    std::string line = "  " + std::string(c.names);
    line.resize(std::max<size_t>(line.size() + 2, 16), ' ');
    const size_t indent = line.size();
    size_t pos = 0;
    while (pos < text.size()) {  // greedy wrap at spaces
      size_t room = size_t(width) > line.size() ? size_t(width) - line.size() : 20;
      size_t end = pos + room >= text.size() ? text.size() : text.rfind(' ', pos + room);
      if (end == std::string::npos || end <= pos) end = std::min(text.size(), pos + room);
      line += text.substr(pos, end - pos);
      out += line + "\n";
      pos = end < text.size() && text[end] == ' ' ? end + 1 : end;
      line.assign(indent, ' ');
    }
  }
  return out;
}

}  // namespace dpmt::cli
