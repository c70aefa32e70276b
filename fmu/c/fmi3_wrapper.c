/*
 * fmi3_wrapper.c - generic FMI 3.0 wrapper of robofmu: Co-Simulation and Model Exchange.
 *
 * The FMI 3.0 counterpart of fmi2_wrapper.c over the same model API (the descriptor rf_model of
 * robofmu_model.h, the same generated model.c) and the same evaluation core (rf_core.h); like it,
 * compiled once and linked into every FMI 3.0 binary.  Differences from FMI 2.0:
 *   - one value reference per variable (rf_model.vars3): time (vr 0), then one per Signal; vectors are
 *     1-D arrays, matrices 2-D arrays serialized row-major (the table maps each element onto the
 *     CasADi column-major vector); every get/set checks nValues against the array sizes;
 *   - memory from malloc/free (FMI 3.0 has no memory callbacks); the logger gets the message as
 *     plain text (no printf format);
 *   - state machine: instantiated -> initializationMode -> stepMode (CS) / eventMode (ME) ...;
 *     the Co-Simulation interface has no event mode (hasEventMode = false) and never returns early;
 *   - FMI 3.0 has no input derivatives (fmi2SetRealInputDerivatives was replaced by intermediate
 *     update, which this FMU does not provide): inputs are held over a step;
 *     fmi3GetOutputDerivatives (order 1) and fmi3GetDirectionalDerivative are provided.
 * Every refused call logs "<function>: <what>" and returns fmi3Error without touching the instance.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#define RF_FMI_VERSION 3u /* written into serialized FMU states */
#include "rf_core.h"

/* ------------------------------------------------------------------------------------ */
/* states, one bit each                                                                 */
/* ------------------------------------------------------------------------------------ */
#define RF_StartAndEnd         (1u << 0)
#define RF_Instantiated        (1u << 1)
#define RF_InitializationMode  (1u << 2)
#define RF_EventMode           (1u << 3)
#define RF_ContinuousTimeMode  (1u << 4)
#define RF_StepMode            (1u << 5)
#define RF_StepDiscarded       (1u << 6)
#define RF_Terminated          (1u << 7)
#define RF_Error               (1u << 8)
#define RF_ConfigurationMode   (1u << 9)
#define RF_N_STATES 10

static const char *const rf_state_names[RF_N_STATES] = {
    "startAndEnd", "instantiated", "initializationMode", "eventMode", "continuousTimeMode", "stepMode",
    "stepDiscarded", "terminated", "error", "configurationMode"};

#define RF_CS_STATES (RF_Instantiated | RF_InitializationMode | RF_StepMode | RF_StepDiscarded | RF_Terminated | RF_Error)
#define RF_ME_STATES (RF_Instantiated | RF_InitializationMode | RF_EventMode | RF_ContinuousTimeMode | RF_Terminated \
                      | RF_Error)
#define RF_ANY (RF_CS_STATES | RF_ME_STATES)

#define MASK_fmi3SetDebugLogging RF_ANY
#define MASK_fmi3EnterInitializationMode RF_Instantiated
#define MASK_fmi3ExitInitializationMode RF_InitializationMode
#define MASK_fmi3EnterEventMode RF_ContinuousTimeMode
#define MASK_fmi3Terminate (RF_EventMode | RF_ContinuousTimeMode | RF_StepMode | RF_StepDiscarded)
#define MASK_fmi3Reset RF_ANY
#define MASK_fmi3GetFloat64 RF_ANY
#define MASK_fmi3SetFloat64 (RF_Instantiated | RF_InitializationMode | RF_EventMode | RF_ContinuousTimeMode | RF_StepMode)
#define MASK_fmi3OtherTypes RF_ANY
#define MASK_fmi3GetFMUState RF_ANY
#define MASK_fmi3SetFMUState RF_ANY
#define MASK_fmi3FreeFMUState RF_ANY
#define MASK_fmi3SerializedFMUStateSize RF_ANY
#define MASK_fmi3SerializeFMUState RF_ANY
#define MASK_fmi3DeserializeFMUState RF_ANY
#define MASK_fmi3GetDirectionalDerivative (RF_InitializationMode | RF_EventMode | RF_ContinuousTimeMode | RF_StepMode \
                                           | RF_StepDiscarded | RF_Terminated | RF_Error)
#define MASK_fmi3Unsupported RF_ANY
#define MASK_fmi3EvaluateDiscreteStates RF_EventMode
#define MASK_fmi3UpdateDiscreteStates RF_EventMode
/* Model Exchange */
#define MASK_fmi3EnterContinuousTimeMode RF_EventMode
#define MASK_fmi3CompletedIntegratorStep RF_ContinuousTimeMode
#define MASK_fmi3SetTime (RF_EventMode | RF_ContinuousTimeMode)
#define MASK_fmi3SetContinuousStates RF_ContinuousTimeMode
#define MASK_fmi3GetContinuousStateDerivatives (RF_InitializationMode | RF_EventMode | RF_ContinuousTimeMode \
                                                | RF_Terminated | RF_Error)
#define MASK_fmi3GetEventIndicators MASK_fmi3GetContinuousStateDerivatives
#define MASK_fmi3GetContinuousStates MASK_fmi3GetContinuousStateDerivatives
#define MASK_fmi3GetNominalsOfContinuousStates (RF_Instantiated | MASK_fmi3GetContinuousStateDerivatives)
#define MASK_fmi3GetNumberOfEventIndicators RF_ANY
#define MASK_fmi3GetNumberOfContinuousStates RF_ANY
/* Co-Simulation */
#define MASK_fmi3EnterStepMode RF_EventMode /* only with eventModeUsed, which this FMU does not offer */
#define MASK_fmi3GetOutputDerivatives (RF_StepMode | RF_StepDiscarded | RF_Terminated | RF_Error)
#define MASK_fmi3DoStep RF_StepMode

/* ------------------------------------------------------------------------------------ */
/* log categories (as in modelDescription.xml)                                          */
/* ------------------------------------------------------------------------------------ */
#define RF_LOG_EVENTS   (1u << 0)
#define RF_LOG_CALLS    (1u << 1)
#define RF_LOG_WARNING  (1u << 2)
#define RF_LOG_DISCARD  (1u << 3)
#define RF_LOG_ERROR    (1u << 4)
#define RF_LOG_FATAL    (1u << 5)
#define RF_LOG_ALL      (RF_LOG_EVENTS | RF_LOG_CALLS | RF_LOG_WARNING | RF_LOG_DISCARD | RF_LOG_ERROR | RF_LOG_FATAL)
#define RF_LOG_DEBUG    (RF_LOG_ALL & ~RF_LOG_CALLS)
#define RF_LOG_DEFAULT  (RF_LOG_WARNING | RF_LOG_DISCARD | RF_LOG_ERROR | RF_LOG_FATAL)
#define RF_LOG_ALWAYS   (RF_LOG_ERROR | RF_LOG_FATAL)
#define RF_N_CATEGORIES 7

