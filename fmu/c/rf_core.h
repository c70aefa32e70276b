/*
 * rf_core.h - the model-evaluation core shared by fmi2_wrapper.c and fmi3_wrapper.c.
 *
 * Not a library: each wrapper includes it once, after defining
 *   - rf_instance_t, a struct with at least the members `rf_data_t d`, `rf_data_t tmp`, `rf_work_t work`
 *     and `rf_scratch_t s`, bound to the instance's memory with rf_core_bind (the types are declared
 *     here: the wrapper includes this file before its struct, and again after it with RF_CORE_FUNCTIONS
 *     defined for the functions, see below);
 *   - static void rf_core_log(const rf_instance_t *S, int status, const char *fname, const char *fmt, ...);
 *     which logs one message with status RF_WARNING/RF_DISCARD/RF_ERROR.
 * Everything here works on plain data and returns an RF_* status that has the numeric value of
 * both fmi2Status and fmi3Status (OK 0, Warning 1, Discard 2, Error 3, Fatal 4).
 *
 * The FMU state (an FMU state copy, serialization) is exactly rf_data_t: its scalars and the
 * vectors it points to (serialized field by field in a fixed little-endian layout, see the end of this file).  The vectors' sizes are known only at run time (rf_model), so the vectors of
 * rf_data_t, rf_scratch_t and rf_work_t are views into memory allocated with the instance or FMU state
 * (rf_core_instance_bytes/rf_core_bind, RF_DATA_DOUBLES/rf_data_bind); rf_data_copy copies one state into
 * another's memory.
 */
#ifndef RF_CORE_H
#define RF_CORE_H

#include <math.h>
#include <string.h>

#include "robofmu_model.h"

#define RF_OK 0
#define RF_WARNING 1
#define RF_DISCARD 2
#define RF_ERROR 3
#define RF_FATAL 4

#define RF_TYPE_ME 0 /* fmi2ModelExchange / fmi3InstantiateModelExchange */
#define RF_TYPE_CS 1 /* fmi2CoSimulation / fmi3InstantiateCoSimulation */

/* everything that defines the simulation state (what an FMU state captures) */
typedef struct {
    /* views into one block of RF_DATA_DOUBLES values owned by the instance or FMU state (rf_data_bind),
     * x first: d->x is the block */
    double *x;                   /* [nx] */
    double *u;                   /* [nu] */
    double *du;                  /* [nu] first time derivatives of the inputs (CS input interpolation) */
    double *p;                   /* [np] */
    double *y;                   /* [ny] cache of output(t, x, u, p), valid if !y_dirty */
    double *xd;                  /* [nx] cache of deriv(t, x, u, p), valid if !xd_dirty */
    double time;                 /* current time (CS: communication point) */
    double start_time;
    double stop_time;
    double last_successful_time; /* CS: end of the last successful communication step */
    unsigned int machine_state;  /* one state bit of the wrapper's state machine */
    int fmu_type;                /* RF_TYPE_ME or RF_TYPE_CS */
    int stop_time_defined;
    int x_dirty;                 /* before/in initialization: x must be recomputed from init(p, u) */
    int y_dirty;
    int xd_dirty;
    int du_nonzero;              /* some du != 0: doStep uses step_du, else the plain step */
    int terminated;              /* CS: fmi2GetBooleanStatus(fmi2Terminated) */
    /* reuse of the step computed with the outputs (RF_HAS_OUTPUT_STEP, see rf_ensure_y): */
    double last_h;               /* CS: size of the last successful communication step, 0 before the first */
    int xn_valid;                /* rf_scratch_t.xn = step(time, last_h, x, u, p); cleared by any change */
    int xn_skip;                 /* output evaluations left without the step after one was wasted */
} rf_data_t;

/* scratch areas, not part of the FMU state */
typedef struct {
    double *x_next; /* [nx] */
    double *sx;     /* [nx] seeds of the directional derivative */
    double *su;     /* [nu] */
    double *sp;     /* [np] */
    double *rx;     /* [nx] sensitivities: dx0, dy, dxdot */
    double *ry;     /* [ny] */
    double *rxd;    /* [nx] */
    double *ydot;   /* [ny] */
    double *xn;     /* [nx] the next state computed with the outputs, valid if rf_data_t.xn_valid */
} rf_scratch_t;

/* values behind one rf_data_t (at least 1, so that every view is a valid pointer) */
#define RF_DATA_DOUBLES ((size_t)(2 * rf_model.nx + 2 * rf_model.nu + rf_model.np + rf_model.ny + 1))
#define RF_SCRATCH_DOUBLES ((size_t)(5 * rf_model.nx + rf_model.nu + rf_model.np + 2 * rf_model.ny + 1))

/* after a precomputed step went unused (the inputs changed before doStep, as in a Jacobi master, or the
 * state was restored), the next RF_XN_RETRY output evaluations compute the outputs alone: a master that
 * never steps from the point where it read the outputs pays one wasted step per RF_XN_RETRY + 1 reads */
#define RF_XN_RETRY 63

#if defined(__GNUC__)
#define RF_MAYBE_UNUSED __attribute__((unused))
#define RF_PRINTF(a, b) __attribute__((format(printf, a, b)))
#else
#define RF_MAYBE_UNUSED
#define RF_PRINTF(a, b)
#endif

