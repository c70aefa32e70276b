/*
 * fmi2_wrapper.c - generic FMI 2.0 Co-Simulation wrapper of robofmu.
 *
 * One hand-written file shared by every robofmu FMU.  The model itself is reached only
 * through robofmu_model.h (value-reference table, start values, rf_init/rf_output/rf_step),
 * implemented by the generated model.c of each FMU.
 *
 * Design:
 *   - the allowed states of every FMI function are bit masks (MASK_fmi2...), checked in one
 *     place (rf_begin) which logs "<function>: illegal call sequence ..." with the state name;
 *   - every failure is logged with the function name, the variable (if any) and the reason;
 *   - memory only through the importer's allocateMemory/freeMemory; no mutable globals;
 *   - everything that defines the simulation state lives in rf_data_t, so that an FMU state
 *     (fmi2GetFMUstate) is a plain copy of it and serialization is header + raw bytes.
 *
 * Usage errors (wrong state, bad argument, unknown value reference, illegal set) return
 * fmi2Error and leave the instance untouched; the FMI standard does not allow the importer
 * to continue after fmi2Error (other than fmi2SetFMUstate/fmi2Reset/fmi2FreeInstance), but
 * this FMU does not corrupt anything when it refuses a call.  Only a failing model function
 * moves the instance into the error state.
 */
#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "robofmu_model.h"

/* ------------------------------------------------------------------------------------ */
/* states of the FMI 2.0 Co-Simulation state machine, one bit each                       */
/* ------------------------------------------------------------------------------------ */
#define RF_StartAndEnd        (1u << 0)
#define RF_Instantiated       (1u << 1)
#define RF_InitializationMode (1u << 2)
#define RF_StepComplete       (1u << 3)
#define RF_StepInProgress     (1u << 4)
#define RF_StepFailed         (1u << 5)
#define RF_StepCanceled       (1u << 6)
#define RF_Terminated         (1u << 7)
#define RF_Error              (1u << 8)
#define RF_Fatal              (1u << 9)
#define RF_N_STATES 10

static const char *const rf_state_names[RF_N_STATES] = {
    "startAndEnd", "instantiated", "initializationMode", "stepComplete", "stepInProgress",
    "stepFailed",  "stepCanceled", "terminated",         "error",        "fatal"};

/* allowed states per function (FMI 2.0.x, section 4.2.4, Co-Simulation state machine) */
#define MASK_fmi2SetDebugLogging (RF_Instantiated | RF_InitializationMode | RF_StepComplete | RF_StepInProgress \
                                  | RF_StepFailed | RF_StepCanceled | RF_Terminated | RF_Error)
#define MASK_fmi2FreeInstance (RF_Instantiated | RF_InitializationMode | RF_StepComplete | RF_StepFailed \
                               | RF_StepCanceled | RF_Terminated | RF_Error)
#define MASK_fmi2SetupExperiment RF_Instantiated
#define MASK_fmi2EnterInitializationMode RF_Instantiated
#define MASK_fmi2ExitInitializationMode RF_InitializationMode
#define MASK_fmi2Terminate (RF_StepComplete | RF_StepFailed)
#define MASK_fmi2Reset MASK_fmi2FreeInstance
#define MASK_fmi2GetReal (RF_InitializationMode | RF_StepComplete | RF_StepFailed | RF_StepCanceled \
                          | RF_Terminated | RF_Error)
#define MASK_fmi2GetInteger MASK_fmi2GetReal
#define MASK_fmi2GetBoolean MASK_fmi2GetReal
#define MASK_fmi2GetString MASK_fmi2GetReal
#define MASK_fmi2SetReal (RF_Instantiated | RF_InitializationMode | RF_StepComplete)
#define MASK_fmi2SetInteger MASK_fmi2SetReal
#define MASK_fmi2SetBoolean MASK_fmi2SetReal
#define MASK_fmi2SetString MASK_fmi2SetReal
#define MASK_fmi2GetFMUstate MASK_fmi2FreeInstance
#define MASK_fmi2SetFMUstate MASK_fmi2FreeInstance
#define MASK_fmi2FreeFMUstate MASK_fmi2FreeInstance
#define MASK_fmi2SerializedFMUstateSize MASK_fmi2FreeInstance
#define MASK_fmi2SerializeFMUstate MASK_fmi2FreeInstance
#define MASK_fmi2DeSerializeFMUstate MASK_fmi2FreeInstance
#define MASK_fmi2GetDirectionalDerivative MASK_fmi2GetReal
#define MASK_fmi2SetRealInputDerivatives (RF_Instantiated | RF_InitializationMode | RF_StepComplete)
#define MASK_fmi2GetRealOutputDerivatives (RF_StepComplete | RF_StepFailed | RF_StepCanceled | RF_Terminated \
                                           | RF_Error)
#define MASK_fmi2DoStep RF_StepComplete
#define MASK_fmi2CancelStep RF_StepInProgress
#define MASK_fmi2GetStatus (RF_StepComplete | RF_StepInProgress | RF_StepFailed | RF_StepCanceled | RF_Terminated)
#define MASK_fmi2GetRealStatus MASK_fmi2GetStatus
#define MASK_fmi2GetIntegerStatus MASK_fmi2GetStatus
#define MASK_fmi2GetBooleanStatus MASK_fmi2GetStatus
#define MASK_fmi2GetStringStatus MASK_fmi2GetStatus

