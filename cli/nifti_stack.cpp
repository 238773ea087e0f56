// SPDX-License-Identifier: Apache-2.0
// NIfTI / ANALYZE stack reader (see nifti_stack.h). The header layouts, byte swapping and the
// header-to-image conversion are libnifti's (nifti1.h, nifti2.h, nifti2_io.h); inflating is
// zlib's. dpmt's own part is the rules: which values are refused, checked against which sizes,
// before which allocation.
#include "cli/nifti_stack.h"

#include "cli/byte_stream.h"

#include <algorithm>
#include <cerrno>
#include <cinttypes>
#include <cmath>
#include <cstdarg>
#include <cstdio>
#include <cstring>
#include <memory>

#include <sys/stat.h>
#include <zlib.h>

#include <nifti2_io.h>

namespace dpmt::cli {
namespace {

// ------------------------------------------------------------------ header
// The fields dpmt uses, from either header version, in CPU byte order.
struct Header {
  int version = 1;     // 1 or 2 (ANALYZE reads as version 1 without magic)
  bool analyze = false;
  bool one_file = true;  // n+1 / n+2: data in the same file
  bool swapped = false;  // stored in the other byte order (header and voxels)
  size_t header_bytes = 348;
  int64_t dim[8] = {};
  double pixdim[8] = {};
  int datatype = 0, bitpix = 0;
  double vox_offset = 0;
  double scl_slope = 0, scl_inter = 0;
  int xyzt_units = 0, slice_code = 0, dim_info = 0;
  int64_t slice_start = 0, slice_end = 0;
  double slice_duration = 0;
  nifti_1_header h1;
  nifti_2_header h2;
};

int32_t swap32(int32_t v) {
  uint32_t u = uint32_t(v);
  u = (u >> 24) | ((u >> 8) & 0xff00u) | ((u << 8) & 0xff0000u) | (u << 24);
  return int32_t(u);
}

Header read_header(Input& in, const std::string& name) {
  Header h;
  uint8_t first[4];
  if (in.read(first, 4) < 4) fail(kExitFailure, "%s is not a NIfTI file (%" PRIu64 " bytes; a header has 348)", name.c_str(), in.consumed());
  int32_t size;
  std::memcpy(&size, first, 4);
  bool swap = false;
  if (size != 348 && size != 540 && (swap32(size) == 348 || swap32(size) == 540)) {
    swap = true;
    size = swap32(size);
  }
  h.swapped = swap;
  if (size != 348 && size != 540)
    fail(kExitFailure, "%s is not a NIfTI or ANALYZE file (its first 4 bytes are not sizeof_hdr 348 or 540)", name.c_str());
  h.header_bytes = size_t(size);
  uint8_t bytes[540];
  std::memcpy(bytes, first, 4);
  if (in.read(bytes + 4, h.header_bytes - 4) < h.header_bytes - 4)
    fail(kExitFailure, "%s is truncated inside its %zu-byte header", name.c_str(), h.header_bytes);
  if (size == 348) {
    std::memcpy(&h.h1, bytes, sizeof h.h1);
    if (swap) nifti_swap_as_nifti1(&h.h1);
    const nifti_1_header& r = h.h1;
    const int magic = NIFTI_VERSION(r);
    if (magic == 0) {
      h.analyze = true;
      h.one_file = false;
    } else if (magic != 1) {
      fail(kExitFailure, "%s has the NIfTI magic '%.3s', which is not NIfTI-1 (sizeof_hdr 348)", name.c_str(), r.magic);
    } else {
      h.one_file = NIFTI_ONEFILE(r);
    }
    for (int i = 0; i < 8; ++i) h.dim[i] = r.dim[i], h.pixdim[i] = r.pixdim[i];
    h.datatype = r.datatype;
    h.bitpix = r.bitpix;
    h.vox_offset = r.vox_offset;
    h.scl_slope = h.analyze ? 0.0 : r.scl_slope;  // ANALYZE has no scaling fields there
    h.scl_inter = h.analyze ? 0.0 : r.scl_inter;
    h.xyzt_units = h.analyze ? NIFTI_UNITS_MM : r.xyzt_units;
    h.slice_code = h.analyze ? 0 : r.slice_code;
    h.slice_start = h.analyze ? 0 : r.slice_start;
    h.slice_end = h.analyze ? 0 : r.slice_end;
    h.dim_info = h.analyze ? 0 : r.dim_info;
    h.slice_duration = h.analyze ? 0.0 : r.slice_duration;
  } else {
    std::memcpy(&h.h2, bytes, sizeof h.h2);
    if (swap) nifti_swap_as_nifti2(&h.h2);
    const nifti_2_header& r = h.h2;
    static const char kTail[4] = {'\r', '\n', '\032', '\n'};
    if (!(r.magic[0] == 'n' && (r.magic[1] == '+' || r.magic[1] == 'i') && r.magic[2] == '2' && r.magic[3] == 0 &&
          std::memcmp(r.magic + 4, kTail, 4) == 0))
      fail(kExitFailure, "%s has sizeof_hdr 540 but not the NIfTI-2 magic", name.c_str());
    h.version = 2;
    h.one_file = r.magic[1] == '+';
    for (int i = 0; i < 8; ++i) h.dim[i] = r.dim[i], h.pixdim[i] = r.pixdim[i];
    h.datatype = r.datatype;
    h.bitpix = r.bitpix;
    h.vox_offset = double(r.vox_offset);
    h.scl_slope = r.scl_slope;
    h.scl_inter = r.scl_inter;
    h.xyzt_units = r.xyzt_units;
    h.slice_code = r.slice_code;
    h.slice_start = r.slice_start;
    h.slice_end = r.slice_end;
    h.dim_info = r.dim_info;
    h.slice_duration = r.slice_duration;
  }
  return h;
}

int datatype_bits(int dt) {
  switch (dt) {
    case DT_UINT8: case DT_INT8: return 8;
    case DT_INT16: case DT_UINT16: return 16;
    case DT_INT32: case DT_UINT32: case DT_FLOAT32: return 32;
    case DT_INT64: case DT_UINT64: case DT_FLOAT64: return 64;
    default: return 0;
  }
}

double unit_scale_to_mm(int space_units) {
  switch (space_units) {
    case NIFTI_UNITS_METER: return 1000.0;
    case NIFTI_UNITS_MICRON: return 0.001;
    default: return 1.0;  // NIFTI_UNITS_MM, or 0 (unknown): millimetres
  }
}

struct Geometry {
  int64_t nx, ny, nz;
  uint64_t voxel_bytes;
  uint64_t data_offset;
};

// The rules. Everything here is checked before any allocation that the header sizes.
Geometry check_header(const Header& h, const std::string& name) {
  const int64_t nd = h.dim[0];
  if (nd < 1 || nd > 7)
    fail(kExitFailure, "%s: dim[0] = %" PRId64 " is not a number of dimensions (1..7); the header is corrupt", name.c_str(), nd);
  std::string dims;
  for (int64_t i = 1; i <= nd; ++i) dims += (i > 1 ? " x " : "") + std::to_string(h.dim[i]);
  for (int64_t i = 1; i <= nd; ++i)
    if (h.dim[i] < 1) fail(kExitFailure, "%s: dim[%" PRId64 "] = %" PRId64 " (dimensions %s); every dimension must be at least 1",
                          name.c_str(), i, h.dim[i], dims.c_str());
  if (nd < 3) fail(kExitFailure, "%s is %" PRId64 "D (%s); expected a 3D stack of slices (a x b x slice)", name.c_str(), nd, dims.c_str());
  for (int64_t i = 4; i <= nd; ++i)
    if (h.dim[i] != 1) {
      if (i == 4)
        fail(kExitFailure, "%s is 4D (%s) with %" PRId64 " volumes; expected a 3D stack of slices (a 4D image must have "
            "a single volume)", name.c_str(), dims.c_str(), h.dim[4]);
      fail(kExitFailure, "%s is %" PRId64 "D (%s); expected a 3D stack of slices (a x b x slice)", name.c_str(), nd, dims.c_str());
    }
  const int64_t nx = h.dim[1], ny = h.dim[2], nz = h.dim[3];
  if (nx > StackLimits::kMaxInPlane || ny > StackLimits::kMaxInPlane)
    fail(kExitFailure, "%s: slices are %" PRId64 " x %" PRId64 " pixels; at most %" PRId64 " x %" PRId64 " are supported",
        name.c_str(), nx, ny, StackLimits::kMaxInPlane, StackLimits::kMaxInPlane);
  if (nz > StackLimits::kMaxSlices)
    fail(kExitFailure, "%s has %" PRId64 " slices; at most %" PRId64 " are supported", name.c_str(), nz, StackLimits::kMaxSlices);
  const int bits = datatype_bits(h.datatype);
  if (!bits)
    fail(kExitFailure, "%s has datatype %d (%s), which cannot be read as real-valued pixels (supported: integers of 8-64 "
        "bits, FLOAT32, FLOAT64)", name.c_str(), h.datatype, nifti_datatype_string(h.datatype));
  if (h.bitpix != bits)
    fail(kExitFailure, "%s: bitpix %d does not match datatype %s (%d bits); the header is corrupt", name.c_str(), h.bitpix,
        nifti_datatype_string(h.datatype), bits);
  // Sizes fit: nx, ny <= 2^13, nz <= 2^16, 8 bytes: at most 2^45.
  const uint64_t voxel_bytes = uint64_t(nx) * uint64_t(ny) * uint64_t(nz) * uint64_t(bits / 8);
  if (voxel_bytes > StackLimits::kMaxVoxelBytes)
    fail(kExitFailure, "%s: %s voxels of %d bits are %.1f GiB; at most %.0f GiB are supported", name.c_str(), dims.c_str(), bits,
        double(voxel_bytes) / double(1 << 30), double(StackLimits::kMaxVoxelBytes) / double(1 << 30));
  const int space = h.xyzt_units & 0x07;
  if (space != 0 && space != NIFTI_UNITS_METER && space != NIFTI_UNITS_MM && space != NIFTI_UNITS_MICRON)
    fail(kExitFailure, "%s: xyzt_units %d names no spatial unit (m, mm or um)", name.c_str(), h.xyzt_units);
  const double to_mm = unit_scale_to_mm(space);
  for (int i = 1; i <= 2; ++i) {
    const double d = h.pixdim[i] * to_mm;
    if (!(std::isfinite(h.pixdim[i]) && h.pixdim[i] > 0 && d >= 1e-3 && d < 1000))
      fail(kExitFailure, "%s: pixdim[%d] = %g (%g mm) is not a pixel size in [0.001, 1000) mm; the header is corrupt",
          name.c_str(), i, h.pixdim[i], d);
  }
  if (!std::isfinite(h.pixdim[3]))
    fail(kExitFailure, "%s: pixdim[3] (the slice spacing) is %g; the header is corrupt", name.c_str(), h.pixdim[3]);
  if (!std::isfinite(h.scl_slope))
    fail(kExitFailure, "%s: scl_slope is %g; a scale factor must be finite (0 means none)", name.c_str(), h.scl_slope);
  if (h.scl_slope != 0 && !std::isfinite(h.scl_inter))
    fail(kExitFailure, "%s: scl_inter is %g; a scale offset must be finite", name.c_str(), h.scl_inter);
  if (!(std::isfinite(h.vox_offset) && h.vox_offset >= 0 && h.vox_offset == std::floor(h.vox_offset) &&
        h.vox_offset < 1e15))
    fail(kExitFailure, "%s: vox_offset %g is not a byte offset", name.c_str(), h.vox_offset);
  const uint64_t off = uint64_t(h.vox_offset);
  if (h.one_file && off < h.header_bytes + 4)
    fail(kExitFailure, "%s: vox_offset %" PRIu64 " lies inside the header (a single-file NIfTI-%d image starts at %zu or later)",
        name.c_str(), off, h.version, h.header_bytes + 4);
  return Geometry{nx, ny, nz, voxel_bytes, off};
}

// libnifti's own reading of the same header must agree with the raw fields: any repair it
// would make is an error here, never a silent change.
// Returns the voxel-to-world affine (mm, row-major) in `affine` and where it came from.
void compare_with_libnifti(const Header& h, const std::string& name, double affine[16], std::string* source) {
  nifti_image* nim = h.version == 2 ? nifti_convert_n2hdr2nim(h.h2, nullptr) : nifti_convert_n1hdr2nim(h.h1, nullptr);
  if (!nim) fail(kExitFailure, "%s: libnifti cannot interpret the header", name.c_str());
  std::unique_ptr<nifti_image, void (*)(nifti_image*)> guard(nim, nifti_image_free);
  for (int i = 0; i <= 3; ++i)
    if (nim->dim[i] != h.dim[i])
      fail(kExitFailure, "%s: libnifti reads dim[%d] as %" PRId64 " where the header has %" PRId64 "; refusing the repaired value",
          name.c_str(), i, int64_t(nim->dim[i]), h.dim[i]);
  for (int i = 1; i <= 3; ++i)
    if (double(nim->pixdim[i]) != double(float(h.pixdim[i])) && double(nim->pixdim[i]) != h.pixdim[i])
      fail(kExitFailure, "%s: libnifti reads pixdim[%d] as %g where the header has %g; refusing the repaired value", name.c_str(), i,
          double(nim->pixdim[i]), h.pixdim[i]);
  if (nim->datatype != h.datatype)
    fail(kExitFailure, "%s: libnifti reads datatype %d where the header has %d", name.c_str(), nim->datatype, h.datatype);
  if (h.one_file && double(nim->iname_offset) != h.vox_offset)
    fail(kExitFailure, "%s: libnifti reads vox_offset as %" PRId64 " where the header has %g; refusing the repaired value",
        name.c_str(), int64_t(nim->iname_offset), h.vox_offset);
  // The orientation: sform when its code is set, else qform, else the pixel sizes alone
  // (libnifti's "method 1", which is also what it gives an ANALYZE header).
  const bool sform = !h.analyze && nim->sform_code > 0;
  const bool qform = !h.analyze && !sform && nim->qform_code > 0;
  const nifti_dmat44& A = sform ? nim->sto_xyz : nim->qto_xyz;
  const double to_mm = unit_scale_to_mm(h.xyzt_units & 0x07);
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) affine[4 * r + c] = r < 3 ? A.m[r][c] * to_mm : A.m[r][c];
  if (!sform && !qform) {
    for (int e = 0; e < 16; ++e) affine[e] = 0.0;
    for (int i = 0; i < 3; ++i) affine[5 * i] = std::fabs(h.pixdim[i + 1]) * to_mm;
    affine[15] = 1.0;
  }
  *source = sform ? "sform" : qform ? "qform" : "pixdim";
  for (int e = 0; e < 16; ++e)
    if (!std::isfinite(affine[e]))
      fail(kExitFailure, "%s: the %s affine has a non-finite entry (row %d, column %d); the header is corrupt", name.c_str(),
          source->c_str(), e / 4, e % 4);
}

template <typename T>
void convert(const uint8_t* src, int64_t n, bool swap, const Header& h, float* dst, const std::string& name) {
  const bool scale = h.scl_slope != 0.0;
  for (int64_t i = 0; i < n; ++i) {
    T v;
    std::memcpy(&v, src + size_t(i) * sizeof(T), sizeof(T));
    if (swap && sizeof(T) > 1) {
      uint8_t b[sizeof(T)];
      std::memcpy(b, &v, sizeof(T));
      std::reverse(b, b + sizeof(T));
      std::memcpy(&v, b, sizeof(T));
    }
    const double x = double(v);
    const double y = scale ? x * h.scl_slope + h.scl_inter : x;
    // (float(y) of a finite y beyond float's range would be undefined: checked first)
    if (std::isfinite(x) && !(std::fabs(y) <= 3.4028234663852886e38))
      fail(kExitFailure, "%s: voxel %" PRId64 " (stored value %g) scaled by scl_slope %g and scl_inter %g is %g, beyond the range "
          "of float", name.c_str(), i, x, h.scl_slope, h.scl_inter, y);
    dst[i] = float(y);  // in range, or a non-finite stored value (left for the engine to report)
  }
}

// The .img beside a two-file image's .hdr: X.hdr -> X.img, X.hdr.gz -> X.img.gz (or X.img).
std::string image_file_of(const Header& h, const std::string& header_path, const std::string& name) {
  std::string base = header_path;
  std::string suffix;
  for (const char* s : {".hdr.gz", ".HDR.gz", ".hdr", ".HDR"}) {
    const size_t n = std::strlen(s);
    if (base.size() > n && base.compare(base.size() - n, n, s) == 0) {
      suffix = s;
      base.resize(base.size() - n);
      break;
    }
  }
  if (suffix.empty())
    fail(kExitFailure, "%s: a two-file image (%s) must be named by its .hdr file", name.c_str(),
        h.analyze ? "ANALYZE 7.5" : "NIfTI 'ni' magic");
  struct stat sb;
  for (const char* s : {".img", ".img.gz", ".IMG"})
    if (::stat((base + s).c_str(), &sb) == 0 && S_ISREG(sb.st_mode)) return base + s;
  fail(kExitFailure, "%s: the image data file %s.img is missing", name.c_str(), base.c_str());
}

// The voxel bytes from `data` (named data_name; data_raw_size bytes stored, gzipped or not),
// checked against the header's size before the allocation and read in pieces, so that a stream
// that ends early is found before the whole declared size is allocated.
std::vector<uint8_t> read_voxels(Input& data, const Geometry& g, const std::string& data_name, bool data_gz,
                                 uint64_t data_raw_size) {
  // A plain file must hold the voxels; a gzip stream expands at most about 1032:1 (deflate's
  // limit), so a small file cannot claim gigabytes.
  const uint64_t start = g.data_offset;
  const uint64_t need = start + g.voxel_bytes;
  if (!data_gz && need > data_raw_size)
    fail(kExitFailure, "%s is truncated: the header declares %" PRIu64 " bytes of voxels from offset %" PRIu64
        ", the file has %" PRIu64 " bytes", data_name.c_str(), g.voxel_bytes, start, data_raw_size);
  if (data_gz && need > data_raw_size * 1040 + 4096)
    fail(kExitFailure, "%s is truncated: the header declares %" PRIu64 " bytes of voxels, more than a %" PRIu64
        "-byte gzip file can hold", data_name.c_str(), g.voxel_bytes, data_raw_size);
  data.skip(start - data.consumed());
  std::vector<uint8_t> bytes;
  const size_t kPiece = size_t(64) << 20;
  while (bytes.size() < g.voxel_bytes) {
    const size_t want = size_t(std::min<uint64_t>(kPiece, g.voxel_bytes - bytes.size()));
    const size_t at = bytes.size();
    bytes.resize(at + want);
    const size_t got = data.read(bytes.data() + at, want);
    if (got < want)
      fail(kExitFailure, "%s is truncated: %" PRIu64 " bytes of voxels expected from offset %" PRIu64 ", %zu found",
          data_name.c_str(), g.voxel_bytes, start, at + got);
  }
  data.finish();
  return bytes;
}

// The stack: the header's fields in dpmt's units, and the voxels converted to float (in the
// header's byte order: swapped when sizeof_hdr was).
Stack make_stack(const Header& h, const Geometry& g, const double affine[16], const std::string& affine_source,
                 const std::vector<uint8_t>& bytes, const std::string& name) {
  Stack st;
  st.nx = g.nx;
  st.ny = g.ny;
  st.nz = g.nz;
  st.format = h.analyze ? "ANALYZE 7.5" : h.version == 2 ? "NIfTI-2" : "NIfTI-1";
  st.datatype = nifti_datatype_string(h.datatype);
  const double to_mm = unit_scale_to_mm(h.xyzt_units & 0x07);
  st.spacing_a = float(h.pixdim[1] * to_mm);
  st.spacing_b = float(h.pixdim[2] * to_mm);
  st.spacing_slice = float(std::fabs(h.pixdim[3] * to_mm));
  std::memcpy(st.affine, affine, sizeof st.affine);
  st.affine_source = affine_source;
  st.slice_code = h.slice_code;
  st.slice_start = h.slice_start;
  st.slice_end = h.slice_end;
  st.slice_dim = (h.dim_info >> 4) & 3;
  // slice_duration in the header's time unit (unknown: seconds); unset, negative or
  // non-finite durations are ignored
  const int time_units = h.xyzt_units & 0x38;
  const double to_s = time_units == NIFTI_UNITS_MSEC ? 1e-3 : time_units == NIFTI_UNITS_USEC ? 1e-6 : 1.0;
  if (std::isfinite(h.slice_duration) && h.slice_duration > 0) st.slice_duration_s = h.slice_duration * to_s;
  const int64_t n = g.nx * g.ny * g.nz;
  st.data.resize(size_t(n));
  const bool swapped = h.swapped;
  const uint8_t* s = bytes.data();
  float* d = st.data.data();
  switch (h.datatype) {
    case DT_UINT8: convert<uint8_t>(s, n, swapped, h, d, name); break;
    case DT_INT8: convert<int8_t>(s, n, swapped, h, d, name); break;
    case DT_INT16: convert<int16_t>(s, n, swapped, h, d, name); break;
    case DT_UINT16: convert<uint16_t>(s, n, swapped, h, d, name); break;
    case DT_INT32: convert<int32_t>(s, n, swapped, h, d, name); break;
    case DT_UINT32: convert<uint32_t>(s, n, swapped, h, d, name); break;
    case DT_INT64: convert<int64_t>(s, n, swapped, h, d, name); break;
    case DT_UINT64: convert<uint64_t>(s, n, swapped, h, d, name); break;
    case DT_FLOAT32: convert<float>(s, n, swapped, h, d, name); break;
    case DT_FLOAT64: convert<double>(s, n, swapped, h, d, name); break;
  }
  return st;
}

Stack read_from(Raw& raw, bool gz, uint64_t raw_size, const std::string& name,
                const std::string& header_path, bool from_file) {
  Input in(raw, gz, name);
  Header h = read_header(in, name);
  const Geometry g = check_header(h, name);
  double affine[16];
  std::string affine_source;
  compare_with_libnifti(h, name, affine, &affine_source);
  if (h.one_file) return make_stack(h, g, affine, affine_source, read_voxels(in, g, name, gz, raw_size), name);
  if (!from_file) fail(kExitFailure, "%s: a two-file (.hdr/.img) image cannot be read from memory", name.c_str());
  const std::string img = image_file_of(h, header_path, name);
  struct stat sb;
  if (::stat(img.c_str(), &sb) != 0) fail(kExitFailure, "cannot open %s: %s", img.c_str(), std::strerror(errno));
  FileRaw img_raw(img, img);
  const bool img_gz = is_gzip_file(img);
  Input img_in(img_raw, img_gz, img);
  const std::vector<uint8_t> bytes = read_voxels(img_in, g, img, img_gz, uint64_t(sb.st_size));
  in.finish();
  return make_stack(h, g, affine, affine_source, bytes, name);
}

}  // namespace

Stack read_stack(const std::string& path) {
  struct stat sb;
  if (::stat(path.c_str(), &sb) != 0) fail(kExitFailure, "input file %s does not exist", path.c_str());
  if (S_ISDIR(sb.st_mode)) fail(kExitFailure, "input %s is a directory, not a NIfTI file", path.c_str());
  if (!S_ISREG(sb.st_mode)) fail(kExitFailure, "input %s is not a regular file", path.c_str());
  FileRaw raw(path, path);
  return read_from(raw, is_gzip_file(path), uint64_t(sb.st_size), path, path, true);
}

Stack read_stack_memory(const uint8_t* data, size_t size, const std::string& name) {
  MemRaw raw(data, size);
  const bool gz = size >= 2 && data[0] == 0x1f && data[1] == 0x8b;
  return read_from(raw, gz, uint64_t(size), name, name, false);
}

}  // namespace dpmt::cli