static const char *const rf_category_names[RF_N_CATEGORIES] = {
    "logEvents", "logCalls", "logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal", "logAll"};
static const unsigned int rf_category_bits[RF_N_CATEGORIES] = {
    RF_LOG_EVENTS, RF_LOG_CALLS, RF_LOG_WARNING, RF_LOG_DISCARD, RF_LOG_ERROR, RF_LOG_FATAL, RF_LOG_ALL};

#define RF_LOG_BUFSIZE 1024

/* ------------------------------------------------------------------------------------ */
/* instance                                                                             */
/* ------------------------------------------------------------------------------------ */
#define RF_INSTANCE_MAGIC 0x52464933u /* "RFI3" */
#define RF_FMUSTATE_MAGIC 0x52465333u /* "RFS3" */

/* an FMU state: allocated with its RF_DATA_DOUBLES values right behind the struct */
typedef struct {
    unsigned int magic;
    unsigned int pad_;
    rf_data_t d;
} rf_fmustate_t;

/* an instance: allocated with its vectors right behind the struct (rf_core_instance_bytes) */
typedef struct {
    unsigned int magic;
    unsigned int log_mask;
    rf_data_t d;
    rf_data_t tmp; /* a deserialized state before it is checked (scratch) */
    rf_work_t work;
    rf_scratch_t s;
    fmi3LogMessageCallback logger;
    fmi3InstanceEnvironment environment;
    char *instance_name;
    int tol_set; /* the importer set the tolerance parameter (rf_model.tol_p) itself: its tolerance does not */
} rf_instance_t;

static const char *rf_category_name(unsigned int bit) {
    int i;
    for (i = 0; i < RF_N_CATEGORIES - 1; i++) {
        if (rf_category_bits[i] == bit) return rf_category_names[i];
    }
    return "logAll";
}

static unsigned int rf_status_category(int status) {
    switch (status) {
    case fmi3Warning: return RF_LOG_WARNING;
    case fmi3Discard: return RF_LOG_DISCARD;
    case fmi3Error: return RF_LOG_ERROR;
    case fmi3Fatal: return RF_LOG_FATAL;
    default: return RF_LOG_EVENTS;
    }
}

static void rf_emit(fmi3LogMessageCallback logger, fmi3InstanceEnvironment env, int status, unsigned int category,
                    const char *fname, const char *fmt, va_list ap) {
    char text[RF_LOG_BUFSIZE];
    int head = snprintf(text, sizeof text, "%s: ", fname ? fname : "robofmu");
    if (head < 0) head = 0;
    if ((size_t)head < sizeof text) vsnprintf(text + head, sizeof text - (size_t)head, fmt, ap);
    logger(env, (fmi3Status)status, rf_category_name(category), text);
}

static void rf_log(const rf_instance_t *S, int status, unsigned int category, const char *fname, const char *fmt, ...)
    RF_PRINTF(5, 6);
static void rf_log(const rf_instance_t *S, int status, unsigned int category, const char *fname, const char *fmt,
                   ...) {
    va_list ap;
    if (!S || !S->logger) return;
    if (category == 0) category = rf_status_category(status);
    if (!(S->log_mask & category) && !(category & RF_LOG_ALWAYS)) return;
    va_start(ap, fmt);
    rf_emit(S->logger, S->environment, status, category, fname, fmt, ap);
    va_end(ap);
}

static void rf_core_log(const rf_instance_t *S, int status, const char *fname, const char *fmt, ...) RF_PRINTF(4, 5);
static void rf_core_log(const rf_instance_t *S, int status, const char *fname, const char *fmt, ...) {
    va_list ap;
    unsigned int category = rf_status_category(status);
    if (!S || !S->logger) return;
    if (!(S->log_mask & category) && !(category & RF_LOG_ALWAYS)) return;
    va_start(ap, fmt);
    rf_emit(S->logger, S->environment, status, category, fname, fmt, ap);
    va_end(ap);
}

#define RF_CORE_FUNCTIONS
#include "rf_core.h"

/* before an instance exists */
static void rf_log_cb(fmi3LogMessageCallback logger, fmi3InstanceEnvironment env, const char *fname,
                      const char *fmt, ...) RF_PRINTF(4, 5);
static void rf_log_cb(fmi3LogMessageCallback logger, fmi3InstanceEnvironment env, const char *fname,
                      const char *fmt, ...) {
    va_list ap;
    if (!logger) return;
    va_start(ap, fmt);
    rf_emit(logger, env, fmi3Error, RF_LOG_ERROR, fname, fmt, ap);
    va_end(ap);
}

#define RF_ERR(fname, ...) rf_log(S, fmi3Error, RF_LOG_ERROR, fname, __VA_ARGS__)

static const char *rf_state_name(unsigned int state) {
    int i;
    for (i = 0; i < RF_N_STATES; i++) {
        if (state == (1u << i)) return rf_state_names[i];
    }
    return "unknown";
}

static const char *rf_type_name(int type) { return type == RF_TYPE_CS ? "Co-Simulation" : "Model Exchange"; }

static const char *rf_kind3(const rf_var3_t *v) {
    switch (v->array) {
    case RF_ARRAY_T: return "the independent variable";
    case RF_ARRAY_P: return v->variability == RF_VARIABILITY_TUNABLE ? "a tunable parameter" : "a fixed parameter";
    case RF_ARRAY_U: return "an input";
    case RF_ARRAY_Y: return "an output";
    case RF_ARRAY_X: return "a continuous state";
    default: return "a state derivative";
    }
}

#define CALL(expr)                                                                                         \
    do {                                                                                                   \
        int s_ = (expr);                                                                                   \
        if (s_ > (int)status) status = (fmi3Status)s_;                                                     \
        if (status > fmi3Warning) goto END;                                                                \
    } while (0)

static int rf_valid(const rf_instance_t *S) { return S != NULL && S->magic == RF_INSTANCE_MAGIC; }

static void rf_illegal(const rf_instance_t *S, unsigned int mask, const char *fname) {
    char allowed[320];
    size_t k = 0;
    int i;
    allowed[0] = '\0';
    mask &= S->d.fmu_type == RF_TYPE_CS ? RF_CS_STATES : RF_ME_STATES;
    for (i = 0; i < RF_N_STATES; i++) {
        if (mask & (1u << i)) {
            int n = snprintf(allowed + k, sizeof allowed - k, "%s%s", k ? ", " : "", rf_state_names[i]);
            if (n < 0 || (size_t)n >= sizeof allowed - k) break;
            k += (size_t)n;
        }
    }
    RF_ERR(fname, "illegal call sequence: called in state %s, allowed only in state(s) %s",
           rf_state_name(S->d.machine_state), k ? allowed : "(none of this interface type)");
}