/* ------------------------------------------------------------------------------------ */
/* log categories (the same list is declared in modelDescription.xml by robofmu.fmu.spec) */
/* ------------------------------------------------------------------------------------ */
#define RF_LOG_EVENTS   (1u << 0)
#define RF_LOG_CALLS    (1u << 1)
#define RF_LOG_WARNING  (1u << 2)
#define RF_LOG_DISCARD  (1u << 3)
#define RF_LOG_ERROR    (1u << 4)
#define RF_LOG_FATAL    (1u << 5)
#define RF_LOG_ALL      (RF_LOG_EVENTS | RF_LOG_CALLS | RF_LOG_WARNING | RF_LOG_DISCARD | RF_LOG_ERROR | RF_LOG_FATAL)
/* logged even when debug logging is off: status messages; errors can never be switched off */
#define RF_LOG_DEFAULT  (RF_LOG_WARNING | RF_LOG_DISCARD | RF_LOG_ERROR | RF_LOG_FATAL)
#define RF_LOG_ALWAYS   (RF_LOG_ERROR | RF_LOG_FATAL)
#define RF_N_CATEGORIES 7

static const char *const rf_category_names[RF_N_CATEGORIES] = {
    "logEvents", "logCalls", "logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal", "logAll"};
static const unsigned int rf_category_bits[RF_N_CATEGORIES] = {
    RF_LOG_EVENTS, RF_LOG_CALLS, RF_LOG_WARNING, RF_LOG_DISCARD, RF_LOG_ERROR, RF_LOG_FATAL, RF_LOG_ALL};

#define RF_LOG_BUFSIZE 1024

/* ------------------------------------------------------------------------------------ */
/* instance data                                                                        */
/* ------------------------------------------------------------------------------------ */

/* everything that an FMU state (fmi2GetFMUstate) captures */
typedef struct {
    double x[RF_ALLOC(RF_NX)];
    double u[RF_ALLOC(RF_NU)];
    double p[RF_ALLOC(RF_NP)];
    double y[RF_ALLOC(RF_NY)];
    double time;                 /* current communication point */
    double start_time;
    double stop_time;
    double last_successful_time; /* end of the last successful communication step */
    unsigned int machine_state;  /* one RF_... bit */
    int stop_time_defined;
    int x_dirty;                 /* initializationMode: x must be recomputed from init(p, u) */
    int y_dirty;                 /* y must be recomputed from output(t, x, u, p) before a get */
    int terminated;              /* value of fmi2GetBooleanStatus(fmi2Terminated) */
    int pad_;
} rf_data_t;

#define RF_INSTANCE_MAGIC 0x52464d49u /* "RFMI" */
#define RF_FMUSTATE_MAGIC 0x52464d53u /* "RFMS" */

typedef struct {
    unsigned int magic;
    unsigned int pad_;
    rf_data_t d;
} rf_fmustate_t;

typedef struct {
    unsigned int magic;
    unsigned int log_mask;
    rf_data_t d;
    rf_work_t work;                  /* CasADi work area (scratch, not part of the FMU state) */
    double x_next[RF_ALLOC(RF_NX)];  /* scratch for fmi2DoStep */
    fmi2CallbackLogger logger;
    fmi2CallbackAllocateMemory allocate_memory;
    fmi2CallbackFreeMemory free_memory;
    fmi2ComponentEnvironment environment;
    char *instance_name;
} rf_instance_t;

/* ------------------------------------------------------------------------------------ */
/* logging                                                                              */
/* ------------------------------------------------------------------------------------ */

static const char *rf_category_name(unsigned int bit) {
    int i;
    for (i = 0; i < RF_N_CATEGORIES - 1; i++) {
        if (rf_category_bits[i] == bit) return rf_category_names[i];
    }
    return "logAll";
}

static unsigned int rf_status_category(fmi2Status status) {
    switch (status) {
    case fmi2Warning: return RF_LOG_WARNING;
    case fmi2Discard: return RF_LOG_DISCARD;
    case fmi2Error: return RF_LOG_ERROR;
    case fmi2Fatal: return RF_LOG_FATAL;
    default: return RF_LOG_EVENTS;
    }
}

/* the logger's message is a printf format: pass the formatted text with '%' doubled */
static void rf_emit(fmi2CallbackLogger logger, fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                    unsigned int category, const char *fname, const char *fmt, va_list ap) {
    char text[RF_LOG_BUFSIZE];
    char escaped[2 * RF_LOG_BUFSIZE];
    size_t n, i, k = 0;
    int head = snprintf(text, sizeof text, "%s: ", fname ? fname : "robofmu");
    if (head < 0) head = 0;
    if ((size_t)head < sizeof text) vsnprintf(text + head, sizeof text - (size_t)head, fmt, ap);
    n = strlen(text);
    for (i = 0; i < n && k + 2 < sizeof escaped; i++) {
        if (text[i] == '%') escaped[k++] = '%';
        escaped[k++] = text[i];
    }
    escaped[k] = '\0';
    logger(env, name ? name : "", status, rf_category_name(category), escaped);
}

#if defined(__GNUC__)
#define RF_PRINTF(a, b) __attribute__((format(printf, a, b)))
#else
#define RF_PRINTF(a, b)
#endif

/* log through an instance; category 0 means "the category of the status" */
static void rf_log(const rf_instance_t *S, fmi2Status status, unsigned int category, const char *fname,
                   const char *fmt, ...) RF_PRINTF(5, 6);
static void rf_log(const rf_instance_t *S, fmi2Status status, unsigned int category, const char *fname,
                   const char *fmt, ...) {
    va_list ap;
    if (!S || !S->logger) return;
    if (category == 0) category = rf_status_category(status);
    if (!(S->log_mask & category) && !(category & RF_LOG_ALWAYS)) return;
    va_start(ap, fmt);
    rf_emit(S->logger, S->environment, S->instance_name, status, category, fname, fmt, ap);
    va_end(ap);
}

