#include <cstdio>
int track_main(int, char**) {
  std::fprintf(stderr, "dpmt track: not built yet\n");
  return 2;
}
