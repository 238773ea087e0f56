// SPDX-License-Identifier: Apache-2.0
// Runs a piece of a test in a forked child whose address space is limited to what it maps now plus
// a few MB, so that thread stacks or large allocations fail there and nowhere else.
#pragma once

#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>

#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define DPMT_UNDER_SANITIZER 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
#define DPMT_UNDER_SANITIZER 1
#endif
#endif

// body() runs in the child under the limit and returns the child's exit code; exit code 4 means
// the limit could not be set. Returns the child's wait status (-1 when fork failed).
template <typename Body>
int run_with_address_space_slack(long slack_mb, Body body) {
  const pid_t pid = fork();
  if (pid < 0) return -1;
  if (pid == 0) {
    long pages = 0, rss = 0;
    FILE* f = std::fopen("/proc/self/statm", "r");
    if (!f || std::fscanf(f, "%ld %ld", &pages, &rss) != 2) _exit(4);
    std::fclose(f);
    const rlim_t limit = rlim_t(pages) * rlim_t(sysconf(_SC_PAGESIZE)) + (rlim_t(slack_mb) << 20);
    const rlimit rl{limit, limit};
    if (setrlimit(RLIMIT_AS, &rl) != 0) _exit(4);
    _exit(body());
  }
  int status = 0;
  return waitpid(pid, &status, 0) == pid ? status : -1;
}