static void rf_log_call(const rf_instance_t *S, const char *fname) {
    rf_log(S, fmi3OK, RF_LOG_CALLS, fname, "called in state %s", rf_state_name(S->d.machine_state));
}

#define RF_BEGIN_MASK(fname, mask)                                                                         \
    rf_instance_t *S = (rf_instance_t *)instance;                                                          \
    if (!rf_valid(S)) return fmi3Error;                                                                    \
    if (S->log_mask & RF_LOG_CALLS) rf_log_call(S, fname);                                                \
    if (!(S->d.machine_state & (mask))) {                                                                  \
        rf_illegal(S, mask, fname);                                                                        \
        return fmi3Error;                                                                                  \
    }
#define RF_BEGIN(fname) RF_BEGIN_MASK(#fname, MASK_##fname)

#define RF_BEGIN_TYPE(fname, type)                                                                         \
    rf_instance_t *S = (rf_instance_t *)instance;                                                          \
    if (!rf_valid(S)) return fmi3Error;                                                                    \
    if (S->log_mask & RF_LOG_CALLS) rf_log_call(S, #fname);                                               \
    if (S->d.fmu_type != (type)) {                                                                         \
        RF_ERR(#fname, "a %s function, called on a %s instance", rf_type_name(type), rf_type_name(S->d.fmu_type)); \
        return fmi3Error;                                                                                  \
    }                                                                                                      \
    if (!(S->d.machine_state & (MASK_##fname))) {                                                          \
        rf_illegal(S, MASK_##fname, #fname);                                                               \
        return fmi3Error;                                                                                  \
    }
#define RF_BEGIN_CS(fname) RF_BEGIN_TYPE(fname, RF_TYPE_CS)
#define RF_BEGIN_ME(fname) RF_BEGIN_TYPE(fname, RF_TYPE_ME)

/* vector index of element k (FMI 3.0 row-major order) of variable v */
static int rf_elem(const rf_var3_t *v, size_t k) {
    return v->offset + (int)(k % (size_t)v->cols) * v->rows + (int)(k / (size_t)v->cols);
}

static size_t rf_size3(const rf_var3_t *v) { return (size_t)v->rows * (size_t)v->cols; }

/* the FMI 3.0 continuous-state vector: the state variables in value-reference order, each row-major */
static void rf_to_fmi3_states(const double *vec, double *out) {
    size_t k = 0, j;
    int vr;
    for (vr = 0; vr < rf_model.nvars3; vr++) {
        const rf_var3_t *v = &rf_model.vars3[vr];
        if (v->array != RF_ARRAY_X) continue;
        for (j = 0; j < rf_size3(v); j++) out[k++] = vec[rf_elem(v, j)];
    }
}

static void rf_from_fmi3_states(const double *in, double *vec) {
    size_t k = 0, j;
    int vr;
    for (vr = 0; vr < rf_model.nvars3; vr++) {
        const rf_var3_t *v = &rf_model.vars3[vr];
        if (v->array != RF_ARRAY_X) continue;
        for (j = 0; j < rf_size3(v); j++) vec[rf_elem(v, j)] = in[k++];
    }
}

static void rf_set_start_values(rf_instance_t *S, int fmu_type) {
    rf_core_start_values(&S->d, fmu_type);
    S->d.machine_state = RF_Instantiated;
    S->tol_set = 0;
}

/* ------------------------------------------------------------------------------------ */
/* inquire version, logging, instantiation                                              */
/* ------------------------------------------------------------------------------------ */

const char *fmi3GetVersion(void) { return fmi3Version; }

static int rf_category_index(fmi3String name) {
    int i;
    if (!name) return -1;
    for (i = 0; i < RF_N_CATEGORIES; i++) {
        if (strcmp(name, rf_category_names[i]) == 0) return i;
    }
    return -1;
}

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    size_t i;
    unsigned int mask = 0;
    RF_BEGIN(fmi3SetDebugLogging);
    if (nCategories > 0 && !categories) {
        RF_ERR("fmi3SetDebugLogging", "categories[] is NULL but nCategories = %lu", (unsigned long)nCategories);
        return fmi3Error;
    }
    for (i = 0; i < nCategories; i++) {
        int k = rf_category_index(categories[i]);
        if (k < 0) {
            RF_ERR("fmi3SetDebugLogging",
                   "unknown log category \"%s\" (known: logEvents, logCalls, logStatusWarning, logStatusDiscard, "
                   "logStatusError, logStatusFatal, logAll); logging unchanged", categories[i] ? categories[i] : "(null)");
            return fmi3Error;
        }
        mask |= rf_category_bits[k];
    }
    if (!loggingOn) {
        S->log_mask = nCategories == 0 ? RF_LOG_DEFAULT : ((S->log_mask & ~mask) | RF_LOG_ALWAYS);
    } else if (nCategories == 0) {
        S->log_mask = RF_LOG_DEBUG;
    } else {
        S->log_mask = mask | RF_LOG_ALWAYS;
    }
    return fmi3OK;
}

static rf_instance_t *rf_new(fmi3String instanceName, fmi3String token, fmi3Boolean loggingOn,
                             fmi3InstanceEnvironment env, fmi3LogMessageCallback logger, int type, const char *fname) {
    rf_instance_t *S;
    size_t len, bytes;
    if (!instanceName) {
        rf_log_cb(logger, env, fname, "instanceName is NULL");
        return NULL;
    }
    if (rf_blank_name(instanceName)) {
        rf_log_cb(logger, env, fname, "instanceName \"%s\" is empty or blank; FMI 3.0 requires a non-empty name",
                  instanceName);
        return NULL;
    }
    if (!token || strcmp(token, rf_model.guid) != 0) {
        rf_log_cb(logger, env, fname, "instantiationToken mismatch: the importer passed %s but this binary of %s has %s",
                  token ? token : "NULL", rf_model.identifier, rf_model.guid);
        return NULL;
    }
    bytes = sizeof(rf_instance_t) + rf_core_instance_bytes();
    S = (rf_instance_t *)calloc(1, bytes);
    if (!S) {
        rf_log_cb(logger, env, fname, "out of memory (%lu bytes)", (unsigned long)bytes);
        return NULL;
    }
    rf_core_bind(&S->d, &S->tmp, &S->s, &S->work, S + 1);
    len = strlen(instanceName);
    S->instance_name = (char *)malloc(len + 1);
    if (!S->instance_name) {
        free(S);
        rf_log_cb(logger, env, fname, "out of memory for the instance name");
        return NULL;
    }
    memcpy(S->instance_name, instanceName, len + 1);
    S->logger = logger;
    S->environment = env;
    S->log_mask = loggingOn ? RF_LOG_DEBUG : RF_LOG_DEFAULT;
    S->magic = RF_INSTANCE_MAGIC;
    rf_set_start_values(S, type);
    rf_log(S, fmi3OK, RF_LOG_EVENTS, fname, "instantiated %s (%s) for %s (token %s, %d states, %d inputs, "
           "%d parameters, %d outputs)", rf_model.identifier, instanceName, rf_type_name(type), rf_model.guid, rf_model.nx,
           rf_model.nu, rf_model.np, rf_model.ny);
    return S;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath;
    (void)visible;
    return (fmi3Instance)rf_new(instanceName, instantiationToken, loggingOn, instanceEnvironment, logMessage,
                                RF_TYPE_ME, "fmi3InstantiateModelExchange");
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath;
    (void)visible;
    (void)earlyReturnAllowed; /* the FMU never returns early */
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate; /* providesIntermediateUpdate = false */
    if (eventModeUsed) {
        rf_log_cb(logMessage, instanceEnvironment, "fmi3InstantiateCoSimulation",
                  "eventModeUsed = true, but %s has no Co-Simulation event mode (hasEventMode = false)",
                  rf_model.identifier);
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        rf_log_cb(logMessage, instanceEnvironment, "fmi3InstantiateCoSimulation",
                  "%lu requiredIntermediateVariables, but %s provides no intermediate update",
                  (unsigned long)nRequiredIntermediateVariables, rf_model.identifier);
        return NULL;
    }
    return (fmi3Instance)rf_new(instanceName, instantiationToken, loggingOn, instanceEnvironment, logMessage,
                                RF_TYPE_CS, "fmi3InstantiateCoSimulation");
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    rf_log_cb(logMessage, instanceEnvironment, "fmi3InstantiateScheduledExecution",
              "%s supports Model Exchange and Co-Simulation, not Scheduled Execution", rf_model.identifier);
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    rf_instance_t *S = (rf_instance_t *)instance;
    if (!rf_valid(S)) return;
    S->magic = 0;
    free(S->instance_name);
    free(S);
}

/* ------------------------------------------------------------------------------------ */
/* initialization, termination, reset                                                   */
/* ------------------------------------------------------------------------------------ */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    int tol_how;
    RF_BEGIN(fmi3EnterInitializationMode);
    if (!isfinite(startTime)) {
        RF_ERR("fmi3EnterInitializationMode", "startTime = %g is not finite", startTime);
        return fmi3Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        RF_ERR("fmi3EnterInitializationMode", "stopTime = %g is before startTime = %g", stopTime, startTime);
        return fmi3Error;
    }
    /* the importer's tolerance is the error-controlled integrator's (a parameter the importer sets wins) */
    tol_how = rf_core_tolerance(&S->d, toleranceDefined ? 1 : 0, tolerance, S->tol_set);
    if (tol_how == 1) {
        rf_log(S, fmi3OK, RF_LOG_EVENTS, "fmi3EnterInitializationMode", "tolerance %g: parameter %s set to it", tolerance,
               rf_var_name(RF_ARRAY_P, rf_model.tol_p));
    } else if (tol_how >= 2) {
        rf_log(S, fmi3Warning, RF_LOG_WARNING, "fmi3EnterInitializationMode",
               tol_how == 2 ? "tolerance %g is outside the range of parameter %s: set to %g"
                            : "tolerance %g is not a relative tolerance in (0, 1): parameter %s keeps %g",
               tolerance, rf_var_name(RF_ARRAY_P, rf_model.tol_p), S->d.p[rf_model.tol_p]);
    }
    S->d.start_time = startTime;
    S->d.time = startTime;
    S->d.last_successful_time = startTime;
    S->d.stop_time_defined = stopTimeDefined ? 1 : 0;
    S->d.stop_time = stopTimeDefined ? stopTime : 0.0;
    S->d.machine_state = RF_InitializationMode;
    S->d.x_dirty = 1;
    rf_core_touch(&S->d);
    rf_log(S, fmi3OK, RF_LOG_EVENTS, "fmi3EnterInitializationMode", "initializationMode at t = %.17g", S->d.time);
    return tol_how >= 2 ? fmi3Warning : fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    fmi3Status status = fmi3OK;
    RF_BEGIN(fmi3ExitInitializationMode);
    S->d.x_dirty = 1;
    CALL(rf_ensure_x(S, "fmi3ExitInitializationMode"));
    S->d.machine_state = S->d.fmu_type == RF_TYPE_CS ? RF_StepMode : RF_EventMode;
    S->d.last_successful_time = S->d.time;
    S->d.terminated = 0;
    rf_core_touch(&S->d);
    rf_log(S, fmi3OK, RF_LOG_EVENTS, "fmi3ExitInitializationMode", "initial state computed, %s at t = %.17g",
           rf_state_name(S->d.machine_state), S->d.time);
END:
    return status;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    RF_BEGIN_ME(fmi3EnterEventMode);
    S->d.machine_state = RF_EventMode;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    RF_BEGIN(fmi3Terminate);
    S->d.machine_state = RF_Terminated;
    rf_log(S, fmi3OK, RF_LOG_EVENTS, "fmi3Terminate", "terminated at t = %.17g", S->d.time);
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    RF_BEGIN(fmi3Reset);
    rf_set_start_values(S, S->d.fmu_type);
    rf_log(S, fmi3OK, RF_LOG_EVENTS, "fmi3Reset", "reset to instantiated with start values");
    return fmi3OK;
}

/* ------------------------------------------------------------------------------------ */
/* Float64 get/set (the only type of this FMU)                                          */
/* ------------------------------------------------------------------------------------ */

/* valid value references; *total = number of values they hold */
static int rf_check_vrs3(rf_instance_t *S, const char *fname, const char *what, const fmi3ValueReference vr[],
                         size_t nvr, size_t *total) {
    size_t i;
    *total = 0;
    if (nvr > 0 && !vr) {
        RF_ERR(fname, "%s[] is NULL but its size is %lu", what, (unsigned long)nvr);
        return 0;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= (fmi3ValueReference)rf_model.nvars3) {
            RF_ERR(fname, "unknown value reference %u (%s[%lu]); this FMU has Float64 variables 0..%d", vr[i], what,
                   (unsigned long)i, rf_model.nvars3 - 1);
            return 0;
        }
        *total += rf_size3(&rf_model.vars3[vr[i]]);
    }
    return 1;
}

static int rf_check_nvalues(rf_instance_t *S, const char *fname, const char *what, size_t n, size_t total,
                            const void *values) {
    if (n != total) {
        RF_ERR(fname, "%s = %lu, but the variables given hold %lu values (arrays count all their elements); "
               "nothing done", what, (unsigned long)n, (unsigned long)total);
        return 0;
    }
    if (n > 0 && !values) {
        RF_ERR(fname, "the value array is NULL but %s = %lu", what, (unsigned long)n);
        return 0;
    }
    return 1;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues) {
    fmi3Status status = fmi3OK;
    size_t i, j, total, k = 0;
    const char *fname = "fmi3GetFloat64";
    RF_BEGIN(fmi3GetFloat64);
    if (!rf_check_vrs3(S, fname, "valueReferences", valueReferences, nValueReferences, &total)) return fmi3Error;
    if (!rf_check_nvalues(S, fname, "nValues", nValues, total, values)) return fmi3Error;
    for (i = 0; i < nValueReferences; i++) {
        const rf_var3_t *v = &rf_model.vars3[valueReferences[i]];
        if ((S->d.machine_state & RF_Instantiated) && !(v->array == RF_ARRAY_P || v->array == RF_ARRAY_U
                                                        || v->array == RF_ARRAY_T)) {
            RF_ERR(fname, "Variable %s is %s and is not available in state instantiated (only parameters, inputs and "
                   "time; call fmi3EnterInitializationMode first)", v->name, rf_kind3(v));
            return fmi3Error;
        }
    }
    for (i = 0; i < nValueReferences; i++) {
        const rf_var3_t *v = &rf_model.vars3[valueReferences[i]];
        for (j = 0; j < rf_size3(v); j++) {
            CALL(rf_core_get(S, fname, v->array, v->array == RF_ARRAY_T ? 0 : rf_elem(v, j), &values[k]));
            k++;
        }
    }
END:
    return status;
}

static int rf_settable3(rf_instance_t *S, const rf_var3_t *v, const char *fname) {
    unsigned int st = S->d.machine_state;
    int before_init = (st & (RF_Instantiated | RF_InitializationMode)) != 0;
    if (v->array == RF_ARRAY_U) return 1;
    if (v->array == RF_ARRAY_P) {
        if (before_init) return 1;
        if (v->variability == RF_VARIABILITY_FIXED) {
            RF_ERR(fname, "Variable %s is a fixed parameter and cannot be set in state %s (only in instantiated or "
                   "initializationMode)", v->name, rf_state_name(st));
            return 0;
        }
        if (st & (RF_StepMode | RF_EventMode)) return 1;
        RF_ERR(fname, "Variable %s is a tunable parameter and cannot be set in state %s (only in instantiated, "
               "initializationMode, stepMode or eventMode)", v->name, rf_state_name(st));
        return 0;
    }
    if (v->array == RF_ARRAY_X) {
        RF_ERR(fname, "Variable %s is a continuous state and cannot be set with fmi3SetFloat64%s", v->name,
               S->d.fmu_type == RF_TYPE_ME ? " (use fmi3SetContinuousStates)" : "");
        return 0;
    }
    RF_ERR(fname, "Variable %s is %s and cannot be set", v->name, rf_kind3(v));
    return 0;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues) {
    size_t i, j, total, k;
    int before_init, feeds_y = 0;
    const char *fname = "fmi3SetFloat64";
    RF_BEGIN(fmi3SetFloat64);
    if (!rf_check_vrs3(S, fname, "valueReferences", valueReferences, nValueReferences, &total)) return fmi3Error;
    if (!rf_check_nvalues(S, fname, "nValues", nValues, total, values)) return fmi3Error;
    before_init = (S->d.machine_state & (RF_Instantiated | RF_InitializationMode)) != 0;
    k = 0;
    for (i = 0; i < nValueReferences; i++) {
        const rf_var3_t *v = &rf_model.vars3[valueReferences[i]];
        if (!rf_settable3(S, v, fname)) return fmi3Error;
        for (j = 0; j < rf_size3(v); j++, k++) {
            if (!isfinite(values[k])) {
                RF_ERR(fname, "Variable %s, element %lu: value %g is not finite; nothing stored", v->name,
                       (unsigned long)(j + 1), values[k]);
                return fmi3Error;
            }
        }
    }
    k = 0;
    for (i = 0; i < nValueReferences; i++) {
        const rf_var3_t *v = &rf_model.vars3[valueReferences[i]];
        double *vec = v->array == RF_ARRAY_U ? S->d.u : S->d.p;
        for (j = 0; j < rf_size3(v); j++) {
            vec[rf_elem(v, j)] = values[k++];
            feeds_y |= rf_core_feeds_y(v->array, rf_elem(v, j));
            if (v->array == RF_ARRAY_P && rf_elem(v, j) == rf_model.tol_p) S->tol_set = 1;
        }
    }
    if (nValueReferences > 0) {
        rf_core_touch_inputs(&S->d, feeds_y || before_init);
        if (before_init) S->d.x_dirty = 1;
    }
    return fmi3OK;
}

/* every other variable type: this FMU has none */
static fmi3Status rf_no_vars3(fmi3Instance instance, const char *fname, const char *type,
                              const fmi3ValueReference vr[], size_t nvr) {
    RF_BEGIN_MASK(fname, MASK_fmi3OtherTypes);
    if (nvr == 0) return fmi3OK;
    RF_ERR(fname, "unknown value reference %u: this FMU has no %s variables (only Float64)", vr ? vr[0] : 0u, type);
    return fmi3Error;
}

#define RF_NO_GET(T, CT)                                                                                   \
    fmi3Status fmi3Get##T(fmi3Instance instance, const fmi3ValueReference valueReferences[],                \
                          size_t nValueReferences, CT values[], size_t nValues) {                           \
        (void)values;                                                                                      \
        (void)nValues;                                                                                     \
        return rf_no_vars3(instance, "fmi3Get" #T, #T, valueReferences, nValueReferences);                 \
    }
#define RF_NO_SET(T, CT)                                                                                   \
    fmi3Status fmi3Set##T(fmi3Instance instance, const fmi3ValueReference valueReferences[],                \
                          size_t nValueReferences, const CT values[], size_t nValues) {                     \
        (void)values;                                                                                      \
        (void)nValues;                                                                                     \
        return rf_no_vars3(instance, "fmi3Set" #T, #T, valueReferences, nValueReferences);                 \
    }

RF_NO_GET(Float32, fmi3Float32)
RF_NO_GET(Int8, fmi3Int8)
RF_NO_GET(UInt8, fmi3UInt8)
RF_NO_GET(Int16, fmi3Int16)
RF_NO_GET(UInt16, fmi3UInt16)
RF_NO_GET(Int32, fmi3Int32)
RF_NO_GET(UInt32, fmi3UInt32)
RF_NO_GET(Int64, fmi3Int64)
RF_NO_GET(UInt64, fmi3UInt64)
RF_NO_GET(Boolean, fmi3Boolean)
RF_NO_GET(String, fmi3String)
RF_NO_SET(Float32, fmi3Float32)
RF_NO_SET(Int8, fmi3Int8)
RF_NO_SET(UInt8, fmi3UInt8)
RF_NO_SET(Int16, fmi3Int16)
RF_NO_SET(UInt16, fmi3UInt16)
RF_NO_SET(Int32, fmi3Int32)
RF_NO_SET(UInt32, fmi3UInt32)
RF_NO_SET(Int64, fmi3Int64)
RF_NO_SET(UInt64, fmi3UInt64)
RF_NO_SET(Boolean, fmi3Boolean)
RF_NO_SET(String, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueSizes; (void)values; (void)nValues;
    return rf_no_vars3(instance, "fmi3GetBinary", "Binary", valueReferences, nValueReferences);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueSizes; (void)values; (void)nValues;
    return rf_no_vars3(instance, "fmi3SetBinary", "Binary", valueReferences, nValueReferences);
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[]) {
    (void)values;
    return rf_no_vars3(instance, "fmi3GetClock", "Clock", valueReferences, nValueReferences);
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[]) {
    (void)values;
    return rf_no_vars3(instance, "fmi3SetClock", "Clock", valueReferences, nValueReferences);
}

/* ------------------------------------------------------------------------------------ */
/* functions this FMU does not offer (the model description says so)                   */
/* ------------------------------------------------------------------------------------ */

static fmi3Status rf_unsupported(fmi3Instance instance, const char *fname, const char *why) {
    RF_BEGIN_MASK(fname, MASK_fmi3Unsupported);
    RF_ERR(fname, "not supported: %s", why);
    return fmi3Error;
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    return rf_unsupported(instance, "fmi3GetNumberOfVariableDependencies",
                          "the dependencies are in modelDescription.xml (providesPerElementDependencies = false)");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    return rf_unsupported(instance, "fmi3GetVariableDependencies",
                          "the dependencies are in modelDescription.xml (providesPerElementDependencies = false)");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    return rf_unsupported(instance, "fmi3GetAdjointDerivative",
                          "providesAdjointDerivatives = false (use fmi3GetDirectionalDerivative)");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return rf_unsupported(instance, "fmi3EnterConfigurationMode", "the FMU has no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return rf_unsupported(instance, "fmi3ExitConfigurationMode", "the FMU has no structural parameters");
}

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals; (void)qualifiers;
    return rf_unsupported(instance, "fmi3GetIntervalDecimal", "the FMU has no clocks");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions; (void)qualifiers;
    return rf_unsupported(instance, "fmi3GetIntervalFraction", "the FMU has no clocks");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return rf_unsupported(instance, "fmi3GetShiftDecimal", "the FMU has no clocks");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return rf_unsupported(instance, "fmi3GetShiftFraction", "the FMU has no clocks");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    return rf_unsupported(instance, "fmi3SetIntervalDecimal", "the FMU has no clocks");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return rf_unsupported(instance, "fmi3SetIntervalFraction", "the FMU has no clocks");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return rf_unsupported(instance, "fmi3SetShiftDecimal", "the FMU has no clocks");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return rf_unsupported(instance, "fmi3SetShiftFraction", "the FMU has no clocks");
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return rf_unsupported(instance, "fmi3ActivateModelPartition", "the FMU has no Scheduled Execution interface");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    RF_BEGIN(fmi3EvaluateDiscreteStates);
    return fmi3OK; /* providesEvaluateDiscreteStates = false: ignored, as the standard says */
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    RF_BEGIN(fmi3UpdateDiscreteStates);
    if (!discreteStatesNeedUpdate || !terminateSimulation || !nominalsOfContinuousStatesChanged
        || !valuesOfContinuousStatesChanged || !nextEventTimeDefined || !nextEventTime) {
        RF_ERR("fmi3UpdateDiscreteStates", "an output argument is NULL");
        return fmi3Error;
    }
    *discreteStatesNeedUpdate = fmi3False;
    *terminateSimulation = fmi3False;
    *nominalsOfContinuousStatesChanged = fmi3False;
    *valuesOfContinuousStatesChanged = fmi3False;
    *nextEventTimeDefined = fmi3False;
    *nextEventTime = 0.0;
    return fmi3OK;
}

/* ------------------------------------------------------------------------------------ */
/* FMU state                                                                            */
/* ------------------------------------------------------------------------------------ */

static rf_fmustate_t *rf_as_state(rf_instance_t *S, const char *fname, fmi3FMUState FMUState) {
    rf_fmustate_t *st = (rf_fmustate_t *)FMUState;
    if (!st) {
        RF_ERR(fname, "FMUState is NULL");
        return NULL;
    }
    if (st->magic != RF_FMUSTATE_MAGIC) {
        RF_ERR(fname, "FMUState was not created by this FMU (or was already freed)");
        return NULL;
    }
    return st;
}

static int rf_state_fits(rf_instance_t *S, const char *fname, const rf_data_t *d) {
    unsigned int allowed = S->d.fmu_type == RF_TYPE_CS ? RF_CS_STATES : RF_ME_STATES;
    unsigned int m = d->machine_state;
    if (d->fmu_type != S->d.fmu_type) {
        RF_ERR(fname, "the FMU state belongs to a %s instance; this is a %s instance", rf_type_name(d->fmu_type),
               rf_type_name(S->d.fmu_type));
        return 0;
    }
    if (m == 0 || (m & (m - 1)) != 0 || !(m & allowed)) {
        RF_ERR(fname, "the FMU state is corrupt (machine state 0x%x)", m);
        return 0;
    }
    return 1;
}

/* a new FMU state with room for its values (NULL after logging if out of memory) */
static rf_fmustate_t *rf_new_state(rf_instance_t *S, const char *fname) {
    size_t bytes = sizeof(rf_fmustate_t) + sizeof(double) * RF_DATA_DOUBLES;
    rf_fmustate_t *st = (rf_fmustate_t *)calloc(1, bytes);
    if (!st) {
        RF_ERR(fname, "out of memory (%lu bytes)", (unsigned long)bytes);
        return NULL;
    }
    rf_data_bind(&st->d, (double *)(void *)(st + 1));
    st->magic = RF_FMUSTATE_MAGIC;
    return st;
}

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi3GetFMUState);
    if (!FMUState) {
        RF_ERR("fmi3GetFMUState", "FMUState is NULL");
        return fmi3Error;
    }
    if (*FMUState) {
        st = rf_as_state(S, "fmi3GetFMUState", *FMUState);
        if (!st) return fmi3Error;
    } else {
        st = rf_new_state(S, "fmi3GetFMUState");
        if (!st) return fmi3Error;
    }
    rf_core_save_state(&st->d, &S->d);
    *FMUState = (fmi3FMUState)st;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi3SetFMUState);
    st = rf_as_state(S, "fmi3SetFMUState", FMUState);
    if (!st || !rf_state_fits(S, "fmi3SetFMUState", &st->d)) return fmi3Error;
    rf_core_restore_state(&S->d, &st->d);
    rf_log(S, fmi3OK, RF_LOG_EVENTS, "fmi3SetFMUState", "state restored: %s at t = %.17g",
           rf_state_name(S->d.machine_state), S->d.time);
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi3FreeFMUState);
    if (!FMUState || !*FMUState) return fmi3OK;
    st = rf_as_state(S, "fmi3FreeFMUState", *FMUState);
    if (!st) return fmi3Error;
    st->magic = 0;
    free(st);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    RF_BEGIN(fmi3SerializedFMUStateSize);
    if (!rf_as_state(S, "fmi3SerializedFMUStateSize", FMUState)) return fmi3Error;
    if (!size) {
        RF_ERR("fmi3SerializedFMUStateSize", "size is NULL");
        return fmi3Error;
    }
    *size = RF_SER_SIZE;
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi3SerializeFMUState);
    st = rf_as_state(S, "fmi3SerializeFMUState", FMUState);
    if (!st) return fmi3Error;
    if (!serializedState || size < RF_SER_SIZE) {
        RF_ERR("fmi3SerializeFMUState", "buffer %s of %lu bytes, %lu bytes are needed (fmi3SerializedFMUStateSize)",
               serializedState ? "is too small" : "is NULL", (unsigned long)size, (unsigned long)RF_SER_SIZE);
        return fmi3Error;
    }
    rf_core_serialize(&st->d, serializedState, RF_FMI_VERSION);
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    rf_fmustate_t *st;
    const char *fname = "fmi3DeserializeFMUState";
    RF_BEGIN(fmi3DeserializeFMUState);
    if (!serializedState || !FMUState) {
        RF_ERR(fname, "%s is NULL", serializedState ? "FMUState" : "serializedState");
        return fmi3Error;
    }
    if (rf_core_deserialize(S, fname, serializedState, size, &S->tmp, RF_FMI_VERSION) != RF_OK) return fmi3Error;
    if (!rf_state_fits(S, fname, &S->tmp)) return fmi3Error;
    if (*FMUState) {
        st = rf_as_state(S, fname, *FMUState);
        if (!st) return fmi3Error;
    } else {
        st = rf_new_state(S, fname);
        if (!st) return fmi3Error;
    }
    rf_core_save_state(&st->d, &S->tmp);
    *FMUState = (fmi3FMUState)st;
    return fmi3OK;
}

