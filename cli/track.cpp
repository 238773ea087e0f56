// dpmt track: run the streaming tracker over the slices of a NIfTI stack (docs/DESIGN.md section 6).
//
// The stack is read with nifti_clib (nifti2 library: NIfTI-1, NIfTI-2 and ANALYZE 7.5, plain
// or gzipped), converted to float, and its slices are pushed one by one in acquisition order
// through the public C API, as a scanner host would: push a slice, take its result, then
// advance the window's prefix while "waiting" for the next slice. Results are buffered in
// memory and written at the end through a temporary file that is renamed into place, so an
// error never leaves a half-written CSV behind.
#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cinttypes>
#include <cmath>
#include <cstdarg>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <new>
#include <string>
#include <vector>

#include <csignal>
#include <memory>
#include <utility>

#include <sys/stat.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>
#include <dirent.h>

#include "cli/recon_export.h"
#include "dpmt/dpmt.h"

#ifndef DPMT_HAVE_NIFTI
#define DPMT_HAVE_NIFTI 0
#endif
#if DPMT_HAVE_NIFTI
#include "cli/nifti_stack.h"
#endif
#ifndef DPMT_HAVE_ISMRMRD
#define DPMT_HAVE_ISMRMRD 0
#endif
#if DPMT_HAVE_ISMRMRD
#include "cli/ismrmrd_stack.h"
#endif