/* log before an instance exists (fmi2Instantiate) */
static void rf_log_cb(const fmi2CallbackFunctions *cb, fmi2String name, fmi2Status status, const char *fname,
                      const char *fmt, ...) RF_PRINTF(5, 6);
static void rf_log_cb(const fmi2CallbackFunctions *cb, fmi2String name, fmi2Status status, const char *fname,
                      const char *fmt, ...) {
    va_list ap;
    if (!cb || !cb->logger) return;
    va_start(ap, fmt);
    rf_emit(cb->logger, cb->componentEnvironment, name, status, rf_status_category(status), fname, fmt, ap);
    va_end(ap);
}

#define RF_ERROR(fname, ...) rf_log(S, fmi2Error, RF_LOG_ERROR, fname, __VA_ARGS__)

static const char *rf_state_name(unsigned int state) {
    int i;
    for (i = 0; i < RF_N_STATES; i++) {
        if (state == (1u << i)) return rf_state_names[i];
    }
    return "unknown";
}

static const char *rf_causality_name(int causality) {
    switch (causality) {
    case RF_CAUSALITY_PARAMETER: return "a parameter";
    case RF_CAUSALITY_INPUT: return "an input";
    case RF_CAUSALITY_OUTPUT: return "an output";
    default: return "a local (state) variable";
    }
}

/* worst status of a sequence of calls; leave at the first error */
#define CALL(expr)                                                                                         \
    do {                                                                                                   \
        fmi2Status s_ = (expr);                                                                            \
        if (s_ > status) status = s_;                                                                      \
        if (status > fmi2Warning) goto END;                                                                \
    } while (0)

/* ------------------------------------------------------------------------------------ */
/* state machine: the one place where the allowed states are enforced                   */
/* ------------------------------------------------------------------------------------ */

static int rf_valid(const rf_instance_t *S) { return S != NULL && S->magic == RF_INSTANCE_MAGIC; }

static int rf_allowed(const rf_instance_t *S, unsigned int mask, const char *fname) {
    char allowed[256];
    size_t k = 0;
    int i;
    if (S->d.machine_state & mask) return 1;
    allowed[0] = '\0';
    for (i = 0; i < RF_N_STATES; i++) {
        if (mask & (1u << i)) {
            int n = snprintf(allowed + k, sizeof allowed - k, "%s%s", k ? ", " : "", rf_state_names[i]);
            if (n < 0 || (size_t)n >= sizeof allowed - k) break;
            k += (size_t)n;
        }
    }
    RF_ERROR(fname, "illegal call sequence: called in state %s, allowed only in state(s) %s",
             rf_state_name(S->d.machine_state), allowed);
    return 0;
}

