// SPDX-License-Identifier: Apache-2.0
#include "cli/ismrmrd_stack.h"

#include <algorithm>
#include <cinttypes>
#include <cmath>
#include <cstdarg>
#include <cstdio>
#include <cstring>
#include <fstream>

#include <hdf5.h>
#include <ismrmrd/ismrmrd.h>

#include "dpmt/dpmt.h"

namespace dpmt::cli {
namespace {

using namespace ISMRMRD;  // the C API lives in this namespace when compiled as C++

struct Quiet {  // HDF5 keeps silent while we read; errors come back as values
  H5E_auto2_t func = nullptr;
  void* data = nullptr;
  Quiet() {
    H5Eget_auto2(H5E_DEFAULT, &func, &data);
    H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr);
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

// Opens `path` read-only, or fails with why: a file another program holds open for writing
// (HDF5's file lock; reading it while it is written would be unsafe) is named as such.
static hid_t open_read_only(const std::string& path) {
  const hid_t file = H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT);
  if (file >= 0) return file;
  // Without locking the open succeeds when a lock was all that stood in the way.
  const hid_t fapl = H5Pcreate(H5P_FILE_ACCESS);
  bool locked = false;
  if (fapl >= 0 && H5Pset_file_locking(fapl, false, true) >= 0) {
    const hid_t f = H5Fopen(path.c_str(), H5F_ACC_RDONLY, fapl);
    if (f >= 0) {
      locked = true;
      H5Fclose(f);
    }
  }
  if (fapl >= 0) H5Pclose(fapl);
  if (locked)
    fail(kExitFailure, "%s: another program has it open for writing (HDF5 file lock); wait until it has closed the "
         "file (a file left marked open by a killed writer: h5clear -s %s)", path.c_str(), path.c_str());
  fail(kExitFailure, "%s: cannot open as an HDF5 file (read-only)", path.c_str());
}

std::vector<std::string> ismrmrd_image_variables(const std::string& path, const std::string& group) {
  Quiet quiet;
  const hid_t file = open_read_only(path);
  std::vector<std::string> vars;
  const hid_t g = H5Lexists(file, group.c_str(), H5P_DEFAULT) > 0 ? H5Gopen2(file, group.c_str(), H5P_DEFAULT) : -1;
  if (g < 0) {
    H5Fclose(file);
    fail(kExitFailure, "%s has no group '%s' (an ISMRMRD file keeps its data in a dataset group, 'dataset' by default; "
        "--ismrmrd-group names another)", path.c_str(), group.c_str());
  }
  hsize_t idx = 0;
  H5Literate(g, H5_INDEX_NAME, H5_ITER_INC, &idx, collect_variable, &vars);
  H5Gclose(g);
  H5Fclose(file);
  return vars;
}

namespace {

// One HDF5 identifier, closed with its own function when it goes out of scope.
struct H5Id {
  hid_t id;
  herr_t (*close)(hid_t);
  H5Id(hid_t i, herr_t (*c)(hid_t)) : id(i), close(c) {}
  ~H5Id() {
    if (id >= 0) close(id);
  }
  H5Id(const H5Id&) = delete;
  H5Id& operator=(const H5Id&) = delete;
  operator hid_t() const { return id; }
};

// The header fields dpmt reads, matched by name against the file's ImageHeader compound (HDF5
// converts each member; a member missing or of another shape is an error of the read).
struct HeaderFields {
  uint16_t data_type;
  uint16_t matrix_size[3];
  float field_of_view[3];
  uint16_t channels;
  float position[3], read_dir[3], phase_dir[3], slice_dir[3];
  uint32_t acquisition_time_stamp;
};

hid_t header_memory_type() {
  const hsize_t three = 3;
  const H5Id u16x3(H5Tarray_create2(H5T_NATIVE_UINT16, 1, &three), H5Tclose);
  const H5Id f32x3(H5Tarray_create2(H5T_NATIVE_FLOAT, 1, &three), H5Tclose);
  const hid_t t = H5Tcreate(H5T_COMPOUND, sizeof(HeaderFields));
  H5Tinsert(t, "data_type", HOFFSET(HeaderFields, data_type), H5T_NATIVE_UINT16);
  H5Tinsert(t, "matrix_size", HOFFSET(HeaderFields, matrix_size), u16x3);
  H5Tinsert(t, "field_of_view", HOFFSET(HeaderFields, field_of_view), f32x3);
  H5Tinsert(t, "channels", HOFFSET(HeaderFields, channels), H5T_NATIVE_UINT16);
  H5Tinsert(t, "position", HOFFSET(HeaderFields, position), f32x3);
  H5Tinsert(t, "read_dir", HOFFSET(HeaderFields, read_dir), f32x3);
  H5Tinsert(t, "phase_dir", HOFFSET(HeaderFields, phase_dir), f32x3);
  H5Tinsert(t, "slice_dir", HOFFSET(HeaderFields, slice_dir), f32x3);
  H5Tinsert(t, "acquisition_time_stamp", HOFFSET(HeaderFields, acquisition_time_stamp), H5T_NATIVE_UINT32);
  return t;
}

constexpr int kMinMatrix = 4;                           // a smaller "slice" is not an image
constexpr uint64_t kMaxPixelBytes = uint64_t(4) << 30;  // as the NIfTI reader's cap

// The image variable to read: `variable`, or the group's only one.
std::string choose_variable(const std::string& path, const std::string& group, const std::string& variable) {
  const std::vector<std::string> vars = ismrmrd_image_variables(path, group);
  auto list = [&] {
    std::string s;
    for (const auto& v : vars) s += (s.empty() ? "" : ", ") + v;
    return s.empty() ? std::string("none") : s;
  };
  if (variable.empty()) {
    if (vars.empty())
      fail(kExitFailure, "%s: group '%s' holds no image data (no image variable with header and data; acquisitions must be "
          "reconstructed to images with their geometry first, for example by Gadgetron; Debian's "
          "ismrmrd_recon_cartesian_2d writes images without geometry, which dpmt refuses)", path.c_str(), group.c_str());
    if (vars.size() > 1)
      fail(kExitFailure, "%s: group '%s' holds %zu image variables (%s); choose one with --ismrmrd-images", path.c_str(),
          group.c_str(), vars.size(), list().c_str());
    return vars[0];
  }
  if (std::find(vars.begin(), vars.end(), variable) == vars.end())
    fail(kExitFailure, "%s: group '%s' has no image variable '%s' (image variables: %s)", path.c_str(), group.c_str(),
        variable.c_str(), list().c_str());
  return variable;
}

// One image variable read with HDF5 directly, read-only: nothing about the input changes, and
// every dataset is checked against the others before anything is read (libismrmrd's reader
// opens files for writing and trusts the header's sizes).
class VariableReader {
 public:
  VariableReader(const std::string& path, const std::string& group, const std::string& variable)
      : path_(path), group_(group), var_(variable), where_("'" + group + "/" + variable + "'"),
        file_(open_read_only(path), H5Fclose),
        header_(-1, H5Dclose), data_(-1, H5Dclose) {
    if (file_ < 0) fail(kExitFailure, "%s: cannot open as an HDF5 file (read-only)", path.c_str());
    header_.id = open_dataset("header");
    data_.id = open_dataset("data");
  }