namespace {

// An error that ends the command: message and exit status.
struct Failure {
  std::string message;
  int code;
};

[[noreturn]] void fail(int code, const char* fmt, ...) __attribute__((format(printf, 2, 3)));
[[noreturn]] void fail(int code, const char* fmt, ...) {
  char buf[2048];
  va_list ap;
  va_start(ap, fmt);
  std::vsnprintf(buf, sizeof buf, fmt, ap);
  va_end(ap);
  std::string msg = buf;
  for (char& c : msg)
    if (c == '\n' || c == '\r') c = ' ';
  throw Failure{msg, code};
}

constexpr int kUsageError = 2;
constexpr int kRunError = 1;

std::string engine_error(dpmt_status st) {
  std::string msg = dpmt_last_error();
  if (msg.empty()) msg = "no details";
  return msg + " (" + dpmt_status_name(st) + ")";
}

bool file_exists(const std::string& path) {
  struct stat sb;
  return ::stat(path.c_str(), &sb) == 0;
}

bool is_directory(const std::string& path) {
  struct stat sb;
  return ::stat(path.c_str(), &sb) == 0 && S_ISDIR(sb.st_mode);
}

// ------------------------------------------------------------------------------- options
struct Options {
  std::string model, input, output, summary, mask;
  std::string order;  // empty: not given
  int window = 0;     // 0: the model's training window
  int horizon = 10;
  int threads = 1;
  int precision = DPMT_PRECISION_FP32;
  bool quiet = false;
  int reference = -1;  // acquisition whose estimate is the prescription's reference; -1: the first not lost
  std::string ismrmrd_group = "dataset", ismrmrd_images;  // ISMRMRD input: dataset group, image variable
  std::string export_tfm, export_dof;  // reconstruction hand-off directories
};

const char* const kDescription =
    "Tracks an acquisition: pushes the slices of a 3D NIfTI stack data[a, b, slice] through the\n"
    "streaming engine in acquisition order and writes, for every acquired slice t, the pose\n"
    "estimate of that slice (horizon 0) and the predictions for the next acquisitions\n"
    "(horizon 1..M) as CSV with header\n"
    "t,slice,horizon,target_slice,lost,time_s,rx,ry,rz,z,wrx,wry,wrz,cx,cy,cz,px,py,pz,nx,ny,nz,ux,uy,uz\n"
    "(rx,ry,rz: rotation as angle-axis in radians in the slice frame, z = slice offset from the\n"
    "brain centre in mm + 64; wrx,wry,wrz: the rotation in the stack's world frame, NIfTI RAS+;\n"
    "cx,cy,cz: the brain centre in world mm; px..uz: the plane to excite for a predicted\n"
    "acquisition; the columns are described in cli/README.md). The\n"
    "stack's affine (sform, else qform) gives the slice frame and pixel size; in-plane flips and\n"
    "swaps are undone before inference.";

const char* const kFooter =
    "Outputs are written under temporary names and renamed into place only when all are\n"
    "complete (all replaced, or none); an output path that names an input, a directory, a\n"
    "symbolic link, a device or a read-only file is refused.\n"
    "\n"
    "Exit status: 0 on success, 2 for a usage error, 1 for any other error (one line on\n"
    "standard error starting 'dpmt track: error:').";

const char* const kOrderHelp =
    "acquisition order of the stack's slices:\n"
    "  stored       slice index order 0..N-1 (the default, unless the header has a slice_code)\n"
    "  interleaved  indices 0,2,4,... then 1,3,5,...\n"
    "  slice_code   the header's NIfTI slice_code (with slice_start and slice_end); used by\n"
    "               default when the header sets one\n"
    "  FILE         text file of 0-based slice indices in acquisition order (separated by\n"
    "               spaces, commas or newlines; '#' starts a comment); each index at most\n"
    "               once; a subset of the slices is allowed";

// Returns false when --help or --version was asked for (and printed).
bool parse_options(int argc, char** argv, Options* o) {
  CLI::App app{kDescription, "dpmt track"};
  app.footer(kFooter);
  app.get_formatter()->column_width(22);
  const CLI::Validator non_empty([](std::string& v) { return v.empty() ? std::string("needs a value") : std::string(); },
                                 "", "non-empty");
  app.add_option("--model", o->model, "the .dpmt model file")->required()->type_name("PATH")->check(non_empty);
  app.add_option("--input", o->input,
                 "NIfTI stack (.nii, .nii.gz, or a .hdr/.img pair), 3D (or 4D with one volume); slices\n"
                 "on the third axis; geometry and pixel size from the header (resampled to the model's\n"
                 "canvas when it differs, with a box prefilter). Or an ISMRMRD file (HDF5) of 2-D\n"
                 "images, each with its own geometry, tracked in the order of their time stamps")
      ->required()->type_name("PATH")->check(non_empty);
  app.add_option("--output", o->output, "poses CSV")->required()->type_name("PATH")->check(non_empty);
  app.add_option("--mask", o->mask,
                 "the stack's brain mask (NIfTI, same grid, or for ISMRMRD input an ISMRMRD file of the\n"
                 "same images; voxels > 0.5 = brain). Required by models\n"
                 "trained with slice_mask centring (each slice is centred on its own mask and zeroed\n"
                 "outside it; an empty mask is a lost slice); refused by brain_centre models, whose\n"
                 "slices must be centred on the brain centre. `dpmt info` shows a model's centring")
      ->type_name("PATH")->check(non_empty);
  app.add_option("--order", o->order, kOrderHelp)->type_name("ORDER")->check(non_empty);
  app.add_option("--window", o->window,
                 "slices kept in the tracking window (default: the model's training window; another\n"
                 "value is a warning)")
      ->check(CLI::Range(1, DPMT_MAX_WINDOW));
  app.add_option("--horizon", o->horizon, "predictions per slice (0 = estimates only)")
      ->check(CLI::Range(0, DPMT_MAX_HORIZON))->capture_default_str();
  app.add_option("--threads", o->threads, "worker threads for one push")
      ->check(CLI::Range(1, DPMT_MAX_THREADS))->capture_default_str();
  std::string precision = "fp32";
  app.add_option("--precision", precision,
                 "fp32, bf16w (bf16-stored matrices, fp32 arithmetic, any CPU) or bf16 (needs AVX512-BF16)")
      ->check(CLI::IsMember({"fp32", "bf16w", "bf16"}))->capture_default_str();
  app.add_option("--ismrmrd-group", o->ismrmrd_group, "ISMRMRD input: the dataset group holding the images")
      ->type_name("NAME")->check(non_empty)->capture_default_str();
  app.add_option("--ismrmrd-images", o->ismrmrd_images,
                 "ISMRMRD input: the image variable to track (default: the group's only one)")
      ->type_name("NAME")->check(non_empty);
  app.add_option("--export-tfm", o->export_tfm,
                 "write one ITK Euler3DTransform file per tracked slice, DIR/<stack>_slice<k>.tfm, as\n"
                 "NiftyMIC's --dir-input-mc reads them (slice to reference-pose volume, LPS; lost slices\n"
                 "are left out). DIR must not exist or be empty")
      ->type_name("DIR")->check(non_empty);
  app.add_option("--export-dof", o->export_dof,
                 "write one MIRTK rigid transformation per stack slice, DIR/transformation<k>.dof, as\n"
                 "SVRTK's -transformations reads them (slice to reference-pose volume, NIfTI world).\n"
                 "DIR must not exist or be empty")
      ->type_name("DIR")->check(non_empty);
  app.add_option("--reference", o->reference,
                 "acquisition index whose estimate is the reference pose of the next-slice prescription\n"
                 "(px..uz columns; default: the first acquisition that is not lost)")
      ->check(CLI::NonNegativeNumber);
  app.add_option("--summary", o->summary, "write the run summary (JSON) to PATH instead of standard output")
      ->type_name("PATH")->check(non_empty);
  app.add_flag("-q,--quiet", o->quiet, "no progress or notes on standard error");
  bool version = false;
  app.add_flag("-V,--version", version, "print the version and exit");
  try {
    // --version alone does not need the required options
    for (int i = 0; i < argc; ++i)
      if (!std::strcmp(argv[i], "--version") || !std::strcmp(argv[i], "-V")) {
        std::printf("dpmt %s\n", dpmt_version());
        return false;
      }
    std::vector<std::string> args;
    for (int i = argc - 1; i >= 0; --i) args.emplace_back(argv[i]);  // CLI11 takes them reversed
    app.parse(args);
  } catch (const CLI::CallForHelp&) {
    std::fputs(app.help().c_str(), stdout);
    return false;
  } catch (const CLI::ParseError& e) {
    fail(kUsageError, "%s (see dpmt track --help)", e.what());
  }
  o->precision = precision == "bf16"    ? DPMT_PRECISION_BF16
                 : precision == "bf16w" ? DPMT_PRECISION_BF16_WEIGHTS
                                        : DPMT_PRECISION_FP32;
  return true;
}

// ------------------------------------------------------------------------------- stack
#if DPMT_HAVE_NIFTI
using dpmt::cli::Stack;

Stack read_stack(const std::string& path) {
  try {
    return dpmt::cli::read_stack(path);
  } catch (const dpmt::cli::StackError& e) {
    fail(kRunError, "%s", e.message.c_str());
  }
}
#else
struct Stack {
  int64_t nx = 0, ny = 0, nz = 0;
  std::vector<float> data;
  float spacing_a = 1.f, spacing_b = 1.f, spacing_slice = 0.f;
  double affine[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  std::string affine_source = "pixdim";
  std::string format, datatype;
  int slice_code = 0;
  int64_t slice_start = 0, slice_end = 0;
  int slice_dim = 0;
  double slice_duration_s = 0;
  const float* slice(int64_t k) const { return data.data() + k * nx * ny; }
};

Stack read_stack(const std::string& path) {
  if (!file_exists(path)) fail(kRunError, "input file %s does not exist", path.c_str());
  fail(kRunError, "this dpmt was built without NIfTI support (libnifti2-dev, libznz-dev and zlib1g-dev "
       "were not found at configure time); cannot read %s", path.c_str());
}
#endif

// ------------------------------------------------------------------------------- order
const char* slice_code_name(int code) {
  switch (code) {
    case 1: return "sequential increasing";
    case 2: return "sequential decreasing";
    case 3: return "alternating increasing";
    case 4: return "alternating decreasing";
    case 5: return "alternating increasing 2";
    case 6: return "alternating decreasing 2";
    default: return "unknown";
  }
}

// Acquisition order from the NIfTI-1 slice timing fields (nifti1.h, NIFTI1_SLICE_ORDER).
// Slices outside slice_start..slice_end are padding (not part of the pattern) and not tracked.
std::vector<int> slice_code_order(const Stack& s, std::string* description) {
  const int64_t N = s.nz;
  if (s.slice_code < 1 || s.slice_code > 6)
    fail(kRunError, "--order slice_code: the input header's slice_code is %d (%s); use --order "
         "stored, interleaved or an index file", s.slice_code, s.slice_code == 0 ? "unknown" : "not a NIfTI code");
  if (s.slice_dim != 0 && s.slice_dim != 3)
    fail(kRunError, "--order slice_code: the input header's slice_dim is %d, so its slice_code "
         "does not describe the stack's third axis", s.slice_dim);
  int64_t lo = s.slice_start, hi = s.slice_end;
  if (hi == 0) hi = N - 1;  // unset: the whole stack (as nibabel does)
  if (lo < 0 || lo > hi || hi >= N)
    fail(kRunError, "--order slice_code: slice_start %" PRId64 " / slice_end %" PRId64
         " do not fit the stack's %" PRId64 " slices", s.slice_start, s.slice_end, N);
  std::vector<int> order;
  auto run = [&](int64_t from, int64_t to, int64_t step) {
    for (int64_t k = from; step > 0 ? k <= to : k >= to; k += step) order.push_back(int(k));
  };
  switch (s.slice_code) {
    case 1: run(lo, hi, 1); break;                           // SEQ_INC
    case 2: run(hi, lo, -1); break;                          // SEQ_DEC
    case 3: run(lo, hi, 2); run(lo + 1, hi, 2); break;       // ALT_INC
    case 4: run(hi, lo, -2); run(hi - 1, lo, -2); break;     // ALT_DEC
    case 5: run(lo + 1, hi, 2); run(lo, hi, 2); break;       // ALT_INC2
    case 6: run(hi - 1, lo, -2); run(hi, lo, -2); break;     // ALT_DEC2
  }
  char buf[160];
  std::snprintf(buf, sizeof buf, "slice_code %d (%s), slices %" PRId64 "..%" PRId64, s.slice_code,
                slice_code_name(s.slice_code), lo, hi);
  *description = buf;
  return order;
}

std::vector<int> file_order(const std::string& path, int64_t N) {
  if (is_directory(path)) fail(kUsageError, "--order %s is a directory, not an index file", path.c_str());
  FILE* f = std::fopen(path.c_str(), "rb");
  if (!f) fail(kRunError, "cannot read order file %s: %s", path.c_str(), std::strerror(errno));
  std::string text;
  char buf[4096];
  size_t got;
  while ((got = std::fread(buf, 1, sizeof buf, f)) > 0) text.append(buf, got);
  const bool bad = std::ferror(f);
  std::fclose(f);
  if (bad) fail(kRunError, "cannot read order file %s", path.c_str());

  std::vector<int> order;
  std::vector<char> seen(size_t(N), 0);
  int line = 1;
  size_t i = 0;
  while (i < text.size()) {
    const char c = text[i];
    if (c == '\n') {
      ++line;
      ++i;
    } else if (c == ' ' || c == '\t' || c == '\r' || c == ',' || c == ';') {
      ++i;
    } else if (c == '#') {
      while (i < text.size() && text[i] != '\n') ++i;
    } else {
      size_t j = i;
      while (j < text.size() && !std::strchr(" \t\r\n,;#", text[j])) ++j;
      const std::string tok = text.substr(i, j - i);
      char* end = nullptr;
      errno = 0;
      const long long v = std::strtoll(tok.c_str(), &end, 10);
      if (*end || errno == ERANGE)
        fail(kRunError, "order file %s line %d: '%s' is not a slice index", path.c_str(), line, tok.c_str());
      if (v < 0 || v >= N)
        fail(kRunError, "order file %s line %d: slice index %lld is out of range (the stack has %" PRId64
             " slices, 0..%" PRId64 ")", path.c_str(), line, v, N, N - 1);
      if (seen[size_t(v)])
        fail(kRunError, "order file %s line %d: slice index %lld is listed twice", path.c_str(), line, v);
      seen[size_t(v)] = 1;
      order.push_back(int(v));
      i = j;
    }
  }
  if (order.empty()) fail(kRunError, "order file %s lists no slice indices", path.c_str());
  return order;
}

std::vector<int> acquisition_order(const Options& o, const Stack& s, std::string* description) {
  const int64_t N = s.nz;
  std::vector<int> order;
  if (o.order.empty()) {
    if (s.slice_code != 0 && (s.slice_dim == 0 || s.slice_dim == 3)) {
      order = slice_code_order(s, description);
      if (!o.quiet)
        std::fprintf(stderr, "dpmt track: no --order given; using the header's %s\n", description->c_str());
      return order;
    }
    if (s.slice_code != 0 && !o.quiet)
      std::fprintf(stderr, "dpmt track: note: header slice_code %d refers to dimension %d, not the "
                   "slice axis; using stored order\n", s.slice_code, s.slice_dim);
    for (int64_t k = 0; k < N; ++k) order.push_back(int(k));
    *description = "stored";
  } else if (o.order == "stored") {
    for (int64_t k = 0; k < N; ++k) order.push_back(int(k));
    *description = "stored";
  } else if (o.order == "interleaved") {
    for (int64_t k = 0; k < N; k += 2) order.push_back(int(k));
    for (int64_t k = 1; k < N; k += 2) order.push_back(int(k));
    *description = "interleaved";
  } else if (o.order == "slice_code") {
    order = slice_code_order(s, description);
  } else if (file_exists(o.order)) {
    order = file_order(o.order, N);
    *description = "file " + o.order;
  } else {
    fail(kUsageError, "unknown --order value '%s' (expected stored, interleaved, slice_code or an "
         "existing index file)", o.order.c_str());
  }
  return order;
}

// ------------------------------------------------------------------------------- output
// The outputs of a run (the CSV and, with --summary, the JSON) are written under temporary
// names beside their targets, all of them flushed, synced and checked, and only then renamed
// into place; when a rename fails, the targets already replaced are restored from hard-link
// backups. So a run replaces all of its outputs or none. Temporary files are removed on every
// exit the process controls: errors (destructors) and SIGINT, SIGTERM, SIGHUP, SIGQUIT (the
// signal handler unlinks them, then the signal takes its default course).

// Registry of live temporary files for the signal handler (fixed storage: async-signal-safe).
constexpr int kMaxTemps = 4;
char g_temp_paths[kMaxTemps][4096];
volatile sig_atomic_t g_temp_live[kMaxTemps];

extern "C" void remove_temps_and_reraise(int sig) {
  for (int i = 0; i < kMaxTemps; ++i)
    if (g_temp_live[i]) ::unlink(g_temp_paths[i]);
  ::signal(sig, SIG_DFL);
  ::raise(sig);
}

void install_temp_cleanup() {
  static bool done = false;
  if (done) return;
  done = true;
  for (int sig : {SIGINT, SIGTERM, SIGHUP, SIGQUIT}) {
    struct sigaction sa {};
    sa.sa_handler = remove_temps_and_reraise;
    sigemptyset(&sa.sa_mask);
    struct sigaction old {};
    ::sigaction(sig, nullptr, &old);
    if (old.sa_handler != SIG_IGN) ::sigaction(sig, &sa, nullptr);  // keep an inherited "ignore"
  }
}

struct FileId {
  dev_t dev = 0;
  ino_t ino = 0;
  bool exists = false;
};

FileId file_id(const std::string& path) {
  struct stat sb;
  FileId id;
  if (::stat(path.c_str(), &sb) == 0) id = FileId{sb.st_dev, sb.st_ino, true};
  return id;
}

// `path` with its directory resolved (the file itself need not exist): two spellings of one
// output path compare equal.
std::string canonical_output(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "." : (slash == 0 ? "/" : path.substr(0, slash));
  const std::string base = slash == std::string::npos ? path : path.substr(slash + 1);
  char* real = ::realpath(dir.c_str(), nullptr);
  if (!real) fail(kRunError, "cannot write %s: directory %s: %s", path.c_str(), dir.c_str(), std::strerror(errno));
  std::string out = std::string(real) + "/" + base;
  std::free(real);
  return out;
}

// Refuses an output path that would replace something it must not: an input (same device and
// inode), a directory, a symbolic link, a device, FIFO or socket, or a read-only file.
void check_output(const std::string& what, const std::string& path,
                  const std::vector<std::pair<std::string, std::string>>& inputs) {
  if (path.empty()) fail(kUsageError, "%s needs a path", what.c_str());
  if (path.back() == '/') fail(kRunError, "%s %s names a directory", what.c_str(), path.c_str());
  struct stat lsb;
  if (::lstat(path.c_str(), &lsb) == 0) {
    if (S_ISLNK(lsb.st_mode))
      fail(kRunError, "%s %s is a symbolic link; refusing to replace it (name the file it points to)",
           what.c_str(), path.c_str());
    if (S_ISDIR(lsb.st_mode)) fail(kRunError, "%s %s is a directory", what.c_str(), path.c_str());
    if (!S_ISREG(lsb.st_mode))
      fail(kRunError, "%s %s is not a regular file (a device, FIFO or socket); refusing to replace it",
           what.c_str(), path.c_str());
    if (::access(path.c_str(), W_OK) != 0 || (lsb.st_mode & (S_IWUSR | S_IWGRP | S_IWOTH)) == 0)
      fail(kRunError, "%s %s is read-only; refusing to replace it", what.c_str(), path.c_str());
    for (const auto& in : inputs) {
      const FileId id = file_id(in.second);
      if (id.exists && id.dev == lsb.st_dev && id.ino == lsb.st_ino)
        fail(kUsageError, "%s %s is the same file as the %s %s; refusing to overwrite an input", what.c_str(),
             path.c_str(), in.first.c_str(), in.second.c_str());
    }
  }
}

class OutputFile {
 public:
  explicit OutputFile(const std::string& path) : path_(path) {
    install_temp_cleanup();
    for (slot_ = 0; slot_ < kMaxTemps && g_temp_live[slot_]; ++slot_) {
    }
    if (slot_ == kMaxTemps) fail(kRunError, "too many output files");
    std::string tmpl = path + ".tmp.XXXXXX";
    if (tmpl.size() >= sizeof g_temp_paths[0]) fail(kRunError, "output path %s is too long", path.c_str());
    std::memcpy(g_temp_paths[slot_], tmpl.c_str(), tmpl.size() + 1);
    const int fd = ::mkstemp(g_temp_paths[slot_]);  // O_EXCL: never follows or reuses a name
    if (fd < 0) fail(kRunError, "cannot write %s: %s", path.c_str(), std::strerror(errno));
    g_temp_live[slot_] = 1;
    tmp_ = g_temp_paths[slot_];
    ::fchmod(fd, mode_for_new_file());
    f_ = ::fdopen(fd, "wb");
    if (!f_) {
      ::close(fd);
      discard();
      fail(kRunError, "cannot write %s: %s", path.c_str(), std::strerror(errno));
    }
  }
  ~OutputFile() {
    if (f_) std::fclose(f_);
    discard();
  }
  OutputFile(const OutputFile&) = delete;
  OutputFile& operator=(const OutputFile&) = delete;
  FILE* file() { return f_; }
  const std::string& path() const { return path_; }
  const std::string& temp() const { return tmp_; }

