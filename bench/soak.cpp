// SPDX-License-Identifier: Apache-2.0
// Soak: a long run of mixed operations on one session, as a scanner host would make them over
// many acquisitions. It reports the resident memory at the start and the end, and checks that a
// probe acquisition pushed after a reset gives bit-identical results at intervals through the
// run (a session that drifts, leaks state between acquisitions or grows is a finding).
// A measurement, not a test: it prints one JSON object.
//   dpmt_soak --model M [--ops 1000000] [--seed 1] [--threads 1] [--probes 10]
// Exit 0 when every probe matched and every call returned what it should; 1 otherwise.
#include <chrono>
#include <cinttypes>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "dpmt/dpmt.h"

namespace {

long rss_kib() {
  std::FILE* f = std::fopen("/proc/self/status", "r");
  if (!f) return -1;
  char line[256];
  long kib = -1;
  while (std::fgets(line, sizeof line, f))
    if (std::strncmp(line, "VmRSS:", 6) == 0) kib = std::strtol(line + 6, nullptr, 10);
  std::fclose(f);
  return kib;
}

struct Slice {
  int na, nb;
  float spacing;
  std::vector<float> px;
  std::vector<uint8_t> mask;
};

Slice make_slice(std::mt19937& g, int na, int nb, float spacing, bool zero) {
  Slice s{na, nb, spacing, std::vector<float>(size_t(na) * nb), std::vector<uint8_t>(size_t(na) * nb)};
  std::normal_distribution<float> d(100.f, 30.f);
  const float r = 0.35f * float(std::min(na, nb));
  for (int a = 0; a < na; ++a)
    for (int b = 0; b < nb; ++b) {
      const float u = a + 0.5f - na / 2.f, v = b + 0.5f - nb / 2.f;
      s.px[size_t(a) * nb + b] = zero ? 0.f : d(g);
      s.mask[size_t(a) * nb + b] = u * u + v * v < r * r;
    }
  return s;
}

dpmt_slice view(const Slice& s, bool masked) {
  dpmt_slice v{};
  v.pixels = s.px.data();
  v.size_a = s.na;
  v.size_b = s.nb;
  v.stride_a = s.nb;
  v.stride_b = 1;
  v.spacing_a_mm = v.spacing_b_mm = s.spacing;
  if (masked) v.mask = s.mask.data();
  return v;
}

}  // namespace

