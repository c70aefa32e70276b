/* robofmu.cosim stepper: the master's inner loop in C, for its three orderings (Gauss-Seidel,
 * Jacobi, Gauss-Seidel predictor-corrector).
 *
 * fmpy loads, instantiates, initializes and wires the FMUs; Python hands this loop the fmi2
 * function pointers fmpy resolved plus preallocated buffers, and it performs exactly the calls the
 * Python reference loop (cosim/master.py) makes, in the same order, for steps [k, k_end].  On the
 * first failure it returns, describing what failed, so Python can report it as it always does.
 */
#include <math.h>
#include <stddef.h>

typedef int (*rf_get_t)(void *, const unsigned int *, size_t, void *);
typedef int (*rf_set_t)(void *, const unsigned int *, size_t, const void *);
typedef int (*rf_step_t)(void *, double, double, int);
typedef int (*rf_getstate_t)(void *, void **);
typedef int (*rf_setstate_t)(void *, void *);
typedef int (*rf_getder_t)(void *, const unsigned int *, size_t, const int *, double *);
typedef int (*rf_setder_t)(void *, const unsigned int *, size_t, const int *, const double *);

typedef struct {
    rf_get_t get; /* fmi2GetReal, or fmi2GetInteger for kind 1 (Integer and Boolean are int in FMI 2) */
    void *src;
    rf_set_t set;
    void *dst;
    const unsigned int *svr;
    const unsigned int *dvr;
    size_t n;
    void *buf;    /* double[n] (kind 0) or int[n] (kind 1) */
    double *save; /* predictor-corrector: the inputs u_k of this link (kind 0 only) */
    int kind;     /* 0: Real, 1: Integer/Boolean (not bound-checked, not averaged) */
    rf_getder_t gder; /* input derivatives: fmi2GetRealOutputDerivatives of the source, or NULL */
    rf_setder_t sder; /* fmi2SetRealInputDerivatives of the destination */
    const int *order; /* n ones */
    double *dbuf;     /* the n derivatives */
} rf_link;

typedef struct {
    rf_step_t step;
    void *comp;
    rf_getstate_t getstate; /* predictor-corrector only */
    rf_setstate_t setstate;
    void **state; /* where fmi2GetFMUstate keeps this instance's state (owned by Python) */
} rf_stepper;

typedef struct {
    rf_get_t get;
    void *comp;
    const unsigned int *vr;
    size_t n;
    size_t col; /* first column in the record table */
    void *buf;  /* double[n] (kind 0) or int[n] (kind 1) */
    int kind;
} rf_rec;

enum { RF_OK = 0, RF_GET = 1, RF_SET = 2, RF_LINK_BOUND = 3, RF_REC_GET = 4, RF_REC_BOUND = 5, RF_STEP = 6,
       RF_GETSTATE = 7, RF_SETSTATE = 8, RF_GETDER = 9, RF_SETDER = 10 };
enum { RF_GAUSS_SEIDEL = 0, RF_JACOBI = 1, RF_GAUSS_SEIDEL_PC = 2 };

typedef struct {
    long k;      /* step index reached (the one that failed, or k_end + 1 when done) */
    long row;    /* next record row */
    int kind;    /* RF_* */
    int index;   /* link, record group or stepper index */
    int element; /* element within the link / record group */
    int status;  /* fmi2 status of a failed call */
} rf_outcome;

static int over(const double *v, size_t n, double bound, int *which) {
    for (size_t i = 0; i < n; ++i) {
        if (!(fabs(v[i]) <= bound)) { /* NaN fails too */
            *which = (int)i;
            return 1;
        }
    }
    return 0;
}

static int record(const rf_rec *recs, int nrecs, double *data, double *times, size_t ncols, long row, double t,
                  double bound, rf_outcome *out) {
    for (int r = 0; r < nrecs; ++r) {
        const rf_rec *R = &recs[r];
        int st = R->get(R->comp, R->vr, R->n, R->buf);
        if (st > 1) {
            out->kind = RF_REC_GET, out->index = r, out->status = st;
            return 1;
        }
        double *dst = data + (size_t)row * ncols + R->col;
        if (R->kind == 1) {
            const int *b = (const int *)R->buf;
            for (size_t i = 0; i < R->n; ++i) dst[i] = (double)b[i];
            continue;
        }
        const double *b = (const double *)R->buf;
        for (size_t i = 0; i < R->n; ++i) dst[i] = b[i];
        int e;
        if (over(b, R->n, bound, &e)) {
            times[row] = t;
            out->kind = RF_REC_BOUND, out->index = r, out->element = e;
            return 1;
        }
    }
    times[row] = t;
    return 0;
}

static int step_all(const rf_stepper *st, int n, double t, double h, rf_outcome *out) {
    for (int i = 0; i < n; ++i) {
        int s = st[i].step(st[i].comp, t, h, 1);
        if (s > 1) {
            out->kind = RF_STEP, out->index = i, out->status = s;
            return 1;
        }
    }
    return 0;
}

