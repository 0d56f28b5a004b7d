// VLA_CHECK: engine-internal invariants (shape agreement between ops). A failure is a bug in the
// engine, never a consequence of user input — inputs are validated into Status before they
// reach the ops — so it aborts with file and line.
#pragma once

#include <cstdio>
#include <cstdlib>

#define VLA_CHECK(cond)                                                          \
  do {                                                                           \
    if (!(cond)) {                                                               \
      std::fprintf(stderr, "%s:%d: VLA_CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
      std::abort();                                                              \
    }                                                                            \
  } while (0)
