/* Error reporting shared by the examples: every failed call prints its status name and the
 * library's message for this thread. */
#ifndef DIFFMPC_EXAMPLES_COMMON_H
#define DIFFMPC_EXAMPLES_COMMON_H

#include <stdio.h>
#include <stdlib.h>

#include <diffmpc.h>

/* The calling thread's last error message, in a buffer the caller frees. */
static char *last_error(void) {
  size_t n = dmpc_last_error_message(NULL, 0);
  char *buf = malloc(n + 1);
  if (buf == NULL) abort();
  dmpc_last_error_message(buf, n + 1);
  return buf;
}

static void report(const char *what, DmpcStatus status) {
  char *message = last_error();
  fprintf(stderr, "%s failed with %s: %s\n", what, dmpc_status_string(status), message);
  free(message);
}

/* Exits on any failure; examples stop at the first error. */
#define CHECK(call)                       \
  do {                                    \
    DmpcStatus check_status_ = (call);    \
    if (check_status_ != DMPC_OK) {       \
      report(#call, check_status_);       \
      exit(EXIT_FAILURE);                 \
    }                                     \
  } while (0)

#endif
