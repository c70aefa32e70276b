/* cmaster.c: a fixed-step FMI 2.0 Co-Simulation master for any graph of FMUs, in plain C: the limit
 * robofmu's master is measured against (bench/bench_cosim.py).
 *
 * It reads a graph that bench_cosim.py writes from robofmu's resolved Master (value references, links
 * in feedthrough order, start values, record groups), dlopen()s every binary, calls the fmi2
 * functions directly and makes the calls cosim/master.py makes, in the same order:
 *   per instance: fmi2Instantiate (calloc/free, a logger), fmi2SetupExperiment(t0, stop), the start
 *   values (fmi2SetReal), fmi2EnterInitializationMode; then max(2, instances) Gauss-Seidel exchanges
 *   in initialization mode; fmi2ExitInitializationMode; then for k = 0..K, t_k = t0 + k*h:
 *     gauss-seidel     each link: get, set (feedthrough order); record; doStep every instance
 *     jacobi           every get; record; every set; doStep every instance
 *     gauss-seidel-pc  Gauss-Seidel exchange, record; save every FMU state, doStep, exchange at t + h,
 *                      restore, set the averaged inputs (u_k + u_{k+1})/2, doStep again
 * Recording: every record group's fmi2GetReal into a preallocated table every RECORD_EVERY steps and at
 * the end (as the master), written to OUT_FILE after the loop.  No bound checks: a status above
 * fmi2Warning stops the run (the rows recorded so far are written).
 * With TIMED = 1 every fmi2DoStep is timed (clock_gettime) and summed per instance.  TIMED = 2 (the
 * floor) also sets one connected input of every instance to the value it has, untimed, just before its
 * doStep: a robofmu FMU whose outputs were read at this point has already computed the step with them
 * (fmu/c/rf_core.h) and would take it in fmi2DoStep for free; after the set it computes the step in
 * fmi2DoStep, so the doStep time of the plant and controller instances is the cost of their steps, the
 * floor of the graph.  The results are the same in every mode.
 *
 * usage: cmaster GRAPH_FILE OUT_FILE|- TIMED
 * GRAPH_FILE, whitespace-separated tokens:
 *   t0 t_stop h K record_every ordering(gauss-seidel|jacobi|gauss-seidel-pc) ninst nlinks nrec
 *   ninst x  { name so guid resources_uri nstart vr_1..vr_n value_1..value_n }
 *   nlinks x { src dst n svr_1..svr_n dvr_1..dvr_n }      (Real links, in feedthrough order)
 *   nrec x   { inst n vr_1..vr_n }                         (Real record groups, table columns in order)
 * Prints one line of JSON: complete, message, steps, rows, ncol, init_s, loop_s, total_s, dostep_s[],
 * dostep_calls[].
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
typedef void *fmi2FMUstate;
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
typedef fmi2Status (*fGetState)(fmi2Component, fmi2FMUstate *);
typedef fmi2Status (*fSetState)(fmi2Component, fmi2FMUstate);
typedef fmi2Status (*fFreeState)(fmi2Component, fmi2FMUstate *);

#define MAXV 256
typedef struct {
    char name[128];
    void *lib;
    fmi2Component c;
    fInstantiate instantiate;
    fFreeInstance freeInstance;
    fSetupExperiment setupExperiment;
    fComp enterInit, exitInit, terminate;
    fGetReal getReal;
    fSetReal setReal;
    fDoStep doStep;
    fGetState getState;
    fSetState setState;
    fFreeState freeState;
    fmi2FMUstate state;
    size_t nstart;
    fmi2ValueReference svr[MAXV];
    double sval[MAXV];
    double step_s;
    int has_touch;                /* TIMED = 2: touch_vr, a connected input, is re-set before each doStep */
    fmi2ValueReference touch_vr;
    long step_calls;
} Fmu;

typedef struct {
    int src, dst;
    size_t n;
    fmi2ValueReference svr[MAXV], dvr[MAXV];
    double buf[MAXV], save[MAXV];
} Link;

typedef struct {
    int inst;
    size_t n, col;
    fmi2ValueReference vr[MAXV];
} Rec;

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

