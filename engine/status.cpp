// SPDX-License-Identifier: Apache-2.0
// The calling thread's message buffer (engine/status.h).
#include "engine/status.h"

#include <cstdarg>
#include <cstdio>

namespace dpmt::engine {
namespace {
thread_local char g_message[1024];
}  // namespace

dpmt_status fail_status(dpmt_status st, const char* fmt, ...) {
  va_list ap;
  va_start(ap, fmt);
  std::vsnprintf(g_message, sizeof g_message, fmt, ap);
  va_end(ap);
  return st;
}

const char* last_message() { return g_message; }

}  // namespace dpmt::engine