/* point the views of d into v (RF_DATA_DOUBLES values) */
RF_MAYBE_UNUSED static void rf_data_bind(rf_data_t *d, double *v) {
    d->x = v;
    d->u = d->x + rf_model.nx;
    d->du = d->u + rf_model.nu;
    d->p = d->du + rf_model.nu;
    d->y = d->p + rf_model.np;
    d->xd = d->y + rf_model.ny;
}

/* *dst = *src, scalars and values, into dst's own memory */
RF_MAYBE_UNUSED static void rf_data_copy(rf_data_t *dst, const rf_data_t *src) {
    double *v = dst->x;
    if (dst == src) return;
    *dst = *src;
    rf_data_bind(dst, v);
    memcpy(v, src->x, sizeof(double) * RF_DATA_DOUBLES);
}

/* bytes an instance needs beyond its struct: two rf_data_t (the state and a scratch state for
 * deserialization), rf_scratch_t and rf_work_t; laid out doubles, then pointers, then ints */
RF_MAYBE_UNUSED static size_t rf_core_instance_bytes(void) {
    return sizeof(double) * (2 * RF_DATA_DOUBLES + RF_SCRATCH_DOUBLES + (size_t)rf_model.sz_w + 1)
           + sizeof(double *) * ((size_t)rf_model.sz_arg + (size_t)rf_model.sz_res + 2)
           + sizeof(int) * ((size_t)rf_model.sz_iw + 1);
}

/* an instance name that is empty or white space only (FMI 2.0 section 2.1.5 and FMI 3.0 require a
 * non-empty one: at least one character that is not white space) */
RF_MAYBE_UNUSED static int rf_blank_name(const char *name) {
    for (; *name; name++) {
        if (*name != ' ' && *name != '\t' && *name != '\n' && *name != '\v' && *name != '\f' && *name != '\r') return 0;
    }
    return 1;
}

/* point d, tmp, s and work into mem (rf_core_instance_bytes, aligned for double) */
RF_MAYBE_UNUSED static void rf_core_bind(rf_data_t *d, rf_data_t *tmp, rf_scratch_t *s, rf_work_t *work,
                                         void *mem) {
    double *v = (double *)mem;
    double **ptr;
    rf_data_bind(d, v);
    v += RF_DATA_DOUBLES;
    rf_data_bind(tmp, v);
    v += RF_DATA_DOUBLES;
    s->x_next = v;
    s->sx = s->x_next + rf_model.nx;
    s->su = s->sx + rf_model.nx;
    s->sp = s->su + rf_model.nu;
    s->rx = s->sp + rf_model.np;
    s->ry = s->rx + rf_model.nx;
    s->rxd = s->ry + rf_model.ny;
    s->ydot = s->rxd + rf_model.nx;
    s->xn = s->ydot + rf_model.ny;
    v += RF_SCRATCH_DOUBLES;
    work->w = v;
    v += rf_model.sz_w + 1;
    ptr = (double **)(void *)v;
    work->arg = (const double **)ptr;
    work->res = ptr + rf_model.sz_arg + 1;
    work->iw = (int *)(void *)(work->res + rf_model.sz_res + 1);
}

#endif /* RF_CORE_H */

/* ---------------------------------------------------------------------------------------------- */
/* second part: the functions (needs rf_instance_t and rf_core_log)                               */
/* ---------------------------------------------------------------------------------------------- */
#if defined(RF_CORE_FUNCTIONS) && !defined(RF_CORE_FUNCTIONS_DONE)
#define RF_CORE_FUNCTIONS_DONE

#define RF_CORE_ERROR(fname, ...) rf_core_log(S, RF_ERROR, fname, __VA_ARGS__)

/* the FMI 2.0 (per element) name of vector entry `index` of `array` */
RF_MAYBE_UNUSED static const char *rf_var_name(int array, int index) {
    int vr;
    for (vr = 0; vr < rf_model.nvars; vr++) {
        if (rf_model.vars[vr].array == array && rf_model.vars[vr].index == index) return rf_model.vars[vr].name;
    }
    return "?";
}

RF_MAYBE_UNUSED static int rf_first_nonfinite(const double *v, int n) {
    int i;
    for (i = 0; i < n; i++) {
        if (!isfinite(v[i])) return i;
    }
    return -1;
}

RF_MAYBE_UNUSED static void rf_core_start_values(rf_data_t *d, int fmu_type) {
    double *v = d->x;
    memset(d, 0, sizeof *d);
    rf_data_bind(d, v);
    memset(v, 0, sizeof(double) * RF_DATA_DOUBLES);
    if (rf_model.nu > 0) memcpy(d->u, rf_model.u_start, sizeof(double) * (size_t)rf_model.nu);
    if (rf_model.np > 0) memcpy(d->p, rf_model.p_start, sizeof(double) * (size_t)rf_model.np);
    d->fmu_type = fmu_type;
    d->x_dirty = 1;
    d->y_dirty = 1;
    d->xd_dirty = 1;
}

/* The tolerance an importer gives (fmi2SetupExperiment, fmi3EnterInitializationMode) sets the parameter
 * rf_model.tol_p, the error-controlled integrator's relative tolerance, unless the importer has set that
 * parameter itself (user_set).  Returns 0: nothing to do, 1: set, 2: set to the nearer end of the parameter's
 * declared range, 3: not a relative tolerance (not in (0, 1)), the parameter unchanged. */
