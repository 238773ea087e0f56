// SPDX-License-Identifier: Apache-2.0
// dpmt command-line tool: info, verify (and track, see cli/track.cpp).
#include <cinttypes>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "cli/command_line.h"
#include "cli/error.h"
#include "cli/precision.h"
#include "cli/tracking.h"
#include "dpmt/dpmt.h"

int track_main(int argc, char** argv);  // cli/track.cpp

namespace {

using dpmt::cli::engine_error;
using dpmt::cli::fail;
using dpmt::cli::kExitFailure;
using dpmt::cli::kExitOk;
using dpmt::cli::kExitUsage;

void usage(FILE* f) {
  std::fprintf(f,
               "usage: dpmt <command> [options]\n"
               "  info MODEL [--window W] [--horizon M]   architecture, parameters, operations, memory plan\n"
               "  verify MODEL                            run the model's embedded self-tests\n"
               "  track --model M --input STACK.nii.gz --output POSES.csv [options]\n"
               "                                          track an acquisition\n"
               "  help [COMMAND]                          this text, or a command's options\n"
               "  -V, --version                           the version\n"
               "`dpmt COMMAND --help` shows a command's options.\n");
}

void load(const std::string& path, dpmt::cli::ModelHandle* model) {
  const dpmt_status st = dpmt_model_load_file(path.c_str(), &model->h);
  if (st) fail(kExitFailure, "cannot load model %s: %s", path.c_str(), engine_error(st).c_str());
}

int info_main(int argc, char** argv) {
  CLI::App app{"Architecture, kernels, parameters, multiply-adds and the session memory plan of a model.",
               "dpmt info"};
  std::string model;
  int window = 0, horizon = 10;
  app.add_option("MODEL", model, "the .dpmt model file")->required()->type_name("PATH");
  app.add_option("--window", window, "window of the memory plan (default: the model's training window)")
      ->check(CLI::Range(1, DPMT_MAX_WINDOW));
  app.add_option("--horizon", horizon, "horizon of the memory plan")->check(CLI::Range(0, DPMT_MAX_HORIZON))
      ->capture_default_str();
  if (!dpmt::cli::parse_command_line(app, argc, argv)) return kExitOk;
  const char* path = model.c_str();
  dpmt::cli::ModelHandle handle;
  load(model, &handle);
  dpmt_model* m = handle.h;
  dpmt_model_info in{};
  dpmt_model_get_info(m, &in);
  if (window == 0) window = in.training_window;
  std::printf("model            %s\n", path);
  const char* v = nullptr;
  for (const char* key : {"source_file", "source_sha256", "converter_version", "created_utc", "notes"})
    if (dpmt_model_get_provenance(m, key, &v) == DPMT_OK && v[0]) std::printf("%-16s %s\n", key, v);
  std::printf("input            1 x %d x %d (%.0f mm field of view, %.3f mm pixels)\n", in.input_size,
              in.input_size, double(in.field_of_view_mm), double(in.field_of_view_mm / in.input_size));
  std::printf("spatial encoder  %d blocks (conv -> batch norm folded -> PReLU -> pool)\n", in.num_blocks);
  std::printf("  %-5s %-8s %-6s %-11s %-11s %-9s %-5s %12s  %s\n", "block", "kernel", "stride",
              "pad t/b/l/r", "channels", "size", "pool", "MACs", "runs as");
  for (int i = 0; i < in.num_blocks; ++i) {
    dpmt_block_info b{};
    dpmt_model_get_block(m, i, &b);
    char pad[32], ch[32], sz[32];
    std::snprintf(pad, sizeof pad, "%d/%d/%d/%d", b.pad_top, b.pad_bottom, b.pad_left, b.pad_right);
    std::snprintf(ch, sizeof ch, "%d->%d", b.in_channels, b.out_channels);
    std::snprintf(sz, sizeof sz, "%d->%d", b.in_size, b.out_size);
    const char* runs = dpmt_model_block_kernel(m, i);
    std::printf("  %-5d %dx%-6d %-6d %-11s %-11s %-9s %-5s %12" PRId64 "  %s\n", i + 1, b.kernel, b.kernel,
                b.stride, pad, ch, sz, b.pool ? "2x2" : "no", b.macs, runs ? runs : "?");
  }
  std::printf("features         %d (flatten C x H x W)\n", in.feature_size);
  std::printf("encoder LSTM     %d -> %d, gates %s\n", in.feature_size, in.hidden_size,
              in.gate_hard_sigmoid ? "hard_sigmoid" : "sigmoid");
  std::printf("decoder LSTM     4 -> %d, free-running\n", in.hidden_size);
  std::printf("heads            %s\n", in.split_heads ? "split (rot xy, rot z, z)" : "single (rot, z)");
  std::printf("training window  %d\n", in.training_window);
  std::printf("decoder output   %s\n", in.decoder_residual ? "increments (previous pose + heads)" : "absolute poses");
  if (in.correction_window > 0)
    std::printf("output correction linear maps fitted on validation acquisitions (estimates from the window's\n"
                "                 others, predictions from the estimates and earlier predictions) for windows\n"
                "                 of 1..%d slices and predictions 1..%d\n",
                in.correction_window, in.correction_horizon);
  else
    std::printf("output correction none (the network's own estimates and predictions)\n");
  std::printf("centring         %s\n", in.centring == DPMT_CENTRING_SLICE_MASK
                                          ? "slice_mask (each slice on its brain mask's centroid; push needs the mask)"
                                          : "brain_centre (slices centred on the brain centre)");
  static const char* const kNormals[] = {"coronal", "axial", "sagittal"};
  std::printf("training slices  %s, %g mm between consecutive acquisitions\n",
              in.training_slice_normal >= 0 && in.training_slice_normal < 3 ? kNormals[in.training_slice_normal]
                                                                            : "unknown",
              double(in.training_gap_mm));
  std::printf("parameters       %" PRId64 " (%.2f M)\n", in.parameters, double(in.parameters) / 1e6);
  const int64_t per_window = int64_t(window) * (in.conv_macs_per_slice + in.encoder_step_macs) +
                             int64_t(horizon) * in.decoder_step_macs;
  const int64_t per_push = in.conv_macs_per_slice + in.encoder_step_macs + int64_t(horizon) * in.decoder_step_macs;
  std::printf("MACs per slice   %" PRId64 " conv + %" PRId64 " encoder step (with input projection and heads)\n",
              in.conv_macs_per_slice, in.encoder_step_macs);
  std::printf("MACs per window  %" PRId64 " (%.3f G; %d slices, %d predictions)\n", per_window,
              double(per_window) / 1e9, window, horizon);
  std::printf("MACs per push    %" PRId64 " (critical path: 1 CNN pass, 1 encoder step, %d decoder steps)\n",
              per_push, horizon);
  dpmt_session_config cfg{window, horizon, 1, DPMT_PRECISION_FP32, 0};
  size_t bytes = 0, align = 0;
  const dpmt_status st = dpmt_session_memory_size(m, &cfg, &bytes, &align);
  if (st) fail(kExitFailure, "memory plan: %s", engine_error(st).c_str());
  std::printf("memory plan      %zu bytes per session (window %d, horizon %d, %zu-byte aligned)\n", bytes,
              window, horizon, align);
  size_t weights = 0;
  const dpmt_status wst = dpmt_model_weight_bytes(m, &weights);
  if (wst) fail(kExitFailure, "weight bytes: %s", engine_error(wst).c_str());
  std::printf("                 + %zu bytes of weights shared by all sessions (every stored form; fp32 alone %" PRId64
              ")\n",
              weights, in.parameters * int64_t(sizeof(float)));
  const char* cap = std::getenv("DPMT_ISA");
  const std::string no_bf16 = cap && *cap ? std::string("not available with DPMT_ISA=") + cap + " on this CPU"
                                          : std::string("not available on this CPU");
  std::printf("kernels          %s (bf16 sessions %s)\n", in.kernels, in.bf16_available ? "available" : no_bf16.c_str());
  std::string runs;  // the session precision modes this CPU runs
  for (const dpmt::cli::Precision& p : dpmt::cli::kPrecisions)
    if (p.value != DPMT_PRECISION_BF16 || in.bf16_available) runs += std::string(runs.empty() ? "" : ", ") + p.name;
  std::printf("precisions       %s  (modes this CPU runs; bf16w, int8w: bf16- and int8-stored matrices)\n",
              runs.c_str());
  std::printf("conv kernels    ");
  for (int i = 0; dpmt_conv_kernel_name(i); ++i) std::printf(" %s%s", i ? "> " : "", dpmt_conv_kernel_name(i));
  std::printf("  (best first: a block runs the first that suits it)\n");
  std::printf("self-tests       %d\n", in.num_self_tests);
  return kExitOk;
}

int verify_main(int argc, char** argv) {
  CLI::App app{"Runs a model's embedded self-tests (PyTorch outputs recorded by the converter) through this "
               "engine and reports the largest error of each.", "dpmt verify"};
  std::string model, precision_name = "fp32";
  app.add_option("MODEL", model, "the .dpmt model file")->required()->type_name("PATH");
  app.add_option("--precision", precision_name,
                 "session precision: " + dpmt::cli::precision_help() + "; each is held to its own tolerance")
      ->check(CLI::IsMember(dpmt::cli::precision_names()));
  if (!dpmt::cli::parse_command_line(app, argc, argv)) return kExitOk;
  const int precision = dpmt::cli::precision_value(precision_name);
  dpmt::cli::ModelHandle handle;
  load(model, &handle);
  dpmt_model* m = handle.h;
  dpmt_model_info in{};
  dpmt_model_get_info(m, &in);
  if (in.num_self_tests == 0) fail(kExitFailure, "%s has no self-test vectors", model.c_str());
  int failed = 0;
  for (int i = 0; i < in.num_self_tests; ++i) {
    dpmt_self_test_result r{};
    const dpmt_status st = dpmt_model_run_self_test_precision(m, i, precision, &r);
    if (st != DPMT_OK && st != DPMT_ERR_SELF_TEST) fail(kExitFailure, "self-test %d: %s", i, engine_error(st).c_str());
    std::printf("self-test %d: window %d horizon %d  max|err| estimates %.3g  predictions %.3g  tolerance %.3g  %s\n",
                i, r.window, r.horizon, double(r.max_abs_error_estimates),
                double(r.max_abs_error_predictions), double(r.tolerance), r.passed ? "PASS" : "FAIL");
    failed += !r.passed;
  }
  std::printf("%s (%s kernels, %s)\n", failed ? "FAILED" : "all self-tests passed", in.kernels, precision_name.c_str());
  return failed ? kExitFailure : kExitOk;
}

int info_command(int argc, char** argv) { return dpmt::cli::guarded("dpmt info", info_main, argc, argv); }
int verify_command(int argc, char** argv) { return dpmt::cli::guarded("dpmt verify", verify_main, argc, argv); }

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    usage(stderr);
    return kExitUsage;
  }
  std::string cmd = argv[1];
  if (cmd == "--help" || cmd == "-h" || (cmd == "help" && argc == 2)) {
    usage(stdout);
    return 0;
  }
  if (cmd == "--version" || cmd == "-V" || cmd == "version") {
    std::printf("dpmt %s\n", dpmt_version());
    return 0;
  }
  if (cmd == "help") {  // dpmt help COMMAND = dpmt COMMAND --help
    static char help_flag[] = "--help";
    char* args[] = {help_flag, nullptr};
    cmd = argv[2];
    if (cmd == "info") return info_command(1, args);
    if (cmd == "verify") return verify_command(1, args);
    if (cmd == "track") return track_main(1, args);
    std::fprintf(stderr, "dpmt: unknown command '%s'\n", cmd.c_str());
    usage(stderr);
    return kExitUsage;
  }
  if (cmd == "info") return info_command(argc - 2, argv + 2);
  if (cmd == "verify") return verify_command(argc - 2, argv + 2);
  if (cmd == "track") return track_main(argc - 2, argv + 2);
  std::fprintf(stderr, "dpmt: unknown command '%s'\n", cmd.c_str());
  usage(stderr);
  return kExitUsage;
}
