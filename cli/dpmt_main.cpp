// dpmt command-line tool: info, verify (and track, see cli/track.cpp).
#include <cinttypes>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "dpmt/dpmt.h"

int track_main(int argc, char** argv);  // cli/track.cpp

namespace {

void usage(FILE* f) {
  std::fprintf(f,
               "usage: dpmt <command> [options]\n"
               "  info MODEL [--window W] [--horizon M]   architecture, parameters, operations, memory plan\n"
               "  verify MODEL                            run the model's embedded self-tests\n"
               "  track --model M --input STACK.nii.gz --output POSES.csv [options]\n"
               "                                          track an acquisition (dpmt track --help)\n");
}

int fail(const char* what, dpmt_status st) {
  std::fprintf(stderr, "dpmt: %s: %s (%s)\n", what, dpmt_last_error(), dpmt_status_name(st));
  return st == DPMT_ERR_SELF_TEST ? 1 : 2;
}

bool parse_int(const char* s, int* out) {
  char* end = nullptr;
  long v = std::strtol(s, &end, 10);
  if (!s[0] || *end || v < -1000000 || v > 1000000) return false;
  *out = int(v);
  return true;
}

int info_main(int argc, char** argv) {
  if (argc < 1) {
    usage(stderr);
    return 2;
  }
  const char* path = argv[0];
  int window = 0, horizon = 10;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--window") && i + 1 < argc && parse_int(argv[i + 1], &window)) {
      ++i;
    } else if (!std::strcmp(argv[i], "--horizon") && i + 1 < argc && parse_int(argv[i + 1], &horizon)) {
      ++i;
    } else {
      std::fprintf(stderr, "dpmt info: unknown or incomplete option '%s'\n", argv[i]);
      return 2;
    }
  }
  dpmt_model* m = nullptr;
  dpmt_status st = dpmt_model_load_file(path, &m);
  if (st) return fail("cannot load model", st);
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
  std::printf("centring         %s\n", in.centring == DPMT_CENTRING_SLICE_MASK
                                          ? "slice_mask (each slice on its brain mask's centroid; push needs the mask)"
                                          : "brain_centre (slices centred on the brain centre)");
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
  dpmt_session_config cfg{window, horizon, 1, DPMT_PRECISION_FP32};
  size_t bytes = 0, align = 0;
  st = dpmt_session_memory_size(m, &cfg, &bytes, &align);
  if (st) return fail("memory plan", st);
  std::printf("memory plan      %zu bytes per session (window %d, horizon %d, %zu-byte aligned)\n", bytes,
              window, horizon, align);
  std::printf("                 + %" PRId64 " bytes of weights shared by all sessions\n",
              in.parameters * int64_t(sizeof(float)));
  std::printf("kernels          %s (bf16 sessions %s)\n", in.kernels, in.bf16_available ? "available" : "not available on this CPU");
  std::printf("self-tests       %d\n", in.num_self_tests);
  dpmt_model_destroy(&m);
  return 0;
}

int verify_main(int argc, char** argv) {
  if (argc != 1) {
    usage(stderr);
    return 2;
  }
  dpmt_model* m = nullptr;
  dpmt_status st = dpmt_model_load_file(argv[0], &m);
  if (st) return fail("cannot load model", st);
  dpmt_model_info in{};
  dpmt_model_get_info(m, &in);
  if (in.num_self_tests == 0) {
    std::fprintf(stderr, "dpmt verify: %s has no self-test vectors\n", argv[0]);
    dpmt_model_destroy(&m);
    return 1;
  }
  int failed = 0;
  for (int i = 0; i < in.num_self_tests; ++i) {
    dpmt_self_test_result r{};
    st = dpmt_model_run_self_test(m, i, &r);
    if (st != DPMT_OK && st != DPMT_ERR_SELF_TEST) {
      dpmt_model_destroy(&m);
      return fail("self-test", st);
    }
    std::printf("self-test %d: window %d horizon %d  max|err| estimates %.3g  predictions %.3g  tolerance %.3g  %s\n",
                i, r.window, r.horizon, double(r.max_abs_error_estimates),
                double(r.max_abs_error_predictions), double(r.tolerance), r.passed ? "PASS" : "FAIL");
    failed += !r.passed;
  }
  dpmt_model_destroy(&m);
  std::printf("%s (%s kernels)\n", failed ? "FAILED" : "all self-tests passed", in.kernels);
  return failed ? 1 : 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2 || !std::strcmp(argv[1], "--help") || !std::strcmp(argv[1], "-h")) {
    usage(argc < 2 ? stderr : stdout);
    return argc < 2 ? 2 : 0;
  }
  const std::string cmd = argv[1];
  if (cmd == "info") return info_main(argc - 2, argv + 2);
  if (cmd == "verify") return verify_main(argc - 2, argv + 2);
  if (cmd == "track") return track_main(argc - 2, argv + 2);
  if (cmd == "--version") {
    std::printf("dpmt %s\n", dpmt_version());
    return 0;
  }
  std::fprintf(stderr, "dpmt: unknown command '%s'\n", cmd.c_str());
  usage(stderr);
  return 2;
}