/* begin every instance function: NULL/garbage instance -> fmi2Error (nothing to log to) */
#define RF_BEGIN(fname)                                                                                    \
    rf_instance_t *S = (rf_instance_t *)c;                                                                 \
    if (!rf_valid(S)) return fmi2Error;                                                                    \
    rf_log(S, fmi2OK, RF_LOG_CALLS, #fname, "called in state %s", rf_state_name(S->d.machine_state));    \
    if (!rf_allowed(S, MASK_##fname, #fname)) return fmi2Error

/* ------------------------------------------------------------------------------------ */
/* model evaluation                                                                     */
/* ------------------------------------------------------------------------------------ */

static void rf_set_start_values(rf_instance_t *S) {
    memset(&S->d, 0, sizeof S->d);
    if (RF_NU > 0) memcpy(S->d.u, rf_u_start, sizeof(double) * (size_t)RF_NU);
    if (RF_NP > 0) memcpy(S->d.p, rf_p_start, sizeof(double) * (size_t)RF_NP);
    S->d.machine_state = RF_Instantiated;
    S->d.x_dirty = 1;
    S->d.y_dirty = 1;
}

static const char *rf_var_name(int array, int index) {
    int vr;
    for (vr = 0; vr < RF_NVARS; vr++) {
        if (rf_vars[vr].array == array && rf_vars[vr].index == index) return rf_vars[vr].name;
    }
    return "?";
}

static int rf_first_nonfinite(const double *v, int n) {
    int i;
    for (i = 0; i < n; i++) {
        if (!isfinite(v[i])) return i;
    }
    return -1;
}

/* in initializationMode the state follows init(p, u) */
static fmi2Status rf_ensure_x(rf_instance_t *S, const char *fname) {
    int bad;
    if (!(S->d.machine_state & RF_InitializationMode) || !S->d.x_dirty) return fmi2OK;
    if (rf_init(&S->work, S->d.p, S->d.u, S->d.x) != 0) {
        RF_ERROR(fname, "the model's init function failed");
        return fmi2Error;
    }
    bad = rf_first_nonfinite(S->d.x, RF_NX);
    if (bad >= 0) {
        RF_ERROR(fname, "init(p, u) gives a non-finite initial state %s = %g; check the parameters",
                 rf_var_name(RF_ARRAY_X, bad), S->d.x[bad]);
        return fmi2Error;
    }
    S->d.x_dirty = 0;
    S->d.y_dirty = 1;
    return fmi2OK;
}

static fmi2Status rf_ensure_y(rf_instance_t *S, const char *fname) {
    fmi2Status status = fmi2OK;
    int bad;
    CALL(rf_ensure_x(S, fname));
    if (!S->d.y_dirty) return fmi2OK;
    if (rf_output(&S->work, S->d.time, S->d.x, S->d.u, S->d.p, S->d.y) != 0) {
        RF_ERROR(fname, "the model's output function failed");
        return fmi2Error;
    }
    S->d.y_dirty = 0;
    bad = rf_first_nonfinite(S->d.y, RF_NY);
    if (bad >= 0) {
        rf_log(S, fmi2Warning, 0, fname, "output %s = %g is not finite", rf_var_name(RF_ARRAY_Y, bad), S->d.y[bad]);
        status = fmi2Warning;
    }
END:
    return status;
}

/* ------------------------------------------------------------------------------------ */
/* inquire version numbers, logging                                                     */
/* ------------------------------------------------------------------------------------ */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

static int rf_category_index(fmi2String name) {
    int i;
    if (!name) return -1;
    for (i = 0; i < RF_N_CATEGORIES; i++) {
        if (strcmp(name, rf_category_names[i]) == 0) return i;
    }
    return -1;
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    size_t i;
    unsigned int mask = 0;
    RF_BEGIN(fmi2SetDebugLogging);
    if (nCategories > 0 && !categories) {
        RF_ERROR("fmi2SetDebugLogging", "categories[] is NULL but nCategories = %lu", (unsigned long)nCategories);
        return fmi2Error;
    }
    for (i = 0; i < nCategories; i++) {
        int k = rf_category_index(categories[i]);
        if (k < 0) {
            RF_ERROR("fmi2SetDebugLogging",
                     "unknown log category \"%s\" (known: logEvents, logCalls, logStatusWarning, logStatusDiscard, "
                     "logStatusError, logStatusFatal, logAll); logging unchanged",
                     categories[i] ? categories[i] : "(null)");
            return fmi2Error;
        }
        mask |= rf_category_bits[k];
    }
    if (!loggingOn) {
        S->log_mask = RF_LOG_DEFAULT;
    } else if (nCategories == 0) {
        S->log_mask = RF_LOG_ALL;
    } else {
        S->log_mask = mask | RF_LOG_ALWAYS;
    }
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------ */
/* creation and destruction                                                             */
/* ------------------------------------------------------------------------------------ */

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    rf_instance_t *S;
    size_t len;
    (void)fmuResourceLocation; /* the FMU has no resources */
    (void)visible;
    if (!functions) return NULL; /* no logger to report to */
    if (!instanceName) {
        rf_log_cb(functions, "", fmi2Error, "fmi2Instantiate", "instanceName is NULL");
        return NULL;
    }
    if (!functions->allocateMemory || !functions->freeMemory) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate",
                  "callback functions allocateMemory and freeMemory are required (got %s%s)",
                  functions->allocateMemory ? "" : "allocateMemory = NULL ",
                  functions->freeMemory ? "" : "freeMemory = NULL");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate",
                  "fmuType = %d: model %s supports only Co-Simulation (fmi2CoSimulation = %d), not Model Exchange",
                  (int)fmuType, RF_MODEL_IDENTIFIER_STR, (int)fmi2CoSimulation);
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, RF_GUID) != 0) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate",
                  "GUID mismatch: the importer passed %s but this binary of %s has GUID %s",
                  fmuGUID ? fmuGUID : "NULL", RF_MODEL_IDENTIFIER_STR, RF_GUID);
        return NULL;
    }
    S = (rf_instance_t *)functions->allocateMemory(1, sizeof(rf_instance_t));
    len = strlen(instanceName);
    if (!S) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate", "allocateMemory(1, %lu) failed",
                  (unsigned long)sizeof(rf_instance_t));
        return NULL;
    }
    memset(S, 0, sizeof *S);
    S->instance_name = (char *)functions->allocateMemory(len + 1, 1);
    if (!S->instance_name) {
        functions->freeMemory(S);
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate", "allocateMemory for the instance name failed");
        return NULL;
    }
    memcpy(S->instance_name, instanceName, len + 1);
    S->logger = functions->logger;
    S->allocate_memory = functions->allocateMemory;
    S->free_memory = functions->freeMemory;
    S->environment = functions->componentEnvironment;
    S->log_mask = loggingOn ? RF_LOG_ALL : RF_LOG_DEFAULT;
    S->magic = RF_INSTANCE_MAGIC;
    rf_set_start_values(S);
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2Instantiate", "instantiated %s (GUID %s, %d states, %d inputs, %d parameters, "
           "%d outputs)", RF_MODEL_IDENTIFIER_STR, RF_GUID, RF_NX, RF_NU, RF_NP, RF_NY);
    return (fmi2Component)S;
}

void fmi2FreeInstance(fmi2Component c) {
    rf_instance_t *S = (rf_instance_t *)c;
    fmi2CallbackFreeMemory free_memory;
    if (!rf_valid(S)) return;
    if (!(S->d.machine_state & MASK_fmi2FreeInstance)) {
        /* fmi2FreeInstance cannot fail: log and free anyway */
        rf_log(S, fmi2Warning, 0, "fmi2FreeInstance", "called in state %s", rf_state_name(S->d.machine_state));
    }
    free_memory = S->free_memory;
    S->magic = 0;
    free_memory(S->instance_name);
    free_memory(S);
}

