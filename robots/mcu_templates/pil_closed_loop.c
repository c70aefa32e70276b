/* pil_closed_loop.c: closed-loop PIL of @NAME@ - the plant runs on the host. Per sample the host writes
 * (t, q[NQ], qd[NQ]) as doubles into the FIFO "pil_in", the target answers tau[NQ] (doubles) on "pil_out".
 * A sample with t < 0 ends the run. Exit code: 0 ok, 2 library error, 3 semihosting error. */
#include <stdint.h>
#include "@NAME@.h"
#include "pil_support.h"

static @NAME@_t ctl;

static int read_all(int fd, void *buf, uint32_t len) {
  char *p = (char *)buf;
  while (len) {
    int left = pil_read(fd, p, len);
    uint32_t got;
    if (left < 0 || (uint32_t)left > len) return -1;
    got = len - (uint32_t)left;
    if (got == 0) return -1; /* EOF */
    p += got;
    len -= got;
  }
  return 0;
}

int main(void) {
  double in[1 + 2 * @UNAME@_NQ], out[@UNAME@_NQ];
  @NAME@_real q[@UNAME@_NQ], qd[@UNAME@_NQ], tau[@UNAME@_NQ];
  int i, k, fi, fo;
  fi = pil_open("pil_in", 1);  /* "rb" */
  fo = pil_open("pil_out", 5); /* "wb" */
  if (fi < 0 || fo < 0) return 3;
  for (k = 0;; ++k) {
    if (read_all(fi, in, sizeof in)) return 3;
    if (in[0] < 0) break;
    for (i = 0; i < @UNAME@_NQ; ++i) {
      q[i] = (@NAME@_real)in[1 + i];
      qd[i] = (@NAME@_real)in[1 + @UNAME@_NQ + i];
    }
    if (k == 0 && @NAME@_init(&ctl, 0, q, qd) != @UNAME@_OK) return 2;
    if (@NAME@_step(&ctl, q, qd, (@NAME@_real)in[0], (@NAME@_real)@UNAME@_DT_DEFAULT, tau) != @UNAME@_OK) return 2;
    for (i = 0; i < @UNAME@_NQ; ++i) out[i] = (double)tau[i];
    if (pil_write(fo, out, sizeof out) != 0) return 3;
  }
  pil_close(fi);
  pil_close(fo);
  return 0;
}
