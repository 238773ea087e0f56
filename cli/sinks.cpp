// SPDX-License-Identifier: Apache-2.0
// The CSV and the reconstruction exports (cli/outputs.h), and the commit of all sinks together.
#include <cstdio>
#include <cstring>

#include "cli/columns.h"
#include "cli/error.h"
#include "cli/outputs.h"
#include "cli/recon_export.h"

namespace dpmt::cli {
namespace {

// ------------------------------------------------------------------ CSV
// One row per (acquisition t, horizon h), columns as cli/columns.cpp describes them; values
// printed with %.9g (exact float round trips).
class CsvSink : public Sink {
 public:
  explicit CsvSink(const std::string& path) : file_(path) {}
  OutputFile* file() override { return &file_; }
  void write(const RunRecord& run) override {
    const Acquisition& acq = *run.acq;
    const Track& tr = *run.track;
    const int T = tr.slices;
    const bool timed = acq.slice_duration_s > 0;
    FILE* f = file_.file();
    std::fprintf(f, "%s\n", csv_header().c_str());
    for (const WorldPose& w : run.poses) {
      char ts[32] = "", tt[32] = "", centre[96] = ",,", plan[320] = ",,,,,,,,,";
      if (w.target < T) std::snprintf(ts, sizeof ts, "%d", acq.order[size_t(w.target)]);
      if (timed) std::snprintf(tt, sizeof tt, "%.9g", double(w.target) * acq.slice_duration_s);
      if (w.has_centre) std::snprintf(centre, sizeof centre, "%.9g,%.9g,%.9g", w.centre[0], w.centre[1], w.centre[2]);
      if (w.has_plane)
        std::snprintf(plan, sizeof plan, "%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%d", w.plane_centre[0],
                      w.plane_centre[1], w.plane_centre[2], w.plane_normal[0], w.plane_normal[1], w.plane_normal[2],
                      w.plane_read[0], w.plane_read[1], w.plane_read[2], int(w.steered));
      const float* p = w.pose;
      std::fprintf(f, "%d,%d,%d,%s,%d,%s,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%s,%s\n", w.t, acq.order[size_t(w.t)],
                   w.horizon, ts, int(tr.lost[size_t(w.t)]), tt, double(p[0]), double(p[1]), double(p[2]),
                   double(p[3]), w.rotation[0], w.rotation[1], w.rotation[2], centre, plan);
    }
  }

 private:
  OutputFile file_;
};

// ------------------------------------------------------------------ exports
// A rigid transform x -> R x + t (R row-major) in the other world frame: with
// P = diag(-1, -1, 1), R' = P R P and t' = P t (RAS <-> LPS).
void to_other_frame(double R[9], double t[3]) {
  const double p[3] = {-1.0, -1.0, 1.0};
  for (int i = 0; i < 3; ++i) {
    t[i] *= p[i];
    for (int j = 0; j < 3; ++j) R[3 * i + j] *= p[i] * p[j];
  }
}

// The transform in the world a tool reads: `lps` true for ITK's LPS, false for NIfTI's RAS.
void in_world(const Acquisition& acq, const SliceTransform& x, bool lps, double R[9], double t[3]) {
  std::memcpy(R, x.R, sizeof x.R);
  std::memcpy(t, x.t, sizeof x.t);
  if ((acq.world == World::lps) != lps) to_other_frame(R, t);
}

std::string stack_name(const std::string& path) {
  std::string base = path.substr(path.find_last_of('/') == std::string::npos ? 0 : path.find_last_of('/') + 1);
  for (const char* ext : {".nii.gz", ".nii", ".hdr.gz", ".hdr", ".h5", ".mrd"}) {
    const size_t n = std::strlen(ext);
    if (base.size() > n && base.compare(base.size() - n, n, ext) == 0) return base.substr(0, base.size() - n);
  }
  return base;
}

class ExportSink : public Sink {
 public:
  ExportSink(const char* option, const std::string& path, const char* convention)
      : dir_(option, path), key_(option + 2), convention_(convention) {
    for (char& c : key_)
      if (c == '-') c = '_';
  }
  OutputDir* dir() override { return &dir_; }
  bool wants_transforms() const override { return true; }
  void describe(nlohmann::ordered_json* j) const override {
    (*j)[key_] = {{"directory", dir_.path()}, {"files", dir_.count()}, {"convention", convention_}};
  }

 protected:
  OutputDir dir_;