  // Ranks, counts, sizes, the memory cap and the chunks: the data's shape (images, channels,
  // z, y, x) is checked against the header before any pixel is read.
  void check_shapes() {
    hsize_t hdims[1] = {0};
    dims_of(header_, "header", 1, hdims);
    n_ = hdims[0];
    if (n_ == 0) fail(kExitFailure, "%s: image variable %s holds no images", path_.c_str(), where_.c_str());
    if (n_ > 65536)
      fail(kExitFailure, "%s: %s holds %" PRIu64 " images; at most 65536 are supported", path_.c_str(), where_.c_str(), n_);
    dims_of(data_, "data", 5, ddims_);
    if (ddims_[0] != n_)
      fail(kExitFailure, "%s: %s/data holds %" PRIu64 " images, its header %" PRIu64, path_.c_str(), where_.c_str(),
          uint64_t(ddims_[0]), n_);
    nx_ = ddims_[4], ny_ = ddims_[3];
    if (nx_ < kMinMatrix || ny_ < kMinMatrix || nx_ > DPMT_MAX_SLICE_SIZE || ny_ > DPMT_MAX_SLICE_SIZE)
      fail(kExitFailure, "%s: %s/data holds %" PRIu64 " x %" PRIu64 " pixels per image; each side must be in %d..%d",
          path_.c_str(), where_.c_str(), nx_, ny_, kMinMatrix, DPMT_MAX_SLICE_SIZE);
    if (ddims_[1] != 1 || ddims_[2] != 1)
      fail(kExitFailure, "%s: %s/data holds %" PRIu64 " channels x %" PRIu64 " planes per image; dpmt takes single-channel "
          "2-D images", path_.c_str(), where_.c_str(), uint64_t(ddims_[1]), uint64_t(ddims_[2]));
    if (n_ * nx_ * ny_ * sizeof(float) > kMaxPixelBytes)
      fail(kExitFailure, "%s: %s holds %" PRIu64 " images of %" PRIu64 " x %" PRIu64 " pixels, more than %" PRIu64
          " GiB as float; split the series", path_.c_str(), where_.c_str(), n_, nx_, ny_, kMaxPixelBytes >> 30);
    check_written();
  }

