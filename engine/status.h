// SPDX-License-Identifier: Apache-2.0
// The engine's error convention after a model or session exists (docs/DESIGN.md section 9,
// "Errors inside"): a call returns a dpmt_status and writes its one-line message into the
// calling thread's message buffer, which dpmt_last_error() reads. Nothing allocates, so the push
// path can fail cleanly. (Before a session exists, reading, preparing and planning throw Error,
// engine/model.h; the C boundary turns both into a status and that message.)
#pragma once

#include "dpmt/dpmt.h"

namespace dpmt::engine {

// Writes printf(fmt, ...) as the calling thread's message and returns `st`.
dpmt_status fail_status(dpmt_status st, const char* fmt, ...) __attribute__((format(printf, 2, 3)));

// The calling thread's last message ("" when none was written).
const char* last_message();

}  // namespace dpmt::engine
