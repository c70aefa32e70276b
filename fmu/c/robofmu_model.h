/*
 * robofmu_model.h - the interface between the generic FMI wrappers (fmi2_wrapper.c for FMI 2.0,
 * fmi3_wrapper.c for FMI 3.0, identical in every robofmu FMU) and the per-FMU generated glue
 * (model.c / model.h, written by robofmu.fmu.build from the FMU's spec).  model.c is the same
 * for both FMI versions: it carries the FMI 2.0 table (one row per scalar) and the FMI 3.0 table
 * (one row per variable), and the call-throughs into the CasADi C.
 *
 * The whole model is one constant descriptor, `rf_model` (rf_model_t below), defined by model.c:
 * sizes, identifier, GUID, tables, start values and the model functions.  The wrappers know nothing
 * else of a model, so one wrapper object serves every model: robofmu.fmu.build compiles it once per
 * wrapper source and flags (with RF_PRECOMPILED defined) and links it into each FMU binary.
 *
 * The generated model.h defines:
 *   MODEL_IDENTIFIER            bare identifier (also the binary's base name)
 *   RF_MODEL_IDENTIFIER_STR     the same as a string literal
 *   RF_GUID                     "{xxxxxxxx-...}" string literal, identical to modelDescription.xml
 *                               (guid in FMI 2.0, instantiationToken in FMI 3.0)
 *   RF_NX, RF_NU, RF_NP, RF_NY  sizes of the state, input, parameter and output vectors
 *   RF_NVARS                    FMI 2.0 variables (scalars); value references 0 .. RF_NVARS-1:
 *                               p, u, y, x, der(x)
 *   RF_NVARS3                   FMI 3.0 variables; value references 0 .. RF_NVARS3-1: time, then one
 *                               per Signal of p, u, y, x, der(x)
 *   RF_SZ_ARG, RF_SZ_RES, RF_SZ_IW, RF_SZ_W   CasADi work sizes (max over the Functions)
 *   RF_HAS_OUTPUT_STEP          1 if output_step computes output and step together (see below)
 *   RF_STEP_USES_TIME           0 if step's result is known not to depend on t
 * (model.c fills rf_model from them) and, unless RF_PRECOMPILED is defined, renames rf_model to
 * <modelIdentifier>_rf_model, so that the sources of several FMUs can be linked into one binary.
 * A binary built by robofmu compiles the wrapper and model.c with RF_PRECOMPILED: each FMU is its own
 * shared library, and rf_model is hidden in it.
 *
 * Everything the model functions need at run time is passed in; the glue keeps no mutable state.
 */
#ifndef ROBOFMU_MODEL_H
#define ROBOFMU_MODEL_H

#ifndef RF_PRECOMPILED
#include "model.h"
#endif

#if defined(__GNUC__) && !defined(_WIN32)
#define RF_INTERNAL __attribute__((visibility("hidden")))
#else
#define RF_INTERNAL
#endif

/* array sizes that are never zero (C99 forbids zero-length arrays) */
#define RF_ALLOC(n) ((n) > 0 ? (n) : 1)

/* which vector an FMI variable lives in */
typedef enum {
    RF_ARRAY_X = 0, /* continuous states x */
    RF_ARRAY_U = 1, /* inputs u */
    RF_ARRAY_P = 2, /* parameters p */
    RF_ARRAY_Y = 3, /* outputs y */
    RF_ARRAY_D = 4, /* state derivatives der(x) = deriv(t, x, u, p) */
    RF_ARRAY_T = 5  /* the independent variable time (FMI 3.0 only) */
} rf_array_t;

typedef enum {
    RF_CAUSALITY_PARAMETER = 0,
    RF_CAUSALITY_INPUT = 1,
    RF_CAUSALITY_OUTPUT = 2,
    RF_CAUSALITY_LOCAL = 3,
    RF_CAUSALITY_INDEPENDENT = 4
} rf_causality_t;

typedef enum {
    RF_VARIABILITY_FIXED = 0,
    RF_VARIABILITY_TUNABLE = 1,
    RF_VARIABILITY_CONTINUOUS = 2
} rf_variability_t;

/* one row of the FMI 2.0 value-reference table: rf_vars[vr] */
typedef struct {
    const char *name;          /* FMI structured name, e.g. "tau[1]", "W0[3,2]", "der(x.q[1])" */
    unsigned char array;       /* rf_array_t */
    unsigned char causality;   /* rf_causality_t */
    unsigned char variability; /* rf_variability_t */
    int index;                 /* index into that vector */
} rf_var_t;

