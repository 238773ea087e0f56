#include "cli/ismrmrd_stack.h"

#include <algorithm>
#include <cinttypes>
#include <cmath>
#include <complex>
#include <cstdarg>
#include <cstdio>
#include <cstring>
#include <fstream>

#include <hdf5.h>
#include <ismrmrd/dataset.h>
#include <ismrmrd/ismrmrd.h>

namespace dpmt::cli {
namespace {

using namespace ISMRMRD;  // the C API lives in this namespace when compiled as C++

[[noreturn]] void bad(const char* fmt, ...) __attribute__((format(printf, 1, 2)));
[[noreturn]] void bad(const char* fmt, ...) {
  char buf[1024];
  va_list ap;
  va_start(ap, fmt);
  std::vsnprintf(buf, sizeof buf, fmt, ap);
  va_end(ap);
  throw IsmrmrdError{buf};
}

// libismrmrd reports errors through a handler (by default printed to stderr): the last one is
// kept for our message instead.
thread_local std::string g_last;
void keep_error(const char*, int, const char*, int, const char* msg) { g_last = msg ? msg : ""; }

struct Quiet {  // HDF5 and libismrmrd keep silent while we read; errors come back as values
  H5E_auto2_t func = nullptr;
  void* data = nullptr;
  Quiet() {
    H5Eget_auto2(H5E_DEFAULT, &func, &data);
    H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr);
    ismrmrd_set_error_handler(keep_error);
    g_last.clear();
  }
  ~Quiet() { H5Eset_auto2(H5E_DEFAULT, func, data); }
};

const char* type_name(int t) {
  switch (t) {
    case ISMRMRD_USHORT: return "ushort";
    case ISMRMRD_SHORT: return "short";
    case ISMRMRD_UINT: return "uint";
    case ISMRMRD_INT: return "int";
    case ISMRMRD_FLOAT: return "float";
    case ISMRMRD_DOUBLE: return "double";
    case ISMRMRD_CXFLOAT: return "cxfloat";
    case ISMRMRD_CXDOUBLE: return "cxdouble";
    default: return "unknown";
  }
}

template <typename T>
void copy_real(const void* src, size_t n, float* dst) {
  const T* s = static_cast<const T*>(src);
  for (size_t i = 0; i < n; ++i) dst[i] = float(s[i]);
}
template <typename T>
void copy_magnitude(const void* src, size_t n, float* dst) {
  const std::complex<T>* s = static_cast<const std::complex<T>*>(src);
  for (size_t i = 0; i < n; ++i) dst[i] = float(std::abs(s[i]));
}

double norm3(const float* v) { return std::sqrt(double(v[0]) * v[0] + double(v[1]) * v[1] + double(v[2]) * v[2]); }
double dot3(const float* a, const float* b) { return double(a[0]) * b[0] + double(a[1]) * b[1] + double(a[2]) * b[2]; }

herr_t collect_variable(hid_t group, const char* name, const H5L_info_t*, void* out) {
  const std::string header = std::string(name) + "/header", data = std::string(name) + "/data";
  if (H5Lexists(group, name, H5P_DEFAULT) > 0 && H5Lexists(group, header.c_str(), H5P_DEFAULT) > 0 &&
      H5Lexists(group, data.c_str(), H5P_DEFAULT) > 0) {
    // an image variable's header is the ImageHeader compound (an acquisition's has other fields)
    const hid_t ds = H5Dopen2(group, header.c_str(), H5P_DEFAULT);
    if (ds >= 0) {
      const hid_t type = H5Dget_type(ds);
      if (type >= 0 && H5Tget_class(type) == H5T_COMPOUND && H5Tget_member_index(type, "image_series_index") >= 0)
        static_cast<std::vector<std::string>*>(out)->push_back(name);
      if (type >= 0) H5Tclose(type);
      H5Dclose(ds);
    }
  }
  return 0;
}

}  // namespace

bool is_hdf5_file(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  char sig[8] = {};
  f.read(sig, 8);
  return f.gcount() == 8 && std::memcmp(sig, "\x89HDF\r\n\x1a\n", 8) == 0;
}

