/* pil_support.h: semihosting, stack and timer helpers of the robofmu PIL firmware. */
#ifndef PIL_SUPPORT_H
#define PIL_SUPPORT_H
#include <stdint.h>
void pil_exit(int code) __attribute__((noreturn));
void pil_puts(const char *s);
int pil_open(const char *name, int mode);
int pil_write(int fd, const void *buf, uint32_t len);
int pil_read(int fd, void *buf, uint32_t len);
void pil_close(int fd);
uint32_t pil_stack_used(void);
void pil_timer_start(void);
uint32_t pil_timer_now(void);
uint32_t pil_calibrate(uint32_t iterations);
#endif