/* ------------------------------------------------------------------------------------ */
/* directional derivatives (CasADi forward AD)                                          */
/* ------------------------------------------------------------------------------------ */

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    fmi3Status status = fmi3OK;
    size_t i, j, k, nu_total, nk_total;
    int init_mode;
    const char *fname = "fmi3GetDirectionalDerivative";
    RF_BEGIN(fmi3GetDirectionalDerivative);
    init_mode = (S->d.machine_state & RF_InitializationMode) != 0;
    if (!rf_check_vrs3(S, fname, "unknowns", unknowns, nUnknowns, &nu_total)) return fmi3Error;
    if (!rf_check_vrs3(S, fname, "knowns", knowns, nKnowns, &nk_total)) return fmi3Error;
    if (!rf_check_nvalues(S, fname, "nSensitivity", nSensitivity, nu_total, sensitivity)) return fmi3Error;
    if (!rf_check_nvalues(S, fname, "nSeed", nSeed, nk_total, seed)) return fmi3Error;
    for (i = 0; i < nUnknowns; i++) {
        const rf_var3_t *v = &rf_model.vars3[unknowns[i]];
        if (!(v->array == RF_ARRAY_Y || v->array == RF_ARRAY_D || (init_mode && v->array == RF_ARRAY_X))) {
            RF_ERR(fname, "unknowns[%lu] = %u: Variable %s is %s, not an unknown in state %s (unknowns: outputs and "
                   "state derivatives%s)", (unsigned long)i, unknowns[i], v->name, rf_kind3(v),
                   rf_state_name(S->d.machine_state), init_mode ? ", states" : "");
            return fmi3Error;
        }
    }
    k = 0;
    for (i = 0; i < nKnowns; i++) {
        const rf_var3_t *v = &rf_model.vars3[knowns[i]];
        if (init_mode ? !(v->array == RF_ARRAY_U || v->array == RF_ARRAY_P)
                      : !(v->array == RF_ARRAY_U || v->array == RF_ARRAY_X)) {
            RF_ERR(fname, "knowns[%lu] = %u: Variable %s is %s, not a known in state %s (knowns: %s)", (unsigned long)i,
                   knowns[i], v->name, rf_kind3(v), rf_state_name(S->d.machine_state),
                   init_mode ? "inputs and parameters" : "inputs and continuous states");
            return fmi3Error;
        }
        for (j = 0; j < rf_size3(v); j++, k++) {
            if (!isfinite(seed[k])) {
                RF_ERR(fname, "seed[%lu] = %g (Variable %s) is not finite", (unsigned long)k, seed[k], v->name);
                return fmi3Error;
            }
        }
    }
    rf_core_clear_seeds(S);
    k = 0;
    for (i = 0; i < nKnowns; i++) {
        const rf_var3_t *v = &rf_model.vars3[knowns[i]];
        double *sv = v->array == RF_ARRAY_U ? S->s.su : v->array == RF_ARRAY_P ? S->s.sp : S->s.sx;
        for (j = 0; j < rf_size3(v); j++) sv[rf_elem(v, j)] += seed[k++];
    }
    CALL(rf_core_jvp(S, fname, init_mode));
    k = 0;
    for (i = 0; i < nUnknowns; i++) {
        const rf_var3_t *v = &rf_model.vars3[unknowns[i]];
        for (j = 0; j < rf_size3(v); j++) {
            sensitivity[k] = rf_core_sensitivity(S, v->array, rf_elem(v, j));
            if (status == fmi3OK && rf_core_check_sensitivity(S, fname, v->array, rf_elem(v, j), sensitivity[k]) != RF_OK) {
                status = fmi3Warning; /* logged once, for the first */
            }
            k++;
        }
    }
