/* pil_main.c: processor-in-the-loop run of @NAME@ over a recorded input sequence (pil_data.c).
 * For every sample k: tau_k = @NAME@_step(q_k, qd_k, t_k, dt); tau_k is written to the semihosting
 * file "pil_tau.bin" (double), compared with the host's tau_ref_k: |tau - tau_ref| <= tol_k.
 * Exit code: 0 all samples within tolerance, 1 a sample out of tolerance, 2 a library error,
 * 3 semihosting file error. SysTick ticks of each step go to "pil_ticks.bin" (uint32). */
#include <stdint.h>
#include "@NAME@.h"
#include "pil_support.h"
#include "pil_data.h"

static @NAME@_t ctl; /* the controller instance: static memory */

static void put_uint(const char *label, uint32_t v) {
  char buf[48];
  int n = 0, i;
  char digits[12];
  int nd = 0;
  while (label[n] && n < 30) { buf[n] = label[n]; ++n; }
  do { digits[nd++] = (char)('0' + (char)(v % 10u)); v /= 10u; } while (v && nd < 11);
  for (i = nd - 1; i >= 0; --i) buf[n++] = digits[i];
  buf[n++] = '\n';
  buf[n] = 0;
  pil_puts(buf);
}

int main(void) {
  int k, i, fails = 0, fd, fdt;
  uint32_t t0, t1, ticks, tmin = 0xFFFFFFFFu, tmax = 0, tsum_hi = 0, tsum = 0;
  @NAME@_real tau[@UNAME@_NQ];
  double out[@UNAME@_NQ];
  fd = pil_open("pil_tau.bin", 5);  /* "wb" */
  fdt = pil_open("pil_ticks.bin", 5);
  if (fd < 0 || fdt < 0) return 3;
  pil_timer_start();
  if (@NAME@_init(&ctl, 0, pil_q[0], pil_qd[0]) != @UNAME@_OK) return 2;
  for (k = 0; k < PIL_K; ++k) {
    t0 = pil_timer_now();
    if (@NAME@_step(&ctl, pil_q[k], pil_qd[k], pil_t[k], (@NAME@_real)PIL_DT, tau) != @UNAME@_OK) return 2;
    t1 = pil_timer_now();
    ticks = (t0 - t1) & 0x00FFFFFFu;
    if (ticks < tmin) tmin = ticks;
    if (ticks > tmax) tmax = ticks;
    if (tsum + ticks < tsum) ++tsum_hi;
    tsum += ticks;
    for (i = 0; i < @UNAME@_NQ; ++i) {
      double e;
      out[i] = (double)tau[i];
      e = out[i] - pil_tau_ref[k][i];
      if (e < 0) e = -e;
      if (!(e <= pil_tol[k])) ++fails;
    }
    if (pil_write(fd, out, sizeof out) != 0) return 3;
    if (pil_write(fdt, &ticks, sizeof ticks) != 0) return 3;
  }
  pil_close(fd);
  pil_close(fdt);
  put_uint("pil samples ", (uint32_t)PIL_K);
  put_uint("pil fails ", (uint32_t)fails);
  put_uint("pil ticks_min ", tmin);
  put_uint("pil ticks_max ", tmax);
  put_uint("pil ticks_mean ", tsum_hi ? 0xFFFFFFFFu : tsum / (uint32_t)PIL_K);
  put_uint("pil stack_used_bytes ", pil_stack_used());
  return fails ? 1 : 0;
}
