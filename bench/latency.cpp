// SPDX-License-Identifier: Apache-2.0
// Latency measurements behind bench/compare, printed as one JSON object:
// full-window and streaming-push percentiles, the first push after create, allocations per
// push, and oneDNN's sgemm rate (the practical fp32 peak of this machine on these threads).
//   dpmt_latency --model M [--pushes 2000] [--full-runs 300] [--horizon 10] [--window 10]
// --threads: threads of one session (spin pool); sgemm uses OMP_NUM_THREADS.
// --dump-stream FILE: every streaming push time (CSV push,ms[,probe_ms]), to see how the tail is spread.
// The machine's own spread (jitter_probe.cpp): a synthetic push of fixed work (as many weight
// bytes as a push reads, from a working set the size of the model's weights, the decoder's
// part read the way the decoder reads it, plus arithmetic up to the streaming p50),
// as many repetitions as pushes, in 10 blocks that alternate with blocks of the streaming
// pushes so both sample the same phases of the machine (--no-probe skips it).
#include <oneapi/dnnl/dnnl.h>

#include <algorithm>
#include <chrono>
#include <cinttypes>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "alloc_counter.h"
#include "cli/precision.h"
#include "dpmt/dpmt.h"

namespace dpmt_bench {
double read_gbps(size_t bytes_per_thread, int threads);
std::vector<double> jitter_probe(int threads, double target_ms, int reps, size_t once_bytes, size_t step_bytes,
                                 int passes, double* read_ms);
}

namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

double pct(std::vector<double> v, double p) {
  std::sort(v.begin(), v.end());
  const size_t i = std::min(v.size() - 1, size_t(p / 100.0 * double(v.size() - 1) + 0.5));
  return v[i];
}

double sgemm_gflops(int n, int reps) {
  std::vector<float> A(size_t(n) * n, 0.5f), B(size_t(n) * n, 0.25f), C(size_t(n) * n);
  std::vector<double> t;
  for (int r = 0; r < reps + 2; ++r) {
    auto t0 = Clock::now();
    dnnl_sgemm('N', 'N', n, n, n, 1.f, A.data(), n, B.data(), n, 0.f, C.data(), n);
    if (r >= 2) t.push_back(ms_since(t0));
  }
  return 2.0 * double(n) * n * n / (pct(t, 50) * 1e-3) / 1e9;
}

}  // namespace