  std::vector<HeaderFields> read_headers() {
    std::vector<HeaderFields> heads(n_);
    const H5Id mt(header_memory_type(), H5Tclose);
    if (H5Dread(header_, mt, H5S_ALL, H5S_ALL, H5P_DEFAULT, heads.data()) < 0)
      fail(kExitFailure, "%s: %s/header is not an ISMRMRD ImageHeader (a field is missing or of another type)",
          path_.c_str(), where_.c_str());
    return heads;
  }

  // The data's element type: a number, or a complex pair (a compound of two numbers), read as
  // two floats by the file's member names.
  void read_element_type() {
    const H5Id ftype(H5Dget_type(data_), H5Tclose);
    const H5T_class_t fclass = H5Tget_class(ftype);
    complex_ = fclass == H5T_COMPOUND && H5Tget_nmembers(ftype) == 2;
    if (!(fclass == H5T_INTEGER || fclass == H5T_FLOAT || complex_))
      fail(kExitFailure, "%s: %s/data elements are neither numbers nor complex pairs", path_.c_str(), where_.c_str());
    if (!complex_) return;
    cx_type_.id = H5Tcreate(H5T_COMPOUND, 2 * sizeof(float));
    for (unsigned m = 0; m < 2; ++m) {
      char* name = H5Tget_member_name(ftype, m);
      const H5T_class_t mc = H5Tget_member_class(ftype, m);
      if (!name || !(mc == H5T_INTEGER || mc == H5T_FLOAT)) {
        if (name) H5free_memory(name);
        fail(kExitFailure, "%s: %s/data elements are compounds other than complex pairs", path_.c_str(), where_.c_str());
      }
      H5Tinsert(cx_type_, name, m * sizeof(float), H5T_NATIVE_FLOAT);
      H5free_memory(name);
    }
  }

  // Image i: its header checked against the data, its pixels (magnitude for complex data) and
  // its geometry.
  IsmrmrdImage read_image(uint32_t i, const HeaderFields& h) {
    check_header(i, h);
    IsmrmrdImage out;
    out.index = i;
    out.time_stamp = h.acquisition_time_stamp;
    out.nx = int(nx_);
    out.ny = int(ny_);
    out.data_type = type_name(h.data_type);
    for (int k = 0; k < 3; ++k) {
      out.fov_mm[k] = h.field_of_view[k];
      out.position[k] = h.position[k];
      out.read_dir[k] = h.read_dir[k];
      out.phase_dir[k] = h.phase_dir[k];
      out.slice_dir[k] = h.slice_dir[k];
    }
    read_pixels(i, &out.pixels);
    set_affine(&out);
    out.where = path_ + " image " + std::to_string(i) + " of " + where_;
    return out;
  }

