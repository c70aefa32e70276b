/*
 * robofmu_model.h - the interface between the generic FMI 2.0 Co-Simulation wrapper
 * (fmi2_wrapper.c, identical in every robofmu FMU) and the per-FMU generated glue
 * (model.c / model.h, written by robofmu.fmu.build from the FMU's spec).
 *
 * The generated model.h defines:
 *   MODEL_IDENTIFIER            bare identifier (also the binary's base name)
 *   RF_MODEL_IDENTIFIER_STR     the same as a string literal
 *   RF_GUID                     "{xxxxxxxx-...}" string literal, identical to modelDescription.xml
 *   RF_NX, RF_NU, RF_NP, RF_NY  sizes of the state, input, parameter and output vectors
 *   RF_NVARS                    number of FMI variables; value references are 0 .. RF_NVARS-1
 *   RF_SZ_ARG, RF_SZ_RES, RF_SZ_IW, RF_SZ_W   CasADi work sizes (max over the Functions)
 *   RF_DEFAULT_STEP             DefaultExperiment stepSize (informational)
 *   rf_vars, rf_u_start, rf_p_start, rf_init, rf_output, rf_step: renamed per model so that
 *                               several FMUs can be linked into one process or one binary.
 *
 * The generated model.c defines the tables and three thin functions that call the CasADi C.
 * Everything the glue needs at run time is passed in; the glue keeps no mutable state.
 */
#ifndef ROBOFMU_MODEL_H
#define ROBOFMU_MODEL_H

#include "model.h"

#if defined(__GNUC__) && !defined(_WIN32)
#define RF_INTERNAL __attribute__((visibility("hidden")))
#else
#define RF_INTERNAL
#endif

/* array sizes that are never zero (C99 forbids zero-length arrays) */
#define RF_ALLOC(n) ((n) > 0 ? (n) : 1)

/* which of the four vectors an FMI variable lives in */
typedef enum { RF_ARRAY_X = 0, RF_ARRAY_U = 1, RF_ARRAY_P = 2, RF_ARRAY_Y = 3 } rf_array_t;

typedef enum {
    RF_CAUSALITY_PARAMETER = 0,
    RF_CAUSALITY_INPUT = 1,
    RF_CAUSALITY_OUTPUT = 2,
    RF_CAUSALITY_LOCAL = 3
} rf_causality_t;

typedef enum {
    RF_VARIABILITY_FIXED = 0,
    RF_VARIABILITY_TUNABLE = 1,
    RF_VARIABILITY_CONTINUOUS = 2
} rf_variability_t;

/* one row of the value-reference table: rf_vars[vr] */
typedef struct {
    const char *name;          /* FMI structured name, e.g. "tau[1]", "W0[3,2]" */
    unsigned char array;       /* rf_array_t */
    unsigned char causality;   /* rf_causality_t */
    unsigned char variability; /* rf_variability_t */
    int index;                 /* index into that vector */
} rf_var_t;

/* fixed-size CasADi work area, one per FMU instance (allocated with the instance) */
typedef struct {
    const double *arg[RF_ALLOC(RF_SZ_ARG)];
    double *res[RF_ALLOC(RF_SZ_RES)];
    int iw[RF_ALLOC(RF_SZ_IW)];
    double w[RF_ALLOC(RF_SZ_W)];
} rf_work_t;

RF_INTERNAL extern const rf_var_t rf_vars[RF_ALLOC(RF_NVARS)];
RF_INTERNAL extern const double rf_u_start[RF_ALLOC(RF_NU)];
RF_INTERNAL extern const double rf_p_start[RF_ALLOC(RF_NP)];

/* All return 0 on success, non-zero if the CasADi function reported a failure. */
/* x0[NX] = init(p[NP], u[NU]) */
RF_INTERNAL int rf_init(rf_work_t *work, const double *p, const double *u, double *x0);
/* y[NY] = output(t, x[NX], u[NU], p[NP]) */
RF_INTERNAL int rf_output(rf_work_t *work, double t, const double *x, const double *u, const double *p, double *y);
/* x_next[NX] = step(t, h, x[NX], u[NU], p[NP]); x_next must not alias x */
RF_INTERNAL int rf_step(rf_work_t *work, double t, double h, const double *x, const double *u, const double *p,
                        double *x_next);

#endif /* ROBOFMU_MODEL_H */