 private:
  std::string key_;
  const char* convention_;
};

// NiftyMIC: one ITK Euler3DTransform per tracked slice, LPS; lost and untracked slices are left out.
class TfmSink : public ExportSink {
 public:
  explicit TfmSink(const std::string& path)
      : ExportSink("--export-tfm", path,
                   "ITK Euler3DTransform, LPS, slice to reference-pose volume (NiftyMIC --dir-input-mc)") {}
  void write(const RunRecord& run) override {
    const std::string name = stack_name(run.input_path);
    const double origin[3] = {0, 0, 0};
    for (const SliceTransform& x : run.transforms) {
      if (!x.estimated) continue;
      double R[9], t[3];
      in_world(*run.acq, x, true, R, t);
      dir_.write(name + "_slice" + std::to_string(x.id) + ".tfm", itk_euler_tfm(R, origin, t));
    }
  }
};

// SVRTK: one MIRTK rigid transformation per stack slice, transformation<k>.dof, NIfTI world.
class DofSink : public ExportSink {
 public:
  explicit DofSink(const std::string& path)
      : ExportSink("--export-dof", path,
                   "MIRTK rigid, NIfTI world, slice to reference-pose volume (SVRTK -transformations)") {}
  void write(const RunRecord& run) override {
    for (const SliceTransform& x : run.transforms) {
      double R[9], t[3], params[6];
      in_world(*run.acq, x, false, R, t);
      mirtk_rigid_parameters(R, t, params);
      dir_.write("transformation" + std::to_string(x.id) + ".dof", mirtk_rigid_dof(params));
    }
  }
};

}  // namespace

std::unique_ptr<Sink> csv_sink(const std::string& path) { return std::make_unique<CsvSink>(path); }
std::unique_ptr<Sink> tfm_sink(const std::string& dir) { return std::make_unique<TfmSink>(dir); }
std::unique_ptr<Sink> dof_sink(const std::string& dir) { return std::make_unique<DofSink>(dir); }

// ------------------------------------------------------------------ all of them
const std::string kNone;  // an output not written to a path

void check_output_paths(const OutputPaths& paths, const NamedPaths& inputs) {
  check_output("--output", paths.csv, inputs);
  if (!paths.summary.empty() && paths.summary != "-") check_output("--summary", paths.summary, inputs);
  // No two outputs may name one path (a file, or a directory for the exports).
  const std::pair<const char*, const std::string*> named[] = {
      {"--output", &paths.csv}, {"--summary", paths.summary == "-" ? &kNone : &paths.summary}, {"--export-tfm", &paths.tfm_dir},
      {"--export-dof", &paths.dof_dir}};
  auto same = [](const std::string& a, const std::string& b) {
    std::string x = a, y = b;
    while (x.size() > 1 && x.back() == '/') x.pop_back();
    while (y.size() > 1 && y.back() == '/') y.pop_back();
    const FileId fa = file_id(x), fb = file_id(y);
    return canonical_output(x) == canonical_output(y) || (fa.exists && fb.exists && fa.dev == fb.dev && fa.ino == fb.ino);
  };
  for (size_t i = 0; i < 4; ++i)
    for (size_t j = i + 1; j < 4; ++j)
      if (!named[i].second->empty() && !named[j].second->empty() && same(*named[i].second, *named[j].second))
        fail(kExitUsage, "%s and %s name the same %s (%s); give two different paths", named[j].first,
             named[i].first, i < 2 && j < 2 ? "file" : "path", named[j].second->c_str());
}

Outputs::Outputs(const OutputPaths& paths) {
  // Directories first, then files: an unusable one fails before the work.
  if (!paths.tfm_dir.empty()) sinks_.push_back(tfm_sink(paths.tfm_dir));
  if (!paths.dof_dir.empty()) sinks_.push_back(dof_sink(paths.dof_dir));
  sinks_.push_back(csv_sink(paths.csv));
  if (!paths.summary.empty()) sinks_.push_back(summary_sink(paths.summary, &sinks_));
}

Outputs::~Outputs() = default;

bool Outputs::wants_transforms() const {
  for (const auto& s : sinks_)
    if (s->wants_transforms()) return true;
  return false;
}

void Outputs::write_and_commit(const RunRecord& run) {
  std::vector<OutputFile*> files;
  std::vector<OutputDir*> dirs;
  for (const auto& s : sinks_) {
    s->write(run);
    if (OutputFile* f = s->file()) files.push_back(f);
    if (OutputDir* d = s->dir()) dirs.push_back(d);
  }
  commit_all(files, dirs);
  for (const auto& s : sinks_) s->after_commit();
}

}  // namespace dpmt::cli