  // Flushes, syncs and closes the temporary file; an error names the target.
  void finish() {
    bool bad = std::fflush(f_) != 0 || std::ferror(f_) != 0;
    const int err = errno;
    bad = ::fsync(::fileno(f_)) != 0 || bad;
    bad = std::fclose(f_) != 0 || bad;
    f_ = nullptr;
    if (bad) fail(kRunError, "cannot write %s: %s", path_.c_str(), std::strerror(err ? err : EIO));
  }
  // After a successful rename the temporary name is gone.
  void renamed() {
    g_temp_live[slot_] = 0;
    tmp_.clear();
  }

 private:
  static mode_t mode_for_new_file() {
    const mode_t mask = ::umask(0);
    ::umask(mask);
    return 0666 & ~mask;
  }
  void discard() {
    if (!tmp_.empty()) ::unlink(tmp_.c_str());
    tmp_.clear();
    if (slot_ < kMaxTemps) g_temp_live[slot_] = 0;
  }

  std::string path_, tmp_;
  FILE* f_ = nullptr;
  int slot_ = kMaxTemps;
};

// All outputs into place, or none.
void commit_all(const std::vector<OutputFile*>& files) {
  for (OutputFile* f : files) f->finish();
  struct Done {
    std::string path, backup;
  };
  std::vector<Done> done;
  auto roll_back = [&] {
    for (auto it = done.rbegin(); it != done.rend(); ++it) {
      if (!it->backup.empty()) ::rename(it->backup.c_str(), it->path.c_str());
      else ::unlink(it->path.c_str());
    }
  };
  for (OutputFile* f : files) {
    std::string backup;
    if (file_exists(f->path()) && files.size() > 1) {  // keep the old file until every rename succeeded
      backup = f->path() + ".bak." + std::to_string(::getpid());
      ::unlink(backup.c_str());
      if (::link(f->path().c_str(), backup.c_str()) != 0) backup.clear();
    }
    if (std::rename(f->temp().c_str(), f->path().c_str()) != 0) {
      const int err = errno;
      if (!backup.empty()) ::unlink(backup.c_str());
      roll_back();
      fail(kRunError, "cannot replace %s: %s (no output was changed)", f->path().c_str(), std::strerror(err));
    }
    f->renamed();
    done.push_back({f->path(), backup});
  }
  for (const auto& d : done)
    if (!d.backup.empty()) ::unlink(d.backup.c_str());
}

struct Latency {
  double p50 = 0, p99 = 0, max = 0, mean = 0;
};

// Nearest-rank percentiles.
Latency latency(std::vector<double> ms) {
  Latency l;
  if (ms.empty()) return l;
  std::sort(ms.begin(), ms.end());
  auto rank = [&](double p) {
    size_t k = size_t(std::ceil(p * double(ms.size())));
    return ms[std::min(ms.size(), std::max<size_t>(k, 1)) - 1];
  };
  l.p50 = rank(0.50);
  l.p99 = rank(0.99);
  l.max = ms.back();
  double sum = 0;
  for (double v : ms) sum += v;
  l.mean = sum / double(ms.size());
  return l;
}


struct ModelHandle {
  dpmt_model* m = nullptr;
  ~ModelHandle() {
    if (m) dpmt_model_destroy(&m);
  }
};
struct SessionHandle {
  dpmt_session* s = nullptr;
  ~SessionHandle() {
    if (s) dpmt_session_destroy(&s);
  }
};

// ------------------------------------------------------------------------------- geometry
const char* normal_name(int normal) {
  switch (normal) {
    case DPMT_SLICE_NORMAL_CORONAL: return "coronal";
    case DPMT_SLICE_NORMAL_AXIAL: return "axial";
    case DPMT_SLICE_NORMAL_SAGITTAL: return "sagittal";
    default: return "unknown";
  }
}

// A slice normal further than this from the training normal is a warning.
constexpr double kNormalWarningDeg = 20.0;
// An acquisition step (distance between consecutive acquisitions along the normal) that
// differs from the training gap by more than this fraction is a warning.
constexpr double kGapWarningFraction = 0.1;
// The mask's affine may differ from the stack's by this much (mm, any entry).
constexpr double kMaskAffineToleranceMm = 1e-3;

// The header's pixel sizes must be the affine's (pixdim[1], pixdim[2] against the lengths of
// its first two columns).
void check_pixel_sizes(const Stack& s, const dpmt_stack_layout& L, const std::string& path) {
  const double along_i = L.swap_ij ? L.spacing_b_mm : L.spacing_a_mm;
  const double along_j = L.swap_ij ? L.spacing_a_mm : L.spacing_b_mm;
  const double header[2] = {s.spacing_a, s.spacing_b}, affine[2] = {along_i, along_j};
  for (int i = 0; i < 2; ++i)
    if (std::fabs(header[i] - affine[i]) > 1e-3 * affine[i])
      fail(kRunError, "%s: pixdim[%d] is %g mm but the %s affine's voxel size along axis %c is %g mm; the "
           "header contradicts itself", path.c_str(), i + 1, header[i], s.affine_source.c_str(), "ij"[i], affine[i]);
}

dpmt_slice_frame frame_of_slice(const dpmt_stack_layout& L, int k) {
  dpmt_slice_frame f = L.slice0;
  for (int i = 0; i < 3; ++i) f.centre_mm[i] += double(k) * L.slice_step_mm[i];
  return f;
}

// ------------------------------------------------------------------------------- sources
// The acquisition as slices with their geometry, whichever file it came from. Slice `id` (a
// stack index, or an image's position in an ISMRMRD variable) has its pixels, its mask and
// a layout: NIfTI slices share the stack's (slice k's frame moves by k slice steps), ISMRMRD
// images each have their own (k = 0).
struct Source {
  std::string format, datatype, world, affine_source;
  int64_t size[3] = {0, 0, 0};  // in-plane size of slice 0, number of slices
  double slice_duration_s = 0;
  std::vector<int> order;        // ids in acquisition order
  std::string order_desc;
  std::vector<const float*> pixels;
  std::vector<const uint8_t*> masks;  // empty without a mask
  std::vector<dpmt_stack_layout> layouts;
  std::vector<int> layout_k;
  Stack stack;                        // NIfTI storage
  std::vector<uint8_t> mask_storage;  // 0/1 per voxel, in the input's layout
#if DPMT_HAVE_ISMRMRD
  dpmt::cli::IsmrmrdSeries series;
#endif
  dpmt_slice_frame frame(int id) const { return frame_of_slice(layouts[size_t(id)], layout_k[size_t(id)]); }
};

void binarise(const std::vector<float>& v, const std::string& path, std::vector<uint8_t>* out) {
  out->resize(v.size());
  for (size_t i = 0; i < v.size(); ++i) {
    if (!std::isfinite(v[i])) fail(kRunError, "mask %s has a non-finite voxel", path.c_str());
    (*out)[i] = v[i] > 0.5f ? 1 : 0;
  }
}

void read_nifti_source(const Options& o, dpmt_model* model, bool by_mask, Source* src) {
  src->stack = read_stack(o.input);
  const Stack& stack = src->stack;
  dpmt_stack_layout layout{};
  const dpmt_status st =
      dpmt_stack_layout_from_affine(model, stack.affine, DPMT_WORLD_RAS, int(stack.nx), int(stack.ny), &layout);
  if (st)
    fail(kRunError, "%s: its %s affine cannot place the slices: %s", o.input.c_str(), stack.affine_source.c_str(),
         engine_error(st).c_str());
  check_pixel_sizes(stack, layout, o.input);
  if (by_mask) {
    const Stack ms = read_stack(o.mask);
    if (ms.nx != stack.nx || ms.ny != stack.ny || ms.nz != stack.nz)
      fail(kRunError, "mask %s is %" PRId64 " x %" PRId64 " x %" PRId64 ", the input %s is %" PRId64 " x %" PRId64
           " x %" PRId64 ": they must be on the same grid", o.mask.c_str(), ms.nx, ms.ny, ms.nz, o.input.c_str(),
           stack.nx, stack.ny, stack.nz);
    double worst = 0.0;
    for (int e = 0; e < 16; ++e) {  // a NaN difference keeps worst NaN (std::fmax would skip it)
      const double d = std::fabs(ms.affine[e] - stack.affine[e]);
      worst = std::isnan(d) || std::isnan(worst) ? d + worst : std::max(worst, d);
    }
    if (!(worst <= kMaskAffineToleranceMm))
      fail(kRunError, "mask %s and input %s have different affines (an entry differs by %g mm; at most %g allowed): "
           "they must be on the same grid", o.mask.c_str(), o.input.c_str(), worst, kMaskAffineToleranceMm);
    binarise(ms.data, o.mask, &src->mask_storage);
  }
  src->format = stack.format;
  src->datatype = stack.datatype;
  src->world = "NIfTI RAS+ (x to the right, y anterior, z superior), mm";
  src->affine_source = stack.affine_source;
  src->size[0] = stack.nx, src->size[1] = stack.ny, src->size[2] = stack.nz;
  src->slice_duration_s = stack.slice_duration_s;
  src->order = acquisition_order(o, stack, &src->order_desc);
  const size_t plane = size_t(stack.nx) * size_t(stack.ny);
  for (int64_t k = 0; k < stack.nz; ++k) {
    src->pixels.push_back(stack.slice(k));
    if (by_mask) src->masks.push_back(src->mask_storage.data() + size_t(k) * plane);
    src->layouts.push_back(layout);
    src->layout_k.push_back(int(k));
  }
}

#if DPMT_HAVE_ISMRMRD
dpmt::cli::IsmrmrdSeries read_series(const std::string& path, const Options& o) {
  try {
    return dpmt::cli::read_ismrmrd(path, o.ismrmrd_group, o.ismrmrd_images);
  } catch (const dpmt::cli::IsmrmrdError& e) {
    fail(kRunError, "%s", e.message.c_str());
  }
}

void read_ismrmrd_source(const Options& o, dpmt_model* model, bool by_mask, Source* src) {
  if (!o.order.empty())
    fail(kUsageError, "--order does not apply to ISMRMRD input: its images are tracked in the order of their "
         "acquisition_time_stamp");
  src->series = read_series(o.input, o);
  const auto& images = src->series.images;
  for (const auto& im : images) {
    try {
      dpmt::cli::check_geometry(im);
    } catch (const dpmt::cli::IsmrmrdError& e) {
      fail(kRunError, "%s", e.message.c_str());
    }
  }
  const std::string where = o.input + " '" + src->series.group + "/" + src->series.variable + "'";
  std::vector<uint8_t>& ms = src->mask_storage;
  std::vector<size_t> mask_at;
  if (by_mask) {
    if (!dpmt::cli::is_hdf5_file(o.mask))
      fail(kRunError, "--mask %s: for ISMRMRD input the mask is an ISMRMRD file of the same images (this is not "
           "an HDF5 file)", o.mask.c_str());
    const auto mseries = read_series(o.mask, o);
    if (mseries.images.size() != images.size())
      fail(kRunError, "mask %s has %zu images, the input %s has %zu", o.mask.c_str(), mseries.images.size(),
           where.c_str(), images.size());
    for (size_t i = 0; i < images.size(); ++i) {
      const auto& a = images[i];
      const auto& b = mseries.images[i];
      double worst = 0.0;
      for (int e = 0; e < 16; ++e) {  // a NaN difference keeps worst NaN (std::fmax would skip it)
        const double d = std::fabs(a.affine[e] - b.affine[e]);
        worst = std::isnan(d) || std::isnan(worst) ? d + worst : std::max(worst, d);
      }
      if (a.nx != b.nx || a.ny != b.ny || !(worst <= kMaskAffineToleranceMm))
        fail(kRunError, "mask image %zu (%d x %d) does not have the geometry of input image %zu (%d x %d; matrix, "
             "position and directions must agree)", i, b.nx, b.ny, i, a.nx, a.ny);
      mask_at.push_back(ms.size());
      std::vector<uint8_t> bin;
      binarise(b.pixels, o.mask, &bin);
      ms.insert(ms.end(), bin.begin(), bin.end());
    }
  }
  for (size_t i = 0; i < images.size(); ++i) {
    const auto& im = images[i];
    dpmt_stack_layout L{};
    const dpmt_status st = dpmt_stack_layout_from_affine(model, im.affine, DPMT_WORLD_LPS, im.nx, im.ny, &L);
    if (st) fail(kRunError, "%s image %zu: its geometry cannot place the slice: %s", where.c_str(), i,
                 engine_error(st).c_str());
    src->pixels.push_back(im.pixels.data());
    if (by_mask) src->masks.push_back(ms.data() + mask_at[i]);
    src->layouts.push_back(L);
    src->layout_k.push_back(0);
  }
  // acquisition order: by time stamp (missing or repeated stamps leave it undefined)
  std::vector<int> order(images.size());
  for (size_t i = 0; i < images.size(); ++i) {
    if (images[i].time_stamp == 0)
      fail(kRunError, "%s image %zu: acquisition_time_stamp is 0 (missing); the acquisition order is taken from "
           "the time stamps", where.c_str(), i);
    order[i] = int(i);
  }
  std::stable_sort(order.begin(), order.end(),
                   [&](int a, int b) { return images[size_t(a)].time_stamp < images[size_t(b)].time_stamp; });
  for (size_t t = 1; t < order.size(); ++t)
    if (images[size_t(order[t])].time_stamp == images[size_t(order[t - 1])].time_stamp)
      fail(kRunError, "%s images %d and %d have the same acquisition_time_stamp %u; the acquisition order is "
           "undefined", where.c_str(), order[t - 1], order[t], images[size_t(order[t])].time_stamp);
  src->order = order;
  src->order_desc = "acquisition_time_stamp";
  src->format = "ISMRMRD";
  src->datatype = images[0].data_type;
  src->world = "ISMRMRD patient coordinates, DICOM LPS (x to the patient's left, y posterior, z superior), mm";
  src->affine_source = "ISMRMRD image headers (position, read_dir, phase_dir, slice_dir, field_of_view)";
  src->size[0] = images[0].nx, src->size[1] = images[0].ny, src->size[2] = int64_t(images.size());
}
#endif

// Median distance along the slice normal between consecutive acquisitions (0 for one slice).
double acquisition_step_mm(const Source& src) {
  std::vector<double> d;
  for (size_t t = 1; t < src.order.size(); ++t) {
    const dpmt_slice_frame a = src.frame(src.order[t - 1]), b = src.frame(src.order[t]);
    double along = 0.0;
    for (int i = 0; i < 3; ++i) along += (b.centre_mm[i] - a.centre_mm[i]) * a.e_n[i];
    d.push_back(std::fabs(along));
  }
  if (d.empty()) return 0.0;
  std::nth_element(d.begin(), d.begin() + ptrdiff_t(d.size() / 2), d.end());
  return d[d.size() / 2];
}

Source read_source(const Options& o, dpmt_model* model, bool by_mask) {
  Source src;
#if DPMT_HAVE_ISMRMRD
  if (dpmt::cli::is_hdf5_file(o.input)) {
    read_ismrmrd_source(o, model, by_mask, &src);
    return src;
  }
#else
  if (o.input.size() > 3 && o.input.compare(o.input.size() - 3, 3, ".h5") == 0)
    fail(kRunError, "this dpmt was built without ISMRMRD support (libismrmrd-dev was not found at configure "
         "time); cannot read %s", o.input.c_str());
#endif
  read_nifti_source(o, model, by_mask, &src);
  return src;
}

// ------------------------------------------------------------------------------- exports
// A directory of exported files, written under a temporary name beside the target and renamed
// into place with the other outputs. The target must not exist, or be an empty directory.
class OutputDir {
 public:
  OutputDir(const std::string& what, const std::string& path) : what_(what), path_(path) {
    while (path_.size() > 1 && path_.back() == '/') path_.pop_back();
    struct stat sb;
    if (::lstat(path_.c_str(), &sb) == 0) {
      if (!S_ISDIR(sb.st_mode)) fail(kRunError, "%s %s exists and is not a directory", what.c_str(), path.c_str());
      if (!empty_dir(path_))
        fail(kRunError, "%s %s is not empty; give a new or empty directory (nothing is overwritten)", what.c_str(),
             path.c_str());
      existed_ = true;
    }
    std::string tmpl = path_ + ".tmp.XXXXXX";
    std::vector<char> buf(tmpl.begin(), tmpl.end());
    buf.push_back('\0');
    if (!::mkdtemp(buf.data())) fail(kRunError, "cannot create %s %s: %s", what.c_str(), path.c_str(), std::strerror(errno));
    tmp_ = buf.data();
  }
  ~OutputDir() {
    if (tmp_.empty()) return;
    for (const auto& f : files_) ::unlink((tmp_ + "/" + f).c_str());
    ::rmdir(tmp_.c_str());
  }
  OutputDir(const OutputDir&) = delete;
  OutputDir& operator=(const OutputDir&) = delete;

