/* cmaster.c: the C limit for bench/bench_cosim.py.
 *
 * A two-FMU fixed-step FMI 2.0 Co-Simulation master (plant + controller) with the fmi2 functions
 * called directly through dlopen/dlsym: no wrapper, no checks in the loop beyond the status codes.
 * It mirrors robofmu's cosim/master.py (docs/cosim.md):
 *   instantiate (fmi2CallbackFunctions with calloc/free and a logger), fmi2SetupExperiment(t0, stop),
 *   fmi2EnterInitializationMode, the Gauss-Seidel exchange twice (plant q,qd -> controller q,qd;
 *   controller tau -> plant tau), fmi2ExitInitializationMode; then for k = 0..K with t_k = t0 + k*h:
 *     gauss-seidel: get plant y -> set controller u -> get controller tau -> set plant tau,
 *                   record, doStep plant, doStep controller
 *     jacobi:       get plant y, get controller tau, record, set controller u, set plant tau,
 *                   doStep plant, doStep controller
 * Recording copies the exchanged values (t, plant outputs, controller tau) into a preallocated
 * array (no extra fmi2 call) that is written to a binary file after the loop.
 *
 * usage: cmaster PLANT_SO PLANT_GUID PLANT_RESOURCES_URI CTRL_SO CTRL_GUID CTRL_RESOURCES_URI
 *                T0 T_STOP H ORDERING OUT_FILE|-
 *                PLANT_OUT_VRS PLANT_IN_VRS CTRL_IN_VRS CTRL_OUT_VRS      (comma-separated lists)
 * A status worse than fmi2Warning in the loop stops the run; the rows recorded so far are written.
 * Prints one line of JSON: {"complete":..,"message":..,"rows":..,"steps":K,"init_s":..,"loop_s":..,...}.
 * Build: gcc -O2 -std=c99 -o cmaster cmaster.c -ldl -lm (bench_cosim.py does this in a temp dir)
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Boolean;
typedef const char *fmi2String;
typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef struct {
    void (*logger)(fmi2ComponentEnvironment, fmi2String, fmi2Status, fmi2String, fmi2String, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(fmi2ComponentEnvironment, fmi2Status);
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

typedef fmi2Component (*fInstantiate)(fmi2String, fmi2Type, fmi2String, fmi2String, const fmi2CallbackFunctions *,
                                      fmi2Boolean, fmi2Boolean);
typedef void (*fFreeInstance)(fmi2Component);
typedef fmi2Status (*fSetupExperiment)(fmi2Component, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, fmi2Real);
typedef fmi2Status (*fComp)(fmi2Component);
typedef fmi2Status (*fGetReal)(fmi2Component, const fmi2ValueReference *, size_t, fmi2Real *);
typedef fmi2Status (*fSetReal)(fmi2Component, const fmi2ValueReference *, size_t, const fmi2Real *);
typedef fmi2Status (*fDoStep)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);

typedef struct {
    const char *name;
    void *lib;
    fmi2Component c;
    fInstantiate instantiate;
    fFreeInstance freeInstance;
    fSetupExperiment setupExperiment;
    fComp enterInit, exitInit, terminate;
    fGetReal getReal;
    fSetReal setReal;
    fDoStep doStep;
} Fmu;

static const char *STATUS[] = {"fmi2OK", "fmi2Warning", "fmi2Discard", "fmi2Error", "fmi2Fatal", "fmi2Pending"};

static void logger(fmi2ComponentEnvironment env, fmi2String inst, fmi2Status st, fmi2String cat, fmi2String msg, ...) {
    (void)env;
    va_list ap;
    va_start(ap, msg);
    fprintf(stderr, "[%s] %s %s: ", inst ? inst : "?", (unsigned)st < 6 ? STATUS[st] : "?", cat ? cat : "");
    vfprintf(stderr, msg, ap);
    fputc('\n', stderr);
    va_end(ap);
}

static const fmi2CallbackFunctions CALLBACKS = {logger, calloc, free, NULL, NULL};

static void die(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fputs("cmaster: ", stderr);
    vfprintf(stderr, fmt, ap);
    fputc('\n', stderr);
    va_end(ap);
    exit(2);
}

static void *sym(Fmu *f, const char *n) {
    void *p = dlsym(f->lib, n);
    if (!p) die("%s: %s not found: %s", f->name, n, dlerror());
    return p;
}

static void load(Fmu *f, const char *name, const char *so) {
    f->name = name;
    f->lib = dlopen(so, RTLD_NOW | RTLD_LOCAL);
    if (!f->lib) die("dlopen %s: %s", so, dlerror());
    f->instantiate = (fInstantiate)sym(f, "fmi2Instantiate");
    f->freeInstance = (fFreeInstance)sym(f, "fmi2FreeInstance");
    f->setupExperiment = (fSetupExperiment)sym(f, "fmi2SetupExperiment");
    f->enterInit = (fComp)sym(f, "fmi2EnterInitializationMode");
    f->exitInit = (fComp)sym(f, "fmi2ExitInitializationMode");
    f->terminate = (fComp)sym(f, "fmi2Terminate");
    f->getReal = (fGetReal)sym(f, "fmi2GetReal");
    f->setReal = (fSetReal)sym(f, "fmi2SetReal");
    f->doStep = (fDoStep)sym(f, "fmi2DoStep");
}

static size_t parse_vrs(const char *s, fmi2ValueReference *out, size_t cap) {
    size_t n = 0;
    char *end;
    while (*s) {
        if (n == cap) die("too many value references in %s", s);
        out[n++] = (fmi2ValueReference)strtoul(s, &end, 10);
        if (end == s) die("bad value reference list");
        s = (*end == ',') ? end + 1 : end;
    }
    return n;
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static char stop_msg[512] = "";

/* in the loop: a status worse than fmi2Warning stops the run; the rows recorded so far are kept */
#define LCHECK(f, call, what, t)                                                                          \
    do {                                                                                                  \
        fmi2Status st_ = (call);                                                                          \
        if (st_ > fmi2Warning) {                                                                          \
            snprintf(stop_msg, sizeof stop_msg, "%s: %s returned %s at t = %.10g s", (f)->name, what,      \
                     STATUS[st_], t);                                                                     \
            goto done;                                                                                    \
        }                                                                                                 \
    } while (0)