RF_MAYBE_UNUSED static int rf_core_tolerance(rf_data_t *d, int defined, double tol, int user_set) {
    if (!defined || rf_model.tol_p < 0 || user_set) return 0;
    if (!(isfinite(tol) && tol > 0.0 && tol < 1.0)) return 3;
    if (tol < rf_model.tol_min || tol > rf_model.tol_max) {
        d->p[rf_model.tol_p] = tol < rf_model.tol_min ? rf_model.tol_min : rf_model.tol_max;
        return 2;
    }
    d->p[rf_model.tol_p] = tol;
    return 1;
}

/* inputs changed; feeds_y = 0 if no output depends on any of them (no direct feedthrough, the
 * ModelStructure's dependencies): the outputs computed before stay valid, bit for bit */
RF_MAYBE_UNUSED static void rf_core_touch_inputs(rf_data_t *d, int feeds_y) {
    if (feeds_y) d->y_dirty = 1;
    d->xd_dirty = 1;
    if (d->xn_valid) d->xn_skip = RF_XN_RETRY; /* computed and not used */
    d->xn_valid = 0;
}

/* anything that x, u, p or time depends on changed */
RF_MAYBE_UNUSED static void rf_core_touch(rf_data_t *d) {
    rf_core_touch_inputs(d, 1);
}

/* does a change of vector entry (array, index) change the outputs? */
RF_MAYBE_UNUSED static int rf_core_feeds_y(int array, int index) {
    return array != RF_ARRAY_U || rf_model.u_feeds_y[index];
}

/* an FMU state copy never claims the precomputed step: that lives in the instance's scratch area */
RF_MAYBE_UNUSED static void rf_core_save_state(rf_data_t *dst, const rf_data_t *src) {
    rf_data_copy(dst, src);
    dst->xn_valid = 0;
}

/* restoring a state discards a precomputed step of the current one (a predictor-corrector master reads
 * the outputs at the end of its predictor step, then restores) */
RF_MAYBE_UNUSED static void rf_core_restore_state(rf_data_t *d, const rf_data_t *src) {
    int wasted = d->xn_valid;
    rf_data_copy(d, src);
    d->xn_valid = 0;
    if (wasted) d->xn_skip = RF_XN_RETRY;
}

/* before the end of initialization the state follows init(p, u) */
RF_MAYBE_UNUSED static int rf_ensure_x(rf_instance_t *S, const char *fname) {
    int bad;
    if (!S->d.x_dirty) return RF_OK;
    if (rf_model.init(&S->work, S->d.p, S->d.u, S->d.x) != 0) {
        RF_CORE_ERROR(fname, "the model's init function failed");
        return RF_ERROR;
    }
    bad = rf_first_nonfinite(S->d.x, rf_model.nx);
    if (bad >= 0) {
        RF_CORE_ERROR(fname, "init(p, u) gives a non-finite initial state %s = %g; check the parameters",
                      rf_var_name(RF_ARRAY_X, bad), S->d.x[bad]);
        return RF_ERROR;
    }
    S->d.x_dirty = 0;
    rf_core_touch(&S->d);
    return RF_OK;
}

RF_MAYBE_UNUSED static int rf_ensure_y(rf_instance_t *S, const char *fname) {
    int bad, status, with_step;
    status = rf_ensure_x(S, fname);
    if (status > RF_WARNING) return status;
    if (!S->d.y_dirty) return RF_OK;
    /* A Co-Simulation master reads the outputs at (t, x, u) and then usually steps from there with the
     * step size it used before: compute that step now, with the outputs, sharing what they have in common,
     * and let rf_core_do_step take it.  Same values bit for bit as output + step. */
    with_step = 0;
    if (rf_model.has_output_step && S->d.fmu_type == RF_TYPE_CS && S->d.last_h > 0.0 && !S->d.du_nonzero) {
        if (S->d.xn_skip > 0) {
            S->d.xn_skip--;
        } else {
            with_step = 1;
        }
    }
    if (with_step) {
        if (rf_model.output_step(&S->work, S->d.time, S->d.last_h, S->d.x, S->d.u, S->d.p, S->d.y, S->s.xn) != 0) {
            RF_CORE_ERROR(fname, "the model's output function failed");
            return RF_ERROR;
        }
        S->d.xn_valid = 1;
    } else if (rf_model.output(&S->work, S->d.time, S->d.x, S->d.u, S->d.p, S->d.y) != 0) {
        RF_CORE_ERROR(fname, "the model's output function failed");
        return RF_ERROR;
    }
    S->d.y_dirty = 0;
    bad = rf_first_nonfinite(S->d.y, rf_model.ny);
    if (bad >= 0) {
        rf_core_log(S, RF_WARNING, fname, "output %s = %g is not finite", rf_var_name(RF_ARRAY_Y, bad), S->d.y[bad]);
        return RF_WARNING;
    }
    return RF_OK;
}

RF_MAYBE_UNUSED static int rf_ensure_xd(rf_instance_t *S, const char *fname) {
    int bad, status;
    status = rf_ensure_x(S, fname);
    if (status > RF_WARNING) return status;
    if (!S->d.xd_dirty) return RF_OK;
    if (rf_model.deriv(&S->work, S->d.time, S->d.x, S->d.u, S->d.p, S->d.xd) != 0) {
        RF_CORE_ERROR(fname, "the model's deriv function failed");
        return RF_ERROR;
    }
    S->d.xd_dirty = 0;
    bad = rf_first_nonfinite(S->d.xd, rf_model.nx);
    if (bad >= 0) {
        rf_core_log(S, RF_WARNING, fname, "state derivative der(%s) = %g is not finite at t = %.17g",
                    rf_var_name(RF_ARRAY_X, bad), S->d.xd[bad], S->d.time);
        return RF_WARNING;
    }
    return RF_OK;
}

