// SPDX-License-Identifier: Apache-2.0
// The acquisition order of a NIfTI stack's slices (cli/slice_order.h).
#include "cli/slice_order.h"

#include <cerrno>
#include <cinttypes>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include "cli/atomic_output.h"
#include "cli/error.h"

namespace dpmt::cli {
namespace {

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
    fail(kExitFailure, "--order slice_code: the input header's slice_code is %d (%s); use --order "
         "stored, interleaved or an index file", s.slice_code, s.slice_code == 0 ? "unknown" : "not a NIfTI code");
  if (s.slice_dim != 0 && s.slice_dim != 3)
    fail(kExitFailure, "--order slice_code: the input header's slice_dim is %d, so its slice_code "
         "does not describe the stack's third axis", s.slice_dim);
  int64_t lo = s.slice_start, hi = s.slice_end;
  if (hi == 0) hi = N - 1;  // unset: the whole stack (as nibabel does)
  if (lo < 0 || lo > hi || hi >= N)
    fail(kExitFailure, "--order slice_code: slice_start %" PRId64 " / slice_end %" PRId64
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
  if (is_directory(path)) fail(kExitUsage, "--order %s is a directory, not an index file", path.c_str());
  FILE* f = std::fopen(path.c_str(), "rb");
  if (!f) fail(kExitFailure, "cannot read order file %s: %s", path.c_str(), std::strerror(errno));
  std::string text;
  char buf[4096];
  size_t got;
  while ((got = std::fread(buf, 1, sizeof buf, f)) > 0) text.append(buf, got);
  const bool bad = std::ferror(f);
  std::fclose(f);
  if (bad) fail(kExitFailure, "cannot read order file %s", path.c_str());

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
        fail(kExitFailure, "order file %s line %d: '%s' is not a slice index", path.c_str(), line, tok.c_str());
      if (v < 0 || v >= N)
        fail(kExitFailure, "order file %s line %d: slice index %lld is out of range (the stack has %" PRId64
             " slices, 0..%" PRId64 ")", path.c_str(), line, v, N, N - 1);
      if (seen[size_t(v)])
        fail(kExitFailure, "order file %s line %d: slice index %lld is listed twice", path.c_str(), line, v);
      seen[size_t(v)] = 1;
      order.push_back(int(v));
      i = j;
    }
  }
  if (order.empty()) fail(kExitFailure, "order file %s lists no slice indices", path.c_str());
  return order;
}

}  // namespace

std::vector<int> acquisition_order(const std::string& order_opt, bool quiet, const Stack& s, std::string* description) {
  const int64_t N = s.nz;
  std::vector<int> order;
  if (order_opt.empty()) {
    if (s.slice_code != 0 && (s.slice_dim == 0 || s.slice_dim == 3)) {
      order = slice_code_order(s, description);
      if (!quiet)
        std::fprintf(stderr, "dpmt track: no --order given; using the header's %s\n", description->c_str());
      return order;
    }
    if (s.slice_code != 0 && !quiet)
      std::fprintf(stderr, "dpmt track: note: header slice_code %d refers to dimension %d, not the "
                   "slice axis; using stored order\n", s.slice_code, s.slice_dim);
    for (int64_t k = 0; k < N; ++k) order.push_back(int(k));
    *description = "stored";
  } else if (order_opt == "stored") {
    for (int64_t k = 0; k < N; ++k) order.push_back(int(k));
    *description = "stored";
  } else if (order_opt == "interleaved") {
    for (int64_t k = 0; k < N; k += 2) order.push_back(int(k));
    for (int64_t k = 1; k < N; k += 2) order.push_back(int(k));
    *description = "interleaved";
  } else if (order_opt == "slice_code") {
    order = slice_code_order(s, description);
  } else if (file_exists(order_opt)) {
    order = file_order(order_opt, N);
    *description = "file " + order_opt;
  } else {
    fail(kExitUsage, "unknown --order value '%s' (expected stored, interleaved, slice_code or an "
         "existing index file)", order_opt.c_str());
  }
  return order;
}

}  // namespace dpmt::cli