END:
    return status;
}

/* ------------------------------------------------------------------------------------ */
/* Model Exchange                                                                       */
/* ------------------------------------------------------------------------------------ */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    RF_BEGIN_ME(fmi3EnterContinuousTimeMode);
    S->d.machine_state = RF_ContinuousTimeMode;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    RF_BEGIN_ME(fmi3CompletedIntegratorStep);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!enterEventMode || !terminateSimulation) {
        RF_ERR("fmi3CompletedIntegratorStep", "%s is NULL", !enterEventMode ? "enterEventMode" : "terminateSimulation");
        return fmi3Error;
    }
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    RF_BEGIN_ME(fmi3SetTime);
    if (!isfinite(time)) {
        RF_ERR("fmi3SetTime", "time = %g is not finite; time unchanged (%.17g)", time, S->d.time);
        return fmi3Error;
    }
    S->d.time = time;
    rf_core_touch(&S->d);
    return fmi3OK;
}

static int rf_check_nx3(rf_instance_t *S, const char *fname, const void *x, size_t n, const char *what,
                        size_t expect) {
    if (n != expect) {
        RF_ERR(fname, "%s = %lu, but this FMU has %lu %s", what, (unsigned long)n, (unsigned long)expect,
               expect == (size_t)rf_model.nx ? "continuous states" : "event indicators");
        return 0;
    }
    if (n > 0 && !x) {
        RF_ERR(fname, "the array is NULL but %s = %lu", what, (unsigned long)n);
        return 0;
    }
    return 1;
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    size_t i;
    RF_BEGIN_ME(fmi3SetContinuousStates);
    if (!rf_check_nx3(S, "fmi3SetContinuousStates", continuousStates, nContinuousStates, "nContinuousStates",
                      (size_t)rf_model.nx))
        return fmi3Error;
    for (i = 0; i < nContinuousStates; i++) {
        if (!isfinite(continuousStates[i])) {
            RF_ERR("fmi3SetContinuousStates", "continuousStates[%lu] = %g is not finite; states unchanged",
                   (unsigned long)i, continuousStates[i]);
            return fmi3Error;
        }
    }
    rf_from_fmi3_states(continuousStates, S->d.x);
    rf_core_touch(&S->d);
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    fmi3Status status = fmi3OK;
    RF_BEGIN_ME(fmi3GetContinuousStateDerivatives);
    if (!rf_check_nx3(S, "fmi3GetContinuousStateDerivatives", derivatives, nContinuousStates, "nContinuousStates",
                      (size_t)rf_model.nx))
        return fmi3Error;
    CALL(rf_ensure_xd(S, "fmi3GetContinuousStateDerivatives"));
    rf_to_fmi3_states(S->d.xd, derivatives);
END:
    return status;
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    RF_BEGIN_ME(fmi3GetEventIndicators);
    if (!rf_check_nx3(S, "fmi3GetEventIndicators", eventIndicators, nEventIndicators, "nEventIndicators", 0))
        return fmi3Error;
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    fmi3Status status = fmi3OK;
    RF_BEGIN_ME(fmi3GetContinuousStates);
    if (!rf_check_nx3(S, "fmi3GetContinuousStates", continuousStates, nContinuousStates, "nContinuousStates",
                      (size_t)rf_model.nx))
        return fmi3Error;
    CALL(rf_ensure_x(S, "fmi3GetContinuousStates"));
    rf_to_fmi3_states(S->d.x, continuousStates);
END:
    return status;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates) {
    RF_BEGIN_ME(fmi3GetNominalsOfContinuousStates);
    if (!rf_check_nx3(S, "fmi3GetNominalsOfContinuousStates", nominals, nContinuousStates, "nContinuousStates",
                      (size_t)rf_model.nx))
        return fmi3Error;
    rf_to_fmi3_states(rf_model.x_nominal, nominals);
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    RF_BEGIN_ME(fmi3GetNumberOfEventIndicators);
    if (!nEventIndicators) {
        RF_ERR("fmi3GetNumberOfEventIndicators", "nEventIndicators is NULL");
        return fmi3Error;
    }
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    RF_BEGIN_ME(fmi3GetNumberOfContinuousStates);
    if (!nContinuousStates) {
        RF_ERR("fmi3GetNumberOfContinuousStates", "nContinuousStates is NULL");
        return fmi3Error;
    }
    *nContinuousStates = (size_t)rf_model.nx;
    return fmi3OK;
}

