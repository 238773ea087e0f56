// SPDX-License-Identifier: Apache-2.0
// dpmt track: the command as a short sequence of named steps (cli/README.md, "dpmt track").
//
// The rooms it walks through, in order: the input registry reads the acquisition
// (cli/acquisition.h: NIfTI, ISMRMRD), the tracking loop pushes it through a session and
// computes the world poses (cli/tracking.h), and the sinks write the CSV, the summary and the
// exports and commit them together (cli/outputs.h, cli/atomic_output.h). Errors are
// cli::Error, reported once with their exit status (cli/error.h).
#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "cli/acquisition.h"
#include "cli/atomic_output.h"
#include "cli/columns.h"
#include "cli/command_line.h"
#include "cli/error.h"
#include "cli/outputs.h"
#include "cli/precision.h"
#include "cli/tracking.h"
#include "dpmt/dpmt.h"

namespace dpmt::cli {
namespace {

struct Options {
  std::string model, input, output, summary, mask;
  std::string order;  // empty: not given
  int window = 0;     // 0: the model's training window
  int horizon = 10;
  int threads = 1;
  int precision = DPMT_PRECISION_FP32;
  bool quiet = false;
  int reference = -1;  // acquisition whose estimate is the prescription's reference; -1: the first not lost
  // the tracker's gate (--gate, --persistence, --ramp, --anchors); open_tracker fills in the rest
  dpmt_tracker_config tracker = dpmt_tracker_default_config();
  std::string ismrmrd_group = "dataset", ismrmrd_images;  // ISMRMRD input: dataset group, image variable
  std::string export_tfm, export_dof;  // reconstruction hand-off directories
};

const char* const kDescription =
    "Tracks an acquisition: pushes the slices of a 3D NIfTI stack data[a, b, slice] (or an ISMRMRD\n"
    "image series) through the streaming engine in acquisition order and writes, for every\n"
    "acquired slice t, the pose estimate of that slice (horizon 0) and the predictions for the next\n"
    "acquisitions (horizon 1..M) as CSV, one row per (t, horizon), with the columns listed below.\n"
    "The stack's affine (sform, else qform) gives the slice frame and pixel size; in-plane flips and\n"
    "swaps are undone before inference.";

// The help's footer: the CSV columns (cli/columns.cpp), the all-or-none outputs, the exit status.
std::string footer() {
  return "CSV columns (header " + csv_header() + "):\n" + columns_help(100) +
         "\n"
         "Outputs are written under temporary names and moved into place only when all are\n"
         "complete (all replaced, or none); an output path that names an input, a directory, a\n"
         "symbolic link, a device or a read-only file is refused.\n"
         "\n"
         "Exit status: 0 on success, 2 for a usage error, 1 for any other error (one line on\n"
         "standard error starting 'dpmt track: error:').";
}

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
  app.footer(footer());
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
  app.add_option("--precision", precision, precision_help())
      ->check(CLI::IsMember(precision_names()))->capture_default_str();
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
  app.add_option("--gate", o->tracker.gate_deg,
                 "the tracker's gate (degrees): it steers the next slice only when the prediction and the\n"
                 "last --persistence estimates have all moved at least this far (the mean rotation from\n"
                 "the first --anchors slices; 0: always; negative: never)")
      ->type_name("DEG")->check(CLI::Range(-1.0f, 180.0f))->capture_default_str();
  app.add_option("--persistence", o->tracker.persistence, "estimates in a row beyond the gate before the tracker steers")
      ->type_name("N")->check(CLI::Range(1, 64))->capture_default_str();
  app.add_option("--ramp", o->tracker.ramp_deg,
                 "a soft gate (degrees): a prediction that moved m >= --gate is steered min(1, (m - gate) /\n"
                 "ramp) of the way; 0: the whole way")
      ->type_name("DEG")->check(CLI::Range(0.0f, 180.0f))->capture_default_str();
  app.add_option("--anchors", o->tracker.gate_anchors,
                 "the gate measures motion from each of the first N slices not lost from the reference on\n"
                 "(those older than the slice measured) and takes the mean")
      ->type_name("N")->check(CLI::Range(1, 8))->capture_default_str();
  app.add_option("--summary", o->summary, "write the run summary (JSON) to PATH; - for standard output (default: none)")
      ->type_name("PATH")->check(non_empty);
  app.add_flag("-q,--quiet", o->quiet, "no progress or notes on standard error");
  bool version = false;
  app.add_flag("-V,--version", version, "print the version and exit");
  // --version alone does not need the required options
  for (int i = 0; i < argc; ++i)
    if (!std::strcmp(argv[i], "--version") || !std::strcmp(argv[i], "-V")) {
      std::printf("dpmt %s\n", dpmt_version());
      return false;
    }
  if (!parse_command_line(app, argc, argv)) return false;
  o->precision = precision_value(precision);
  return true;
}

// ------------------------------------------------------------------------------- steps
// The inputs a run reads (an output must not be any of them): for a .hdr, its .img too.
NamedPaths run_inputs(const Options& o) {
  NamedPaths in = {{"--model", o.model}, {"--input", o.input}};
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

OutputPaths output_paths(const Options& o) { return OutputPaths{o.output, o.summary, o.export_tfm, o.export_dof}; }

void load_model(const Options& o, ModelHandle* model, dpmt_model_info* info) {
  dpmt_status st = dpmt_model_load_file(o.model.c_str(), &model->h);
  if (st) fail(kExitFailure, "cannot load model %s: %s", o.model.c_str(), engine_error(st).c_str());
  st = dpmt_model_get_info(model->h, info);
  if (st) fail(kExitFailure, "cannot query model %s: %s", o.model.c_str(), engine_error(st).c_str());
}

// The model's centring decides whether a mask is needed (and allowed).
InputRequest input_request(const Options& o, dpmt_model* model, const dpmt_model_info& info) {
  InputRequest r;
  r.by_mask = info.centring == DPMT_CENTRING_SLICE_MASK;
  if (!r.by_mask && !o.mask.empty())
    fail(kExitUsage, "model %s was trained on slices centred on the brain centre (centring "
         "brain_centre) and takes no --mask", o.model.c_str());
  r.input = o.input;
  r.mask = o.mask;
  r.order = o.order;
  r.ismrmrd_group = o.ismrmrd_group;
  r.ismrmrd_images = o.ismrmrd_images;
  r.quiet = o.quiet;
  r.model = model;
  return r;
}

// A slice normal further than this from the training normal is a warning.
constexpr double kNormalWarningDeg = 20.0;
// An acquisition step (distance between consecutive acquisitions along the normal) that
// differs from the training gap by more than this fraction is a warning.
constexpr double kGapWarningFraction = 0.1;

// What the model was not trained for, as warnings (also on stderr unless --quiet).
std::vector<std::string> warnings_for(const Options& o, const RunRecord& run) {
  const Acquisition& acq = *run.acq;
  const dpmt_model_info& info = run.info;
  const dpmt_stack_layout& layout = acq.layouts[size_t(acq.order[0])];  // the first acquisition's
  std::vector<std::string> w;
  char buf[320];
  if (run.window != info.training_window) {
    std::snprintf(buf, sizeof buf, "--window %d differs from the model's training window %d: the model has not "
                  "been trained or evaluated for it", run.window, info.training_window);
    w.push_back(buf);
  }
  if (acq.affine_source == "pixdim")
    w.push_back("the input header has no orientation (no sform or qform): the slices are taken as stored, "
                "and world poses are in voxel axes scaled by the pixel sizes");
  if (layout.normal_angle_deg > kNormalWarningDeg) {
    std::snprintf(buf, sizeof buf, "the slice normal is %.1f degrees from the model's training slice normal (%s): "
                  "the model was trained on %s slices only", layout.normal_angle_deg,
                  normal_name(info.training_slice_normal), normal_name(info.training_slice_normal));
    w.push_back(buf);
  }
  if (acq.order.size() > 1 && std::fabs(run.step_mm - info.training_gap_mm) > kGapWarningFraction * info.training_gap_mm) {
    std::snprintf(buf, sizeof buf, "consecutive acquisitions are %.3g mm apart along the slice normal (median; "
                  "slice spacing %.3g mm, order %s), the model was trained with %.3g mm", run.step_mm,
                  double(layout.slice_spacing_mm), acq.order_desc.c_str(), double(info.training_gap_mm));
    w.push_back(buf);
  }
  if (run.frames_vary) w.push_back("the slices do not share one orientation: the model was trained on parallel slices");
  if (!o.quiet)
    for (const std::string& s : w) std::fprintf(stderr, "dpmt track: warning: %s\n", s.c_str());
  return w;
}

// The tracker of the run: the options' gate with the run's window, threads, precision, horizon and
// reference; its config is kept in the run record (the summary's `steering`).
void open_tracker(const Options& o, dpmt_model* model, RunRecord* run, TrackerHandle* tracker) {
  dpmt_tracker_config cfg = o.tracker;
  cfg.window = run->window;
  cfg.threads = o.threads;
  cfg.precision = o.precision;
  cfg.horizon = o.horizon;  // 0: the tracker's one (its next plane), none of it written
  cfg.reference = o.reference;
  const dpmt_status st = dpmt_tracker_create(model, &cfg, &tracker->h);
  if (st)
    fail(kExitUsage, "cannot create a tracker with --window %d, --horizon %d: %s", run->window, o.horizon,
         engine_error(st).c_str());
  run->tracker = cfg;
}

int run(const Options& o) {
  if (!file_exists(o.input)) fail(kExitFailure, "input file %s does not exist", o.input.c_str());
  check_output_paths(output_paths(o), run_inputs(o));  // fail early on what needs no work

  ModelHandle model;
  RunRecord run;
  load_model(o, &model, &run.info);
  const Acquisition acq = read_acquisition(input_request(o, model.h, run.info));  // the input checked first
  if (run.info.centring == DPMT_CENTRING_SLICE_MASK && o.mask.empty())
    fail(kExitUsage, "model %s centres each slice on its brain mask (centring slice_mask): give the input's brain "
         "mask with %s", o.model.c_str(),
         acq.format == "ISMRMRD" ? "--mask MASK.h5 (an ISMRMRD file of the same images, nonzero = brain; "
                                   "cli/README.md, \"ISMRMRD input\", says how to write one)"
                                 : "--mask MASK.nii.gz (a NIfTI on the stack's grid, nonzero = brain)");
  run.model_path = o.model, run.input_path = o.input, run.output_path = o.output, run.mask_path = o.mask;
  run.window = o.window ? o.window : run.info.training_window;
  run.horizon = o.horizon, run.threads = o.threads, run.precision = o.precision;
  run.acq = &acq;
  run.step_mm = acquisition_step_mm(acq);
  run.frames_vary = frames_vary(acq);
  run.warnings = warnings_for(o, run);

  TrackerHandle tracker;
  open_tracker(o, model.h, &run, &tracker);
  Outputs outputs(output_paths(o));  // opened now: an unusable output fails before the work

  const Track track = track_acquisition(tracker.h, acq, o.input, o.horizon, o.quiet);
  run.track = &track;
  run.reference = choose_reference(acq, track, o.reference);
  if (run.reference.t < 0 && !o.quiet) std::fprintf(stderr, "dpmt track: note: every slice was lost; no prescription\n");
  run.poses = world_poses(acq, track);
  if (outputs.wants_transforms()) run.transforms = slice_transforms(acq, track, run.reference);
  outputs.write_and_commit(run);
  return kExitOk;
}

int track_command(int argc, char** argv) {
  Options o;
  if (!parse_options(argc, argv, &o)) return kExitOk;
  return run(o);
}

}  // namespace
}  // namespace dpmt::cli

int track_main(int argc, char** argv) { return dpmt::cli::guarded("dpmt track", dpmt::cli::track_command, argc, argv); }
