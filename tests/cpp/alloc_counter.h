// SPDX-License-Identifier: Apache-2.0
#pragma once
#include <atomic>
#include <cstddef>
// Counts every malloc/calloc/realloc/aligned allocation and operator new in this process
// while counting is switched on (per thread), so a test can assert that a call allocates nothing.
namespace alloc_counter {
void start();
long stop();  // allocations on this thread since start()
}  // namespace alloc_counter