static void load(Fmu *f, const char *so) {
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
    f->getState = (fGetState)sym(f, "fmi2GetFMUstate");
    f->setState = (fSetState)sym(f, "fmi2SetFMUstate");
    f->freeState = (fFreeState)sym(f, "fmi2FreeFMUstate");
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static FILE *in;
static void tok(char *out, size_t cap) {
    if (fscanf(in, "%1023s", out) != 1) die("graph file ended early");
    if (strlen(out) >= cap) die("token too long: %s", out);
}
static long tol(void) {
    char s[1024];
    tok(s, sizeof s);
    return strtol(s, NULL, 10);
}
static double tod(void) {
    char s[1024];
    tok(s, sizeof s);
    return strtod(s, NULL);
}

static char stop_msg[512] = "";

#define LCHECK(f, call, what, t)                                                                          \
    do {                                                                                                  \
        fmi2Status st_ = (call);                                                                          \
        if (st_ > fmi2Warning) {                                                                          \
            snprintf(stop_msg, sizeof stop_msg, "%s: %s returned %s at t = %.10g s", (f)->name, what,      \
                     STATUS[st_], t);                                                                     \
            goto done;                                                                                    \
        }                                                                                                 \
    } while (0)

#define CHECK(f, call, what)                                                              \
    do {                                                                                  \
        fmi2Status st_ = (call);                                                          \
        if (st_ > fmi2Warning) die("%s: %s returned %s", (f)->name, what, STATUS[st_]); \
    } while (0)

/* TIMED = 2: re-set a connected input to its own value (no change of the results) */
static fmi2Status touch(Fmu *f) {
    double v;
    fmi2Status st;
    if (!f->has_touch) return fmi2OK;
    st = f->getReal(f->c, &f->touch_vr, 1, &v);
    if (st > fmi2Warning) return st;
    return f->setReal(f->c, &f->touch_vr, 1, &v);
}

int main(int argc, char **argv) {
    if (argc != 4) die("usage: cmaster GRAPH_FILE OUT_FILE|- TIMED");
    in = fopen(argv[1], "r");
    if (!in) die("cannot open %s", argv[1]);
    const char *out_file = argv[2];
    const int timed = atoi(argv[3]);
    const double t0 = tod(), t_stop = tod(), h = tod();
    const long K = tol(), every = tol();
    char ord[64];
    tok(ord, sizeof ord);
    const int pc = strcmp(ord, "gauss-seidel-pc") == 0, jacobi = strcmp(ord, "jacobi") == 0;
    if (!pc && !jacobi && strcmp(ord, "gauss-seidel") != 0) die("unknown ordering %s", ord);
    const int ni = (int)tol(), nl = (int)tol(), nr = (int)tol();
    Fmu *F = calloc((size_t)ni, sizeof(Fmu));
    Link *L = calloc((size_t)(nl > 0 ? nl : 1), sizeof(Link));
    Rec *R = calloc((size_t)(nr > 0 ? nr : 1), sizeof(Rec));
    char so[4096], guid[1024], res[4096];
    double tic = now();
    for (int i = 0; i < ni; i++) {
        tok(F[i].name, sizeof F[i].name);
        tok(so, sizeof so);
        tok(guid, sizeof guid);
        tok(res, sizeof res);
        F[i].nstart = (size_t)tol();
        if (F[i].nstart > MAXV) die("too many start values");
        for (size_t j = 0; j < F[i].nstart; j++) F[i].svr[j] = (fmi2ValueReference)tol();
        for (size_t j = 0; j < F[i].nstart; j++) F[i].sval[j] = tod();
        load(&F[i], so);
        F[i].c = F[i].instantiate(F[i].name, fmi2CoSimulation, guid, res, &CALLBACKS, 0, 0);
        if (!F[i].c) die("%s: fmi2Instantiate failed", F[i].name);
    }
    for (int j = 0; j < nl; j++) {
        L[j].src = (int)tol(), L[j].dst = (int)tol(), L[j].n = (size_t)tol();
        if (L[j].n > MAXV) die("link too wide");
        for (size_t e = 0; e < L[j].n; e++) L[j].svr[e] = (fmi2ValueReference)tol();
        for (size_t e = 0; e < L[j].n; e++) L[j].dvr[e] = (fmi2ValueReference)tol();
        if (L[j].n && !F[L[j].dst].has_touch) F[L[j].dst].has_touch = 1, F[L[j].dst].touch_vr = L[j].dvr[0];
    }
    size_t ncol = 0;
    for (int r = 0; r < nr; r++) {
        R[r].inst = (int)tol(), R[r].n = (size_t)tol(), R[r].col = ncol;
        if (R[r].n > MAXV) die("record group too wide");
        for (size_t e = 0; e < R[r].n; e++) R[r].vr[e] = (fmi2ValueReference)tol();
        ncol += R[r].n;
    }
    fclose(in);
    const long nrows = K / every + 2;
    double *tab = malloc(sizeof(double) * (ncol + 1) * (size_t)nrows); /* column 0: time */
    if (!tab) die("out of memory");

    for (int i = 0; i < ni; i++) {
        CHECK(&F[i], F[i].setupExperiment(F[i].c, 0, 0.0, t0, 1, t_stop), "fmi2SetupExperiment");
        if (F[i].nstart) CHECK(&F[i], F[i].setReal(F[i].c, F[i].svr, F[i].nstart, F[i].sval), "fmi2SetReal (start)");
        CHECK(&F[i], F[i].enterInit(F[i].c), "fmi2EnterInitializationMode");
    }
    for (int it = 0; it < (ni > 2 ? ni : 2); it++)
        for (int j = 0; j < nl; j++) {
            CHECK(&F[L[j].src], F[L[j].src].getReal(F[L[j].src].c, L[j].svr, L[j].n, L[j].buf), "fmi2GetReal (init)");
            CHECK(&F[L[j].dst], F[L[j].dst].setReal(F[L[j].dst].c, L[j].dvr, L[j].n, L[j].buf), "fmi2SetReal (init)");
        }
    for (int i = 0; i < ni; i++) CHECK(&F[i], F[i].exitInit(F[i].c), "fmi2ExitInitializationMode");
    double t_init = now();

    long k = 0, row = 0;
    for (k = 0;; k++) {
        const double t = t0 + (double)k * h;
        for (int j = 0; j < nl; j++) {
            Link *l = &L[j];
            LCHECK(&F[l->src], F[l->src].getReal(F[l->src].c, l->svr, l->n, l->buf), "fmi2GetReal", t);
            if (!jacobi) LCHECK(&F[l->dst], F[l->dst].setReal(F[l->dst].c, l->dvr, l->n, l->buf), "fmi2SetReal", t);
        }
        if (k % every == 0 || k == K) {
            double *rw = tab + (size_t)row * (ncol + 1);
            rw[0] = t;
            for (int r = 0; r < nr; r++)
                LCHECK(&F[R[r].inst], F[R[r].inst].getReal(F[R[r].inst].c, R[r].vr, R[r].n, rw + 1 + R[r].col),
                       "fmi2GetReal (record)", t);
            row++;
        }
        if (jacobi)
            for (int j = 0; j < nl; j++) {
                Link *l = &L[j];
                LCHECK(&F[l->dst], F[l->dst].setReal(F[l->dst].c, l->dvr, l->n, l->buf), "fmi2SetReal", t);
            }
        if (k == K) break;
        if (pc) {
            for (int j = 0; j < nl; j++) memcpy(L[j].save, L[j].buf, sizeof(double) * L[j].n);
            for (int i = 0; i < ni; i++) LCHECK(&F[i], F[i].getState(F[i].c, &F[i].state), "fmi2GetFMUstate", t);
            for (int i = 0; i < ni; i++) {
                if (timed == 2) LCHECK(&F[i], touch(&F[i]), "fmi2GetReal/fmi2SetReal (floor)", t);
                double a = timed ? now() : 0.0;
                LCHECK(&F[i], F[i].doStep(F[i].c, t, h, 1), "fmi2DoStep", t);
                if (timed) F[i].step_s += now() - a, F[i].step_calls++;
            }
            for (int j = 0; j < nl; j++) {
                Link *l = &L[j];
                LCHECK(&F[l->src], F[l->src].getReal(F[l->src].c, l->svr, l->n, l->buf), "fmi2GetReal", t + h);
                LCHECK(&F[l->dst], F[l->dst].setReal(F[l->dst].c, l->dvr, l->n, l->buf), "fmi2SetReal", t + h);
            }
            for (int i = 0; i < ni; i++) LCHECK(&F[i], F[i].setState(F[i].c, F[i].state), "fmi2SetFMUstate", t);
            for (int j = 0; j < nl; j++) {
                Link *l = &L[j];
                for (size_t e = 0; e < l->n; e++) l->buf[e] = 0.5 * (l->save[e] + l->buf[e]);
                LCHECK(&F[l->dst], F[l->dst].setReal(F[l->dst].c, l->dvr, l->n, l->buf), "fmi2SetReal", t);
            }
        }
        for (int i = 0; i < ni; i++) {
            if (timed == 2) LCHECK(&F[i], touch(&F[i]), "fmi2GetReal/fmi2SetReal (floor)", t);
            double a = timed ? now() : 0.0;
            LCHECK(&F[i], F[i].doStep(F[i].c, t, h, 1), "fmi2DoStep", t);
            if (timed) F[i].step_s += now() - a, F[i].step_calls++;
        }
    }
done:;
    double t_loop = now();
    for (int i = 0; i < ni; i++) {
        if (F[i].state) F[i].freeState(F[i].c, &F[i].state);
        F[i].terminate(F[i].c);
        F[i].freeInstance(F[i].c);
    }
    double toc = now();
    if (strcmp(out_file, "-") != 0) {
        FILE *fh = fopen(out_file, "wb");
        size_t nv = (ncol + 1) * (size_t)row;
        if (!fh || fwrite(tab, sizeof(double), nv, fh) != nv) die("cannot write %s", out_file);
        fclose(fh);
    }
    free(tab);
    printf("{\"complete\": %s, \"message\": \"%s\", \"steps\": %ld, \"rows\": %ld, \"ncol\": %zu, \"init_s\": %.9f, "
           "\"loop_s\": %.9f, \"total_s\": %.9f, \"dostep_s\": [", stop_msg[0] ? "false" : "true", stop_msg,
           stop_msg[0] ? k : K, row, ncol + 1, t_init - tic, t_loop - t_init, toc - tic);
    for (int i = 0; i < ni; i++) printf("%s%.9f", i ? ", " : "", F[i].step_s);
    printf("], \"dostep_calls\": [");
    for (int i = 0; i < ni; i++) printf("%s%ld", i ? ", " : "", F[i].step_calls);
    printf("]}\n");
    return 0;
}
