// SPDX-License-Identifier: Apache-2.0
// libFuzzer target: dpmt's ISMRMRD reader (the one `dpmt track` uses for .h5 input), on files
// whose *structure* comes from the input. The input does not become the file's bytes: it
// chooses what an ISMRMRD image variable holds (the header's rank, count, fields and their
// types and values; the data's rank, dimensions, element type, layout, which chunks are
// written, or a group in its place), and HDF5 itself writes that file. So the fuzzer explores
// what dpmt checks (every dataset against the others, before a pixel is read), not HDF5's own
// parser, which a byte-level fuzzer would mostly exercise. A clear dpmt::cli::Error is the
// expected outcome for most inputs; a crash, sanitizer report, leak, hang or runaway
// allocation is a finding, and so is an HDF5 object the reader leaves open.
#include <fuzzer/FuzzedDataProvider.h>
#include <hdf5.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "cli/ismrmrd_stack.h"

namespace {

// DPMT_FUZZ_VERBOSE=1: each input's outcome on stderr (to replay an artifact, or to see how
// far the generated files get).
bool verbose() {
  static const bool v = std::getenv("DPMT_FUZZ_VERBOSE") != nullptr;
  return v;
}

// The file, one per fuzzing process (TMPDIR, else /tmp).
const std::string& file_path() {
  static const std::string path = [] {
    const char* dir = std::getenv("TMPDIR");
    return std::string(dir && *dir ? dir : "/tmp") + "/dpmt_fuzz_ismrmrd_" + std::to_string(getpid()) + ".h5";
  }();
  return path;
}

// A member of the header's compound: the ImageHeader fields the reader asks for by name, and
// image_series_index, by which it tells an image variable's header from an acquisition's.
struct Member {
  const char* name;
  bool integer;  // an unsigned integer (else float32) in ISMRMRD's layout
  int count;     // array length (1: a scalar member)
  bool wide = false;  // uint32 (else uint16)
};
const Member kMembers[] = {{"data_type", true, 1},  {"matrix_size", true, 3}, {"field_of_view", false, 3},
                           {"channels", true, 1},   {"position", false, 3},   {"read_dir", false, 3},
                           {"phase_dir", false, 3}, {"slice_dir", false, 3},  {"acquisition_time_stamp", true, 1, true},
                           {"image_series_index", true, 1}, {"attribute_string_len", true, 1, true}};

hid_t base_type(FuzzedDataProvider& in, const Member& m) {
  switch (in.ConsumeIntegralInRange(0, 15)) {  // mostly the right type
    case 0: return H5T_NATIVE_DOUBLE;
    case 1: return H5T_NATIVE_INT32;
    case 2: return H5T_NATIVE_UINT8;
    default: return m.integer ? (m.wide ? H5T_NATIVE_UINT32 : H5T_NATIVE_UINT16) : H5T_NATIVE_FLOAT;
  }
}

// A value for one element of a member: a plausible one (so that images get past the first
// checks) or anything the input gives, NaN and infinities included.
// What the file is meant to hold when nothing is bent: images of nx x ny pixels.
// The attacks of issue 23 on libismrmrd's reader, each a shape the input's first byte can force
// (modulo the count; the seed corpus holds one input per shape, fuzz/make_corpus.py), then
// bent further by the rest of the input like any other file.
enum Shape : int {
  kFree = 0,           // whatever the input chooses
  kMatrixSmaller,      // the header's matrix smaller than the data
  kMatrixLarger,       // ... larger than the data
  kHeaderRank2,        // the header dataset of rank 2
  kScalarHeader,       // a scalar header
  kDataGroup,          // a group where the data should be
  kAttributes,         // an attributes dataset of rank 2 and attribute_string_len 2^32 - 1
  kUnwrittenChunks,    // chunked data claiming 8 images of 8192 x 8192, never written
  kManyTinyImages,     // 65,536 images of 1 x 1
  kShapes
};

struct Plan {
  Shape shape = kFree;
  hsize_t images = 1;
  int nx = 8, ny = 8;          // the data's
  int header_nx = 8, header_ny = 8;  // what the header claims
};

double member_value(FuzzedDataProvider& in, const Member& m, int k, int image, const Plan& plan) {
  if (in.ConsumeIntegralInRange(0, 31) == 0) return in.ConsumeFloatingPoint<double>();  // now and then
  const std::string n = m.name;
  if (n == "data_type") return 5;  // ISMRMRD_FLOAT
  if (n == "matrix_size") return k == 0 ? plan.header_nx : k == 1 ? plan.header_ny : 1;
  if (n == "field_of_view") return k < 2 ? 40.0 : 5.0;
  if (n == "channels") return 1;
  if (n == "position") return k == 1 ? 5.0 * image : 0.0;
  if (n == "read_dir") return k == 0;
  if (n == "phase_dir") return k == 2;
  if (n == "slice_dir") return k == 1;
  if (n == "attribute_string_len") return plan.shape == kAttributes ? 4294967295.0 : 0.0;
  return 1000 + 600 * image;  // the time stamp (0 means missing)
}

void write_header(FuzzedDataProvider& in, hid_t var, const Plan& plan) {
  const hsize_t images = plan.images;
  std::vector<hid_t> types;
  std::vector<size_t> offsets;
  std::vector<const Member*> members;
  size_t size = 0;
  for (const Member& m : kMembers) {
    if (in.ConsumeIntegralInRange(0, 31) == 0) continue;  // now and then a member is missing
    const hid_t base = base_type(in, m);
    hsize_t n = hsize_t(m.count);
    const hid_t t = m.count > 1 ? H5Tarray_create2(base, 1, &n) : H5Tcopy(base);
    types.push_back(t);
    offsets.push_back(size);
    members.push_back(&m);
    size += H5Tget_size(t);
  }
  if (members.empty()) return;  // no header dataset at all
  const hid_t compound = H5Tcreate(H5T_COMPOUND, size);
  for (size_t i = 0; i < members.size(); ++i) H5Tinsert(compound, members[i]->name, offsets[i], types[i]);
  // rank 1 (ISMRMRD's), now and then a scalar or rank 2
  const int pick = in.ConsumeIntegralInRange(0, 15);
  const int rank = plan.shape == kScalarHeader ? 0 : plan.shape == kHeaderRank2 ? 2 : pick == 0 ? 0 : pick == 1 ? 2 : 1;
  hsize_t dims[2] = {images, 1};
  const hid_t space = rank == 0 ? H5Screate(H5S_SCALAR) : H5Screate_simple(rank, dims, nullptr);
  const hsize_t records = rank == 0 ? 1 : images;
  std::vector<unsigned char> buf(size * records, 0);
  // The first kDrawn records from the input, the others copies of them (a series of 70,000
  // images costs one memcpy each, not the input's bytes and HDF5's conversions).
  constexpr hsize_t kDrawn = 16;
  for (hsize_t r = 0; r < std::min(records, kDrawn); ++r)
    for (size_t i = 0; i < members.size(); ++i) {
      const hid_t base = H5Tget_class(types[i]) == H5T_ARRAY ? H5Tget_super(types[i]) : H5Tcopy(types[i]);
      const size_t width = H5Tget_size(base);
      for (int k = 0; k < members[i]->count; ++k) {
        const double v = member_value(in, *members[i], k, int(r), plan);
        // the value converted to the member's type by HDF5 (out of range or NaN: its rules)
        unsigned char cell[8] = {};
        std::memcpy(cell, &v, sizeof v);
        H5Tconvert(H5T_NATIVE_DOUBLE, base, 1, cell, nullptr, H5P_DEFAULT);
        std::memcpy(&buf[r * size + offsets[i] + size_t(k) * width], cell, width);
      }
      H5Tclose(base);
    }
  for (hsize_t r = kDrawn; r < records; ++r) std::memcpy(&buf[r * size], &buf[(r % kDrawn) * size], size);
  const hid_t ds = H5Dcreate2(var, "header", compound, space, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
  if (ds >= 0) {
    H5Dwrite(ds, compound, H5S_ALL, H5S_ALL, H5P_DEFAULT, buf.data());
    H5Dclose(ds);
  }
  H5Sclose(space);
  H5Tclose(compound);
  for (hid_t t : types) H5Tclose(t);
}

// The data's element type: float mostly, other numbers, a complex pair, or compounds that are not.
hid_t element_type(FuzzedDataProvider& in) {
  const int kind = in.ConsumeIntegralInRange(0, 11);
  if (kind < 6) return H5Tcopy(H5T_NATIVE_FLOAT);
  if (kind == 6) return H5Tcopy(H5T_NATIVE_INT16);
  if (kind == 7) return H5Tcopy(H5T_NATIVE_DOUBLE);
  const int members = kind == 8 || kind == 9 ? 2 : kind == 10 ? 3 : 1;
  const hid_t member = kind == 9 ? H5T_NATIVE_INT32 : H5T_NATIVE_FLOAT;
  const hid_t t = H5Tcreate(H5T_COMPOUND, size_t(members) * 4);
  const char* names[] = {"real", "imag", "extra"};
  for (int m = 0; m < members; ++m) H5Tinsert(t, names[m], size_t(m) * 4, member);
  return t;
}

void write_data(FuzzedDataProvider& in, hid_t var, const Plan& plan) {
  const hsize_t images = plan.images;
  if (in.ConsumeIntegralInRange(0, 31) == 0 || plan.shape == kDataGroup) {  // a group where the data should be
    if (verbose()) std::fprintf(stderr, "fuzz_ismrmrd: data as a group\n");
    const hid_t g = H5Gcreate2(var, "data", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    if (g >= 0) H5Gclose(g);
    return;
  }
  const int rank = in.ConsumeIntegralInRange(0, 15) == 0 ? in.ConsumeIntegralInRange(0, 6) : 5;
  hsize_t dims[6] = {images, 1, 1, hsize_t(plan.ny), hsize_t(plan.nx), 1};
  if (rank == 5) {  // now and then one dimension bent
    switch (in.ConsumeIntegralInRange(0, 15)) {
      case 0: dims[0] = in.ConsumeIntegralInRange<hsize_t>(0, images + 2); break;
      case 1: dims[1] = in.ConsumeIntegralInRange<hsize_t>(0, 3); break;
      case 2: dims[2] = in.ConsumeIntegralInRange<hsize_t>(0, 3); break;
      case 3: dims[3] = in.ConsumeIntegralInRange<hsize_t>(0, 40); break;
      case 4: dims[4] = in.ConsumeIntegralInRange<hsize_t>(0, 40); break;
      case 5: dims[3] = in.ConsumeIntegralInRange<hsize_t>(1, 20000); break;  // claimed, mostly not written
      default: break;
    }
  } else {
    for (int k = 0; k < rank; ++k) dims[k] = in.ConsumeIntegralInRange<hsize_t>(0, 8);
  }
  hsize_t elements = 1;
  for (int k = 0; k < rank; ++k) elements *= dims[k];
  const hid_t type = element_type(in);
  const hid_t space = rank == 0 ? H5Screate(H5S_SCALAR) : H5Screate_simple(rank, dims, nullptr);
  const hid_t dcpl = H5Pcreate(H5P_DATASET_CREATE);
  int layout = in.ConsumeIntegralInRange(0, 3);  // 0: contiguous; else chunked (one image per chunk)
  if (plan.shape == kUnwrittenChunks) layout = 1;
  bool chunked = false;
  if (layout > 0 && rank > 0 && elements > 0) {
    hsize_t chunk[6];
    for (int k = 0; k < rank; ++k) chunk[k] = std::max<hsize_t>(1, k == 0 ? 1 : dims[k]);
    chunked = H5Pset_chunk(dcpl, rank, chunk) >= 0;
  }
  const hid_t ds = H5Dcreate2(var, "data", type, space, H5P_DEFAULT, dcpl, H5P_DEFAULT);
  if (ds < 0 && verbose())
    std::fprintf(stderr, "fuzz_ismrmrd: HDF5 did not create the data (rank %d, %llu x %llu, chunked %d)\n", rank,
                 (unsigned long long)dims[3], (unsigned long long)dims[4], int(chunked));
  // Writes what is small enough to hold: everything, or (chunked) the first images only, or nothing.
  const int written = plan.shape == kUnwrittenChunks ? 0 : in.ConsumeIntegralInRange(0, 7);
  if (ds >= 0 && elements > 0 && elements <= (1u << 20) && written > 0) {
    std::vector<unsigned char> bytes(size_t(elements) * H5Tget_size(type));
    const size_t given = in.ConsumeData(bytes.data(), std::min(bytes.size(), in.remaining_bytes() / 2));
    for (size_t i = given; i < bytes.size(); ++i) bytes[i] = uint8_t(i * 131u);  // the rest: a pattern
    if (chunked && written == 1 && rank > 0 && dims[0] > 1) {  // only image 0
      hsize_t start[6] = {0}, count[6];
      for (int k = 0; k < rank; ++k) count[k] = k == 0 ? 1 : dims[k];
      const hid_t mem = H5Screate_simple(rank, count, nullptr);
      H5Sselect_hyperslab(space, H5S_SELECT_SET, start, nullptr, count, nullptr);
      H5Dwrite(ds, type, mem, space, H5P_DEFAULT, bytes.data());
      H5Sclose(mem);
    } else {
      H5Dwrite(ds, type, H5S_ALL, H5S_ALL, H5P_DEFAULT, bytes.data());
    }
  }
  if (ds >= 0) H5Dclose(ds);
  H5Pclose(dcpl);
  H5Sclose(space);
  H5Tclose(type);
}

// kAttributes: ISMRMRD's attribute strings as a dataset of the wrong rank, and a header claiming
// 2^32 - 1 bytes of them (dpmt never reads them).
void write_attributes(hid_t var) {
  const hid_t str = H5Tcopy(H5T_C_S1);
  H5Tset_size(str, H5T_VARIABLE);
  hsize_t dims[2] = {2, 2};
  const hid_t space = H5Screate_simple(2, dims, nullptr);
  const hid_t ds = H5Dcreate2(var, "attributes", str, space, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
  const char* text[4] = {"<ismrmrdMeta>", "</ismrmrdMeta>", "x", "y"};
  if (ds >= 0) {
    H5Dwrite(ds, str, H5S_ALL, H5S_ALL, H5P_DEFAULT, text);
    H5Dclose(ds);
  }
  H5Sclose(space);
  H5Tclose(str);
}

// The plan of one image variable: the input's choices, then the forced shape's.
Plan make_plan(FuzzedDataProvider& in, Shape shape) {
  Plan plan;
  plan.shape = shape;
  plan.images = in.ConsumeIntegralInRange(0, 15) == 0 ? in.ConsumeIntegralInRange<hsize_t>(0, 70000)
                                                      : in.ConsumeIntegralInRange<hsize_t>(1, 4);
  plan.nx = in.ConsumeIntegralInRange(1, 24);
  plan.ny = in.ConsumeIntegralInRange(1, 24);
  if (shape == kUnwrittenChunks) plan.images = 8, plan.nx = plan.ny = 8192;
  if (shape == kManyTinyImages) plan.images = 65536, plan.nx = plan.ny = 1;
  plan.header_nx = plan.nx, plan.header_ny = plan.ny;
  if (shape == kMatrixSmaller) plan.header_nx = std::max(1, plan.nx - 3), plan.header_ny = std::max(1, plan.ny / 2);
  if (shape == kMatrixLarger) plan.header_nx = plan.nx + 5, plan.header_ny = plan.ny + 7;
  return plan;
}

// Builds the file; false when HDF5 could not create it.
bool build_file(FuzzedDataProvider& in, Shape shape) {
  const hid_t file = H5Fcreate(file_path().c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT);
  if (file < 0) return false;
  const hid_t group = H5Gcreate2(file, "dataset", H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
  const int variables = in.ConsumeIntegralInRange(0, 15) == 0 ? in.ConsumeIntegralInRange(0, 2) : 1;
  for (int v = 0; v < variables && group >= 0; ++v) {
    const std::string name = "image_" + std::to_string(v);
    const hid_t var = H5Gcreate2(group, name.c_str(), H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT);
    if (var < 0) continue;
    const Plan plan = make_plan(in, shape);
    write_header(in, var, plan);
    write_data(in, var, plan);
    if (shape == kAttributes) write_attributes(var);
    H5Gclose(var);
  }
  if (group >= 0) H5Gclose(group);
  H5Fclose(file);
  return true;
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr);  // HDF5's own error stack printing: noise here
  std::atexit([] { unlink(file_path().c_str()); });
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const Shape shape = size > 0 ? Shape(data[0] % kShapes) : kFree;
  FuzzedDataProvider in(size > 0 ? data + 1 : data, size > 0 ? size - 1 : 0);
  const bool by_name = in.ConsumeBool();
  if (!build_file(in, shape)) return 0;
  try {
    const dpmt::cli::IsmrmrdSeries s = dpmt::cli::read_ismrmrd(file_path(), "dataset", by_name ? "image_0" : "");
    volatile float sum = 0.f;  // touch the result as the tracker does
    for (const dpmt::cli::IsmrmrdImage& im : s.images) {
      dpmt::cli::check_geometry(im);
      for (float v : im.pixels) sum = sum + v;
    }
    (void)sum;
    if (verbose()) std::fprintf(stderr, "fuzz_ismrmrd: read %zu images\n", s.images.size());
  } catch (const dpmt::cli::Error& e) {
    if (verbose()) std::fprintf(stderr, "fuzz_ismrmrd: refused: %s\n", e.message.c_str());
  }
  // The reader must close everything it opened, on every path: a leaked HDF5 object keeps the
  // file open in a long-running host (LeakSanitizer cannot see it: HDF5 frees all at exit).
  const ssize_t open_objects = H5Fget_obj_count(H5F_OBJ_ALL, H5F_OBJ_ALL);
  if (open_objects != 0) {
    std::fprintf(stderr, "fuzz_ismrmrd: %zd HDF5 objects left open after the read\n", open_objects);
    std::abort();
  }
  return 0;
}