/* ------------------------------------------------------------------------------------ */
/* initialization, termination, reset                                                   */
/* ------------------------------------------------------------------------------------ */

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    RF_BEGIN(fmi2SetupExperiment);
    (void)toleranceDefined; /* the step is a fixed integration scheme: no tolerance control */
    (void)tolerance;
    if (!isfinite(startTime)) {
        RF_ERROR("fmi2SetupExperiment", "startTime = %g is not finite", startTime);
        return fmi2Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        RF_ERROR("fmi2SetupExperiment", "stopTime = %g is before startTime = %g", stopTime, startTime);
        return fmi2Error;
    }
    S->d.start_time = startTime;
    S->d.time = startTime;
    S->d.last_successful_time = startTime;
    S->d.stop_time_defined = stopTimeDefined ? 1 : 0;
    S->d.stop_time = stopTimeDefined ? stopTime : 0.0;
    S->d.y_dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    RF_BEGIN(fmi2EnterInitializationMode);
    S->d.machine_state = RF_InitializationMode;
    S->d.x_dirty = 1;
    S->d.y_dirty = 1;
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2EnterInitializationMode", "entered initializationMode at t = %.17g",
           S->d.time);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    fmi2Status status = fmi2OK;
    RF_BEGIN(fmi2ExitInitializationMode);
    S->d.x_dirty = 1; /* x = init(p, u) with the final parameters and inputs */
    CALL(rf_ensure_x(S, "fmi2ExitInitializationMode"));
    S->d.machine_state = RF_StepComplete;
    S->d.last_successful_time = S->d.time;
    S->d.terminated = 0;
    S->d.y_dirty = 1;
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2ExitInitializationMode", "initial state computed, stepComplete at t = %.17g",
           S->d.time);
END:
    return status;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    RF_BEGIN(fmi2Terminate);
    S->d.machine_state = RF_Terminated;
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2Terminate", "terminated at t = %.17g", S->d.time);
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    RF_BEGIN(fmi2Reset);
    rf_set_start_values(S);
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2Reset", "reset to instantiated with start values");
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------ */
/* getting and setting values                                                           */
/* ------------------------------------------------------------------------------------ */

static fmi2Status rf_check_vrs(rf_instance_t *S, const char *fname, const fmi2ValueReference vr[], size_t nvr,
                               const void *value) {
    size_t i;
    if (nvr == 0) return fmi2OK;
    if (!vr || !value) {
        RF_ERROR(fname, "%s is NULL but nvr = %lu", vr ? "value[]" : "vr[]", (unsigned long)nvr);
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= (fmi2ValueReference)RF_NVARS) {
            RF_ERROR(fname, "unknown value reference %u (vr[%lu]); this FMU has Real variables 0..%d", vr[i],
                     (unsigned long)i, RF_NVARS - 1);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    fmi2Status status = fmi2OK;
    size_t i;
    RF_BEGIN(fmi2GetReal);
    CALL(rf_check_vrs(S, "fmi2GetReal", vr, nvr, value));
    for (i = 0; i < nvr; i++) {
        const rf_var_t *v = &rf_vars[vr[i]];
        switch (v->array) {
        case RF_ARRAY_X:
            CALL(rf_ensure_x(S, "fmi2GetReal"));
            value[i] = S->d.x[v->index];
            break;
        case RF_ARRAY_U: value[i] = S->d.u[v->index]; break;
        case RF_ARRAY_P: value[i] = S->d.p[v->index]; break;
        default:
            CALL(rf_ensure_y(S, "fmi2GetReal"));
            value[i] = S->d.y[v->index];
            break;
        }
    }
END:
    return status;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    fmi2Status status = fmi2OK;
    size_t i;
    int before_init;
    RF_BEGIN(fmi2SetReal);
    CALL(rf_check_vrs(S, "fmi2SetReal", vr, nvr, value));
    before_init = (S->d.machine_state & (RF_Instantiated | RF_InitializationMode)) != 0;
    /* check everything first: a rejected call stores nothing */
    for (i = 0; i < nvr; i++) {
        const rf_var_t *v = &rf_vars[vr[i]];
        if (v->causality != RF_CAUSALITY_PARAMETER && v->causality != RF_CAUSALITY_INPUT) {
            RF_ERROR("fmi2SetReal", "Variable %s is %s and cannot be set", v->name, rf_causality_name(v->causality));
            return fmi2Error;
        }
        if (v->causality == RF_CAUSALITY_PARAMETER && v->variability == RF_VARIABILITY_FIXED && !before_init) {
            RF_ERROR("fmi2SetReal",
                     "Variable %s is a fixed parameter and cannot be set in state %s (only in instantiated or "
                     "initializationMode)", v->name, rf_state_name(S->d.machine_state));
            return fmi2Error;
        }
        if (!isfinite(value[i])) {
            RF_ERROR("fmi2SetReal", "Variable %s: value %g is not finite; value not stored", v->name, value[i]);
            return fmi2Error;
        }
    }
    for (i = 0; i < nvr; i++) {
        const rf_var_t *v = &rf_vars[vr[i]];
        if (v->array == RF_ARRAY_U) {
            S->d.u[v->index] = value[i];
        } else {
            S->d.p[v->index] = value[i];
        }
    }
    if (nvr > 0) {
        S->d.y_dirty = 1;
        if (before_init) S->d.x_dirty = 1;
    }
END:
    return status;
}

/* this model has only Real variables: any Integer/Boolean/String value reference is unknown */
static fmi2Status rf_no_vars(rf_instance_t *S, const char *fname, const char *type, const fmi2ValueReference vr[],
                             size_t nvr) {
    if (nvr == 0) return fmi2OK;
    RF_ERROR(fname, "unknown value reference %u: this FMU has no %s variables", vr ? vr[0] : 0u, type);
    return fmi2Error;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    RF_BEGIN(fmi2GetInteger);
    (void)value;
    return rf_no_vars(S, "fmi2GetInteger", "Integer", vr, nvr);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    RF_BEGIN(fmi2GetBoolean);
    (void)value;
    return rf_no_vars(S, "fmi2GetBoolean", "Boolean", vr, nvr);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    RF_BEGIN(fmi2GetString);
    (void)value;
    return rf_no_vars(S, "fmi2GetString", "String", vr, nvr);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    RF_BEGIN(fmi2SetInteger);
    (void)value;
    return rf_no_vars(S, "fmi2SetInteger", "Integer", vr, nvr);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    RF_BEGIN(fmi2SetBoolean);
    (void)value;
    return rf_no_vars(S, "fmi2SetBoolean", "Boolean", vr, nvr);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    RF_BEGIN(fmi2SetString);
    (void)value;
    return rf_no_vars(S, "fmi2SetString", "String", vr, nvr);
}

/* ------------------------------------------------------------------------------------ */
/* FMU state: copy, restore, serialize                                                  */
/* ------------------------------------------------------------------------------------ */

static rf_fmustate_t *rf_as_state(rf_instance_t *S, const char *fname, fmi2FMUstate FMUstate) {
    rf_fmustate_t *st = (rf_fmustate_t *)FMUstate;
    if (!st) {
        RF_ERROR(fname, "FMUstate is NULL");
        return NULL;
    }
    if (st->magic != RF_FMUSTATE_MAGIC) {
        RF_ERROR(fname, "FMUstate was not created by this FMU (or was already freed)");
        return NULL;
    }
    return st;
}

static int rf_is_single_state(unsigned int s) { return s != 0 && (s & (s - 1)) == 0 && s < (1u << RF_N_STATES); }

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi2GetFMUstate);
    if (!FMUstate) {
        RF_ERROR("fmi2GetFMUstate", "FMUstate is NULL");
        return fmi2Error;
    }
    if (*FMUstate) {
        st = rf_as_state(S, "fmi2GetFMUstate", *FMUstate);
        if (!st) return fmi2Error;
    } else {
        st = (rf_fmustate_t *)S->allocate_memory(1, sizeof(rf_fmustate_t));
        if (!st) {
            RF_ERROR("fmi2GetFMUstate", "allocateMemory(1, %lu) failed", (unsigned long)sizeof(rf_fmustate_t));
            return fmi2Error;
        }
    }
    memset(st, 0, sizeof *st);
    st->magic = RF_FMUSTATE_MAGIC;
    st->d = S->d;
    *FMUstate = (fmi2FMUstate)st;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi2SetFMUstate);
    st = rf_as_state(S, "fmi2SetFMUstate", FMUstate);
    if (!st) return fmi2Error;
    S->d = st->d;
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2SetFMUstate", "state restored: %s at t = %.17g",
           rf_state_name(S->d.machine_state), S->d.time);
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi2FreeFMUstate);
    if (!FMUstate || !*FMUstate) return fmi2OK; /* nothing to free */
    st = rf_as_state(S, "fmi2FreeFMUstate", *FMUstate);
    if (!st) return fmi2Error;
    st->magic = 0;
    S->free_memory(st);
    *FMUstate = NULL;
    return fmi2OK;
}