std::vector<std::string> ismrmrd_image_variables(const std::string& path, const std::string& group) {
  Quiet quiet;
  const hid_t file = H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT);
  if (file < 0) bad("%s: cannot open as an HDF5 file", path.c_str());
  std::vector<std::string> vars;
  const hid_t g = H5Lexists(file, group.c_str(), H5P_DEFAULT) > 0 ? H5Gopen2(file, group.c_str(), H5P_DEFAULT) : -1;
  if (g < 0) {
    H5Fclose(file);
    bad("%s has no group '%s' (an ISMRMRD file keeps its data in a dataset group, 'dataset' by default; "
        "--ismrmrd-group names another)", path.c_str(), group.c_str());
  }
  hsize_t idx = 0;
  H5Literate(g, H5_INDEX_NAME, H5_ITER_INC, &idx, collect_variable, &vars);
  H5Gclose(g);
  H5Fclose(file);
  return vars;
}

IsmrmrdSeries read_ismrmrd(const std::string& path, const std::string& group, const std::string& variable) {
  IsmrmrdSeries series;
  series.group = group;
  series.variable = variable;
  const std::vector<std::string> vars = ismrmrd_image_variables(path, group);
  auto list = [&] {
    std::string s;
    for (const auto& v : vars) s += (s.empty() ? "" : ", ") + v;
    return s.empty() ? std::string("none") : s;
  };
  if (variable.empty()) {
    if (vars.empty())
      bad("%s: group '%s' holds no image data (no image variable with header and data; acquisitions must be "
          "reconstructed to images first, e.g. with ismrmrd_recon_cartesian_2d)", path.c_str(), group.c_str());
    if (vars.size() > 1)
      bad("%s: group '%s' holds %zu image variables (%s); choose one with --ismrmrd-images", path.c_str(),
          group.c_str(), vars.size(), list().c_str());
    series.variable = vars[0];
  } else if (std::find(vars.begin(), vars.end(), variable) == vars.end()) {
    bad("%s: group '%s' has no image variable '%s' (image variables: %s)", path.c_str(), group.c_str(),
        variable.c_str(), list().c_str());
  }
  Quiet quiet;
  ISMRMRD_Dataset d;
  if (ismrmrd_init_dataset(&d, path.c_str(), group.c_str()) != ISMRMRD_NOERROR ||
      ismrmrd_open_dataset(&d, false) != ISMRMRD_NOERROR)
    bad("%s: libismrmrd cannot open group '%s': %s", path.c_str(), group.c_str(), g_last.c_str());
  struct Closer {
    ISMRMRD_Dataset* d;
    ~Closer() { ismrmrd_close_dataset(d); }
  } closer{&d};
  const char* var = series.variable.c_str();
  const uint32_t n = ismrmrd_get_number_of_images(&d, var);
  if (n == 0) bad("%s: image variable '%s/%s' holds no images", path.c_str(), group.c_str(), var);
  if (n > 65536) bad("%s: '%s/%s' holds %u images; at most 65536 are supported", path.c_str(), group.c_str(), var, n);
  for (uint32_t i = 0; i < n; ++i) {
    ISMRMRD_Image im;
    ismrmrd_init_image(&im);
    struct Freer {
      ISMRMRD_Image* im;
      ~Freer() {
        ismrmrd_cleanup_image(im);
      }
    } freer{&im};
    if (ismrmrd_read_image(&d, var, i, &im) != ISMRMRD_NOERROR)
      bad("%s: image %u of '%s/%s' cannot be read: %s", path.c_str(), i, group.c_str(), var, g_last.c_str());
    const ISMRMRD_ImageHeader& h = im.head;
    auto field = [&](const char* name, const char* fmt, auto... args) {
      char what[512];
      std::snprintf(what, sizeof what, fmt, args...);
      bad("%s: image %u of '%s/%s': %s %s", path.c_str(), i, group.c_str(), var, name, what);
    };
    if (h.matrix_size[2] != 1) field("matrix_size", "is %u x %u x %u; dpmt tracks 2-D slices (matrix_size[2] = 1)",
                                      h.matrix_size[0], h.matrix_size[1], h.matrix_size[2]);
    if (h.matrix_size[0] < 1 || h.matrix_size[1] < 1 || h.matrix_size[0] > 8192 || h.matrix_size[1] > 8192)
      field("matrix_size", "is %u x %u; each must be in 1..8192", h.matrix_size[0], h.matrix_size[1]);
    if (h.channels != 1) field("channels", "is %u; dpmt takes single-channel (combined) images", h.channels);
    const char* tn = type_name(h.data_type);
    if (!std::strcmp(tn, "unknown")) field("data_type", "is %u, not an ISMRMRD image data type", h.data_type);
    IsmrmrdImage out;
    out.index = i;
    out.time_stamp = h.acquisition_time_stamp;
    out.nx = h.matrix_size[0];
    out.ny = h.matrix_size[1];
    out.data_type = tn;
    for (int k = 0; k < 3; ++k) {
      out.fov_mm[k] = h.field_of_view[k];
      out.position[k] = h.position[k];
      out.read_dir[k] = h.read_dir[k];
      out.phase_dir[k] = h.phase_dir[k];
      out.slice_dir[k] = h.slice_dir[k];
    }
    const size_t count = size_t(out.nx) * size_t(out.ny);
    if (ismrmrd_size_of_image_data(&im) != count * ismrmrd_sizeof_data_type(h.data_type))
      field("data", "has %zu bytes, the header's matrix (%d x %d of %s) needs %zu", ismrmrd_size_of_image_data(&im),
            out.nx, out.ny, tn, count * ismrmrd_sizeof_data_type(h.data_type));
    out.pixels.resize(count);
    switch (h.data_type) {
      case ISMRMRD_USHORT: copy_real<uint16_t>(im.data, count, out.pixels.data()); break;
      case ISMRMRD_SHORT: copy_real<int16_t>(im.data, count, out.pixels.data()); break;
      case ISMRMRD_UINT: copy_real<uint32_t>(im.data, count, out.pixels.data()); break;
      case ISMRMRD_INT: copy_real<int32_t>(im.data, count, out.pixels.data()); break;
      case ISMRMRD_FLOAT: copy_real<float>(im.data, count, out.pixels.data()); break;
      case ISMRMRD_DOUBLE: copy_real<double>(im.data, count, out.pixels.data()); break;
      case ISMRMRD_CXFLOAT: copy_magnitude<float>(im.data, count, out.pixels.data()); break;
      case ISMRMRD_CXDOUBLE: copy_magnitude<double>(im.data, count, out.pixels.data()); break;
    }
    // voxel (x, y, 0) -> patient: centre at `position`
    const double dx = double(out.fov_mm[0]) / out.nx, dy = double(out.fov_mm[1]) / out.ny, dz = out.fov_mm[2];
    for (int r = 0; r < 3; ++r) {
      out.affine[4 * r + 0] = dx * out.read_dir[r];
      out.affine[4 * r + 1] = dy * out.phase_dir[r];
      out.affine[4 * r + 2] = dz * out.slice_dir[r];
      out.affine[4 * r + 3] = double(out.position[r]) - 0.5 * (out.nx - 1) * dx * out.read_dir[r] -
                              0.5 * (out.ny - 1) * dy * out.phase_dir[r];
    }
    out.affine[15] = 1.0;
    out.where = path + " image " + std::to_string(i) + " of '" + group + "/" + var + "'";
    series.images.push_back(std::move(out));
  }
  return series;
}