#define CHECK(f, call, what, t)                                                                          \
    do {                                                                                                 \
        fmi2Status st_ = (call);                                                                         \
        if (st_ > fmi2Warning) die("%s: %s returned %s at t = %.10g s", (f)->name, what, STATUS[st_], t); \
    } while (0)

int main(int argc, char **argv) {
    if (argc != 16) die("usage: see the header of cmaster.c (got %d arguments)", argc - 1);
    Fmu P, C;
    const double t0 = atof(argv[7]), t_stop = atof(argv[8]), h = atof(argv[9]);
    /* ORDERING "gauss-seidel:timed" also times every call class (clock_gettime around each call) */
    const int timed = strstr(argv[10], ":timed") != NULL;
    const int gs = strncmp(argv[10], "gauss-seidel", 12) == 0;
    if (!gs && strncmp(argv[10], "jacobi", 6) != 0) die("ordering must be gauss-seidel or jacobi");
    const char *out_file = argv[11];
    fmi2ValueReference pout[16], pin[16], cin[16], cout[16];
    const size_t npo = parse_vrs(argv[12], pout, 16), npi = parse_vrs(argv[13], pin, 16);
    const size_t nci = parse_vrs(argv[14], cin, 16), nco = parse_vrs(argv[15], cout, 16);
    if (npo != nci || nco != npi) die("connection sizes differ");
    const long K = lround((t_stop - t0) / h);
    const size_t ncol = 1 + npo + nco;
    double *rec = malloc(sizeof(double) * ncol * (size_t)(K + 1));
    double y[16], u[16];
    if (!rec) die("out of memory");

    double tic = now();
    load(&P, "plant", argv[1]);
    load(&C, "controller", argv[4]);
    P.c = P.instantiate("plant", fmi2CoSimulation, argv[2], argv[3], &CALLBACKS, 0, 0);
    C.c = C.instantiate("controller", fmi2CoSimulation, argv[5], argv[6], &CALLBACKS, 0, 0);
    if (!P.c || !C.c) die("fmi2Instantiate failed");
    CHECK(&P, P.setupExperiment(P.c, 0, 0.0, t0, 1, t_stop), "fmi2SetupExperiment", t0);
    CHECK(&C, C.setupExperiment(C.c, 0, 0.0, t0, 1, t_stop), "fmi2SetupExperiment", t0);
    CHECK(&P, P.enterInit(P.c), "fmi2EnterInitializationMode", t0);
    CHECK(&C, C.enterInit(C.c), "fmi2EnterInitializationMode", t0);
    for (int it = 0; it < 2; it++) { /* as cosim/master.py: the Gauss-Seidel exchange twice */
        CHECK(&P, P.getReal(P.c, pout, npo, y), "fmi2GetReal", t0);
        CHECK(&C, C.setReal(C.c, cin, nci, y), "fmi2SetReal", t0);
        CHECK(&C, C.getReal(C.c, cout, nco, u), "fmi2GetReal", t0);
        CHECK(&P, P.setReal(P.c, pin, npi, u), "fmi2SetReal", t0);
    }
    CHECK(&P, P.exitInit(P.c), "fmi2ExitInitializationMode", t0);
    CHECK(&C, C.exitInit(C.c), "fmi2ExitInitializationMode", t0);
    double t_init = now();

    long k = 0, rows = 0;
    /* call classes: plant get y, controller set u, controller get tau, plant set tau, plant doStep, controller doStep */
    double acc[6] = {0, 0, 0, 0, 0, 0};
#define TIMED(i, f, call, what, t)            \
    do {                                      \
        double a_ = now();                    \
        LCHECK(f, call, what, t);             \
        acc[i] += now() - a_;                 \
    } while (0)
    if (timed && gs) {
        for (k = 0;; k++) {
            const double t = t0 + k * h;
            double *r = rec + (size_t)k * ncol;
            TIMED(0, &P, P.getReal(P.c, pout, npo, y), "fmi2GetReal", t);
            TIMED(1, &C, C.setReal(C.c, cin, nci, y), "fmi2SetReal", t);
            TIMED(2, &C, C.getReal(C.c, cout, nco, u), "fmi2GetReal", t);
            TIMED(3, &P, P.setReal(P.c, pin, npi, u), "fmi2SetReal", t);
            r[0] = t;
            memcpy(r + 1, y, sizeof(double) * npo);
            memcpy(r + 1 + npo, u, sizeof(double) * nco);
            rows = k + 1;
            if (k == K) break;
            TIMED(4, &P, P.doStep(P.c, t, h, 1), "fmi2DoStep", t);
            TIMED(5, &C, C.doStep(C.c, t, h, 1), "fmi2DoStep", t);
        }
    } else
    for (k = 0;; k++) {
        const double t = t0 + k * h;
        double *r = rec + (size_t)k * ncol;
        if (gs) {
            LCHECK(&P, P.getReal(P.c, pout, npo, y), "fmi2GetReal", t);
            LCHECK(&C, C.setReal(C.c, cin, nci, y), "fmi2SetReal", t);
            LCHECK(&C, C.getReal(C.c, cout, nco, u), "fmi2GetReal", t);
            LCHECK(&P, P.setReal(P.c, pin, npi, u), "fmi2SetReal", t);
        } else {
            LCHECK(&P, P.getReal(P.c, pout, npo, y), "fmi2GetReal", t);
            LCHECK(&C, C.getReal(C.c, cout, nco, u), "fmi2GetReal", t);
            LCHECK(&C, C.setReal(C.c, cin, nci, y), "fmi2SetReal", t);
            LCHECK(&P, P.setReal(P.c, pin, npi, u), "fmi2SetReal", t);
        }
        r[0] = t;
        memcpy(r + 1, y, sizeof(double) * npo);
        memcpy(r + 1 + npo, u, sizeof(double) * nco);
        rows = k + 1;
        if (k == K) break;
        LCHECK(&P, P.doStep(P.c, t, h, 1), "fmi2DoStep", t);
        LCHECK(&C, C.doStep(C.c, t, h, 1), "fmi2DoStep", t);
    }
done:;
    double t_loop = now();
    P.terminate(P.c);
    C.terminate(C.c);
    P.freeInstance(P.c);
    C.freeInstance(C.c);
    double toc = now();

    if (strcmp(out_file, "-") != 0) {
        FILE *fh = fopen(out_file, "wb");
        if (!fh || fwrite(rec, sizeof(double), ncol * (size_t)rows, fh) != ncol * (size_t)rows) die("cannot write %s", out_file);
        fclose(fh);
    }
    free(rec);
    printf("{\"complete\": %s, \"message\": \"%s\", \"rows\": %ld, \"steps_done\": %ld, ", stop_msg[0] ? "false" : "true",
           stop_msg, rows, stop_msg[0] ? k : K);
    printf("\"steps\": %ld, \"ncol\": %zu, \"init_s\": %.9f, \"loop_s\": %.9f, \"total_s\": %.9f, "
           "\"calls_s\": [%.9f, %.9f, %.9f, %.9f, %.9f, %.9f]}\n", K, ncol, t_init - tic, t_loop - t_init, toc - tic,
           acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]);
    return 0;
}