/* ------------------------------------------------------------------------------------ */
/* Co-Simulation                                                                        */
/* ------------------------------------------------------------------------------------ */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    RF_BEGIN_CS(fmi3EnterStepMode);
    S->d.machine_state = RF_StepMode;
    return fmi3OK;
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    fmi3Status status = fmi3OK;
    size_t i, j, total, k = 0;
    const char *fname = "fmi3GetOutputDerivatives";
    RF_BEGIN_CS(fmi3GetOutputDerivatives);
    if (!rf_check_vrs3(S, fname, "valueReferences", valueReferences, nValueReferences, &total)) return fmi3Error;
    if (!rf_check_nvalues(S, fname, "nValues", nValues, total, values)) return fmi3Error;
    if (nValueReferences > 0 && !orders) {
        RF_ERR(fname, "orders[] is NULL but nValueReferences = %lu", (unsigned long)nValueReferences);
        return fmi3Error;
    }
    for (i = 0; i < nValueReferences; i++) {
        const rf_var3_t *v = &rf_model.vars3[valueReferences[i]];
        if (v->array != RF_ARRAY_Y) {
            RF_ERR(fname, "Variable %s (vr %u) is %s, not an output", v->name, valueReferences[i], rf_kind3(v));
            return fmi3Error;
        }
        if (orders[i] != 1 || rf_model.max_output_der_order < 1) {
            RF_ERR(fname, "Variable %s: derivative order %d is not available (maxOutputDerivativeOrder = %d%s)", v->name,
                   (int)orders[i], rf_model.max_output_der_order,
                   rf_model.max_output_der_order < 1 ? ": a sampled model's outputs are constant between samples" : "");
            return fmi3Error;
        }
    }
    if (nValueReferences == 0) return fmi3OK;
    CALL(rf_core_output_derivatives(S, fname));
    for (i = 0; i < nValueReferences; i++) {
        const rf_var3_t *v = &rf_model.vars3[valueReferences[i]];
        for (j = 0; j < rf_size3(v); j++) {
            values[k++] = S->s.ydot[rf_elem(v, j)];
            if (rf_core_check_output_derivative(S, fname, rf_elem(v, j)) != RF_OK) status = fmi3Warning;
        }
    }
END:
    return status;
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    int rc;
    RF_BEGIN_CS(fmi3DoStep);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!eventHandlingNeeded || !terminateSimulation || !earlyReturn || !lastSuccessfulTime) {
        RF_ERR("fmi3DoStep", "an output argument (eventHandlingNeeded, terminateSimulation, earlyReturn, "
               "lastSuccessfulTime) is NULL");
        return fmi3Error;
    }
    rc = rf_core_do_step(S, "fmi3DoStep", currentCommunicationPoint, communicationStepSize);
    if (rc == RF_FATAL) {
        S->d.machine_state = RF_Error;
        return fmi3Error;
    }
    if (rc == RF_ERROR) return fmi3Error; /* refused: nothing changed, outputs untouched */
    *eventHandlingNeeded = fmi3False;
    *earlyReturn = fmi3False;
    *terminateSimulation = rc == RF_DISCARD ? fmi3True : fmi3False;
    *lastSuccessfulTime = S->d.last_successful_time;
    if (rc == RF_DISCARD) S->d.machine_state = RF_StepDiscarded;
    return (fmi3Status)rc;
}
