// SPDX-License-Identifier: Apache-2.0
// The outputs of `dpmt track` as sinks behind one interface (cli/README.md, "Output" and
// "Reconstruction hand-off"): the CSV, the JSON summary, ITK .tfm and MIRTK .dof exports. Each
// sink owns its temporary (cli/atomic_output.h), is opened before the work so that an unusable
// path fails early, writes from the finished run, and is committed with all the others.
#pragma once
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cli/acquisition.h"
#include "cli/atomic_output.h"
#include "cli/tracking.h"

namespace dpmt::cli {

// A finished run: what was asked, what was read and what was tracked.
struct RunRecord {
  std::string model_path, input_path, output_path, mask_path;
  int window = 0, horizon = 0, threads = 1, precision = DPMT_PRECISION_FP32;
  dpmt_tracker_config tracker{};  // the tracker's config as created (its gate: the summary's `steering`)
  dpmt_model_info info{};
  const Acquisition* acq = nullptr;
  const Track* track = nullptr;
  Reference reference;
  std::vector<WorldPose> poses;               // world_poses()
  std::vector<SliceTransform> transforms;     // slice_transforms(), when a sink wants them
  std::vector<std::string> warnings;
  double step_mm = 0;
  bool frames_vary = false;
};

class Sink {
 public:
  virtual ~Sink() = default;
  // Writes the run into the sink's temporary.
  virtual void write(const RunRecord& run) = 0;
  // Adds the sink's entry to the summary (exports: directory, files, convention).
  virtual void describe(nlohmann::ordered_json*) const {}
  virtual OutputFile* file() { return nullptr; }
  virtual OutputDir* dir() { return nullptr; }
  virtual bool wants_transforms() const { return false; }
  // After every output is in place (the summary without a path goes to standard output then).
  virtual void after_commit() {}
};

// Where the outputs go; empty: not asked for; the summary "-": standard output.
struct OutputPaths {
  std::string csv, summary, tfm_dir, dof_dir;
};

// Refuses (Error) output paths that are inputs, name one path twice, or name what must not be
// replaced (check_output). Run before any work.
void check_output_paths(const OutputPaths& paths, const NamedPaths& inputs);

// The run's sinks. The constructor opens every sink (an unusable directory or file fails here,
// before the tracking); write_and_commit() writes them all, the summary last, and commits them
// together: all outputs are replaced, or none.
class Outputs {
 public:
  explicit Outputs(const OutputPaths& paths);
  ~Outputs();
  bool wants_transforms() const;
  void write_and_commit(const RunRecord& run);

 private:
  std::vector<std::unique_ptr<Sink>> sinks_;  // the summary sink last
};

// The sinks (cli/sinks.cpp, cli/summary.cpp).
std::unique_ptr<Sink> csv_sink(const std::string& path);
std::unique_ptr<Sink> tfm_sink(const std::string& dir);
std::unique_ptr<Sink> dof_sink(const std::string& dir);
// The summary describes the run and every other sink; with the path "-" it goes to stdout
// after the commit.
std::unique_ptr<Sink> summary_sink(const std::string& path, const std::vector<std::unique_ptr<Sink>>* others);

}  // namespace dpmt::cli