/* one row of the FMI 3.0 value-reference table: rf_vars3[vr]; a variable is rows x cols elements
 * starting at `offset` of its vector, stored column-major there and serialized row-major in FMI 3.0:
 * element k of the FMI 3.0 array is vector entry offset + (k % cols) * rows + k / cols */
typedef struct {
    const char *name;          /* "q", "W0", "x.W", "der(x.W)", "time" */
    unsigned char array;       /* rf_array_t */
    unsigned char causality;   /* rf_causality_t */
    unsigned char variability; /* rf_variability_t */
    int offset;
    int rows;
    int cols;
} rf_var3_t;

/* the CasADi work area of one FMU instance: views into memory allocated with the instance
 * (rf_model.sz_arg, sz_res, sz_iw and sz_w entries) */
typedef struct {
    const double **arg;
    double **res;
    int *iw;
    double *w;
} rf_work_t;

/* The model functions all return 0 on success, non-zero if the CasADi function reported a failure.
 * Outputs must not alias inputs. */
typedef struct {
    const char *identifier;       /* modelIdentifier */
    const char *guid;             /* GUID / instantiationToken */
    int nx, nu, np, ny;           /* sizes of x, u, p, y */
    int nvars;                    /* FMI 2.0 variables (rows of vars) */
    int nvars3;                   /* FMI 3.0 variables (rows of vars3) */
    int max_output_der_order;     /* maxOutputDerivativeOrder: 1, or 0 for a sampled model */
    int sz_arg, sz_res, sz_iw, sz_w; /* CasADi work sizes (max over the functions) */
    int has_output_step;          /* 1 if output_step computes output and step together */
    int step_uses_time;           /* 0 if step's result is known not to depend on t */
    int tol_p;                    /* index in p of the parameter that an importer's tolerance sets (the error-
                                     controlled integrator's rtol), -1 if none */
    double tol_min, tol_max;      /* that parameter's declared range */
    const rf_var_t *vars;         /* [nvars] FMI 2.0 value-reference table */
    const rf_var3_t *vars3;       /* [nvars3] FMI 3.0 value-reference table */
    const double *u_start;        /* [nu] */
    const double *p_start;        /* [np] */
    const double *x_nominal;      /* [nx] */
    const unsigned char *u_feeds_y; /* [nu] 1 if some output depends on u[i] */
    /* x0[NX] = init(p[NP], u[NU]) */
    int (*init)(rf_work_t *work, const double *p, const double *u, double *x0);
    /* y[NY] = output(t, x[NX], u[NU], p[NP]) */
    int (*output)(rf_work_t *work, double t, const double *x, const double *u, const double *p, double *y);
    /* xdot[NX] = deriv(t, x, u, p) */
    int (*deriv)(rf_work_t *work, double t, const double *x, const double *u, const double *p, double *xdot);
    /* x_next[NX] = step(t, h, x, u, p), u held over [t, t + h] */
    int (*step)(rf_work_t *work, double t, double h, const double *x, const double *u, const double *p,
                double *x_next);
    /* (y[NY], x_next[NX]) = (output(t, x, u, p), step(t, h, x, u, p)) computed together, bit for bit the same
     * values; only if has_output_step (else it returns -1) */
    int (*output_step)(rf_work_t *work, double t, double h, const double *x, const double *u, const double *p,
                       double *y, double *x_next);
    /* x_next[NX] = step with the input ramp u + du (tau - t) over [t, t + h] (first-order hold) */
    int (*step_du)(rf_work_t *work, double t, double h, const double *x, const double *u, const double *du,
                   const double *p, double *x_next);
    /* ydot[NY] = d/dt output along xdot = deriv(t, x, u, p) and du */
    int (*output_der)(rf_work_t *work, double t, const double *x, const double *u, const double *du,
                      const double *p, double *ydot);
    /* (dy[NY], dxdot[NX]) = Jacobian of (output, deriv) in (x, u) times (dx, du) */
    int (*jvp)(rf_work_t *work, double t, const double *x, const double *u, const double *p, const double *dx,
               const double *du, double *dy, double *dxdot);
    /* (dx0[NX], dy[NY], dxdot[NX]) = Jacobian of (init, output, deriv) at x = init(p, u) in (p, u) times (dp, du) */
    int (*jvp_init)(rf_work_t *work, double t, const double *p, const double *u, const double *dp, const double *du,
                    double *dx0, double *dy, double *dxdot);
} rf_model_t;

RF_INTERNAL extern const rf_model_t rf_model;

#endif /* ROBOFMU_MODEL_H */