  uint64_t images() const { return n_; }

 private:
  hid_t open_dataset(const char* name) {
    const std::string p = group_ + "/" + var_ + "/" + name;
    H5O_info_t info{};
    if (H5Oget_info_by_name(file_, p.c_str(), &info, H5P_DEFAULT) < 0 || info.type != H5O_TYPE_DATASET)
      fail(kExitFailure, "%s: %s/%s is not a dataset", path_.c_str(), where_.c_str(), name);
    const hid_t ds = H5Dopen2(file_, p.c_str(), H5P_DEFAULT);
    if (ds < 0) fail(kExitFailure, "%s: %s/%s cannot be opened", path_.c_str(), where_.c_str(), name);
    return ds;
  }

  void dims_of(hid_t ds, const char* name, int rank, hsize_t* dims) {
    const H5Id space(H5Dget_space(ds), H5Sclose);
    const int r = space < 0 ? -1 : H5Sget_simple_extent_ndims(space);
    if (r != rank)
      fail(kExitFailure, "%s: %s/%s has rank %d; ISMRMRD images store it with rank %d", path_.c_str(), where_.c_str(),
          name, r, rank);
    H5Sget_simple_extent_dims(space, dims, nullptr);
  }

  // Every chunk (or the contiguous block) written: else the missing images are fill values.
  void check_written() {
    const H5Id dcpl(H5Dget_create_plist(data_), H5Pclose);
    uint64_t expected = 1, have = 0;
    if (dcpl >= 0 && H5Pget_layout(dcpl) == H5D_CHUNKED) {
      hsize_t chunk[5] = {1, 1, 1, 1, 1};
      if (H5Pget_chunk(dcpl, 5, chunk) != 5)
        fail(kExitFailure, "%s: %s/data has an unreadable chunk layout", path_.c_str(), where_.c_str());
      for (int k = 0; k < 5; ++k) expected *= (ddims_[k] + chunk[k] - 1) / std::max<hsize_t>(chunk[k], 1);
      hsize_t got = 0;
      const H5Id all(H5Dget_space(data_), H5Sclose);  // HDF5 1.10 wants the dataspace, not H5S_ALL
      if (all < 0 || H5Sselect_all(all) < 0 || H5Dget_num_chunks(data_, all, &got) < 0) got = 0;
      have = got;
    } else {
      H5D_space_status_t status = H5D_SPACE_STATUS_ERROR;
      have = H5Dget_space_status(data_, &status) >= 0 && status == H5D_SPACE_STATUS_ALLOCATED ? 1 : 0;
    }
    if (have < expected)
      fail(kExitFailure, "%s: %s/data was not written in full (%" PRIu64 " of %" PRIu64 " HDF5 storage chunks exist): "
          "its images would be fill values", path_.c_str(), where_.c_str(), have, expected);
  }

  template <typename... A>
  [[noreturn]] void field(uint32_t i, const char* name, const char* fmt, A... args) {
    char what[512];
    std::snprintf(what, sizeof what, fmt, args...);
    fail(kExitFailure, "%s: image %u of %s: %s %s", path_.c_str(), i, where_.c_str(), name, what);
  }

  void check_header(uint32_t i, const HeaderFields& h) {
    if (h.matrix_size[2] != 1)
      field(i, "matrix_size", "is %u x %u x %u; dpmt tracks 2-D slices (matrix_size[2] = 1)", h.matrix_size[0],
            h.matrix_size[1], h.matrix_size[2]);
    if (h.matrix_size[0] != nx_ || h.matrix_size[1] != ny_)
      field(i, "matrix_size", "is %u x %u, but the data holds %" PRIu64 " x %" PRIu64 " pixels per image",
            h.matrix_size[0], h.matrix_size[1], nx_, ny_);
    if (h.channels != 1) field(i, "channels", "is %u; dpmt takes single-channel (combined) images", h.channels);
    const char* tn = type_name(h.data_type);
    if (!std::strcmp(tn, "unknown")) field(i, "data_type", "is %u, not an ISMRMRD image data type", h.data_type);
    const bool complex_type = h.data_type == ISMRMRD_CXFLOAT || h.data_type == ISMRMRD_CXDOUBLE;
    if (complex_type != complex_)
      field(i, "data_type", "is %s, but the data holds %s elements", tn, complex_ ? "complex" : "real");
  }