/* serialized layout (little/big endian and padding of the host; the header guards against
 * feeding it to a different FMU, a different build, or a different robofmu format):
 *   0  char[8]  magic "RFMUSTAT"
 *   8  uint32   format version
 *  12  uint32   header size (80)
 *  16  char[40] GUID of the FMU, NUL padded
 *  56  uint32   NX, NU, NP, NY
 *  72  uint64   payload size (sizeof rf_data_t)
 *  80  payload  raw rf_data_t                                                             */
#define RF_SER_MAGIC "RFMUSTAT"
#define RF_SER_VERSION 1u
#define RF_SER_HEADER 80u
#define RF_SER_GUIDLEN 40u

static void rf_put_u32(fmi2Byte *b, size_t off, unsigned int v) {
    unsigned long long w = v;
    unsigned char t[4];
    t[0] = (unsigned char)(w & 0xffu); t[1] = (unsigned char)((w >> 8) & 0xffu);
    t[2] = (unsigned char)((w >> 16) & 0xffu); t[3] = (unsigned char)((w >> 24) & 0xffu);
    memcpy(b + off, t, 4);
}

static unsigned int rf_get_u32(const fmi2Byte *b, size_t off) {
    unsigned char t[4];
    memcpy(t, b + off, 4);
    return (unsigned int)t[0] | ((unsigned int)t[1] << 8) | ((unsigned int)t[2] << 16) | ((unsigned int)t[3] << 24);
}

static void rf_put_u64(fmi2Byte *b, size_t off, unsigned long long v) {
    rf_put_u32(b, off, (unsigned int)(v & 0xffffffffu));
    rf_put_u32(b, off + 4, (unsigned int)(v >> 32));
}

static unsigned long long rf_get_u64(const fmi2Byte *b, size_t off) {
    return (unsigned long long)rf_get_u32(b, off) | ((unsigned long long)rf_get_u32(b, off + 4) << 32);
}