  void write(const std::string& name, const std::string& bytes) {
    const std::string p = tmp_ + "/" + name;
    files_.push_back(name);
    FILE* f = std::fopen(p.c_str(), "wb");
    bool ok = f && std::fwrite(bytes.data(), 1, bytes.size(), f) == bytes.size();
    ok = f && std::fflush(f) == 0 && ::fsync(::fileno(f)) == 0 && ok;
    if (f) ok = std::fclose(f) == 0 && ok;
    if (!ok) fail(kRunError, "cannot write %s %s/%s: %s", what_.c_str(), path_.c_str(), name.c_str(), std::strerror(errno));
  }
  void commit() {
    if (existed_ && ::rmdir(path_.c_str()) != 0)
      fail(kRunError, "cannot replace %s %s: %s", what_.c_str(), path_.c_str(), std::strerror(errno));
    if (std::rename(tmp_.c_str(), path_.c_str()) != 0)
      fail(kRunError, "cannot create %s %s: %s", what_.c_str(), path_.c_str(), std::strerror(errno));
    tmp_.clear();
  }
  // After a failed commit of the other outputs: the directory's files removed again (an
  // empty directory that was there before stays).
  void uncommit() {
    for (const auto& f : files_) ::unlink((path_ + "/" + f).c_str());
    if (!existed_) ::rmdir(path_.c_str());
  }
  size_t count() const { return files_.size(); }
  const std::string& path() const { return path_; }

