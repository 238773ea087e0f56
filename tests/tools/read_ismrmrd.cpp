// SPDX-License-Identifier: Apache-2.0
// Test tool: reads an ISMRMRD image variable with dpmt's reader (the one `dpmt track` uses)
// and reports it.
//   dpmt_read_ismrmrd FILE [GROUP [VARIABLE]] [--pixels OUT.f32]
// On success: one JSON object on stdout (the group's image variables, the one read, and per
// image its size, data type, time stamp, geometry and whether the geometry passes the checks
// tracking needs) and, when asked, every image's pixels as raw float32 (x fastest), in file
// order. On a refused file: the message on stderr, exit 1.
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include "cli/ismrmrd_stack.h"

int main(int argc, char** argv) {
  std::vector<std::string> pos;
  std::string pixels;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--pixels") && i + 1 < argc) pixels = argv[++i];
    else pos.push_back(argv[i]);
  }
  if (pos.empty() || pos.size() > 3) {
    std::fprintf(stderr, "usage: dpmt_read_ismrmrd FILE [GROUP [VARIABLE]] [--pixels OUT.f32]\n");
    return 2;
  }
  const std::string group = pos.size() > 1 ? pos[1] : "dataset", var = pos.size() > 2 ? pos[2] : "";
  try {
    const auto vars = dpmt::cli::ismrmrd_image_variables(pos[0], group);
    const auto s = dpmt::cli::read_ismrmrd(pos[0], group, var);
    std::printf("{\"variables\": [");
    for (size_t i = 0; i < vars.size(); ++i) std::printf("%s\"%s\"", i ? ", " : "", vars[i].c_str());
    std::printf("], \"variable\": \"%s\", \"images\": [", s.variable.c_str());
    for (size_t i = 0; i < s.images.size(); ++i) {
      const auto& im = s.images[i];
      std::string problem;
      try {
        dpmt::cli::check_geometry(im);
      } catch (const dpmt::cli::Error& e) {
        problem = e.message;
      }
      for (char& c : problem)
        if (c == '"' || c == '\\') c = '\'';
      std::printf("%s{\"size\": [%d, %d], \"data_type\": \"%s\", \"time_stamp\": %u, \"fov_mm\": [%g, %g, %g], "
                  "\"position\": [%g, %g, %g], \"read_dir\": [%g, %g, %g], \"geometry_ok\": %s, \"problem\": \"%s\"}",
                  i ? ", " : "", im.nx, im.ny, im.data_type.c_str(), im.time_stamp, double(im.fov_mm[0]),
                  double(im.fov_mm[1]), double(im.fov_mm[2]), double(im.position[0]), double(im.position[1]),
                  double(im.position[2]), double(im.read_dir[0]), double(im.read_dir[1]), double(im.read_dir[2]),
                  problem.empty() ? "true" : "false", problem.c_str());
    }
    std::printf("]}\n");
    if (!pixels.empty()) {
      std::FILE* f = std::fopen(pixels.c_str(), "wb");
      bool ok = f != nullptr;
      for (const auto& im : s.images)
        ok = ok && std::fwrite(im.pixels.data(), sizeof(float), im.pixels.size(), f) == im.pixels.size();
      if (f) std::fclose(f);
      if (!ok) {
        std::fprintf(stderr, "cannot write %s\n", pixels.c_str());
        return 3;
      }
    }
    return 0;
  } catch (const dpmt::cli::Error& e) {
    std::fprintf(stderr, "error: %s\n", e.message.c_str());
    return 1;
  }
}