#define RF_SER_SIZE ((size_t)RF_SER_HEADER + sizeof(rf_data_t))

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    RF_BEGIN(fmi2SerializedFMUstateSize);
    if (!rf_as_state(S, "fmi2SerializedFMUstateSize", FMUstate)) return fmi2Error;
    if (!size) {
        RF_ERROR("fmi2SerializedFMUstateSize", "size is NULL");
        return fmi2Error;
    }
    *size = RF_SER_SIZE;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    rf_fmustate_t *st;
    char guid[RF_SER_GUIDLEN];
    RF_BEGIN(fmi2SerializeFMUstate);
    st = rf_as_state(S, "fmi2SerializeFMUstate", FMUstate);
    if (!st) return fmi2Error;
    if (!serializedState) {
        RF_ERROR("fmi2SerializeFMUstate", "serializedState is NULL");
        return fmi2Error;
    }
    if (size < RF_SER_SIZE) {
        RF_ERROR("fmi2SerializeFMUstate", "buffer of %lu bytes is too small, %lu bytes are needed "
                 "(see fmi2SerializedFMUstateSize)", (unsigned long)size, (unsigned long)RF_SER_SIZE);
        return fmi2Error;
    }
    memset(serializedState, 0, RF_SER_SIZE);
    memcpy(serializedState, RF_SER_MAGIC, 8);
    rf_put_u32(serializedState, 8, RF_SER_VERSION);
    rf_put_u32(serializedState, 12, RF_SER_HEADER);
    memset(guid, 0, sizeof guid);
    strncpy(guid, RF_GUID, sizeof guid - 1);
    memcpy(serializedState + 16, guid, sizeof guid);
    rf_put_u32(serializedState, 56, (unsigned int)RF_NX);
    rf_put_u32(serializedState, 60, (unsigned int)RF_NU);
    rf_put_u32(serializedState, 64, (unsigned int)RF_NP);
    rf_put_u32(serializedState, 68, (unsigned int)RF_NY);
    rf_put_u64(serializedState, 72, (unsigned long long)sizeof(rf_data_t));
    memcpy(serializedState + RF_SER_HEADER, &st->d, sizeof(rf_data_t));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    char guid[RF_SER_GUIDLEN + 1];
    rf_data_t d;
    rf_fmustate_t *st;
    unsigned int n[4];
    int i;
    static const int expect[4] = {RF_NX, RF_NU, RF_NP, RF_NY};
    static const char *const what[4] = {"states", "inputs", "parameters", "outputs"};
    const char *fname = "fmi2DeSerializeFMUstate";
    RF_BEGIN(fmi2DeSerializeFMUstate);
    if (!serializedState || !FMUstate) {
        RF_ERROR(fname, "%s is NULL", serializedState ? "FMUstate" : "serializedState");
        return fmi2Error;
    }
    if (size < RF_SER_HEADER) {
        RF_ERROR(fname, "serialized state has %lu bytes, less than the %u-byte header", (unsigned long)size,
                 RF_SER_HEADER);
        return fmi2Error;
    }
    if (memcmp(serializedState, RF_SER_MAGIC, 8) != 0) {
        RF_ERROR(fname, "not a robofmu FMU state (bad magic)");
        return fmi2Error;
    }
    if (rf_get_u32(serializedState, 8) != RF_SER_VERSION || rf_get_u32(serializedState, 12) != RF_SER_HEADER) {
        RF_ERROR(fname, "serialization format version %u (header %u bytes) is not supported; expected version %u",
                 rf_get_u32(serializedState, 8), rf_get_u32(serializedState, 12), RF_SER_VERSION);
        return fmi2Error;
    }
    memcpy(guid, serializedState + 16, RF_SER_GUIDLEN);
    guid[RF_SER_GUIDLEN] = '\0';
    if (strcmp(guid, RF_GUID) != 0) {
        RF_ERROR(fname, "state was serialized by an FMU with GUID %s; this FMU has GUID %s", guid, RF_GUID);
        return fmi2Error;
    }
    for (i = 0; i < 4; i++) {
        n[i] = rf_get_u32(serializedState, 56 + 4 * (size_t)i);
        if (n[i] != (unsigned int)expect[i]) {
            RF_ERROR(fname, "serialized state has %u %s, this FMU has %d", n[i], what[i], expect[i]);
            return fmi2Error;
        }
    }
    if (rf_get_u64(serializedState, 72) != (unsigned long long)sizeof(rf_data_t) || size != RF_SER_SIZE) {
        RF_ERROR(fname, "serialized state has %lu bytes (payload %llu), expected %lu (payload %lu)",
                 (unsigned long)size, rf_get_u64(serializedState, 72), (unsigned long)RF_SER_SIZE,
                 (unsigned long)sizeof(rf_data_t));
        return fmi2Error;
    }
    memcpy(&d, serializedState + RF_SER_HEADER, sizeof d);
    if (!rf_is_single_state(d.machine_state) || (d.machine_state & (RF_StartAndEnd | RF_Fatal))) {
        RF_ERROR(fname, "serialized state is corrupt (machine state 0x%x)", d.machine_state);
        return fmi2Error;
    }
    if (*FMUstate) {
        st = rf_as_state(S, fname, *FMUstate);
        if (!st) return fmi2Error;
    } else {
        st = (rf_fmustate_t *)S->allocate_memory(1, sizeof(rf_fmustate_t));
        if (!st) {
            RF_ERROR(fname, "allocateMemory(1, %lu) failed", (unsigned long)sizeof(rf_fmustate_t));
            return fmi2Error;
        }
    }
    memset(st, 0, sizeof *st);
    st->magic = RF_FMUSTATE_MAGIC;
    st->d = d;
    *FMUstate = (fmi2FMUstate)st;
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------ */
/* unsupported: partial derivatives, input/output derivatives                           */
/* ------------------------------------------------------------------------------------ */

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    RF_BEGIN(fmi2GetDirectionalDerivative);
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    RF_ERROR("fmi2GetDirectionalDerivative", "not supported (providesDirectionalDerivative = false)");
    return fmi2Error;
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    RF_BEGIN(fmi2SetRealInputDerivatives);
    (void)value;
    if (nvr == 0) return fmi2OK;
    RF_ERROR("fmi2SetRealInputDerivatives",
             "input derivatives are not supported (canInterpolateInputs = false): vr %u, order %d",
             vr ? vr[0] : 0u, order ? (int)order[0] : 0);
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    RF_BEGIN(fmi2GetRealOutputDerivatives);
    (void)value;
    if (nvr == 0) return fmi2OK;
    RF_ERROR("fmi2GetRealOutputDerivatives",
             "output derivatives are not supported (maxOutputDerivativeOrder = 0): vr %u, order %d",
             vr ? vr[0] : 0u, order ? (int)order[0] : 0);
    return fmi2Error;
}