/* the value of vector entry (array, index), computing what is needed */
RF_MAYBE_UNUSED static int rf_core_get(rf_instance_t *S, const char *fname, int array, int index, double *value) {
    int status = RF_OK;
    switch (array) {
    case RF_ARRAY_X:
        status = rf_ensure_x(S, fname);
        if (status <= RF_WARNING) *value = S->d.x[index];
        break;
    case RF_ARRAY_U: *value = S->d.u[index]; break;
    case RF_ARRAY_P: *value = S->d.p[index]; break;
    case RF_ARRAY_Y:
        status = rf_ensure_y(S, fname);
        if (status <= RF_WARNING) *value = S->d.y[index];
        break;
    case RF_ARRAY_D:
        status = rf_ensure_xd(S, fname);
        if (status <= RF_WARNING) *value = S->d.xd[index];
        break;
    default: *value = S->d.time; break;
    }
    return status;
}

/* One communication step [t, t + h]: checks, then step or step_du (first-order hold) when some du != 0.
 * A non-finite state keeps the old state and returns RF_DISCARD (the FMU then requests termination). */
RF_MAYBE_UNUSED static int rf_core_do_step(rf_instance_t *S, const char *fname, double t, double h) {
    double tol;
    int bad, rc;
    if (!(h > 0.0) || !isfinite(h)) {
        RF_CORE_ERROR(fname, "communicationStepSize = %g must be positive and finite", h);
        return RF_ERROR;
    }
    /* The master computes t_k = t0 + k*h; the FMU stores t_(k-1) + h.  The two differ by a few
     * rounding errors of |t|, far below 1e-9*max(1,|t|); a skipped or repeated step (|dt| >= h)
     * is far above it. */
    tol = 1e-9 * fmax(1.0, fabs(S->d.time));
    if (!isfinite(t) || fabs(t - S->d.time) > tol) {
        RF_CORE_ERROR(fname, "currentCommunicationPoint = %.17g does not match the FMU time %.17g (difference %g, "
                      "tolerance %g)", t, S->d.time, t - S->d.time, tol);
        return RF_ERROR;
    }
    if (S->d.stop_time_defined) {
        double stol = 1e-9 * fmax(1.0, fabs(S->d.stop_time));
        if (t + h > S->d.stop_time + stol) {
            RF_CORE_ERROR(fname, "the step from t = %.17g with h = %g ends at %.17g, after stopTime = %.17g set by "
                          "the importer (tolerance %g); the FMU does not simulate past stopTime",
                          t, h, t + h, S->d.stop_time, stol);
            return RF_ERROR;
        }
    }
    if (S->d.xn_valid && h == S->d.last_h && (t == S->d.time || !rf_model.step_uses_time) && !S->d.du_nonzero) {
        /* computed with the outputs at this (h, x, u, p) and at the FMU time, which is the master's t within
         * the tolerance above; a step that depends on t is reused only if the two are equal */
        if (rf_model.nx > 0) memcpy(S->s.x_next, S->s.xn, sizeof(double) * (size_t)rf_model.nx);
        S->d.xn_valid = 0;
        rc = 0;
    } else if (S->d.du_nonzero) {
        rc = rf_model.step_du(&S->work, t, h, S->d.x, S->d.u, S->d.du, S->d.p, S->s.x_next);
    } else {
        rc = rf_model.step(&S->work, t, h, S->d.x, S->d.u, S->d.p, S->s.x_next);
    }
    if (rc != 0) {
        RF_CORE_ERROR(fname, "the model's step function failed at t = %.17g", t);
        return RF_FATAL; /* the caller moves the instance into its error state and returns Error */
    }
    bad = rf_first_nonfinite(S->s.x_next, rf_model.nx);
    if (bad >= 0) {
        S->d.terminated = 1;
        S->d.last_successful_time = S->d.time;
        rf_core_log(S, RF_DISCARD, fname,
                    "step from t = %.17g with h = %g gives non-finite state %s = %g; state kept at t = %.17g, "
                    "the FMU requests termination unless restored with a saved FMU state",
                    t, h, rf_var_name(RF_ARRAY_X, bad), S->s.x_next[bad], S->d.time);
        return RF_DISCARD;
    }
    if (rf_model.nx > 0) memcpy(S->d.x, S->s.x_next, sizeof(double) * (size_t)rf_model.nx);
    S->d.time = t + h;
    S->d.last_successful_time = S->d.time;
    S->d.last_h = h;
    rf_core_touch(&S->d);
    return RF_OK;
}

RF_MAYBE_UNUSED static void rf_core_update_du_flag(rf_data_t *d) {
    int i;
    d->du_nonzero = 0;
    for (i = 0; i < rf_model.nu; i++) {
        if (d->du[i] != 0.0) d->du_nonzero = 1;
    }
}

/* S->s.ydot = d/dt output at the current point (inputs ramp with du); the callers check the values they
 * return (an output that is not asked for, such as a norm at 0, may have no derivative) */
