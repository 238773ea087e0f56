// SPDX-License-Identifier: Apache-2.0
// The command-line tool's one error convention (cli/README.md, "Exit status"): every failure is
// an Error carrying its one-line message and its exit status, thrown where it is found and
// reported once, by guarded(), as "dpmt COMMAND: error: MESSAGE" on stderr.
#pragma once
#include <string>

#include "dpmt/dpmt.h"

namespace dpmt::cli {

// The exit statuses of every dpmt command.
enum ExitStatus : int {
  kExitOk = 0,
  kExitFailure = 1,  // the command ran and failed: bad input, an engine error, a self-test failure, a write error
  kExitUsage = 2,    // the command line is wrong: an unknown or missing option, a bad value, conflicting options
};

struct Error {
  std::string message;  // one line
  int status = kExitFailure;
};

// Throws Error{printf(fmt, ...), status} (line breaks in the message become spaces).
[[noreturn]] void fail(int status, const char* fmt, ...) __attribute__((format(printf, 2, 3)));

// "dpmt_last_error() (STATUS_NAME)" for a status returned by the C API.
std::string engine_error(dpmt_status st);

// Runs body() and turns whatever it throws into the one-line report and its exit status.
int guarded(const char* command, int (*body)(int, char**), int argc, char** argv);

}  // namespace dpmt::cli