/* Gauss-Seidel exchange of the Real links without bound checks (the predictor's look-ahead). */
static int exchange(const rf_link *links, int nlinks, rf_outcome *out) {
    for (int j = 0; j < nlinks; ++j) {
        const rf_link *L = &links[j];
        if (L->kind != 0) continue;
        int st = L->get(L->src, L->svr, L->n, L->buf);
        if (st > 1) {
            out->kind = RF_GET, out->index = j, out->status = st;
            return 1;
        }
        st = L->set(L->dst, L->dvr, L->n, L->buf);
        if (st > 1) {
            out->kind = RF_SET, out->index = j, out->status = st;
            return 1;
        }
    }
    return 0;
}

/* first derivatives of the links that carry them (after the value exchange, same order) */
static int derivatives(const rf_link *links, int nlinks, rf_outcome *out) {
    for (int j = 0; j < nlinks; ++j) {
        const rf_link *L = &links[j];
        if (!L->gder) continue;
        int st = L->gder(L->src, L->svr, L->n, L->order, L->dbuf);
        if (st > 1) {
            out->kind = RF_GETDER, out->index = j, out->status = st;
            return 1;
        }
        st = L->sder(L->dst, L->dvr, L->n, L->order, L->dbuf);
        if (st > 1) {
            out->kind = RF_SETDER, out->index = j, out->status = st;
            return 1;
        }
    }
    return 0;
}

/* ordering RF_GAUSS_SEIDEL: links in feedthrough order, each get immediately followed by its set;
 * RF_JACOBI: all gets, record, then all sets; RF_GAUSS_SEIDEL_PC: Gauss-Seidel, then per step:
 * save the FMU states, step, exchange at t + h, restore, set the averaged inputs, step again.
 * Time is t0 + k*h. */
__attribute__((visibility("default"))) void rf_run(int ordering, double t0, double h, long k, long k_end, long K,
                                                   long record_every, const rf_link *links, int nlinks,
                                                   const rf_stepper *steppers, int nsteppers, const rf_rec *recs,
                                                   int nrecs, double *data, double *times, size_t ncols, long row,
                                                   double bound, int with_derivatives, rf_outcome *out) {
    int jacobi = ordering == RF_JACOBI;
    out->kind = RF_OK, out->index = out->element = out->status = 0;
    for (; k <= k_end; ++k) {
        double t = t0 + (double)k * h;
        int last = k == K;
        out->k = k, out->row = row;
        for (int j = 0; j < nlinks; ++j) {
            const rf_link *L = &links[j];
            int st = L->get(L->src, L->svr, L->n, L->buf);
            if (st > 1) {
                out->kind = RF_GET, out->index = j, out->status = st;
                return;
            }
            if (!jacobi) {
                st = L->set(L->dst, L->dvr, L->n, L->buf);
                if (st > 1) {
                    out->kind = RF_SET, out->index = j, out->status = st;
                    return;
                }
            }
            int e;
            if (L->kind == 0 && over((const double *)L->buf, L->n, bound, &e)) {
                out->kind = RF_LINK_BOUND, out->index = j, out->element = e;
                return;
            }
        }
        if (!jacobi && with_derivatives && !last && derivatives(links, nlinks, out)) return;
        if (k % record_every == 0 || last) {
            if (record(recs, nrecs, data, times, ncols, row, t, bound, out)) return;
            ++row;
            out->row = row;
        }
        if (jacobi) {
            for (int j = 0; j < nlinks; ++j) {
                const rf_link *L = &links[j];
                int st = L->set(L->dst, L->dvr, L->n, L->buf);
                if (st > 1) {
                    out->kind = RF_SET, out->index = j, out->status = st;
                    return;
                }
            }
            if (with_derivatives && !last && derivatives(links, nlinks, out)) return;
        }
        if (last) {
            out->k = k + 1;
            return;
        }
        if (ordering == RF_GAUSS_SEIDEL_PC) {
            for (int j = 0; j < nlinks; ++j)
                if (links[j].kind == 0)
                    for (size_t i = 0; i < links[j].n; ++i) links[j].save[i] = ((const double *)links[j].buf)[i];
            for (int i = 0; i < nsteppers; ++i) {
                int st = steppers[i].getstate(steppers[i].comp, steppers[i].state);
                if (st > 1) {
                    out->kind = RF_GETSTATE, out->index = i, out->status = st;
                    return;
                }
            }
            if (step_all(steppers, nsteppers, t, h, out) || exchange(links, nlinks, out)) return;
            for (int i = 0; i < nsteppers; ++i) {
                int st = steppers[i].setstate(steppers[i].comp, *steppers[i].state);
                if (st > 1) {
                    out->kind = RF_SETSTATE, out->index = i, out->status = st;
                    return;
                }
            }
            for (int j = 0; j < nlinks; ++j) {
                const rf_link *L = &links[j];
                if (L->kind != 0) continue;
                double *b = (double *)L->buf;
                for (size_t i = 0; i < L->n; ++i) b[i] = 0.5 * (L->save[i] + b[i]);
                int st = L->set(L->dst, L->dvr, L->n, L->buf);
                if (st > 1) {
                    out->kind = RF_SET, out->index = j, out->status = st;
                    return;
                }
            }
        }
        if (step_all(steppers, nsteppers, t, h, out)) return;
    }
    out->k = k, out->row = row;
}
