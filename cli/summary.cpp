// SPDX-License-Identifier: Apache-2.0
// The JSON summary of a run (cli/outputs.h; keys listed in cli/README.md, "Output").
#include <cstdio>

#include "cli/columns.h"
#include "cli/latency.h"
#include "cli/outputs.h"
#include "cli/precision.h"

namespace dpmt::cli {
namespace {

using json = nlohmann::ordered_json;

json v3(const double* v) { return json{v[0], v[1], v[2]}; }

json latency_json(const std::vector<double>& ms) {
  const Latency l = latency(ms);
  return json{{"p50", l.p50}, {"p99", l.p99}, {"max", l.max}, {"mean", l.mean}};
}

json columns_json() {
  json j = json::object();
  for (const Column& c : csv_columns()) j[c.names] = {{"meaning", c.meaning}, {"unit", c.unit}};
  return j;
}

json frame_json(const RunRecord& run) {
  const dpmt_stack_layout& L = run.acq->layouts[size_t(run.acq->order[0])];  // the first acquisition's
  return json{{"world", run.acq->world_desc},
              {"affine_source", run.acq->affine_source},
              {"frames_vary", run.frames_vary},
              {"in_plane", {{"swap_ij", bool(L.swap_ij)}, {"flip_a", bool(L.flip_a)}, {"flip_b", bool(L.flip_b)}}},
              {"e_u", v3(L.slice0.e_u)},
              {"e_n", v3(L.slice0.e_n)},
              {"e_v", v3(L.slice0.e_v)},
              {"pixel_spacing_mm", {L.spacing_a_mm, L.spacing_b_mm}},
              {"slice_spacing_mm", L.slice_spacing_mm},
              {"acquisition_step_mm", run.step_mm},
              {"normal_angle_deg", L.normal_angle_deg},
              {"training_slice_normal", normal_name(run.info.training_slice_normal)},
              {"training_gap_mm", run.info.training_gap_mm}};
}

json summary_json(const RunRecord& run, const std::vector<std::unique_ptr<Sink>>& sinks) {
  const Acquisition& acq = *run.acq;
  const Track& tr = *run.track;
  const dpmt_stack_layout& L = acq.layouts[size_t(acq.order[0])];
  const bool by_mask = run.info.centring == DPMT_CENTRING_SLICE_MASK;
  json j;
  j["version"] = dpmt_version();
  j["model"] = run.model_path;
  j["input"] = run.input_path;
  j["output"] = run.output_path;
  j["stack_size"] = {acq.size[0], acq.size[1], acq.size[2]};
  j["pixel_spacing_mm"] = {L.swap_ij ? L.spacing_b_mm : L.spacing_a_mm, L.swap_ij ? L.spacing_a_mm : L.spacing_b_mm};
  j["format"] = acq.format;
  j["datatype"] = acq.datatype;
  j["model_input_size"] = run.info.input_size;
  j["kernels"] = run.info.kernels ? run.info.kernels : "";
  j["slices"] = tr.slices;
  j["lost_slices"] = tr.lost_slices.size();
  j["lost_slice_indices"] = tr.lost_slices;
  j["centring"] = by_mask ? "slice_mask" : "brain_centre";
  if (by_mask) j["mask"] = run.mask_path;
  j["order"] = acq.order_desc;
  j["acquisition_order"] = acq.order;
  j["window"] = run.window;
  j["training_window"] = run.info.training_window;
  j["horizon"] = run.horizon;
  j["threads"] = run.threads;
  j["precision"] = precision_name(run.precision);
  j["rows"] = int64_t(tr.slices) * (tr.horizon + 1);
  j["slice_duration_s"] = acq.slice_duration_s > 0 ? json(acq.slice_duration_s) : json();
  j["columns"] = columns_json();
  j["frame"] = frame_json(run);
  const Reference& ref = run.reference;
  if (ref.t >= 0)
    j["prescription_reference"] = {{"acquisition", ref.t}, {"slice", acq.order[size_t(ref.t)]},
                                   {"rotation_world", v3(ref.rotation)}, {"brain_centre_mm", v3(ref.centre)}};
  else
    j["prescription_reference"] = nullptr;
  int steered = 0;
  for (const WorldPose& w : run.poses) steered += w.has_plane && w.steered;
  const dpmt_tracker_config& g = run.tracker;
  j["steering"] = {{"gate_deg", g.gate_deg}, {"persistence", g.persistence}, {"ramp_deg", g.ramp_deg},
                   {"gate_anchors", g.gate_anchors}, {"steered_acquisitions", steered}};
  j["warnings"] = run.warnings;
  j["push_latency_ms"] = latency_json(tr.push_ms);
  j["advance_latency_ms"] = latency_json(tr.advance_ms);
  for (const auto& s : sinks) s->describe(&j);
  return j;
}

class SummarySink : public Sink {
 public:
  SummarySink(const std::string& path, const std::vector<std::unique_ptr<Sink>>* others) : others_(others) {
    if (path != "-") file_ = std::make_unique<OutputFile>(path);
  }
  OutputFile* file() override { return file_.get(); }
  void write(const RunRecord& run) override {
    text_ = summary_json(run, *others_).dump(2) + "\n";
    if (file_) std::fputs(text_.c_str(), file_->file());
  }
  void after_commit() override {
    if (file_) return;
    std::fputs(text_.c_str(), stdout);
    std::fflush(stdout);
  }

 private:
  const std::vector<std::unique_ptr<Sink>>* others_;
  std::unique_ptr<OutputFile> file_;
  std::string text_;
};

}  // namespace

std::unique_ptr<Sink> summary_sink(const std::string& path, const std::vector<std::unique_ptr<Sink>>* others) {
  return std::make_unique<SummarySink>(path, others);
}

}  // namespace dpmt::cli