/* ------------------------------------------------------------------------------------ */
/* co-simulation step                                                                   */
/* ------------------------------------------------------------------------------------ */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    double tol;
    int bad;
    const char *fname = "fmi2DoStep";
    RF_BEGIN(fmi2DoStep);
    (void)noSetFMUStatePriorToCurrentPoint; /* states are always restorable */
    if (!(communicationStepSize > 0.0) || !isfinite(communicationStepSize)) {
        RF_ERROR(fname, "communicationStepSize = %g must be positive and finite", communicationStepSize);
        return fmi2Error;
    }
    /* The master computes t_k = t0 + k*h; the FMU stores t_(k-1) + h.  The two differ by a few
     * rounding errors of |t|, far below 1e-9*max(1,|t|); a skipped or repeated step (|dt| >= h)
     * is far above it. */
    tol = 1e-9 * fmax(1.0, fabs(S->d.time));
    if (!isfinite(currentCommunicationPoint) || fabs(currentCommunicationPoint - S->d.time) > tol) {
        RF_ERROR(fname, "currentCommunicationPoint = %.17g does not match the FMU time %.17g (difference %g, "
                 "tolerance %g)", currentCommunicationPoint, S->d.time, currentCommunicationPoint - S->d.time, tol);
        return fmi2Error;
    }
    if (rf_step(&S->work, currentCommunicationPoint, communicationStepSize, S->d.x, S->d.u, S->d.p, S->x_next) != 0) {
        S->d.machine_state = RF_Error;
        RF_ERROR(fname, "the model's step function failed at t = %.17g", currentCommunicationPoint);
        return fmi2Error;
    }
    bad = rf_first_nonfinite(S->x_next, RF_NX);
    if (bad >= 0) {
        S->d.machine_state = RF_StepFailed;
        S->d.terminated = 1;
        S->d.last_successful_time = S->d.time;
        rf_log(S, fmi2Discard, 0, fname,
               "step from t = %.17g with h = %g gives non-finite state %s = %g; state kept at t = %.17g, "
               "the FMU requests termination (fmi2Terminated = true) unless restored with fmi2SetFMUstate",
               currentCommunicationPoint, communicationStepSize, rf_var_name(RF_ARRAY_X, bad), S->x_next[bad],
               S->d.time);
        return fmi2Discard;
    }
    if (RF_NX > 0) memcpy(S->d.x, S->x_next, sizeof(double) * (size_t)RF_NX);
    S->d.time = currentCommunicationPoint + communicationStepSize;
    S->d.last_successful_time = S->d.time;
    S->d.y_dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    RF_BEGIN(fmi2CancelStep);
    /* unreachable: fmi2DoStep is synchronous, so the FMU is never in stepInProgress */
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    RF_BEGIN(fmi2GetStatus);
    (void)value;
    rf_log(S, fmi2Discard, 0, "fmi2GetStatus", "status kind %d is not available: fmi2DoStep is synchronous and never "
           "returns fmi2Pending", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    RF_BEGIN(fmi2GetRealStatus);
    if (!value) {
        RF_ERROR("fmi2GetRealStatus", "value is NULL");
        return fmi2Error;
    }
    if (s == fmi2LastSuccessfulTime) {
        *value = S->d.last_successful_time;
        return fmi2OK;
    }
    rf_log(S, fmi2Discard, 0, "fmi2GetRealStatus", "status kind %d is not available (only fmi2LastSuccessfulTime)",
           (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    RF_BEGIN(fmi2GetIntegerStatus);
    (void)value;
    rf_log(S, fmi2Discard, 0, "fmi2GetIntegerStatus", "status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    RF_BEGIN(fmi2GetBooleanStatus);
    if (!value) {
        RF_ERROR("fmi2GetBooleanStatus", "value is NULL");
        return fmi2Error;
    }
    if (s == fmi2Terminated) {
        *value = S->d.terminated ? fmi2True : fmi2False;
        return fmi2OK;
    }
    rf_log(S, fmi2Discard, 0, "fmi2GetBooleanStatus", "status kind %d is not available (only fmi2Terminated)", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    RF_BEGIN(fmi2GetStringStatus);
    (void)value;
    rf_log(S, fmi2Discard, 0, "fmi2GetStringStatus", "status kind %d is not available: fmi2DoStep is synchronous",
           (int)s);
    return fmi2Discard;
}

/* ------------------------------------------------------------------------------------ */
/* Model Exchange: not supported (Co-Simulation only)                                   */
/* ------------------------------------------------------------------------------------ */

static fmi2Status rf_no_me(fmi2Component c, const char *fname) {
    rf_instance_t *S = (rf_instance_t *)c;
    if (!rf_valid(S)) return fmi2Error;
    RF_ERROR(fname, "Model Exchange is not supported: %s is a Co-Simulation-only FMU", RF_MODEL_IDENTIFIER_STR);
    return fmi2Error;
}

fmi2Status fmi2EnterEventMode(fmi2Component c) { return rf_no_me(c, "fmi2EnterEventMode"); }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *fmi2eventInfo) {
    (void)fmi2eventInfo;
    return rf_no_me(c, "fmi2NewDiscreteStates");
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return rf_no_me(c, "fmi2EnterContinuousTimeMode"); }

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return rf_no_me(c, "fmi2CompletedIntegratorStep");
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    return rf_no_me(c, "fmi2SetTime");
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    return rf_no_me(c, "fmi2SetContinuousStates");
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives; (void)nx;
    return rf_no_me(c, "fmi2GetDerivatives");
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators; (void)ni;
    return rf_no_me(c, "fmi2GetEventIndicators");
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    return rf_no_me(c, "fmi2GetContinuousStates");
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal; (void)nx;
    return rf_no_me(c, "fmi2GetNominalsOfContinuousStates");
}