int main(int argc, char** argv) {
  std::string model_path;
  long long ops = 1000000;
  unsigned seed = 1;
  int threads = 1, probes = 10;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> const char* {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "dpmt_soak: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--model") model_path = next();
    else if (a == "--ops") ops = std::atoll(next());
    else if (a == "--seed") seed = unsigned(std::atoi(next()));
    else if (a == "--threads") threads = std::atoi(next());
    else if (a == "--probes") probes = std::atoi(next());
    else {
      std::fprintf(stderr, "usage: dpmt_soak --model M [--ops N] [--seed S] [--threads T] [--probes P]\n");
      return 2;
    }
  }
  if (model_path.empty() || ops < 1 || probes < 1 || threads < 1) {
    std::fprintf(stderr, "usage: dpmt_soak --model M [--ops N] [--seed S] [--threads T] [--probes P]\n");
    return 2;
  }
  dpmt_model* m = nullptr;
  if (dpmt_model_load_file(model_path.c_str(), &m) != DPMT_OK) {
    std::fprintf(stderr, "dpmt_soak: %s\n", dpmt_last_error());
    return 1;
  }
  dpmt_model_info info{};
  dpmt_model_get_info(m, &info);
  const bool masked = info.centring == DPMT_CENTRING_SLICE_MASK;
  dpmt_session_config cfg{0, 10, threads, DPMT_PRECISION_FP32, 0};
  dpmt_session* s = nullptr;
  if (dpmt_session_create(m, &cfg, nullptr, 0, &s) != DPMT_OK) {
    std::fprintf(stderr, "dpmt_soak: %s\n", dpmt_last_error());
    return 1;
  }
  std::mt19937 g(seed);
  const float d = info.field_of_view_mm / float(info.input_size);
  // A pool of slices of assorted sizes and spacings (coarser and finer than the canvas, one of
  // the canvas's own geometry, all-zero ones) that the run draws from.
  std::vector<Slice> pool;
  const int sizes[][2] = {{info.input_size, info.input_size}, {48, 48}, {96, 80}, {128, 128}, {200, 160}, {256, 256}, {31, 57}};
  for (const auto& sz : sizes)
    for (float f : {0.5f, 1.0f, 2.0f})
      pool.push_back(make_slice(g, sz[0], sz[1], d * f * float(info.input_size) / float(std::max(sz[0], sz[1])), false));
  pool.push_back(make_slice(g, 64, 64, d, true));  // all zero: a lost slice
  // The probe acquisition: 12 canvas slices, pushed after a reset.
  std::vector<Slice> probe;
  for (int t = 0; t < 12; ++t) probe.push_back(make_slice(g, info.input_size, info.input_size, d, false));
  auto run_probe = [&](std::vector<float>* out) {
    out->clear();
    if (dpmt_session_reset(s) != DPMT_OK) return false;
    for (const Slice& p : probe) {
      dpmt_slice v = view(p, masked);
      dpmt_result r{};
      if (dpmt_session_push(s, &v, &r) != DPMT_OK) return false;
      out->insert(out->end(), r.estimates, r.estimates + size_t(r.window_count) * DPMT_POSE_SIZE);
      out->insert(out->end(), r.predictions, r.predictions + size_t(r.horizon) * DPMT_POSE_SIZE);
      if (dpmt_session_advance(s) != DPMT_OK) return false;
    }
    return true;
  };
  std::vector<float> reference, again;
  reference.reserve(12 * 20 * DPMT_POSE_SIZE);
  again.reserve(reference.capacity());
  if (!run_probe(&reference)) {
    std::fprintf(stderr, "dpmt_soak: probe failed: %s\n", dpmt_last_error());
    return 1;
  }
  const long rss_start = rss_kib();
  long rss_max = rss_start;
  long long n_push = 0, n_lost = 0, n_zero = 0, n_advance = 0, n_reset = 0, errors = 0;
  int probe_runs = 0, probe_mismatches = 0;
  std::uniform_int_distribution<int> kind(0, 99);
  std::uniform_int_distribution<size_t> pick(0, pool.size() - 2);
  const auto t0 = std::chrono::steady_clock::now();
  const long long every = std::max(1LL, ops / probes);
  for (long long i = 0; i < ops; ++i) {
    const int k = kind(g);
    dpmt_result r{};
    dpmt_status st = DPMT_OK;
    if (k < 60) {
      dpmt_slice v = view(pool[pick(g)], masked);
      st = dpmt_session_push(s, &v, &r);
      ++n_push;
    } else if (k < 68) {
      st = dpmt_session_push_lost(s, &r);
      ++n_lost;
    } else if (k < 72) {
      dpmt_slice v = view(pool.back(), masked);
      st = dpmt_session_push(s, &v, &r);
      ++n_zero;
    } else if (k < 98) {
      st = dpmt_session_advance(s);
      ++n_advance;
    } else {
      st = dpmt_session_reset(s);
      ++n_reset;
    }
    if (st != DPMT_OK) {
      if (errors < 5) std::fprintf(stderr, "dpmt_soak: op %lld: %s\n", i, dpmt_last_error());
      ++errors;
    }
    if ((i + 1) % every == 0) {
      ++probe_runs;
      if (!run_probe(&again) || again.size() != reference.size() ||
          std::memcmp(again.data(), reference.data(), reference.size() * sizeof(float)) != 0)
        ++probe_mismatches;
      const long now = rss_kib();
      if (now > rss_max) rss_max = now;
    }
  }
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const long rss_end = rss_kib();
  std::printf("{\"model\": \"%s\", \"ops\": %lld, \"seed\": %u, \"threads\": %d, \"seconds\": %.1f,\n"
              " \"pushes\": %lld, \"lost_pushes\": %lld, \"zero_slice_pushes\": %lld, \"advances\": %lld, \"resets\": %lld,\n"
              " \"errors\": %lld, \"probe_runs\": %d, \"probe_mismatches\": %d,\n"
              " \"rss_kib_start\": %ld, \"rss_kib_end\": %ld, \"rss_kib_max\": %ld}\n",
              model_path.c_str(), ops, seed, threads, secs, n_push, n_lost, n_zero, n_advance, n_reset, errors,
              probe_runs, probe_mismatches, rss_start, rss_end, rss_max);
  dpmt_session_destroy(&s);
  dpmt_model_destroy(&m);
  return (errors == 0 && probe_mismatches == 0) ? 0 : 1;
}
