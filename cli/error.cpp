// SPDX-License-Identifier: Apache-2.0
// The command-line tool's error convention (cli/error.h).
#include "cli/error.h"

#include <cstdarg>
#include <cstdio>
#include <exception>
#include <new>

namespace dpmt::cli {

void fail(int status, const char* fmt, ...) {
  char buf[2048];
  va_list ap;
  va_start(ap, fmt);
  std::vsnprintf(buf, sizeof buf, fmt, ap);
  va_end(ap);
  std::string msg = buf;
  for (char& c : msg)
    if (c == '\n' || c == '\r') c = ' ';
  throw Error{msg, status};
}

std::string engine_error(dpmt_status st) {
  std::string msg = dpmt_last_error();
  if (msg.empty()) msg = "no details";
  return msg + " (" + dpmt_status_name(st) + ")";
}

int guarded(const char* command, int (*body)(int, char**), int argc, char** argv) {
  try {
    return body(argc, argv);
  } catch (const Error& e) {
    std::fprintf(stderr, "%s: error: %s\n", command, e.message.c_str());
    return e.status;
  } catch (const std::bad_alloc&) {
    std::fprintf(stderr, "%s: error: out of memory\n", command);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s: error: %s\n", command, e.what());
  } catch (...) {
    std::fprintf(stderr, "%s: error: unexpected failure\n", command);
  }
  return kExitFailure;
}

}  // namespace dpmt::cli