RF_MAYBE_UNUSED static int rf_core_output_derivatives(rf_instance_t *S, const char *fname) {
    if (rf_model.output_der(&S->work, S->d.time, S->d.x, S->d.u, S->d.du, S->d.p, S->s.ydot) != 0) {
        RF_CORE_ERROR(fname, "the model's output derivative function failed");
        return RF_ERROR;
    }
    return RF_OK;
}

/* warn about a non-finite derivative of output index `index` that is being returned */
RF_MAYBE_UNUSED static int rf_core_check_output_derivative(rf_instance_t *S, const char *fname, int index) {
    if (!isfinite(S->s.ydot[index])) {
        rf_core_log(S, RF_WARNING, fname, "derivative of output %s = %g is not finite", rf_var_name(RF_ARRAY_Y, index),
                    S->s.ydot[index]);
        return RF_WARNING;
    }
    return RF_OK;
}

RF_MAYBE_UNUSED static void rf_core_clear_seeds(rf_instance_t *S) {
    memset(S->s.sx, 0, sizeof(double) * (size_t)rf_model.nx);
    memset(S->s.su, 0, sizeof(double) * (size_t)rf_model.nu);
    memset(S->s.sp, 0, sizeof(double) * (size_t)rf_model.np);
}

/* directional derivatives for the seeds in S->s.sx/su/sp: init_mode -> through x0 = init(p, u)
 * (knowns p, u; results rx = dx0, ry = dy, rxd = dxdot), else knowns x, u (results ry, rxd) */
RF_MAYBE_UNUSED static int rf_core_jvp(rf_instance_t *S, const char *fname, int init_mode) {
    int rc;
    if (init_mode) {
        rc = rf_model.jvp_init(&S->work, S->d.time, S->d.p, S->d.u, S->s.sp, S->s.su, S->s.rx, S->s.ry, S->s.rxd);
    } else {
        int status = rf_ensure_x(S, fname);
        if (status > RF_WARNING) return status;
        rc = rf_model.jvp(&S->work, S->d.time, S->d.x, S->d.u, S->d.p, S->s.sx, S->s.su, S->s.ry, S->s.rxd);
    }
    if (rc != 0) {
        RF_CORE_ERROR(fname, "the model's directional derivative function failed");
        return RF_ERROR;
    }
    return RF_OK;
}

/* the sensitivity of unknown vector entry (array, index) after rf_core_jvp */
RF_MAYBE_UNUSED static double rf_core_sensitivity(const rf_instance_t *S, int array, int index) {
    switch (array) {
    case RF_ARRAY_X: return S->s.rx[index];
    case RF_ARRAY_Y: return S->s.ry[index];
    default: return S->s.rxd[index];
    }
}

/* warn about a non-finite sensitivity of unknown (array, index) that is being returned (a model whose
 * derivative is not defined at this point: robofmu's own expressions have finite derivatives at every
 * finite point, e.g. codegen/safe.py's norm) */