int main(int argc, char** argv) {
  std::string model_path, dump_path;
  int pushes = 2000, full_runs = 300, horizon = 10, window = 10, threads = 1, precision = 0;
  bool probe = true;
  double steady_ratio = 1.10;  // the sgemm rates may differ by this factor in a steady run
  for (int i = 1; i < argc; ++i) {
    auto next = [&](int* v) {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "dpmt_latency: %s needs a value\n", argv[i]);
        std::exit(2);
      }
      *v = std::atoi(argv[++i]);
    };
    if (!std::strcmp(argv[i], "--model") && i + 1 < argc) model_path = argv[++i];
    else if (!std::strcmp(argv[i], "--pushes")) next(&pushes);
    else if (!std::strcmp(argv[i], "--full-runs")) next(&full_runs);
    else if (!std::strcmp(argv[i], "--horizon")) next(&horizon);
    else if (!std::strcmp(argv[i], "--window")) next(&window);
    else if (!std::strcmp(argv[i], "--threads")) next(&threads);
    else if (!std::strcmp(argv[i], "--bf16")) precision = DPMT_PRECISION_BF16;
    else if (!std::strcmp(argv[i], "--bf16w")) precision = DPMT_PRECISION_BF16_WEIGHTS;
    else if (!std::strcmp(argv[i], "--int8w")) precision = DPMT_PRECISION_INT8_WEIGHTS;
    else if (!std::strcmp(argv[i], "--no-probe")) probe = false;
    else if (!std::strcmp(argv[i], "--dump-stream") && i + 1 < argc) dump_path = argv[++i];
    else if (!std::strcmp(argv[i], "--steady-ratio") && i + 1 < argc) steady_ratio = std::atof(argv[++i]);
    else {
      std::fprintf(stderr, "usage: dpmt_latency --model M [--pushes N] [--full-runs N] [--horizon M] [--window W] [--threads T] [--bf16 | --bf16w | --int8w] [--no-probe] [--dump-stream FILE] [--steady-ratio R]\n");
      return 2;
    }
  }
  if (model_path.empty() || pushes < 10 || full_runs < 5 || window < 1) {
    std::fprintf(stderr, "dpmt_latency: need --model, pushes >= 10, full-runs >= 5\n");
    return 2;
  }
  dpmt_model* m = nullptr;
  if (dpmt_model_load_file(model_path.c_str(), &m) != DPMT_OK) {
    std::fprintf(stderr, "dpmt_latency: %s\n", dpmt_last_error());
    return 2;
  }
  dpmt_model_info info{};
  dpmt_model_get_info(m, &info);
  const int S = info.input_size;
  std::mt19937 g(1);
  std::normal_distribution<float> d(100.f, 30.f);
  std::vector<std::vector<float>> raw(32, std::vector<float>(size_t(S) * S));
  for (auto& s : raw)
    for (float& v : s) v = d(g);
  // Mask-centred models need each slice's brain mask: a disc off the canvas centre, so the
  // timed push includes the centroid, the masking and the resampling onto the centred canvas.
  std::vector<uint8_t> disc(size_t(S) * S);
  for (int a = 0; a < S; ++a)
    for (int b = 0; b < S; ++b) {
      const double u = a + 0.5 - 0.55 * S, v = b + 0.5 - 0.45 * S;
      disc[size_t(a) * S + b] = u * u + v * v < (0.35 * S) * (0.35 * S);
    }
  const bool by_mask = info.centring == DPMT_CENTRING_SLICE_MASK;
  auto bench_slice = [&](const float* px) {
    return dpmt_slice{px, S, S, S, 1, 128.f / S, 128.f / S, by_mask ? disc.data() : nullptr, 0, 0, 0.f, 0.f};
  };
  auto push_or_die = [](dpmt_session* ss, const dpmt_slice* sl, dpmt_result* r) {
    if (dpmt_session_push(ss, sl, r) != DPMT_OK) {  // never time a failing push
      std::fprintf(stderr, "dpmt_latency: push failed: %s\n", dpmt_last_error());
      std::exit(2);
    }
  };

  // The sgemm rate before the engine runs as well as after: a large gap means the machine
  // changed speed during the run (a neighbour on a shared host), and its figures are suspect.
  const double peak_start = sgemm_gflops(1024, 20);

  // Full window: network inputs, run_window (resets and recomputes everything).
  dpmt_session_config cfg{window, horizon, threads, precision, 0};
  dpmt_session* s = nullptr;
  if (dpmt_session_create(m, &cfg, nullptr, 0, &s) != DPMT_OK) {  // also refuses bf16 without AVX512-BF16
    std::fprintf(stderr, "dpmt_latency: %s\n", dpmt_last_error());
    return 2;
  }
  std::vector<float> win(size_t(window) * S * S);
  for (float& v : win) v = d(g) / 30.f;
  std::vector<float> est(size_t(4) * window), pred(size_t(4) * std::max(1, horizon));
  std::vector<double> full;
  for (int i = 0; i < full_runs + 5; ++i) {
    auto t0 = Clock::now();
    dpmt_session_run_window(s, win.data(), window, horizon, est.data(), pred.data());
    if (i >= 5) full.push_back(ms_since(t0));
  }
  dpmt_session_destroy(&s);

  // First push after create (create warms up; the first push should not be slow).
  std::vector<double> first;
  for (int i = 0; i < 20; ++i) {
    dpmt_session_create(m, &cfg, nullptr, 0, &s);
    const dpmt_slice sl = bench_slice(raw[size_t(i) % 32].data());
    dpmt_result r{};
    auto t0 = Clock::now();
    push_or_die(s, &sl, &r);
    first.push_back(ms_since(t0));
    dpmt_session_destroy(&s);
  }

  const double peak_mid = sgemm_gflops(1024, 20);  // between the full-window and streaming parts

  // Memory term of the roofline and the probe's reads: every LSTM and head weight is read once
  // per step (encoder step with the input projection, then `horizon` decoder steps).
  // bf16 and bf16w store 2 bytes per weight; int8w the decoder's 1 (and a scale per row), the encoder's 2.
  const double wbytes = precision == DPMT_PRECISION_FP32 ? 4.0 : 2.0;
  const double dec_wbytes = precision == DPMT_PRECISION_INT8_WEIGHTS ? 1.0 : wbytes;
  const double step_bytes = dec_wbytes * double(info.decoder_step_macs);
  const double mat_bytes = wbytes * double(info.encoder_step_macs) + double(horizon) * step_bytes;
  // The probe's working set is the model's weights: all but one decoder step's matrices read
  // once, those read once per decoder step.
  const size_t probe_once = size_t(std::max(0.0, wbytes * double(info.parameters) - step_bytes));

  // Streaming: window full, the host advances the prefix between slices (not timed). With the
  // probe, in blocks that alternate with blocks of the probe; a session's spinning worker and
  // the probe's are never alive at the same time.
  const int blocks = probe ? 10 : 1;
  std::vector<double> stream, advance, no_advance, jitter, probe_read;
  long allocs = 0;
  int slice = 0;
  for (int blk = 0; blk < blocks; ++blk) {
    const int n = int(int64_t(pushes) * (blk + 1) / blocks - int64_t(pushes) * blk / blocks);
    if (dpmt_session_create(m, &cfg, nullptr, 0, &s) != DPMT_OK) {
      std::fprintf(stderr, "dpmt_latency: %s\n", dpmt_last_error());
      return 2;
    }
    dpmt_result r{};
    for (int i = 0; i < window + 2; ++i) {
      const dpmt_slice sl = bench_slice(raw[size_t(i) % 32].data());
      push_or_die(s, &sl, &r);
      dpmt_session_advance(s);
    }
    for (int i = 0; i < n; ++i, ++slice) {
      const dpmt_slice sl = bench_slice(raw[size_t(slice) % 32].data());
      alloc_counter::start();
      auto t0 = Clock::now();
      push_or_die(s, &sl, &r);
      const double t = ms_since(t0);
      allocs += alloc_counter::stop();
      stream.push_back(t);
      auto t1 = Clock::now();
      dpmt_session_advance(s);
      advance.push_back(ms_since(t1));
    }
    if (blk + 1 == blocks) {
      // Without the explicit advance: the push does it first.
      for (int i = 0; i < std::min(pushes, 500); ++i) {
        const dpmt_slice sl = bench_slice(raw[size_t(i) % 32].data());
        auto t0 = Clock::now();
        push_or_die(s, &sl, &r);
        no_advance.push_back(ms_since(t0));
      }
    }
    dpmt_session_destroy(&s);
    if (probe) {
      double read_ms = 0;
      const std::vector<double> j =
          dpmt_bench::jitter_probe(threads, pct(stream, 50), n, probe_once, size_t(step_bytes), horizon, &read_ms);
      jitter.insert(jitter.end(), j.begin(), j.end());
      probe_read.push_back(read_ms);
    }
  }
  dpmt_model_destroy(&m);
  if (!dump_path.empty()) {  // every streaming push in order, for looking at the tail
    FILE* f = std::fopen(dump_path.c_str(), "w");
    if (!f) {
      std::fprintf(stderr, "dpmt_latency: cannot write %s\n", dump_path.c_str());
      return 1;
    }
    // With the probe, its repetition i of the same block beside push i (not at the same moment).
    const bool with_probe = jitter.size() == stream.size();
    std::fprintf(f, with_probe ? "push,ms,probe_ms\n" : "push,ms\n");
    for (size_t i = 0; i < stream.size(); ++i) {
      if (with_probe) std::fprintf(f, "%zu,%.4f,%.4f\n", i, stream[i], jitter[i]);
      else std::fprintf(f, "%zu,%.4f\n", i, stream[i]);
    }
    std::fclose(f);
  }

  const double peak = sgemm_gflops(1024, 20);
  const double full_gflop =
      2.0 * (double(window) * double(info.conv_macs_per_slice + info.encoder_step_macs) +
             double(horizon) * double(info.decoder_step_macs)) / 1e9;
  const double stream_gflop = 2.0 * (double(info.conv_macs_per_slice + info.encoder_step_macs) +
                                     double(horizon) * double(info.decoder_step_macs)) / 1e9;
  const char* omp = std::getenv("OMP_NUM_THREADS");
  std::printf("{\n");
  std::printf("  \"engine_threads\": %d,\n  \"sgemm_threads\": %s,\n", threads, omp ? omp : "null");
  std::printf("  \"kernels\": \"%s\",\n  \"precision\": \"%s\",\n", info.kernels,
              dpmt::cli::precision_name(precision));
  std::printf("  \"window\": %d, \"horizon\": %d,\n", window, horizon);
  std::printf("  \"engine_full_p50_ms\": %.4f,\n  \"engine_full_p99_ms\": %.4f,\n  \"engine_full_runs\": %zu,\n",
              pct(full, 50), pct(full, 99), full.size());
  std::printf("  \"engine_stream_p50_ms\": %.4f,\n  \"engine_stream_p99_ms\": %.4f,\n  \"engine_stream_max_ms\": %.4f,\n",
              pct(stream, 50), pct(stream, 99), *std::max_element(stream.begin(), stream.end()));
  std::printf("  \"engine_stream_p90_ms\": %.4f,\n  \"engine_stream_p999_ms\": %.4f,\n", pct(stream, 90),
              pct(stream, 99.9));
  std::printf("  \"engine_stream_pushes\": %zu,\n", stream.size());
  std::printf("  \"engine_advance_p50_ms\": %.4f,\n  \"engine_push_without_advance_p50_ms\": %.4f,\n",
              pct(advance, 50), pct(no_advance, 50));
  std::printf("  \"engine_first_push_p50_ms\": %.4f,\n  \"engine_first_push_max_ms\": %.4f,\n", pct(first, 50),
              *std::max_element(first.begin(), first.end()));
  std::printf("  \"allocations_per_push\": %.4f,\n", double(allocs) / double(pushes));
  if (!jitter.empty())
    std::printf("  \"machine_jitter_p50_ms\": %.4f,\n  \"machine_jitter_p99_ms\": %.4f,\n"
                "  \"machine_jitter_max_ms\": %.4f,\n  \"machine_jitter_reps\": %zu,\n"
                "  \"machine_read_matrices_ms\": %.4f,\n",
                pct(jitter, 50), pct(jitter, 99), *std::max_element(jitter.begin(), jitter.end()), jitter.size(),
                pct(probe_read, 50));
  std::printf("  \"peak_gflops\": %.2f,\n  \"peak_gflops_start\": %.2f,\n  \"peak_gflops_mid\": %.2f,\n", peak,
              peak_start, peak_mid);
  // The machine was steady when the sgemm rate measured at the start, in the middle and at the
  // end moved by at most steady_ratio (samples of a steady run differ by up to ~5 %), as
  // bench/compare judges it; else the figures are not comparable with another run's.
  const double hi = std::max({peak, peak_start, peak_mid}), lo = std::min({peak, peak_start, peak_mid});
  const bool steady = lo > 0 && hi <= steady_ratio * lo;
  std::printf("  \"machine_steady\": %s,\n", steady ? "true" : "false");
  if (!steady)
    std::fprintf(stderr, "dpmt_latency: warning: the sgemm rate moved from %.1f to %.1f GFLOP/s during this run (more "
                 "than x%.2f): the machine was not steady (another load?); rerun before comparing figures\n",
                 lo, hi, steady_ratio);
  std::printf("  \"full_gflop\": %.6f,\n  \"stream_gflop\": %.6f,\n", full_gflop, stream_gflop);
  // The matrices at the read rate this machine sustains for one decoder step's matrices split
  // over the threads.
  const double gbps = dpmt_bench::read_gbps(size_t(step_bytes / std::max(1, threads)), std::max(1, threads));
  const double conv_ms = 2.0 * double(info.conv_macs_per_slice) / peak * 1e-6;
  std::printf("  \"roofline_full_ms\": %.4f,\n  \"roofline_stream_ms\": %.4f,\n", full_gflop / peak * 1e3,
              stream_gflop / peak * 1e3);
  std::printf("  \"matrix_mbytes_per_push\": %.3f,\n  \"read_gbps\": %.2f,\n", mat_bytes / 1e6, gbps);
  std::printf("  \"roofline_stream_mem_ms\": %.4f\n}\n", conv_ms + mat_bytes / gbps * 1e-6);
  return 0;
}