  void read_pixels(uint32_t i, std::vector<float>* pixels) {
    const size_t count = size_t(nx_) * size_t(ny_);
    pixels->resize(count);
    const H5Id file_space(H5Dget_space(data_), H5Sclose);
    const hsize_t one_count[5] = {1, 1, 1, ny_, nx_};
    const H5Id mem_space(H5Screate_simple(5, one_count, nullptr), H5Sclose);
    const hsize_t start[5] = {i, 0, 0, 0, 0};
    if (H5Sselect_hyperslab(file_space, H5S_SELECT_SET, start, nullptr, one_count, nullptr) < 0)
      field(i, "data", "%s", "cannot be selected");
    cx_.resize(complex_ ? 2 * count : 0);
    const herr_t st = complex_ ? H5Dread(data_, cx_type_, mem_space, file_space, H5P_DEFAULT, cx_.data())
                               : H5Dread(data_, H5T_NATIVE_FLOAT, mem_space, file_space, H5P_DEFAULT, pixels->data());
    if (st < 0) field(i, "data", "%s", "cannot be read (a damaged or truncated file)");
    if (complex_)
      for (size_t k = 0; k < count; ++k) (*pixels)[k] = float(std::hypot(double(cx_[2 * k]), double(cx_[2 * k + 1])));
  }

  // Voxel (x, y, 0) -> patient: the image centre at `position`.
  static void set_affine(IsmrmrdImage* out) {
    const double dx = double(out->fov_mm[0]) / out->nx, dy = double(out->fov_mm[1]) / out->ny, dz = out->fov_mm[2];
    for (int r = 0; r < 3; ++r) {
      out->affine[4 * r + 0] = dx * out->read_dir[r];
      out->affine[4 * r + 1] = dy * out->phase_dir[r];
      out->affine[4 * r + 2] = dz * out->slice_dir[r];
      out->affine[4 * r + 3] = double(out->position[r]) - 0.5 * (out->nx - 1) * dx * out->read_dir[r] -
                               0.5 * (out->ny - 1) * dy * out->phase_dir[r];
    }
    out->affine[15] = 1.0;
  }

  std::string path_, group_, var_, where_;
  H5Id file_, header_, data_;
  H5Id cx_type_{-1, H5Tclose};
  hsize_t ddims_[5] = {0, 0, 0, 0, 0};  // images, channels, z, y, x
  uint64_t n_ = 0, nx_ = 0, ny_ = 0;
  bool complex_ = false;
  std::vector<float> cx_;
};

}  // namespace

IsmrmrdSeries read_ismrmrd(const std::string& path, const std::string& group, const std::string& variable) {
  IsmrmrdSeries series;
  series.group = group;
  series.variable = choose_variable(path, group, variable);
  Quiet quiet;
  VariableReader reader(path, group, series.variable);
  reader.check_shapes();
  const std::vector<HeaderFields> heads = reader.read_headers();
  reader.read_element_type();
  for (uint32_t i = 0; i < reader.images(); ++i) series.images.push_back(reader.read_image(i, heads[i]));
  return series;
}

void check_geometry(const IsmrmrdImage& im) {
  auto field = [&](const char* name, const char* fmt, auto... args) {
    char what[512];
    std::snprintf(what, sizeof what, fmt, args...);
    fail(kExitFailure, "%s: %s %s", im.where.c_str(), name, what);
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
      field(names[k], "is (%g, %g, %g), not a unit vector (the image has no usable geometry; Debian's "
            "ismrmrd_recon_cartesian_2d writes none: reconstruct with one that keeps the acquisition's geometry)", double(v[0]),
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
