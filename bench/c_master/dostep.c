/* dostep.c: time fmi2DoStep of one FMI 2.0 Co-Simulation FMU from C (bench/bench_fmu.py).
 *
 * dlopen()s the binary, instantiates (calloc/free, a logger), sets up, initializes, sets the inputs
 * once (held), makes WARMUP doSteps, then N doSteps at t_k = k*h timed with clock_gettime around the
 * whole loop.  No Python, no ctypes: the time per call is the FMU's own (plus one indirect call).
 *
 * usage: dostep SO GUID RESOURCES_URI H N NIN [vr_1..vr_NIN value_1..value_NIN]
 * prints one line of JSON: {"ns_per_dostep": .., "n": .., "status": ..}
 * Build: gcc -O2 -std=c99 -o dostep dostep.c -ldl
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

typedef void *fmi2Component;
typedef unsigned int fmi2ValueReference;
typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, int);
    void *componentEnvironment;
} fmi2CallbackFunctions;
typedef fmi2Component (*fInstantiate)(const char *, int, const char *, const char *, const fmi2CallbackFunctions *,
                                      int, int);
typedef int (*fSetup)(fmi2Component, int, double, double, int, double);
typedef int (*fComp)(fmi2Component);
typedef int (*fSetReal)(fmi2Component, const fmi2ValueReference *, size_t, const double *);
typedef int (*fDoStep)(fmi2Component, double, double, int);
typedef void (*fFree)(fmi2Component);

static void logger(void *env, const char *inst, int st, const char *cat, const char *msg, ...) {
    (void)env;
    va_list ap;
    va_start(ap, msg);
    fprintf(stderr, "[%s] %d %s: ", inst ? inst : "?", st, cat ? cat : "");
    vfprintf(stderr, msg, ap);
    fputc('\n', stderr);
    va_end(ap);
}

static void *sym(void *lib, const char *n) {
    void *p = dlsym(lib, n);
    if (!p) {
        fprintf(stderr, "dostep: %s not found\n", n);
        exit(2);
    }
    return p;
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char **argv) {
    if (argc < 7) {
        fprintf(stderr, "usage: dostep SO GUID RESOURCES_URI H N NIN [vrs values]\n");
        return 2;
    }
    const double h = atof(argv[4]);
    const long n = atol(argv[5]);
    const int nin = atoi(argv[6]);
    if (argc != 7 + 2 * nin) {
        fprintf(stderr, "dostep: expected %d input arguments\n", 2 * nin);
        return 2;
    }
    fmi2ValueReference *vr = malloc(sizeof(*vr) * (size_t)(nin + 1));
    double *val = malloc(sizeof(*val) * (size_t)(nin + 1));
    for (int i = 0; i < nin; i++) vr[i] = (fmi2ValueReference)atol(argv[7 + i]), val[i] = atof(argv[7 + nin + i]);
    void *lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "dostep: dlopen %s: %s\n", argv[1], dlerror());
        return 2;
    }
    static const fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = ((fInstantiate)sym(lib, "fmi2Instantiate"))("bench", 1, argv[2], argv[3], &cb, 0, 0);
    if (!c) return 2;
    fDoStep step = (fDoStep)sym(lib, "fmi2DoStep");
    int st = ((fSetup)sym(lib, "fmi2SetupExperiment"))(c, 0, 0.0, 0.0, 0, 0.0);
    st |= ((fComp)sym(lib, "fmi2EnterInitializationMode"))(c);
    if (nin) st |= ((fSetReal)sym(lib, "fmi2SetReal"))(c, vr, (size_t)nin, val);
    st |= ((fComp)sym(lib, "fmi2ExitInitializationMode"))(c);
    const long warm = n / 10 + 1;
    long k = 0;
    for (; k < warm; k++) st |= step(c, (double)k * h, h, 1);
    double t0 = now();
    for (long i = 0; i < n; i++, k++) st |= step(c, (double)k * h, h, 1);
    double t1 = now();
    ((fComp)sym(lib, "fmi2Terminate"))(c);
    ((fFree)sym(lib, "fmi2FreeInstance"))(c);
    printf("{\"ns_per_dostep\": %.3f, \"n\": %ld, \"status\": %d}\n", (t1 - t0) / (double)n * 1e9, n, st);
    return 0;
}