RF_MAYBE_UNUSED static int rf_core_check_sensitivity(rf_instance_t *S, const char *fname, int array, int index,
                                                     double value) {
    if (!isfinite(value)) {
        rf_core_log(S, RF_WARNING, fname, "directional derivative of %s = %g is not finite at t = %.17g",
                    rf_var_name(array, index), value, S->d.time);
        return RF_WARNING;
    }
    return RF_OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* serialized FMU states, format version 5 (docs/fmu.md, "Editing the state of a robofmu FMU")      */
/* ---------------------------------------------------------------------------------------------- */
/* Every field at a fixed offset, little-endian, independent of the host's struct layout; doubles are
 * IEEE 754 binary64 (little-endian).  Offsets in bytes from the start of the buffer:
 *
 * header (RF_SER_HEADER = 128 bytes)
 *     0  char[8]  magic "RFMUSTAT"
 *     8  uint32   format version (5)
 *    12  uint32   header size (128)
 *    16  uint64   total size of the buffer
 *    24  uint32   checksum: CRC-32 (ISO-HDLC, the one of zlib.crc32) of the whole buffer, these 4 bytes as 0
 *    28  uint32   FMI version of the FMU that wrote it (2 or 3; names machine_state, below)
 *    32  char[40] GUID (FMI 3.0: instantiationToken) of the FMU, NUL padded
 *    72  uint32   nx, nu, np, ny
 *    88  uint64   offset of the scalar block (128)
 *    96  uint32   size of the scalar block (80)
 *   100  uint32   0
 *   104  uint64   offset of the value block (208)
 *   112  uint64   number of doubles in the value block (2 nx + 2 nu + np + ny)
 *   120  uint64   0
 * scalar block (RF_SER_SCALARS = 80 bytes)
 *     0  double   time, start_time, stop_time, last_successful_time, last_h (the last step size, 0 before)
 *    40  uint32   machine_state (one bit of the wrapper's state machine), fmu_type (0 ME, 1 CS),
 *                 stop_time_defined, x_dirty (1: x still follows init(p, u)), y_valid, xd_valid (the caches
 *                 below were current when the state was taken; informative, never trusted),
 *                 terminated, xn_skip, 0, 0
 * value block: x[nx], u[nu], du[nu], p[np], y[ny], xd[nx]
 *
 * Deserialization checks every field and the checksum; it takes x, u, du, p, the times and the machine
 * state, and marks every derived value (y, xd, a step computed with the outputs) as to be recomputed. */
#define RF_SER_MAGIC "RFMUSTAT"
#define RF_SER_VERSION 5u
#define RF_SER_HEADER 128u
#define RF_SER_GUIDLEN 40u
#define RF_SER_SCALARS 80u
#define RF_SER_VALUES (RF_SER_HEADER + RF_SER_SCALARS)
#define RF_SER_NDOUBLES ((size_t)(2 * rf_model.nx + 2 * rf_model.nu + rf_model.np + rf_model.ny))
#define RF_SER_SIZE ((size_t)RF_SER_VALUES + 8 * RF_SER_NDOUBLES)

/* the format assumes 64-bit IEEE doubles */
typedef char rf_double_is_64_bits[(sizeof(double) == 8 && sizeof(unsigned long long) == 8) ? 1 : -1];

RF_MAYBE_UNUSED static void rf_put_u32(unsigned char *b, size_t off, unsigned int v) {
    b[off] = (unsigned char)(v & 0xffu);
    b[off + 1] = (unsigned char)((v >> 8) & 0xffu);
    b[off + 2] = (unsigned char)((v >> 16) & 0xffu);
    b[off + 3] = (unsigned char)((v >> 24) & 0xffu);
}

RF_MAYBE_UNUSED static unsigned int rf_get_u32(const unsigned char *b, size_t off) {
    return (unsigned int)b[off] | ((unsigned int)b[off + 1] << 8) | ((unsigned int)b[off + 2] << 16)
           | ((unsigned int)b[off + 3] << 24);
}

RF_MAYBE_UNUSED static void rf_put_u64(unsigned char *b, size_t off, unsigned long long v) {
    rf_put_u32(b, off, (unsigned int)(v & 0xffffffffu));
    rf_put_u32(b, off + 4, (unsigned int)(v >> 32));
}

RF_MAYBE_UNUSED static unsigned long long rf_get_u64(const unsigned char *b, size_t off) {
    return (unsigned long long)rf_get_u32(b, off) | ((unsigned long long)rf_get_u32(b, off + 4) << 32);
}

RF_MAYBE_UNUSED static void rf_put_f64(unsigned char *b, size_t off, double v) {
    unsigned long long bits;
    memcpy(&bits, &v, 8);
    rf_put_u64(b, off, bits);
}

RF_MAYBE_UNUSED static double rf_get_f64(const unsigned char *b, size_t off) {
    unsigned long long bits = rf_get_u64(b, off);
    double v;
    memcpy(&v, &bits, 8);
    return v;
}

/* CRC-32 (reflected polynomial 0xEDB88320, initial value and final xor 0xFFFFFFFF: zlib's crc32) of
 * b[0..size) with the checksum field b[24..28) taken as zero.  Slicing by 8 (8 bytes per table round, the
 * tables built on the stack from the polynomial, about 2 us) instead of the byte-wise loop (about 4x
 * slower on a 13 kB state, the dependent table loads); the same value. */
RF_MAYBE_UNUSED static unsigned int rf_ser_crc32(const unsigned char *b, size_t size) {
    unsigned int t[8][256], c, crc = 0xffffffffu;
    size_t i = 0;
    int k;
    for (k = 0; k < 256; k++) {
        int j;
        c = (unsigned int)k;
        for (j = 0; j < 8; j++) c = (c & 1u) ? 0xedb88320u ^ (c >> 1) : c >> 1;
        t[0][k] = c;
    }
    for (k = 0; k < 256; k++) {
        int j;
        for (j = 1; j < 8; j++) t[j][k] = (t[j - 1][k] >> 8) ^ t[0][t[j - 1][k] & 0xffu];
    }
    /* bytes 0..23, then the zeroed checksum field, then the rest */
    for (; i < size && i < 32; i++) {
        unsigned int byte = (i >= 24 && i < 28) ? 0u : b[i];
        crc = t[0][(crc ^ byte) & 0xffu] ^ (crc >> 8);
    }
    for (; i + 8 <= size; i += 8) {
        unsigned int lo = crc ^ ((unsigned int)b[i] | ((unsigned int)b[i + 1] << 8) | ((unsigned int)b[i + 2] << 16)
                                 | ((unsigned int)b[i + 3] << 24));
        unsigned int hi = (unsigned int)b[i + 4] | ((unsigned int)b[i + 5] << 8) | ((unsigned int)b[i + 6] << 16)
                          | ((unsigned int)b[i + 7] << 24);
        crc = t[7][lo & 0xffu] ^ t[6][(lo >> 8) & 0xffu] ^ t[5][(lo >> 16) & 0xffu] ^ t[4][lo >> 24]
              ^ t[3][hi & 0xffu] ^ t[2][(hi >> 8) & 0xffu] ^ t[1][(hi >> 16) & 0xffu] ^ t[0][hi >> 24];
    }
    for (; i < size; i++) crc = t[0][(crc ^ b[i]) & 0xffu] ^ (crc >> 8);
    return crc ^ 0xffffffffu;
}

/* is this host little-endian (the format's byte order: then the value block is a plain copy)? */
RF_MAYBE_UNUSED static int rf_little_endian(void) {
    const unsigned int one = 1u;
    unsigned char first;
    memcpy(&first, &one, 1);
    return first == 1;
}

/* out has RF_SER_SIZE bytes; fmi_version 2 or 3 */
RF_MAYBE_UNUSED static void rf_core_serialize(const rf_data_t *d, unsigned char *out, unsigned int fmi_version) {
    char guid[RF_SER_GUIDLEN];
    size_t i, n = RF_SER_NDOUBLES, off = RF_SER_HEADER;
    unsigned int flags[10];
    memset(out, 0, RF_SER_SIZE);
    memcpy(out, RF_SER_MAGIC, 8);
    rf_put_u32(out, 8, RF_SER_VERSION);
    rf_put_u32(out, 12, RF_SER_HEADER);
    rf_put_u64(out, 16, (unsigned long long)RF_SER_SIZE);
    rf_put_u32(out, 28, fmi_version);
    memset(guid, 0, sizeof guid);
    strncpy(guid, rf_model.guid, sizeof guid - 1);
    memcpy(out + 32, guid, sizeof guid);
    rf_put_u32(out, 72, (unsigned int)rf_model.nx);
    rf_put_u32(out, 76, (unsigned int)rf_model.nu);
    rf_put_u32(out, 80, (unsigned int)rf_model.np);
    rf_put_u32(out, 84, (unsigned int)rf_model.ny);
    rf_put_u64(out, 88, (unsigned long long)RF_SER_HEADER);
    rf_put_u32(out, 96, RF_SER_SCALARS);
    rf_put_u64(out, 104, (unsigned long long)RF_SER_VALUES);
    rf_put_u64(out, 112, (unsigned long long)n);
    rf_put_f64(out, off, d->time);
    rf_put_f64(out, off + 8, d->start_time);
    rf_put_f64(out, off + 16, d->stop_time);
    rf_put_f64(out, off + 24, d->last_successful_time);
    rf_put_f64(out, off + 32, d->last_h);
    flags[0] = d->machine_state;
    flags[1] = (unsigned int)d->fmu_type;
    flags[2] = d->stop_time_defined != 0;
    flags[3] = d->x_dirty != 0;
    flags[4] = !d->y_dirty;
    flags[5] = !d->xd_dirty;
    flags[6] = d->terminated != 0;
    flags[7] = (unsigned int)d->xn_skip;
    flags[8] = flags[9] = 0;
    for (i = 0; i < 10; i++) rf_put_u32(out, off + 40 + 4 * i, flags[i]);
    /* x first: the views are consecutive (rf_data_bind) */
    if (rf_little_endian()) {
        if (n > 0) memcpy(out + RF_SER_VALUES, d->x, 8 * n);
    } else {
        for (i = 0; i < n; i++) rf_put_f64(out, RF_SER_VALUES + 8 * i, d->x[i]);
    }
    rf_put_u32(out, 24, rf_ser_crc32(out, RF_SER_SIZE));
}

/* Checks the header, the checksum and every scalar and value; on success *d (bound to its own memory)
 * holds the state with every derived value to be recomputed (the caller checks the machine state against
 * the instance).  On failure *d is unspecified and the error is logged. */
RF_MAYBE_UNUSED static int rf_core_deserialize(rf_instance_t *S, const char *fname, const unsigned char *in,
                                               size_t size, rf_data_t *d, unsigned int fmi_version) {
    char guid[RF_SER_GUIDLEN + 1];
    unsigned int n, crc, want, u32[10];
    unsigned long long total;
    size_t i, off = RF_SER_HEADER, nd = RF_SER_NDOUBLES;
    int bad, k;
    double *v, times[5];
    const int expect[4] = {rf_model.nx, rf_model.nu, rf_model.np, rf_model.ny};
    static const char *const what[4] = {"states", "inputs", "parameters", "outputs"};
    static const char *const time_names[5] = {"time", "start_time", "stop_time", "last_successful_time", "last_h"};
    static const char *const flag_names[4] = {"stop_time_defined", "x_dirty", "y_valid", "xd_valid"};
    if (size < RF_SER_HEADER) {
        RF_CORE_ERROR(fname, "serialized state has %lu bytes, less than the %u-byte header", (unsigned long)size,
                      RF_SER_HEADER);
        return RF_ERROR;
    }
    if (memcmp(in, RF_SER_MAGIC, 8) != 0) {
        RF_CORE_ERROR(fname, "not a robofmu FMU state (bad magic)");
        return RF_ERROR;
    }
    if (rf_get_u32(in, 8) != RF_SER_VERSION || rf_get_u32(in, 12) != RF_SER_HEADER) {
        RF_CORE_ERROR(fname, "serialization format version %u (header %u bytes) is not supported; expected version %u "
                      "(header %u bytes)", rf_get_u32(in, 8), rf_get_u32(in, 12), RF_SER_VERSION, RF_SER_HEADER);
        return RF_ERROR;
    }
    total = rf_get_u64(in, 16);
    if (total != (unsigned long long)size) {
        RF_CORE_ERROR(fname, "serialized state is %lu bytes long, but its header says %llu (truncated or extended)",
                      (unsigned long)size, total);
        return RF_ERROR;
    }
    crc = rf_get_u32(in, 24);
    want = rf_ser_crc32(in, size);
    if (crc != want) {
        RF_CORE_ERROR(fname, "serialized state is corrupt: checksum 0x%08x, the bytes give 0x%08x (CRC-32)", crc, want);
        return RF_ERROR;
    }
    if (rf_get_u32(in, 28) != fmi_version) {
        RF_CORE_ERROR(fname, "state was serialized by an FMI %u FMU; this is an FMI %u FMU", rf_get_u32(in, 28),
                      fmi_version);
        return RF_ERROR;
    }
    memcpy(guid, in + 32, RF_SER_GUIDLEN);
    guid[RF_SER_GUIDLEN] = '\0';
    if (strcmp(guid, rf_model.guid) != 0) {
        RF_CORE_ERROR(fname, "state was serialized by an FMU with GUID %s; this FMU has GUID %s", guid, rf_model.guid);
        return RF_ERROR;
    }
    for (k = 0; k < 4; k++) {
        n = rf_get_u32(in, 72 + 4 * (size_t)k);
        if (n != (unsigned int)expect[k]) {
            RF_CORE_ERROR(fname, "serialized state has %u %s, this FMU has %d", n, what[k], expect[k]);
            return RF_ERROR;
        }
    }
    if (size != RF_SER_SIZE || rf_get_u64(in, 88) != RF_SER_HEADER || rf_get_u32(in, 96) != RF_SER_SCALARS
        || rf_get_u32(in, 100) != 0 || rf_get_u64(in, 104) != RF_SER_VALUES
        || rf_get_u64(in, 112) != (unsigned long long)nd || rf_get_u64(in, 120) != 0) {
        RF_CORE_ERROR(fname, "serialized state has %lu bytes, scalars at %llu (%u bytes), %llu values at %llu; "
                      "this FMU expects %lu bytes, scalars at %u (%u bytes), %lu values at %u",
                      (unsigned long)size, rf_get_u64(in, 88), rf_get_u32(in, 96), rf_get_u64(in, 112),
                      rf_get_u64(in, 104), (unsigned long)RF_SER_SIZE, RF_SER_HEADER, RF_SER_SCALARS,
                      (unsigned long)nd, RF_SER_VALUES);
        return RF_ERROR;
    }
    for (k = 0; k < 5; k++) {
        times[k] = rf_get_f64(in, off + 8 * (size_t)k);
        if (!isfinite(times[k]) || (k == 4 && times[k] < 0.0)) {
            RF_CORE_ERROR(fname, "serialized state has %s = %g", time_names[k], times[k]);
            return RF_ERROR;
        }
    }
    for (k = 0; k < 10; k++) u32[k] = rf_get_u32(in, off + 40 + 4 * (size_t)k);
    if (u32[1] != RF_TYPE_ME && u32[1] != RF_TYPE_CS) {
        RF_CORE_ERROR(fname, "serialized state has fmu_type = %u (0 Model Exchange, 1 Co-Simulation)", u32[1]);
        return RF_ERROR;
    }
    for (k = 2; k < 7; k++) {
        if (u32[k] > 1) {
            RF_CORE_ERROR(fname, "serialized state has %s = %u (0 or 1)", k < 6 ? flag_names[k - 2] : "terminated",
                          u32[k]);
            return RF_ERROR;
        }
    }
    if (u32[7] > RF_XN_RETRY || u32[8] != 0 || u32[9] != 0) {
        RF_CORE_ERROR(fname, "serialized state has xn_skip = %u (at most %d) and reserved fields %u, %u (0)", u32[7],
                      RF_XN_RETRY, u32[8], u32[9]);
        return RF_ERROR;
    }
    v = d->x;
    memset(d, 0, sizeof *d);
    rf_data_bind(d, v);
    if (rf_little_endian()) {
        if (nd > 0) memcpy(v, in + RF_SER_VALUES, 8 * nd);
    } else {
        for (i = 0; i < nd; i++) v[i] = rf_get_f64(in, RF_SER_VALUES + 8 * i);
    }
    v[nd] = 0.0;
    /* x, u, du, p: only finite values can be set; y and xd are caches and not read */
    bad = rf_first_nonfinite(v, rf_model.nx + 2 * rf_model.nu + rf_model.np);
    if (bad >= 0) {
        int nx = rf_model.nx, nu = rf_model.nu;
        const char *kind = bad >= nx + nu && bad < nx + 2 * nu ? "the derivative of " : "";
        const char *name = bad < nx               ? rf_var_name(RF_ARRAY_X, bad)
                           : bad < nx + nu        ? rf_var_name(RF_ARRAY_U, bad - nx)
                           : bad < nx + 2 * nu    ? rf_var_name(RF_ARRAY_U, bad - nx - nu)
                                                  : rf_var_name(RF_ARRAY_P, bad - nx - 2 * nu);
        RF_CORE_ERROR(fname, "serialized state has the non-finite value %g for %s%s", v[bad], kind, name);
        return RF_ERROR;
    }
    d->time = times[0];
    d->start_time = times[1];
    d->stop_time = times[2];
    d->last_successful_time = times[3];
    d->last_h = times[4];
    d->machine_state = u32[0];
    d->fmu_type = (int)u32[1];
    d->stop_time_defined = (int)u32[2];
    d->x_dirty = (int)u32[3];
    d->terminated = (int)u32[6];
    d->xn_skip = (int)u32[7];
    /* never trust a derived value that came through the bytes: outputs, derivatives and the step computed with
     * the outputs are recomputed from (t, x, u, du, p) */
    d->y_dirty = 1;
    d->xd_dirty = 1;
    d->xn_valid = 0;
    rf_core_update_du_flag(d);
    return RF_OK;
}

#endif /* RF_CORE_FUNCTIONS */
