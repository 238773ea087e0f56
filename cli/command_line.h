// SPDX-License-Identifier: Apache-2.0
// Parsing a command's arguments with CLI11, the same way for every dpmt command.
#pragma once
#include <cstdio>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "cli/error.h"

namespace dpmt::cli {

// Parses a command's arguments (argv without the program and command names). Returns false
// when the help was asked for (and printed); a usage error is an Error with kExitUsage.
inline bool parse_command_line(CLI::App& app, int argc, char** argv) {
  try {
    std::vector<std::string> args;
    for (int i = argc - 1; i >= 0; --i) args.emplace_back(argv[i]);  // CLI11 takes them reversed
    app.parse(args);
  } catch (const CLI::CallForHelp&) {
    std::fputs(app.help().c_str(), stdout);
    return false;
  } catch (const CLI::ParseError& e) {
    fail(kExitUsage, "%s (see %s --help)", e.what(), app.get_name().c_str());
  }
  return true;
}

}  // namespace dpmt::cli