void check_geometry(const IsmrmrdImage& im) {
  auto field = [&](const char* name, const char* fmt, auto... args) {
    char what[512];
    std::snprintf(what, sizeof what, fmt, args...);
    bad("%s: %s %s", im.where.c_str(), name, what);
  };
  for (int k = 0; k < 3; ++k)
    if (!(std::isfinite(im.fov_mm[k]) && im.fov_mm[k] > 0 && im.fov_mm[k] < 1e5))
      field("field_of_view", "is (%g, %g, %g) mm; each must be a positive size", double(im.fov_mm[0]),
            double(im.fov_mm[1]), double(im.fov_mm[2]));
  const float* dirs[3] = {im.read_dir, im.phase_dir, im.slice_dir};
  const char* names[3] = {"read_dir", "phase_dir", "slice_dir"};
  for (int k = 0; k < 3; ++k) {
    const float* v = dirs[k];
    if (!(std::isfinite(v[0]) && std::isfinite(v[1]) && std::isfinite(v[2])) || std::fabs(norm3(v) - 1.0) > 1e-3)
      field(names[k], "is (%g, %g, %g), not a unit vector (the image has no usable geometry)", double(v[0]),
            double(v[1]), double(v[2]));
  }
  for (int a = 0; a < 3; ++a)
    for (int b = a + 1; b < 3; ++b)
      if (std::fabs(dot3(dirs[a], dirs[b])) > 1e-3)
        field(names[b], "is not orthogonal to %s (cosine %.3g)", names[a], dot3(dirs[a], dirs[b]));
  for (int k = 0; k < 3; ++k)
    if (!std::isfinite(im.position[k]))
      field("position", "(%g, %g, %g) is not finite", double(im.position[0]), double(im.position[1]),
            double(im.position[2]));
}

}  // namespace dpmt::cli