 private:
  static bool empty_dir(const std::string& p) {
    DIR* d = ::opendir(p.c_str());
    if (!d) return false;
    bool empty = true;
    while (struct dirent* e = ::readdir(d))
      if (std::strcmp(e->d_name, ".") && std::strcmp(e->d_name, "..")) empty = false;
    ::closedir(d);
    return empty;
  }
  std::string what_, path_, tmp_;
  std::vector<std::string> files_;
  bool existed_ = false;
};

// A rigid transform x -> R x + t (R row-major) in the other world frame: with
// P = diag(-1, -1, 1), R' = P R P and t' = P t (RAS <-> LPS).
void to_other_frame(double R[9], double t[3]) {
  const double p[3] = {-1.0, -1.0, 1.0};
  for (int i = 0; i < 3; ++i) {
    t[i] *= p[i];
    for (int j = 0; j < 3; ++j) R[3 * i + j] *= p[i] * p[j];
  }
}

std::string stack_name(const std::string& path) {
  std::string base = path.substr(path.find_last_of('/') == std::string::npos ? 0 : path.find_last_of('/') + 1);
  for (const char* ext : {".nii.gz", ".nii", ".hdr.gz", ".hdr", ".h5", ".mrd"}) {
    const size_t n = std::strlen(ext);
    if (base.size() > n && base.compare(base.size() - n, n, ext) == 0) return base.substr(0, base.size() - n);
  }
  return base;
}

// The inputs a run reads (an output must not be any of them): for a .hdr, its .img too.
std::vector<std::pair<std::string, std::string>> run_inputs(const Options& o) {
  std::vector<std::pair<std::string, std::string>> in = {{"--model", o.model}, {"--input", o.input}};
  if (!o.mask.empty()) in.push_back({"--mask", o.mask});
  if (!o.order.empty() && file_exists(o.order)) in.push_back({"--order file", o.order});
  const size_t n = in.size();
  for (size_t i = 0; i < n; ++i) {
    for (const char* hdr : {".hdr", ".hdr.gz"}) {
      const std::string& p = in[i].second;
      const size_t k = std::strlen(hdr);
      if (p.size() > k && p.compare(p.size() - k, k, hdr) == 0)
        for (const char* img : {".img", ".img.gz"}) in.push_back({in[i].first + " image", p.substr(0, p.size() - k) + img});
    }
  }
  return in;
}

int run(const Options& o) {
  using clock = std::chrono::steady_clock;
  // Fail early on what can be checked without work.
  if (!file_exists(o.input)) fail(kRunError, "input file %s does not exist", o.input.c_str());
  const auto inputs = run_inputs(o);
  check_output("--output", o.output, inputs);
  if (!o.summary.empty()) {
    check_output("--summary", o.summary, inputs);
    const FileId a = file_id(o.output), b = file_id(o.summary);
    if (canonical_output(o.output) == canonical_output(o.summary) ||
        (a.exists && b.exists && a.dev == b.dev && a.ino == b.ino))
      fail(kUsageError, "--summary and --output name the same file (%s); give two different paths",
           o.summary.c_str());
  }

  ModelHandle model;
  dpmt_status st = dpmt_model_load_file(o.model.c_str(), &model.m);
  if (st) fail(kRunError, "cannot load model %s: %s", o.model.c_str(), engine_error(st).c_str());
  dpmt_model_info info{};
  st = dpmt_model_get_info(model.m, &info);
  if (st) fail(kRunError, "cannot query model %s: %s", o.model.c_str(), engine_error(st).c_str());

  const bool by_mask = info.centring == DPMT_CENTRING_SLICE_MASK;
  if (by_mask && o.mask.empty())
    fail(kUsageError, "model %s centres each slice on its brain mask (centring slice_mask): give the "
         "stack's brain mask with --mask MASK.nii.gz", o.model.c_str());
  if (!by_mask && !o.mask.empty())
    fail(kUsageError, "model %s was trained on slices centred on the brain centre (centring "
         "brain_centre) and takes no --mask", o.model.c_str());
  const Source src = read_source(o, model.m, by_mask);
  const std::vector<int>& order = src.order;
  const std::string& order_desc = src.order_desc;
  const dpmt_stack_layout& layout = src.layouts[size_t(order[0])];  // the first acquisition's
  const int T = int(order.size());
  const int m = o.horizon;
  const int window = o.window ? o.window : info.training_window;
  std::vector<std::string> warnings;
  if (window != info.training_window) {
    char w[256];
    std::snprintf(w, sizeof w, "--window %d differs from the model's training window %d: the model has not "
                  "been trained or evaluated for it", window, info.training_window);
    warnings.push_back(w);
  }
  if (src.affine_source == "pixdim")
    warnings.push_back("the input header has no orientation (no sform or qform): the slices are taken as stored, "
                       "and world poses are in voxel axes scaled by the pixel sizes");
  if (layout.normal_angle_deg > kNormalWarningDeg) {
    char w[320];
    std::snprintf(w, sizeof w, "the slice normal is %.1f degrees from the model's training slice normal (%s): the "
                  "model was trained on %s slices only", layout.normal_angle_deg,
                  normal_name(info.training_slice_normal), normal_name(info.training_slice_normal));
    warnings.push_back(w);
  }
  const double step_mm = acquisition_step_mm(src);
  if (T > 1 && std::fabs(step_mm - info.training_gap_mm) > kGapWarningFraction * info.training_gap_mm) {
    char w[320];
    std::snprintf(w, sizeof w, "consecutive acquisitions are %.3g mm apart along the slice normal (median; slice "
                  "spacing %.3g mm, order %s), the model was trained with %.3g mm", step_mm,
                  double(layout.slice_spacing_mm), order_desc.c_str(), double(info.training_gap_mm));
    warnings.push_back(w);
  }
  bool frames_vary = false;
  for (int id : order)
    for (int i = 0; i < 3; ++i)
      frames_vary = frames_vary || std::fabs(src.layouts[size_t(id)].slice0.e_n[i] - layout.slice0.e_n[i]) > 1e-6;
  if (frames_vary) {
    char w[320];
    std::snprintf(w, sizeof w, "the slices do not share one orientation: the model was trained on parallel slices");
    warnings.push_back(w);
  }
  for (const std::string& w : warnings)
    if (!o.quiet) std::fprintf(stderr, "dpmt track: warning: %s\n", w.c_str());

  dpmt_session_config cfg{window, o.horizon, o.threads, o.precision};
  SessionHandle session;
  st = dpmt_session_create(model.m, &cfg, nullptr, 0, &session.s);
  if (st)
    fail(kUsageError, "cannot create a session with --window %d, --horizon %d: %s", window, o.horizon,
         engine_error(st).c_str());

  std::unique_ptr<OutputDir> tfm_dir, dof_dir;  // created now: an unusable directory fails before the work
  if (!o.export_tfm.empty()) tfm_dir = std::make_unique<OutputDir>("--export-tfm", o.export_tfm);
  if (!o.export_dof.empty()) dof_dir = std::make_unique<OutputDir>("--export-dof", o.export_dof);
  OutputFile csv(o.output);  // opened now so that an unwritable output fails before the work
  std::unique_ptr<OutputFile> summary;
  if (!o.summary.empty()) summary = std::make_unique<OutputFile>(o.summary);

  std::vector<float> newest(size_t(T) * DPMT_POSE_SIZE);
  std::vector<float> predictions(size_t(T) * size_t(m) * DPMT_POSE_SIZE);
  std::vector<double> push_ms, advance_ms;
  push_ms.reserve(size_t(T));
  advance_ms.reserve(size_t(T));
  int lost = 0;
  std::vector<int> lost_slices;
  std::vector<char> lost_at(size_t(T), 0);
  std::vector<float> canvas_centre(size_t(T) * 2);
  for (int t = 0; t < T; ++t) {
    const int k = order[size_t(t)];
    // The slice in the model's orientation: in-plane flips and swaps by strides (no resampling).
    const dpmt_stack_layout& L = src.layouts[size_t(k)];
    dpmt_slice sl{};
    sl.pixels = src.pixels[size_t(k)] + L.offset;
    sl.size_a = L.size_a;
    sl.size_b = L.size_b;
    sl.stride_a = L.stride_a;
    sl.stride_b = L.stride_b;
    sl.spacing_a_mm = L.spacing_a_mm;
    sl.spacing_b_mm = L.spacing_b_mm;
    if (by_mask) {
      sl.mask = src.masks[size_t(k)] + L.offset;
      sl.mask_stride_a = L.stride_a;  // one byte per voxel: the same element strides
      sl.mask_stride_b = L.stride_b;
    }
    dpmt_result r{};
    const auto t0 = clock::now();
    st = dpmt_session_push(session.s, &sl, &r);
    const auto t1 = clock::now();
    if (st == DPMT_ERR_BAD_INPUT)
      fail(kRunError, "slice %d (acquisition %d) of %s is not valid input: %s", k, t, o.input.c_str(),
           engine_error(st).c_str());
    if (st)
      fail(kRunError, "push of slice %d (acquisition %d) failed: %s", k, t, engine_error(st).c_str());
    push_ms.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
    int was_lost = 0;
    st = dpmt_session_newest_canvas(session.s, &canvas_centre[size_t(t) * 2], &was_lost);
    if (st) fail(kRunError, "cannot query slice %d's canvas: %s", k, engine_error(st).c_str());
    if (was_lost) ++lost, lost_slices.push_back(k), lost_at[size_t(t)] = 1;
    std::memcpy(&newest[size_t(t) * DPMT_POSE_SIZE], r.newest, DPMT_POSE_SIZE * sizeof(float));
    if (m > 0)
      std::memcpy(&predictions[size_t(t) * size_t(m) * DPMT_POSE_SIZE], r.predictions,
                  size_t(m) * DPMT_POSE_SIZE * sizeof(float));
    if (t + 1 < T) {  // idle time before the next slice: advance the window's prefix
      const auto a0 = clock::now();
      st = dpmt_session_advance(session.s);
      const auto a1 = clock::now();
      if (st) fail(kRunError, "advance after slice %d failed: %s", k, engine_error(st).c_str());
      advance_ms.push_back(std::chrono::duration<double, std::milli>(a1 - a0).count());
    }
    if (!o.quiet && ((t + 1) % 10 == 0 || t + 1 == T)) {
      const Latency l = latency(push_ms);
      std::fprintf(stderr, "dpmt track: %d/%d slices, p50 %.3g ms/push\n", t + 1, T, l.p50);
    }
  }

  // The prescription's reference: the world pose estimated for one acquisition.
  int ref = o.reference;
  if (ref >= T)
    fail(kUsageError, "--reference %d: the acquisition has only %d slices (0..%d)", ref, T, T - 1);
  if (ref >= 0 && lost_at[size_t(ref)])
    fail(kRunError, "--reference %d: that acquisition's slice was lost; choose another", ref);
  if (ref < 0)
    for (int t = 0; t < T && ref < 0; ++t)
      if (!lost_at[size_t(t)]) ref = t;
  double ref_rot[3] = {0, 0, 0}, ref_centre[3] = {0, 0, 0};
  if (ref >= 0) {
    const dpmt_slice_frame fr = src.frame(order[size_t(ref)]);
    st = dpmt_pose_to_world(&fr, &canvas_centre[size_t(ref) * 2], &newest[size_t(ref) * DPMT_POSE_SIZE], ref_rot,
                            ref_centre);
    if (st) fail(kRunError, "cannot convert the reference pose to world: %s", engine_error(st).c_str());
  } else if (!o.quiet) {
    std::fprintf(stderr, "dpmt track: note: every slice was lost; no prescription\n");
  }
  // A slice's read direction (its voxel axis i) in frame coordinates (e_u, e_n, e_v).
  auto read_in_frame = [](const dpmt_stack_layout& L, double out[3]) {
    out[0] = L.swap_ij ? 0.0 : (L.flip_a ? -1.0 : 1.0);
    out[1] = 0.0;
    out[2] = L.swap_ij ? (L.flip_b ? -1.0 : 1.0) : 0.0;
  };

  // CSV (cli/README.md, "Output"): one row per (acquisition t, horizon h).
  const bool timed = src.slice_duration_s > 0;
  FILE* f = csv.file();
  std::fprintf(f, "t,slice,horizon,target_slice,lost,time_s,rx,ry,rz,z,wrx,wry,wrz,cx,cy,cz,px,py,pz,nx,ny,nz,ux,uy,"
               "uz\n");
  auto row = [&](int t, int h, const float* p) {
    const int target = t + h;  // the acquisition this pose is for
    char ts[32] = "", tt[32] = "", centre[96] = ",,";
    if (target < T) std::snprintf(ts, sizeof ts, "%d", order[size_t(target)]);
    if (timed) std::snprintf(tt, sizeof tt, "%.9g", double(target) * src.slice_duration_s);
    // World pose: the rotation F R on every row; the brain centre on the target acquisition's
    // plane, with the in-plane position of acquisition t's canvas centre (none beyond the last
    // acquisition, which has no plane).
    const int plane_id = target < T ? order[size_t(target)] : order[size_t(t)];
    const dpmt_slice_frame fr = src.frame(plane_id);
    double wr[3], c[3];
    const dpmt_status ws = dpmt_pose_to_world(&fr, &canvas_centre[size_t(t) * 2], p, wr, c);
    if (ws) fail(kRunError, "cannot convert the pose of acquisition %d to world: %s", t, engine_error(ws).c_str());
    if (target < T) std::snprintf(centre, sizeof centre, "%.9g,%.9g,%.9g", c[0], c[1], c[2]);
    // The plane to excite for a predicted acquisition of the plan, made after the reference.
    char plan[320] = ",,,,,,,,";
    if (h >= 1 && target < T && ref >= 0 && t >= ref) {
      dpmt_slice_frame ex{};
      const dpmt_status ps = dpmt_prescribe(&fr, ref_rot, wr, ref_centre, &ex);
      if (ps) fail(kRunError, "cannot prescribe acquisition %d: %s", target, engine_error(ps).c_str());
      double rf[3], read[3];
      read_in_frame(src.layouts[size_t(plane_id)], rf);
      for (int i = 0; i < 3; ++i) read[i] = rf[0] * ex.e_u[i] + rf[1] * ex.e_n[i] + rf[2] * ex.e_v[i];
      std::snprintf(plan, sizeof plan, "%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g", ex.centre_mm[0], ex.centre_mm[1],
                    ex.centre_mm[2], ex.e_n[0], ex.e_n[1], ex.e_n[2], read[0], read[1], read[2]);
    }
    std::fprintf(f, "%d,%d,%d,%s,%d,%s,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%s,%s\n", t, order[size_t(t)], h, ts,
                 int(lost_at[size_t(t)]), tt, double(p[0]), double(p[1]), double(p[2]), double(p[3]), wr[0], wr[1],
                 wr[2], centre, plan);
  };
  for (int t = 0; t < T; ++t) {
    row(t, 0, &newest[size_t(t) * DPMT_POSE_SIZE]);
    for (int h = 1; h <= m; ++h) row(t, h, &predictions[(size_t(t) * size_t(m) + size_t(h - 1)) * DPMT_POSE_SIZE]);
  }

  const Latency lp = latency(push_ms), la = latency(advance_ms);
  auto lat = [](const Latency& l) {
    return nlohmann::ordered_json{{"p50", l.p50}, {"p99", l.p99}, {"max", l.max}, {"mean", l.mean}};
  };
  nlohmann::ordered_json j;
  j["version"] = dpmt_version();
  j["model"] = o.model;
  j["input"] = o.input;
  j["output"] = o.output;
  j["stack_size"] = {src.size[0], src.size[1], src.size[2]};
  j["pixel_spacing_mm"] = {layout.swap_ij ? layout.spacing_b_mm : layout.spacing_a_mm,
                           layout.swap_ij ? layout.spacing_a_mm : layout.spacing_b_mm};
  j["format"] = src.format;
  j["datatype"] = src.datatype;
  j["model_input_size"] = info.input_size;
  j["kernels"] = info.kernels ? info.kernels : "";
  j["slices"] = T;
  j["lost_slices"] = lost;
  j["lost_slice_indices"] = lost_slices;
  j["centring"] = by_mask ? "slice_mask" : "brain_centre";
  if (by_mask) j["mask"] = o.mask;
  j["order"] = order_desc;
  j["acquisition_order"] = order;
  j["window"] = window;
  j["training_window"] = info.training_window;
  j["horizon"] = o.horizon;
  j["threads"] = o.threads;
  j["precision"] = o.precision == DPMT_PRECISION_BF16            ? "bf16"
                   : o.precision == DPMT_PRECISION_BF16_WEIGHTS ? "bf16w"
                                                                : "fp32";
  j["rows"] = int64_t(T) * (m + 1);
  j["slice_duration_s"] = timed ? nlohmann::ordered_json(src.slice_duration_s) : nlohmann::ordered_json();
  j["columns"] = {
      {"t", "acquisition index (0 = the first slice pushed)"},
      {"slice", "stack index (third axis) of acquisition t's slice"},
      {"horizon", "0: the estimate for acquisition t; h >= 1: the prediction, made after acquisition t, for acquisition t + h"},
      {"target_slice", "stack index of acquisition t + horizon; empty beyond the last acquisition"},
      {"lost", "1 when acquisition t's slice was lost (all zero, or no nonzero pixel inside its mask)"},
      {"time_s", "time of acquisition t + horizon after the first acquisition, from the header's slice_duration; empty when the header has none"},
      {"rx,ry,rz", "rotation of the brain as an angle-axis vector (radians) in the slice frame F = [e_u, e_n, e_v] (docs/DESIGN.md, Poses and units)"},
      {"z", "slice position: offset of the slice plane from the brain centre along the slice normal e_n, mm, plus 64"},
      {"wrx,wry,wrz", "rotation of the brain from its canonical (atlas) frame to the world frame, F R, as an angle-axis vector (radians)"},
      {"cx,cy,cz", "brain centre in world mm: the target acquisition's plane at the in-plane position of acquisition t's canvas centre (its mask centroid), minus (z - 64) e_n; empty beyond the last acquisition"}};
  j["columns"]["px,py,pz"] = "prediction rows (horizon >= 1) after the reference: centre of the plane to excite (world mm) so that acquisition t + horizon images the anatomical slice its planned plane held at the reference pose; empty otherwise";
  j["columns"]["nx,ny,nz"] = "that plane's normal (unit, world)";
  j["columns"]["ux,uy,uz"] = "that plane's read direction: the stack's voxel axis i, moved with the plane (unit, world)";
  auto v3 = [](const double* v) { return nlohmann::ordered_json{v[0], v[1], v[2]}; };
  j["frame"] = {
      {"world", src.world},
      {"affine_source", src.affine_source},
      {"frames_vary", frames_vary},
      {"in_plane", {{"swap_ij", bool(layout.swap_ij)}, {"flip_a", bool(layout.flip_a)}, {"flip_b", bool(layout.flip_b)}}},
      {"e_u", v3(layout.slice0.e_u)},
      {"e_n", v3(layout.slice0.e_n)},
      {"e_v", v3(layout.slice0.e_v)},
      {"pixel_spacing_mm", {layout.spacing_a_mm, layout.spacing_b_mm}},
      {"slice_spacing_mm", layout.slice_spacing_mm},
      {"acquisition_step_mm", step_mm},
      {"normal_angle_deg", layout.normal_angle_deg},
      {"training_slice_normal", normal_name(info.training_slice_normal)},
      {"training_gap_mm", info.training_gap_mm}};
  if (ref >= 0)
    j["prescription_reference"] = {{"acquisition", ref}, {"slice", order[size_t(ref)]},
                                   {"rotation_world", v3(ref_rot)}, {"brain_centre_mm", v3(ref_centre)}};
  else
    j["prescription_reference"] = nullptr;
  j["warnings"] = warnings;
  j["push_latency_ms"] = lat(lp);
  j["advance_latency_ms"] = lat(la);
  // Reconstruction hand-off: per slice, T(x) = c + D^T (x - c) to the reference pose.
  if ((tfm_dir || dof_dir) && ref < 0) fail(kRunError, "every slice was lost: nothing to export");
  if (tfm_dir || dof_dir) {
    const bool lps_input = src.format == "ISMRMRD";
    std::vector<int> acq_of(src.pixels.size(), -1);
    for (int t = 0; t < T; ++t) acq_of[size_t(order[size_t(t)])] = t;
    const std::string name = stack_name(o.input);
    for (size_t id = 0; id < src.pixels.size(); ++id) {
      const int t = acq_of[id];
      // the pose of the slice: its estimate; for a lost slice the prediction made one
      // acquisition before it (none: the reference pose, the identity)
      const float* pose = nullptr;
      if (t >= 0 && !lost_at[size_t(t)]) pose = &newest[size_t(t) * DPMT_POSE_SIZE];
      else if (t >= 1 && m >= 1 && !lost_at[size_t(t - 1)]) pose = &predictions[(size_t(t - 1) * size_t(m)) * DPMT_POSE_SIZE];
      double w[3] = {ref_rot[0], ref_rot[1], ref_rot[2]}, R[9], tr[3];
      if (pose) {
        const dpmt_slice_frame fr = src.frame(int(id));
        const float cc[2] = {0.f, 0.f};  // (only the rotation is used)
        st = dpmt_pose_to_world(&fr, cc, pose, w, nullptr);
        if (st) fail(kRunError, "cannot convert slice %zu's pose: %s", id, engine_error(st).c_str());
      }
      st = dpmt_slice_to_reference(ref_rot, w, ref_centre, R, tr);
      if (st) fail(kRunError, "cannot compute slice %zu's transform: %s", id, engine_error(st).c_str());
      if (tfm_dir && t >= 0 && !lost_at[size_t(t)]) {  // NiftyMIC: LPS; lost slices are left out
        double Rl[9], tl[3];
        std::memcpy(Rl, R, sizeof R);
        std::memcpy(tl, tr, sizeof tr);
        if (!lps_input) to_other_frame(Rl, tl);
        const double origin[3] = {0, 0, 0};
        tfm_dir->write(name + "_slice" + std::to_string(id) + ".tfm", dpmt::cli::itk_euler_tfm(Rl, origin, tl));
      }
      if (dof_dir) {  // SVRTK: NIfTI world; one per stack slice, transformation<k>.dof
        if (lps_input) to_other_frame(R, tr);
        double params[6];
        dpmt::cli::mirtk_rigid_parameters(R, tr, params);
        dof_dir->write("transformation" + std::to_string(id) + ".dof", dpmt::cli::mirtk_rigid_dof(params));
      }
    }
  }
  if (tfm_dir)
    j["export_tfm"] = {{"directory", tfm_dir->path()}, {"files", tfm_dir->count()},
                       {"convention", "ITK Euler3DTransform, LPS, slice to reference-pose volume (NiftyMIC --dir-input-mc)"}};
  if (dof_dir)
    j["export_dof"] = {{"directory", dof_dir->path()}, {"files", dof_dir->count()},
                       {"convention", "MIRTK rigid, NIfTI world, slice to reference-pose volume (SVRTK -transformations)"}};
  const std::string js = j.dump(2) + "\n";

  // The directories first, then the files; if the files cannot be committed, the directories
  // are taken back, so a run still replaces all of its outputs or none.
  if (tfm_dir) tfm_dir->commit();
  if (dof_dir) dof_dir->commit();
  try {
    if (summary) {
      std::fputs(js.c_str(), summary->file());
      commit_all({&csv, summary.get()});
    } else {
      commit_all({&csv});
    }
  } catch (const Failure&) {
    if (tfm_dir) tfm_dir->uncommit();
    if (dof_dir) dof_dir->uncommit();
    throw;
  }
  if (!summary) {
    std::fputs(js.c_str(), stdout);
    std::fflush(stdout);
  }
  return 0;
}

}  // namespace

int track_main(int argc, char** argv) {
  try {
    Options o;
    if (!parse_options(argc, argv, &o)) return 0;
    return run(o);
  } catch (const Failure& f) {
    std::fprintf(stderr, "dpmt track: error: %s\n", f.message.c_str());
    return f.code;
  } catch (const std::bad_alloc&) {
    std::fprintf(stderr, "dpmt track: error: out of memory\n");
    return 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "dpmt track: error: %s\n", e.what());
    return 1;
  } catch (...) {
    std::fprintf(stderr, "dpmt track: error: unexpected failure\n");
    return 1;
  }
}
