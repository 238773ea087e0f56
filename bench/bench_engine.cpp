// SPDX-License-Identifier: Apache-2.0
// Google Benchmark over the model's real shapes: the full window, each conv block, one encoder
// step, the decoder, the streaming push and the prefix advance.
//   DPMT_BENCH_MODEL=model.dpmt build/bench/dpmt_bench
// (bench/compare creates the paper-configuration model when none is given).
#include <benchmark/benchmark.h>

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "cli/precision.h"
#include "dpmt/dpmt.h"
#include "engine/model.h"
#include "engine/stages.h"
#include "kernels/conv_cases.h"

namespace {

std::string model_path() {
  const char* p = std::getenv("DPMT_BENCH_MODEL");
  return p ? p : "build/bench_models/paper.dpmt";
}

dpmt_model* shared_model() {
  static dpmt_model* m = [] {
    dpmt_model* mm = nullptr;
    if (dpmt_model_load_file(model_path().c_str(), &mm) != DPMT_OK) {
      std::fprintf(stderr, "dpmt_bench: %s (set DPMT_BENCH_MODEL)\n", dpmt_last_error());
      std::exit(2);
    }
    return mm;
  }();
  return m;
}

const dpmt::engine::Model& internal_model() {
  static std::unique_ptr<dpmt::engine::Model> m = [] {
    std::FILE* f = std::fopen(model_path().c_str(), "rb");
    std::vector<uint8_t> buf;
    if (f) {
      std::fseek(f, 0, SEEK_END);
      buf.resize(size_t(std::ftell(f)));
      std::fseek(f, 0, SEEK_SET);
      if (std::fread(buf.data(), 1, buf.size(), f) != buf.size()) buf.clear();
      std::fclose(f);
    }
    return dpmt::engine::Model::load(buf.data(), buf.size());
  }();
  return *m;
}

// DPMT_BENCH_THREADS=N runs every benchmark with N engine threads (default 1).
int bench_threads() {
  const char* t = std::getenv("DPMT_BENCH_THREADS");
  return t ? std::atoi(t) : 1;
}

int input_size() {
  dpmt_model_info i{};
  dpmt_model_get_info(shared_model(), &i);
  return i.input_size;
}

// DPMT_BENCH_PRECISION=fp32|bf16w|int8w|bf16 (`dpmt track --precision`'s names) runs every
// engine benchmark in that precision (default fp32); DPMT_BENCH_BF16=1 is the older spelling of
// bf16. An unknown name exits with the list.
int bench_precision() {
  static const int p = [] {
    const char* name = std::getenv("DPMT_BENCH_PRECISION");
    if (!name || !*name) {
      const char* bf16 = std::getenv("DPMT_BENCH_BF16");
      return bf16 && *bf16 && std::strcmp(bf16, "0") != 0 ? int(DPMT_PRECISION_BF16) : int(DPMT_PRECISION_FP32);
    }
    for (const dpmt::cli::Precision& q : dpmt::cli::kPrecisions)
      if (std::strcmp(name, q.name) == 0) return q.value;
    std::string names;
    for (const std::string& n : dpmt::cli::precision_names()) names += (names.empty() ? "" : ", ") + n;
    std::fprintf(stderr, "dpmt_bench: DPMT_BENCH_PRECISION=%s is not one of %s\n", name, names.c_str());
    std::exit(2);
  }();
  return p;
}

// A session in DPMT_BENCH_PRECISION on DPMT_BENCH_THREADS threads; exits with the reason if
// create fails.
dpmt_session* bench_session(int window, int horizon) {
  dpmt_session_config cfg{window, horizon, bench_threads(), bench_precision(), 0};
  dpmt_session* s = nullptr;
  if (dpmt_session_create(shared_model(), &cfg, nullptr, 0, &s) != DPMT_OK) {
    std::fprintf(stderr, "dpmt_bench: %s\n", dpmt_last_error());
    std::exit(2);
  }
  return s;
}

std::vector<float> random_slice(int S, unsigned seed) {
  std::mt19937 g(seed);
  std::normal_distribution<float> d(100.f, 30.f);
  std::vector<float> v(size_t(S) * S);
  for (float& x : v) x = d(g);
  return v;
}

void BM_FullWindow(benchmark::State& st) {
  const int S = input_size(), n = 10, m = 10;
  dpmt_session* s = bench_session(n, m);
  std::vector<float> win(size_t(n) * S * S);
  std::mt19937 g(1);
  std::normal_distribution<float> d;
  for (float& x : win) x = d(g);
  std::vector<float> est(4 * n), pred(4 * m);
  for (auto _ : st) {
    dpmt_session_run_window(s, win.data(), n, m, est.data(), pred.data());
    benchmark::DoNotOptimize(est.data());
  }
  dpmt_model_info i{};
  dpmt_model_get_info(shared_model(), &i);
  const double flop = 2.0 * (n * (i.conv_macs_per_slice + i.encoder_step_macs) + m * i.decoder_step_macs);
  st.counters["GFLOP/s"] = benchmark::Counter(flop, benchmark::Counter::kIsIterationInvariantRate, benchmark::Counter::kIs1000);
  dpmt_session_destroy(&s);
}
BENCHMARK(BM_FullWindow)->Unit(benchmark::kMillisecond)->UseRealTime();


// Preprocessing of one acquired slice already on the canvas grid: checks, copy, whitening.
void BM_Preprocess(benchmark::State& st) {
  const int S = input_size();
  const auto raw = random_slice(S, 3);
  std::vector<float> canvas(size_t(S) * S);
  dpmt_slice sl{raw.data(), S, S, S, 1, 128.f / S, 128.f / S, nullptr, 0, 0, 0.f, 0.f};
  int lost = 0;
  for (auto _ : st) {
    dpmt_model_preprocess(shared_model(), &sl, canvas.data(), &lost);
    benchmark::DoNotOptimize(canvas.data());
  }
}
BENCHMARK(BM_Preprocess)->Unit(benchmark::kMicrosecond)->UseRealTime();

// A lost-slice push with horizon 0: the cached lost-slice encoding, the encoder step and the
// estimation heads (no CNN, no decoder).
void BM_PushNoDecoder(benchmark::State& st) {
  dpmt_session* s = bench_session(10, 0);
  dpmt_result r{};
  for (auto _ : st) {
    st.PauseTiming();
    dpmt_session_advance(s);
    st.ResumeTiming();
    dpmt_session_push_lost(s, &r);
  }
  dpmt_session_destroy(&s);
}
BENCHMARK(BM_PushNoDecoder)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_StreamPush(benchmark::State& st) {
  const int S = input_size();
  dpmt_session* s = bench_session(10, int(st.range(0)));
  std::vector<std::vector<float>> slices;
  for (unsigned i = 0; i < 16; ++i) slices.push_back(random_slice(S, i));
  dpmt_result r{};
  for (int i = 0; i < 12; ++i) {  // fill the window
    dpmt_slice sl{slices[size_t(i) % 16].data(), S, S, S, 1, 128.f / S, 128.f / S, nullptr, 0, 0, 0.f, 0.f};
    dpmt_session_push(s, &sl, &r);
  }
  size_t k = 0;
  for (auto _ : st) {
    st.PauseTiming();
    dpmt_session_advance(s);  // off the critical path, as a host does between slices
    dpmt_slice sl{slices[k++ % 16].data(), S, S, S, 1, 128.f / S, 128.f / S, nullptr, 0, 0, 0.f, 0.f};
    st.ResumeTiming();
    dpmt_session_push(s, &sl, &r);
    benchmark::DoNotOptimize(r.predictions);
  }
  dpmt_session_destroy(&s);
}
BENCHMARK(BM_StreamPush)->Arg(10)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_PrefixAdvance(benchmark::State& st) {
  dpmt_session* s = bench_session(10, 10);
  dpmt_result r{};
  for (int i = 0; i < 12; ++i) dpmt_session_push_lost(s, &r);
  for (auto _ : st) {
    st.PauseTiming();
    dpmt_session_push_lost(s, &r);  // makes the prefix stale again
    st.ResumeTiming();
    dpmt_session_advance(s);
  }
  dpmt_session_destroy(&s);
}
BENCHMARK(BM_PrefixAdvance)->Unit(benchmark::kMicrosecond)->UseRealTime();

// Per-stage timings through the engine's internal stage interface (engine/stages.h).
struct StageSession : dpmt::engine::StageSession {
  StageSession() : dpmt::engine::StageSession(internal_model(), 10, 10, bench_threads(), bench_precision()) {}
};

// One conv block (+ its pool) through the session's kernel choice (`dpmt info`), in
// DPMT_BENCH_PRECISION (bf16: the bf16 variants).
void BM_ConvBlock(benchmark::State& st) {
  StageSession ss;
  const auto& M = internal_model();
  const size_t bi = size_t(st.range(0));
  if (bi >= M.blocks.size()) {
    st.SkipWithError("no such block");
    return;
  }
  const auto& b = M.blocks[bi];
  for (auto _ : st) ss.conv_block(int(bi));
  st.counters["GFLOP/s"] = benchmark::Counter(2.0 * double(b.macs()), benchmark::Counter::kIsIterationInvariantRate, benchmark::Counter::kIs1000);
  st.SetLabel("block " + std::to_string(bi + 1) + " " + std::string(b.kernel_name()) + (ss.bf16() ? " bf16" : ""));
}
BENCHMARK(BM_ConvBlock)->DenseRange(0, 5)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_SpatialEncoder(benchmark::State& st) {
  StageSession ss;
  for (auto _ : st) ss.spatial_encoder();
  st.SetLabel("all conv blocks + pools + input projection");
}
BENCHMARK(BM_SpatialEncoder)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_EncoderStep(benchmark::State& st) {
  StageSession ss;
  for (auto _ : st) ss.encoder_step();
  st.SetLabel("recurrent matvec + gates");
}
BENCHMARK(BM_EncoderStep)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_Heads(benchmark::State& st) {
  StageSession ss;
  float out[4];
  for (auto _ : st) {
    ss.heads(out);
    benchmark::DoNotOptimize(out);
  }
}
BENCHMARK(BM_Heads)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_Decoder(benchmark::State& st) {
  StageSession ss;
  const int m = int(st.range(0));
  for (auto _ : st) ss.decoder(m);
  st.SetLabel(std::to_string(m) + " steps with heads");
}
BENCHMARK(BM_Decoder)->Arg(10)->Unit(benchmark::kMicrosecond)->UseRealTime();

// The same stages with the caches as a real push finds them: between iterations (untimed) the
// rest of a push and the host's prefix advance run, so every other weight has been read since
// the stage last ran. The gap to the hot figures above is the cost of a per-push working set
// (23 MB of fp32 weights in the paper configuration) that the caches do not hold.
void BM_SpatialEncoderCold(benchmark::State& st) {
  StageSession ss;
  for (auto _ : st) {
    st.PauseTiming();
    ss.rest_of_push(true, false);
    st.ResumeTiming();
    ss.spatial_encoder();
  }
  st.SetLabel("after the rest of a push and an advance");
}
BENCHMARK(BM_SpatialEncoderCold)->Unit(benchmark::kMicrosecond)->UseRealTime();

void BM_DecoderCold(benchmark::State& st) {
  StageSession ss;
  for (auto _ : st) {
    st.PauseTiming();
    ss.rest_of_push(false, true);
    ss.spatial_encoder();
    st.ResumeTiming();
    ss.decoder(10);
  }
  st.SetLabel("10 steps, after an advance and a CNN pass");
}
BENCHMARK(BM_DecoderCold)->Unit(benchmark::kMicrosecond)->UseRealTime();

// Each kernel table entry on each case of the kernel tests' list (kernels/conv_cases.h, the
// first kBenchConvCases: the paper's blocks), one thread, through the engine's call: registered
// for the entries that suit the case (or, with direct_first, can run it). Arguments: case index.
void register_kernel_benchmarks() {
  using namespace dpmt::kernels;
  const IsaChoice choice = select_isa(std::getenv("DPMT_ISA"));  // what the engine would run here
  const Isa* isa = choice.isa;
  if (!isa || isa == &kIsaReference) return;
  std::vector<const ConvKernel*> entries(isa->conv_f32, isa->conv_f32 + isa->conv_f32_count);
  if (choice.bf16) entries.insert(entries.end(), isa->conv_bf16, isa->conv_bf16 + isa->conv_bf16_count);
  for (const ConvKernel* k : entries)
    for (int ci = 0; ci < kBenchConvCases; ++ci) {
      const ConvShape s = conv_case_shape(kConvCases[ci]);
      if (!k->suits(s, true)) continue;
      const std::string name = std::string("BM_ConvKernel/") + k->name + (k->bf16 ? "/bf16/" : "/fp32/") +
                               std::to_string(ci);
      benchmark::RegisterBenchmark(name.c_str(), [k, s](benchmark::State& st) {
        std::mt19937 g(5);
        std::uniform_real_distribution<float> u(-1.f, 1.f);
        std::vector<float> x(size_t(s.in_channels) * s.in_h * s.in_w), w(size_t(s.out_channels) * s.K()),
            b(size_t(s.out_channels)), sl(size_t(s.out_channels), 0.1f);
        for (float& v : x) v = u(g);
        for (float& v : w) v = 0.1f * u(g);
        ConvKernelRun r(*k, s, x, w, b.data(), sl.data());
        for (auto _ : st) {
          r.run();
          benchmark::DoNotOptimize(r.y.data());
        }
        st.counters["GFLOP/s"] = benchmark::Counter(2.0 * double(s.K()) * s.out_channels * s.P(),
                                                    benchmark::Counter::kIsIterationInvariantRate,
                                                    benchmark::Counter::kIs1000);
        st.SetLabel(std::to_string(s.in_channels) + "->" + std::to_string(s.out_channels) + " " +
                    std::to_string(s.kernel) + "x" + std::to_string(s.kernel) + "/" + std::to_string(s.stride) +
                    " on " + std::to_string(s.in_h) + "x" + std::to_string(s.in_w));
      })->Unit(benchmark::kMicrosecond)->UseRealTime();
    }
}

}  // namespace

int main(int argc, char** argv) {
  register_kernel_benchmarks();
  benchmark::AddCustomContext("dpmt_precision", dpmt::cli::precision_name(bench_precision()));
  benchmark::AddCustomContext("dpmt_threads", std::to_string(bench_threads()));
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
