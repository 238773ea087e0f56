// SPDX-License-Identifier: Apache-2.0
// The columns of `dpmt track`'s CSV, described once: the CSV header, the summary's `columns`,
// the help text and the table in cli/README.md (checked by tests/python/test_track_cli.py)
// all come from this table.
#pragma once
#include <string>
#include <vector>

namespace dpmt::cli {

struct Column {
  const char* names;    // one column, or a group such as "rx,ry,rz"
  const char* meaning;  // one sentence, as in cli/README.md
  const char* unit;     // "" when none
};

const std::vector<Column>& csv_columns();

// "t,slice,horizon,...": the CSV's header line (without the newline).
std::string csv_header();

// The columns as help text: one "  names  meaning [unit]" entry per column, wrapped at `width`.
std::string columns_help(int width);

}  // namespace dpmt::cli
