/*
 * fmi2_wrapper.c - generic FMI 2.0 wrapper of robofmu: Co-Simulation and Model Exchange.
 *
 * One hand-written file shared by every robofmu FMU.  The model itself is reached only
 * through the descriptor rf_model of robofmu_model.h (sizes, value-reference tables, start values,
 * init/output/deriv/step/... into the CasADi C), defined by the generated model.c of each FMU; the
 * evaluation logic shared with fmi3_wrapper.c is in rf_core.h.  Nothing here depends on the model at
 * compile time: robofmu compiles this file once and links the object into every FMI 2.0 binary.
 *
 * Design:
 *   - the allowed states of every FMI function are bit masks (MASK_fmi2...), checked in one
 *     place (RF_BEGIN) which logs "<function>: illegal call sequence ..." with the state name;
 *     Co-Simulation-only and Model-Exchange-only functions also check the instance type;
 *   - every failure is logged with the function name, the variable (if any) and the reason;
 *   - memory only through the importer's allocateMemory/freeMemory; no mutable globals;
 *   - everything that defines the simulation state lives in rf_data_t, so that an FMU state
 *     (fmi2GetFMUstate) is a copy of it (rf_data_copy); serialization writes its fields in a fixed,
 *     checksummed layout (rf_core.h);
 *   - the per-call log (category logCalls) costs one flag test unless it was asked for by name.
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
#define RF_FMI_VERSION 2u /* written into serialized FMU states */
#include "rf_core.h"

/* ------------------------------------------------------------------------------------ */
/* states of the FMI 2.0 state machines (Co-Simulation and Model Exchange), one bit each */
/* ------------------------------------------------------------------------------------ */
#define RF_StartAndEnd         (1u << 0)
#define RF_Instantiated        (1u << 1)
#define RF_InitializationMode  (1u << 2)
#define RF_StepComplete        (1u << 3)
#define RF_StepInProgress      (1u << 4)
#define RF_StepFailed          (1u << 5)
#define RF_StepCanceled        (1u << 6)
#define RF_Terminated          (1u << 7)
#define RF_Error               (1u << 8)
#define RF_Fatal               (1u << 9)
#define RF_EventMode           (1u << 10)
#define RF_ContinuousTimeMode  (1u << 11)
#define RF_N_STATES 12

static const char *const rf_state_names[RF_N_STATES] = {
    "startAndEnd", "instantiated", "initializationMode", "stepComplete", "stepInProgress", "stepFailed",
    "stepCanceled", "terminated", "error", "fatal", "eventMode", "continuousTimeMode"};

/* states a Co-Simulation / Model Exchange instance can be in */
#define RF_CS_STATES (RF_Instantiated | RF_InitializationMode | RF_StepComplete | RF_StepInProgress | RF_StepFailed \
                      | RF_StepCanceled | RF_Terminated | RF_Error)
#define RF_ME_STATES (RF_Instantiated | RF_InitializationMode | RF_EventMode | RF_ContinuousTimeMode | RF_Terminated \
                      | RF_Error)

/* allowed states per function (FMI 2.0.x, sections 3.2.3 and 4.2.4) */
#define MASK_fmi2SetDebugLogging (RF_CS_STATES | RF_ME_STATES)
#define MASK_fmi2FreeInstance ((RF_CS_STATES | RF_ME_STATES) & ~RF_StepInProgress)
#define MASK_fmi2SetupExperiment RF_Instantiated
#define MASK_fmi2EnterInitializationMode RF_Instantiated
#define MASK_fmi2ExitInitializationMode RF_InitializationMode
#define MASK_fmi2Terminate (RF_StepComplete | RF_StepFailed | RF_EventMode | RF_ContinuousTimeMode)
#define MASK_fmi2Reset MASK_fmi2FreeInstance
#define MASK_fmi2GetReal (RF_InitializationMode | RF_StepComplete | RF_StepFailed | RF_StepCanceled | RF_Terminated \
                          | RF_Error | RF_EventMode | RF_ContinuousTimeMode)
#define MASK_fmi2GetInteger MASK_fmi2GetReal
#define MASK_fmi2GetBoolean MASK_fmi2GetReal
#define MASK_fmi2GetString MASK_fmi2GetReal
#define MASK_fmi2SetReal (RF_Instantiated | RF_InitializationMode | RF_StepComplete | RF_EventMode \
                          | RF_ContinuousTimeMode)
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
/* Co-Simulation */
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
/* Model Exchange */
#define MASK_fmi2EnterEventMode (RF_EventMode | RF_ContinuousTimeMode)
#define MASK_fmi2NewDiscreteStates RF_EventMode
#define MASK_fmi2EnterContinuousTimeMode RF_EventMode
#define MASK_fmi2CompletedIntegratorStep RF_ContinuousTimeMode
#define MASK_fmi2SetTime (RF_EventMode | RF_ContinuousTimeMode)
#define MASK_fmi2SetContinuousStates RF_ContinuousTimeMode
#define MASK_fmi2GetEventIndicators (RF_InitializationMode | RF_EventMode | RF_ContinuousTimeMode | RF_Terminated \
                                     | RF_Error)
#define MASK_fmi2GetContinuousStates MASK_fmi2GetEventIndicators
#define MASK_fmi2GetDerivatives MASK_fmi2GetEventIndicators
#define MASK_fmi2GetNominalsOfContinuousStates (RF_Instantiated | MASK_fmi2GetEventIndicators)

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
/* loggingOn = true (and fmi2SetDebugLogging(true) without categories): everything but the
 * per-call log, which is only switched on by naming logCalls (or logAll) */
#define RF_LOG_DEBUG    (RF_LOG_ALL & ~RF_LOG_CALLS)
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

#define RF_INSTANCE_MAGIC 0x52464d49u /* "RFMI" */
#define RF_FMUSTATE_MAGIC 0x52464d53u /* "RFMS" */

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
    rf_data_t tmp;   /* a deserialized state before it is checked (scratch) */
    rf_work_t work;  /* CasADi work area (scratch, not part of the FMU state) */
    rf_scratch_t s;  /* scratch vectors */
    fmi2CallbackLogger logger;
    fmi2CallbackAllocateMemory allocate_memory;
    fmi2CallbackFreeMemory free_memory;
    fmi2ComponentEnvironment environment;
    char *instance_name;
    int tol_set; /* the importer set the tolerance parameter (rf_model.tol_p) itself: its tolerance does not */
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

static unsigned int rf_status_category(int status) {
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

/* the core's logger (rf_core.h) */
static void rf_core_log(const rf_instance_t *S, int status, const char *fname, const char *fmt, ...) RF_PRINTF(4, 5);
static void rf_core_log(const rf_instance_t *S, int status, const char *fname, const char *fmt, ...) {
    va_list ap;
    unsigned int category = rf_status_category(status);
    if (!S || !S->logger) return;
    if (!(S->log_mask & category) && !(category & RF_LOG_ALWAYS)) return;
    va_start(ap, fmt);
    rf_emit(S->logger, S->environment, S->instance_name, (fmi2Status)status, category, fname, fmt, ap);
    va_end(ap);
}

#define RF_CORE_FUNCTIONS
#include "rf_core.h"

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

#define RF_ERR(fname, ...) rf_log(S, fmi2Error, RF_LOG_ERROR, fname, __VA_ARGS__)

static const char *rf_state_name(unsigned int state) {
    int i;
    for (i = 0; i < RF_N_STATES; i++) {
        if (state == (1u << i)) return rf_state_names[i];
    }
    return "unknown";
}

static const char *rf_kind_name(const rf_var_t *v) {
    if (v->array == RF_ARRAY_D) return "a state derivative";
    switch (v->causality) {
    case RF_CAUSALITY_PARAMETER: return "a parameter";
    case RF_CAUSALITY_INPUT: return "an input";
    case RF_CAUSALITY_OUTPUT: return "an output";
    default: return "a local (state) variable";
    }
}

static const char *rf_type_name(int type) { return type == RF_TYPE_CS ? "Co-Simulation" : "Model Exchange"; }

/* worst status of a sequence of calls; leave at the first error */
#define CALL(expr)                                                                                         \
    do {                                                                                                   \
        int s_ = (expr);                                                                                   \
        if (s_ > (int)status) status = (fmi2Status)s_;                                                     \
        if (status > fmi2Warning) goto END;                                                                \
    } while (0)

/* ------------------------------------------------------------------------------------ */
/* state machine: the one place where the allowed states are enforced                   */
/* ------------------------------------------------------------------------------------ */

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
             rf_state_name(S->d.machine_state), allowed);
}

static void rf_log_call(const rf_instance_t *S, const char *fname) {
    rf_log(S, fmi2OK, RF_LOG_CALLS, fname, "called in state %s", rf_state_name(S->d.machine_state));
}

/* begin every instance function: NULL/garbage instance -> fmi2Error (nothing to log to);
 * the per-call log costs one flag test when not asked for */
#define RF_BEGIN(fname)                                                                                    \
    rf_instance_t *S = (rf_instance_t *)c;                                                                 \
    if (!rf_valid(S)) return fmi2Error;                                                                    \
    if (S->log_mask & RF_LOG_CALLS) rf_log_call(S, #fname);                                               \
    if (!(S->d.machine_state & (MASK_##fname))) {                                                          \
        rf_illegal(S, MASK_##fname, #fname);                                                               \
        return fmi2Error;                                                                                  \
    }

/* functions of one interface type only: checked before the state */
#define RF_BEGIN_TYPE(fname, type)                                                                         \
    rf_instance_t *S = (rf_instance_t *)c;                                                                 \
    if (!rf_valid(S)) return fmi2Error;                                                                    \
    if (S->log_mask & RF_LOG_CALLS) rf_log_call(S, #fname);                                               \
    if (S->d.fmu_type != (type)) {                                                                         \
        RF_ERR(#fname, "a %s function, called on a %s instance (fmi2Instantiate with fmuType = %s)",      \
                 rf_type_name(type), rf_type_name(S->d.fmu_type),                                          \
                 S->d.fmu_type == RF_TYPE_CS ? "fmi2CoSimulation" : "fmi2ModelExchange");                  \
        return fmi2Error;                                                                                  \
    }                                                                                                      \
    if (!(S->d.machine_state & (MASK_##fname))) {                                                          \
        rf_illegal(S, MASK_##fname, #fname);                                                               \
        return fmi2Error;                                                                                  \
    }
#define RF_BEGIN_CS(fname) RF_BEGIN_TYPE(fname, RF_TYPE_CS)
#define RF_BEGIN_ME(fname) RF_BEGIN_TYPE(fname, RF_TYPE_ME)

static void rf_set_start_values(rf_instance_t *S, int fmu_type) {
    rf_core_start_values(&S->d, fmu_type);
    S->d.machine_state = RF_Instantiated;
    S->tol_set = 0;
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
        RF_ERR("fmi2SetDebugLogging", "categories[] is NULL but nCategories = %lu", (unsigned long)nCategories);
        return fmi2Error;
    }
    for (i = 0; i < nCategories; i++) {
        int k = rf_category_index(categories[i]);
        if (k < 0) {
            RF_ERR("fmi2SetDebugLogging",
                     "unknown log category \"%s\" (known: logEvents, logCalls, logStatusWarning, logStatusDiscard, "
                     "logStatusError, logStatusFatal, logAll); logging unchanged",
                     categories[i] ? categories[i] : "(null)");
            return fmi2Error;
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
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------ */
/* creation and destruction                                                             */
/* ------------------------------------------------------------------------------------ */

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    rf_instance_t *S;
    size_t len, bytes;
    (void)fmuResourceLocation; /* the FMU has no resources */
    (void)visible;
    if (!functions) return NULL; /* no logger to report to */
    if (!instanceName) {
        rf_log_cb(functions, "", fmi2Error, "fmi2Instantiate", "instanceName is NULL");
        return NULL;
    }
    if (rf_blank_name(instanceName)) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate",
                  "instanceName \"%s\" is empty or blank; FMI 2.0 (section 2.1.5) requires a non-empty name",
                  instanceName);
        return NULL;
    }
    if (!functions->allocateMemory || !functions->freeMemory) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate",
                  "callback functions allocateMemory and freeMemory are required (got %s%s)",
                  functions->allocateMemory ? "" : "allocateMemory = NULL ",
                  functions->freeMemory ? "" : "freeMemory = NULL");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation && fmuType != fmi2ModelExchange) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate",
                  "fmuType = %d: model %s supports fmi2ModelExchange (%d) and fmi2CoSimulation (%d)",
                  (int)fmuType, rf_model.identifier, (int)fmi2ModelExchange, (int)fmi2CoSimulation);
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, rf_model.guid) != 0) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate",
                  "GUID mismatch: the importer passed %s but this binary of %s has GUID %s",
                  fmuGUID ? fmuGUID : "NULL", rf_model.identifier, rf_model.guid);
        return NULL;
    }
    bytes = sizeof(rf_instance_t) + rf_core_instance_bytes();
    S = (rf_instance_t *)functions->allocateMemory(1, bytes);
    len = strlen(instanceName);
    if (!S) {
        rf_log_cb(functions, instanceName, fmi2Error, "fmi2Instantiate", "allocateMemory(1, %lu) failed",
                  (unsigned long)bytes);
        return NULL;
    }
    memset(S, 0, bytes);
    rf_core_bind(&S->d, &S->tmp, &S->s, &S->work, S + 1);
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
    S->log_mask = loggingOn ? RF_LOG_DEBUG : RF_LOG_DEFAULT;
    S->magic = RF_INSTANCE_MAGIC;
    rf_set_start_values(S, fmuType == fmi2CoSimulation ? RF_TYPE_CS : RF_TYPE_ME);
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2Instantiate", "instantiated %s for %s (GUID %s, %d states, %d inputs, "
           "%d parameters, %d outputs)", rf_model.identifier, rf_type_name(S->d.fmu_type), rf_model.guid, rf_model.nx, rf_model.nu,
           rf_model.np, rf_model.ny);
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
    int tol_how;
    RF_BEGIN(fmi2SetupExperiment);
    if (!isfinite(startTime)) {
        RF_ERR("fmi2SetupExperiment", "startTime = %g is not finite", startTime);
        return fmi2Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        RF_ERR("fmi2SetupExperiment", "stopTime = %g is before startTime = %g", stopTime, startTime);
        return fmi2Error;
    }
    /* the importer's tolerance is the error-controlled integrator's (a parameter the importer sets wins) */
    tol_how = rf_core_tolerance(&S->d, toleranceDefined ? 1 : 0, tolerance, S->tol_set);
    if (tol_how == 1) {
        rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2SetupExperiment", "tolerance %g: parameter %s set to it", tolerance,
               rf_var_name(RF_ARRAY_P, rf_model.tol_p));
    } else if (tol_how >= 2) {
        rf_log(S, fmi2Warning, RF_LOG_WARNING, "fmi2SetupExperiment",
               tol_how == 2 ? "tolerance %g is outside the range of parameter %s: set to %g"
                            : "tolerance %g is not a relative tolerance in (0, 1): parameter %s keeps %g",
               tolerance, rf_var_name(RF_ARRAY_P, rf_model.tol_p), S->d.p[rf_model.tol_p]);
    }
    S->d.start_time = startTime;
    S->d.time = startTime;
    S->d.last_successful_time = startTime;
    S->d.stop_time_defined = stopTimeDefined ? 1 : 0;
    S->d.stop_time = stopTimeDefined ? stopTime : 0.0;
    rf_core_touch(&S->d);
    return tol_how >= 2 ? fmi2Warning : fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    RF_BEGIN(fmi2EnterInitializationMode);
    S->d.machine_state = RF_InitializationMode;
    S->d.x_dirty = 1;
    rf_core_touch(&S->d);
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2EnterInitializationMode", "entered initializationMode at t = %.17g",
           S->d.time);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    fmi2Status status = fmi2OK;
    RF_BEGIN(fmi2ExitInitializationMode);
    S->d.x_dirty = 1; /* x = init(p, u) with the final parameters and inputs */
    CALL(rf_ensure_x(S, "fmi2ExitInitializationMode"));
    S->d.machine_state = S->d.fmu_type == RF_TYPE_CS ? RF_StepComplete : RF_EventMode;
    S->d.last_successful_time = S->d.time;
    S->d.terminated = 0;
    rf_core_touch(&S->d);
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2ExitInitializationMode", "initial state computed, %s at t = %.17g",
           rf_state_name(S->d.machine_state), S->d.time);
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
    rf_set_start_values(S, S->d.fmu_type);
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
        RF_ERR(fname, "%s is NULL but nvr = %lu", vr ? "value[]" : "vr[]", (unsigned long)nvr);
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        if (vr[i] >= (fmi2ValueReference)rf_model.nvars) {
            RF_ERR(fname, "unknown value reference %u (vr[%lu]); this FMU has Real variables 0..%d", vr[i],
                     (unsigned long)i, rf_model.nvars - 1);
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
        const rf_var_t *v = &rf_model.vars[vr[i]];
        CALL(rf_core_get(S, "fmi2GetReal", v->array, v->index, &value[i]));
    }
END:
    return status;
}

/* may variable v be set in the current state?  logs the reason if not */
static int rf_settable(rf_instance_t *S, const rf_var_t *v, const char *fname) {
    unsigned int st = S->d.machine_state;
    int before_init = (st & (RF_Instantiated | RF_InitializationMode)) != 0;
    if (v->causality == RF_CAUSALITY_INPUT) return 1;
    if (v->causality == RF_CAUSALITY_PARAMETER) {
        if (before_init) return 1;
        if (v->variability == RF_VARIABILITY_FIXED) {
            RF_ERR(fname, "Variable %s is a fixed parameter and cannot be set in state %s (only in instantiated or "
                     "initializationMode)", v->name, rf_state_name(st));
            return 0;
        }
        if (st & (RF_StepComplete | RF_EventMode)) return 1;
        RF_ERR(fname, "Variable %s is a tunable parameter and cannot be set in state %s (only in instantiated, "
                 "initializationMode, stepComplete or eventMode)", v->name, rf_state_name(st));
        return 0;
    }
    if (v->array == RF_ARRAY_X && (st & RF_ContinuousTimeMode)) return 1; /* a continuous state, FMI 2.0.1 rule 5 */
    if (v->array == RF_ARRAY_X && S->d.fmu_type == RF_TYPE_ME) {
        RF_ERR(fname, "Variable %s is a continuous state and can be set only in continuousTimeMode (state is %s)",
                 v->name, rf_state_name(st));
        return 0;
    }
    RF_ERR(fname, "Variable %s is %s and cannot be set", v->name, rf_kind_name(v));
    return 0;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    fmi2Status status = fmi2OK;
    size_t i;
    int before_init, feeds_y = 0;
    RF_BEGIN(fmi2SetReal);
    CALL(rf_check_vrs(S, "fmi2SetReal", vr, nvr, value));
    before_init = (S->d.machine_state & (RF_Instantiated | RF_InitializationMode)) != 0;
    /* check everything first: a rejected call stores nothing */
    for (i = 0; i < nvr; i++) {
        const rf_var_t *v = &rf_model.vars[vr[i]];
        if (!rf_settable(S, v, "fmi2SetReal")) return fmi2Error;
        if (!isfinite(value[i])) {
            RF_ERR("fmi2SetReal", "Variable %s: value %g is not finite; value not stored", v->name, value[i]);
            return fmi2Error;
        }
    }
    for (i = 0; i < nvr; i++) {
        const rf_var_t *v = &rf_model.vars[vr[i]];
        switch (v->array) {
        case RF_ARRAY_U: S->d.u[v->index] = value[i]; break;
        case RF_ARRAY_P:
            S->d.p[v->index] = value[i];
            if (v->index == rf_model.tol_p) S->tol_set = 1;
            break;
        default: S->d.x[v->index] = value[i]; break;
        }
        feeds_y |= rf_core_feeds_y(v->array, v->index);
    }
    if (nvr > 0) {
        rf_core_touch_inputs(&S->d, feeds_y || before_init);
        if (before_init) S->d.x_dirty = 1;
    }
END:
    return status;
}

/* this model has only Real variables: any Integer/Boolean/String value reference is unknown */
static fmi2Status rf_no_vars(rf_instance_t *S, const char *fname, const char *type, const fmi2ValueReference vr[],
                             size_t nvr) {
    if (nvr == 0) return fmi2OK;
    RF_ERR(fname, "unknown value reference %u: this FMU has no %s variables", vr ? vr[0] : 0u, type);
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
        RF_ERR(fname, "FMUstate is NULL");
        return NULL;
    }
    if (st->magic != RF_FMUSTATE_MAGIC) {
        RF_ERR(fname, "FMUstate was not created by this FMU (or was already freed)");
        return NULL;
    }
    return st;
}

/* a new FMU state with room for its values (NULL after logging if out of memory) */
static rf_fmustate_t *rf_new_state(rf_instance_t *S, const char *fname) {
    size_t bytes = sizeof(rf_fmustate_t) + sizeof(double) * RF_DATA_DOUBLES;
    rf_fmustate_t *st = (rf_fmustate_t *)S->allocate_memory(1, bytes);
    if (!st) {
        RF_ERR(fname, "allocateMemory(1, %lu) failed", (unsigned long)bytes);
        return NULL;
    }
    memset(st, 0, bytes);
    rf_data_bind(&st->d, (double *)(void *)(st + 1));
    st->magic = RF_FMUSTATE_MAGIC;
    return st;
}

static int rf_is_single_state(unsigned int s) { return s != 0 && (s & (s - 1)) == 0 && s < (1u << RF_N_STATES); }

/* is `d` a state this instance may take (same interface type, a state that type has)? */
static int rf_state_fits(rf_instance_t *S, const char *fname, const rf_data_t *d) {
    unsigned int allowed = S->d.fmu_type == RF_TYPE_CS ? RF_CS_STATES : RF_ME_STATES;
    if (d->fmu_type != S->d.fmu_type) {
        RF_ERR(fname, "the FMU state belongs to a %s instance; this is a %s instance", rf_type_name(d->fmu_type),
                 rf_type_name(S->d.fmu_type));
        return 0;
    }
    if (!rf_is_single_state(d->machine_state) || !(d->machine_state & allowed)) {
        RF_ERR(fname, "the FMU state is corrupt (machine state 0x%x)", d->machine_state);
        return 0;
    }
    return 1;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi2GetFMUstate);
    if (!FMUstate) {
        RF_ERR("fmi2GetFMUstate", "FMUstate is NULL");
        return fmi2Error;
    }
    if (*FMUstate) {
        st = rf_as_state(S, "fmi2GetFMUstate", *FMUstate);
        if (!st) return fmi2Error;
    } else {
        st = rf_new_state(S, "fmi2GetFMUstate");
        if (!st) return fmi2Error;
    }
    rf_core_save_state(&st->d, &S->d);
    *FMUstate = (fmi2FMUstate)st;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi2SetFMUstate);
    st = rf_as_state(S, "fmi2SetFMUstate", FMUstate);
    if (!st) return fmi2Error;
    if (!rf_state_fits(S, "fmi2SetFMUstate", &st->d)) return fmi2Error;
    rf_core_restore_state(&S->d, &st->d);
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

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    RF_BEGIN(fmi2SerializedFMUstateSize);
    if (!rf_as_state(S, "fmi2SerializedFMUstateSize", FMUstate)) return fmi2Error;
    if (!size) {
        RF_ERR("fmi2SerializedFMUstateSize", "size is NULL");
        return fmi2Error;
    }
    *size = RF_SER_SIZE;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    rf_fmustate_t *st;
    RF_BEGIN(fmi2SerializeFMUstate);
    st = rf_as_state(S, "fmi2SerializeFMUstate", FMUstate);
    if (!st) return fmi2Error;
    if (!serializedState) {
        RF_ERR("fmi2SerializeFMUstate", "serializedState is NULL");
        return fmi2Error;
    }
    if (size < RF_SER_SIZE) {
        RF_ERR("fmi2SerializeFMUstate", "buffer of %lu bytes is too small, %lu bytes are needed "
                 "(see fmi2SerializedFMUstateSize)", (unsigned long)size, (unsigned long)RF_SER_SIZE);
        return fmi2Error;
    }
    rf_core_serialize(&st->d, (unsigned char *)serializedState, RF_FMI_VERSION);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    rf_fmustate_t *st;
    const char *fname = "fmi2DeSerializeFMUstate";
    RF_BEGIN(fmi2DeSerializeFMUstate);
    if (!serializedState || !FMUstate) {
        RF_ERR(fname, "%s is NULL", serializedState ? "FMUstate" : "serializedState");
        return fmi2Error;
    }
    if (rf_core_deserialize(S, fname, (const unsigned char *)serializedState, size, &S->tmp, RF_FMI_VERSION) != RF_OK) {
        return fmi2Error;
    }
    if (!rf_state_fits(S, fname, &S->tmp)) return fmi2Error;
    if (*FMUstate) {
        st = rf_as_state(S, fname, *FMUstate);
        if (!st) return fmi2Error;
    } else {
        st = rf_new_state(S, fname);
        if (!st) return fmi2Error;
    }
    rf_core_save_state(&st->d, &S->tmp);
    *FMUstate = (fmi2FMUstate)st;
    return fmi2OK;
}

/* ------------------------------------------------------------------------------------ */
/* partial derivatives (CasADi forward AD)                                              */
/* ------------------------------------------------------------------------------------ */

/* In initializationMode: unknowns outputs, states and der(x), knowns inputs and parameters, through
 * x0 = init(p, u).  Otherwise: unknowns outputs and der(x), knowns states and inputs. */
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    fmi2Status status = fmi2OK;
    size_t i;
    int init_mode;
    const char *fname = "fmi2GetDirectionalDerivative";
    RF_BEGIN(fmi2GetDirectionalDerivative);
    init_mode = (S->d.machine_state & RF_InitializationMode) != 0;
    if (nUnknown == 0) return fmi2OK;
    if (!vUnknown_ref || !dvUnknown || (nKnown > 0 && (!vKnown_ref || !dvKnown))) {
        RF_ERR(fname, "%s is NULL (nUnknown = %lu, nKnown = %lu)",
                 !vUnknown_ref ? "vUnknown_ref[]" : !dvUnknown ? "dvUnknown[]" : !vKnown_ref ? "vKnown_ref[]"
                 : "dvKnown[]", (unsigned long)nUnknown, (unsigned long)nKnown);
        return fmi2Error;
    }
    for (i = 0; i < nUnknown; i++) {
        const rf_var_t *v;
        if (vUnknown_ref[i] >= (fmi2ValueReference)rf_model.nvars) {
            RF_ERR(fname, "unknown value reference %u (vUnknown_ref[%lu]); this FMU has Real variables 0..%d",
                     vUnknown_ref[i], (unsigned long)i, rf_model.nvars - 1);
            return fmi2Error;
        }
        v = &rf_model.vars[vUnknown_ref[i]];
        if (!(v->array == RF_ARRAY_Y || v->array == RF_ARRAY_D || (init_mode && v->array == RF_ARRAY_X))) {
            RF_ERR(fname, "vUnknown_ref[%lu] = %u: Variable %s is %s, not an unknown in state %s (unknowns: outputs "
                     "and state derivatives der(x.*)%s)", (unsigned long)i, vUnknown_ref[i], v->name, rf_kind_name(v),
                     rf_state_name(S->d.machine_state), init_mode ? ", states" : "");
            return fmi2Error;
        }
    }
    for (i = 0; i < nKnown; i++) {
        const rf_var_t *v;
        if (vKnown_ref[i] >= (fmi2ValueReference)rf_model.nvars) {
            RF_ERR(fname, "unknown value reference %u (vKnown_ref[%lu]); this FMU has Real variables 0..%d",
                     vKnown_ref[i], (unsigned long)i, rf_model.nvars - 1);
            return fmi2Error;
        }
        v = &rf_model.vars[vKnown_ref[i]];
        if (init_mode ? !(v->array == RF_ARRAY_U || v->array == RF_ARRAY_P)
                      : !(v->array == RF_ARRAY_U || v->array == RF_ARRAY_X)) {
            RF_ERR(fname, "vKnown_ref[%lu] = %u: Variable %s is %s, not a known in state %s (knowns: %s)",
                     (unsigned long)i, vKnown_ref[i], v->name, rf_kind_name(v), rf_state_name(S->d.machine_state),
                     init_mode ? "inputs and parameters" : "inputs and states x.*");
            return fmi2Error;
        }
        if (!isfinite(dvKnown[i])) {
            RF_ERR(fname, "dvKnown[%lu] = %g (seed of %s) is not finite", (unsigned long)i, dvKnown[i], v->name);
            return fmi2Error;
        }
    }
    rf_core_clear_seeds(S);
    for (i = 0; i < nKnown; i++) {
        const rf_var_t *v = &rf_model.vars[vKnown_ref[i]];
        switch (v->array) {
        case RF_ARRAY_U: S->s.su[v->index] += dvKnown[i]; break;
        case RF_ARRAY_P: S->s.sp[v->index] += dvKnown[i]; break;
        default: S->s.sx[v->index] += dvKnown[i]; break;
        }
    }
    CALL(rf_core_jvp(S, fname, init_mode));
    for (i = 0; i < nUnknown; i++) {
        const rf_var_t *v = &rf_model.vars[vUnknown_ref[i]];
        dvUnknown[i] = rf_core_sensitivity(S, v->array, v->index);
        if (status == fmi2OK && rf_core_check_sensitivity(S, fname, v->array, v->index, dvUnknown[i]) != RF_OK) {
            status = fmi2Warning; /* logged once, for the first */
        }
    }
END:
    return status;
}

/* ------------------------------------------------------------------------------------ */
/* Co-Simulation: input and output derivatives                                          */
/* ------------------------------------------------------------------------------------ */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    size_t i;
    const char *fname = "fmi2SetRealInputDerivatives";
    RF_BEGIN_CS(fmi2SetRealInputDerivatives);
    if (nvr == 0) return fmi2OK;
    if (!vr || !order || !value) {
        RF_ERR(fname, "%s is NULL but nvr = %lu", !vr ? "vr[]" : !order ? "order[]" : "value[]", (unsigned long)nvr);
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        const rf_var_t *v;
        if (vr[i] >= (fmi2ValueReference)rf_model.nvars) {
            RF_ERR(fname, "unknown value reference %u (vr[%lu]); this FMU has Real variables 0..%d", vr[i],
                     (unsigned long)i, rf_model.nvars - 1);
            return fmi2Error;
        }
        v = &rf_model.vars[vr[i]];
        if (v->array != RF_ARRAY_U) {
            RF_ERR(fname, "Variable %s (vr %u) is %s: only inputs have derivatives to set; nothing stored", v->name,
                     vr[i], rf_kind_name(v));
            return fmi2Error;
        }
        if (order[i] != 1) {
            RF_ERR(fname, "Variable %s: derivative order %d is not supported (the FMU interpolates inputs to first "
                     "order, u(t) = u + du (t - t_k); order must be 1); nothing stored", v->name, (int)order[i]);
            return fmi2Error;
        }
        if (!isfinite(value[i])) {
            RF_ERR(fname, "Variable %s: derivative value %g is not finite; nothing stored", v->name, value[i]);
            return fmi2Error;
        }
    }
    for (i = 0; i < nvr; i++) S->d.du[rf_model.vars[vr[i]].index] = value[i];
    rf_core_update_du_flag(&S->d);
    return fmi2OK;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    fmi2Status status = fmi2OK;
    size_t i;
    const char *fname = "fmi2GetRealOutputDerivatives";
    RF_BEGIN_CS(fmi2GetRealOutputDerivatives);
    if (nvr == 0) return fmi2OK;
    if (!vr || !order || !value) {
        RF_ERR(fname, "%s is NULL but nvr = %lu", !vr ? "vr[]" : !order ? "order[]" : "value[]", (unsigned long)nvr);
        return fmi2Error;
    }
    for (i = 0; i < nvr; i++) {
        const rf_var_t *v;
        if (vr[i] >= (fmi2ValueReference)rf_model.nvars) {
            RF_ERR(fname, "unknown value reference %u (vr[%lu]); this FMU has Real variables 0..%d", vr[i],
                     (unsigned long)i, rf_model.nvars - 1);
            return fmi2Error;
        }
        v = &rf_model.vars[vr[i]];
        if (v->array != RF_ARRAY_Y) {
            RF_ERR(fname, "Variable %s (vr %u) is %s, not an output", v->name, vr[i], rf_kind_name(v));
            return fmi2Error;
        }
        if (order[i] != 1 || rf_model.max_output_der_order < 1) {
            RF_ERR(fname, "Variable %s: derivative order %d is not available (maxOutputDerivativeOrder = %d%s)",
                     v->name, (int)order[i], rf_model.max_output_der_order,
                     rf_model.max_output_der_order < 1 ? ": a sampled model's outputs are constant between samples" : "");
            return fmi2Error;
        }
    }
    CALL(rf_core_output_derivatives(S, fname));
    for (i = 0; i < nvr; i++) {
        value[i] = S->s.ydot[rf_model.vars[vr[i]].index];
        if (rf_core_check_output_derivative(S, fname, rf_model.vars[vr[i]].index) != RF_OK) status = fmi2Warning;
    }
END:
    return status;
}

/* ------------------------------------------------------------------------------------ */
/* Co-Simulation: step                                                                  */
/* ------------------------------------------------------------------------------------ */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    int rc;
    RF_BEGIN_CS(fmi2DoStep);
    (void)noSetFMUStatePriorToCurrentPoint; /* states are always restorable */
    rc = rf_core_do_step(S, "fmi2DoStep", currentCommunicationPoint, communicationStepSize);
    if (rc == RF_FATAL) {
        S->d.machine_state = RF_Error;
        return fmi2Error;
    }
    if (rc == RF_DISCARD) S->d.machine_state = RF_StepFailed;
    return (fmi2Status)rc;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    RF_BEGIN_CS(fmi2CancelStep);
    /* unreachable: fmi2DoStep is synchronous, so the FMU is never in stepInProgress */
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    RF_BEGIN_CS(fmi2GetStatus);
    (void)value;
    rf_log(S, fmi2Discard, 0, "fmi2GetStatus", "status kind %d is not available: fmi2DoStep is synchronous and never "
           "returns fmi2Pending", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    RF_BEGIN_CS(fmi2GetRealStatus);
    if (!value) {
        RF_ERR("fmi2GetRealStatus", "value is NULL");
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
    RF_BEGIN_CS(fmi2GetIntegerStatus);
    (void)value;
    rf_log(S, fmi2Discard, 0, "fmi2GetIntegerStatus", "status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    RF_BEGIN_CS(fmi2GetBooleanStatus);
    if (!value) {
        RF_ERR("fmi2GetBooleanStatus", "value is NULL");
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
    RF_BEGIN_CS(fmi2GetStringStatus);
    (void)value;
    rf_log(S, fmi2Discard, 0, "fmi2GetStringStatus", "status kind %d is not available: fmi2DoStep is synchronous",
           (int)s);
    return fmi2Discard;
}

/* ------------------------------------------------------------------------------------ */
/* Model Exchange: continuous states x, derivatives deriv(t, x, u, p), no events        */
/* ------------------------------------------------------------------------------------ */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    RF_BEGIN_ME(fmi2EnterEventMode);
    S->d.machine_state = RF_EventMode;
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2EnterEventMode", "eventMode at t = %.17g", S->d.time);
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *fmi2eventInfo) {
    RF_BEGIN_ME(fmi2NewDiscreteStates);
    if (!fmi2eventInfo) {
        RF_ERR("fmi2NewDiscreteStates", "fmi2eventInfo is NULL");
        return fmi2Error;
    }
    /* no discrete states, no events: nothing to iterate */
    fmi2eventInfo->newDiscreteStatesNeeded = fmi2False;
    fmi2eventInfo->terminateSimulation = fmi2False;
    fmi2eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    fmi2eventInfo->valuesOfContinuousStatesChanged = fmi2False;
    fmi2eventInfo->nextEventTimeDefined = fmi2False;
    fmi2eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    RF_BEGIN_ME(fmi2EnterContinuousTimeMode);
    S->d.machine_state = RF_ContinuousTimeMode;
    rf_log(S, fmi2OK, RF_LOG_EVENTS, "fmi2EnterContinuousTimeMode", "continuousTimeMode at t = %.17g", S->d.time);
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    RF_BEGIN_ME(fmi2CompletedIntegratorStep);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!enterEventMode || !terminateSimulation) {
        RF_ERR("fmi2CompletedIntegratorStep", "%s is NULL", !enterEventMode ? "enterEventMode" : "terminateSimulation");
        return fmi2Error;
    }
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    RF_BEGIN_ME(fmi2SetTime);
    if (!isfinite(time)) {
        RF_ERR("fmi2SetTime", "time = %g is not finite; time unchanged (%.17g)", time, S->d.time);
        return fmi2Error;
    }
    S->d.time = time;
    rf_core_touch(&S->d);
    return fmi2OK;
}

static fmi2Status rf_check_nx(rf_instance_t *S, const char *fname, const void *x, size_t nx, const char *what) {
    if (nx != (size_t)rf_model.nx) {
        RF_ERR(fname, "%s = %lu, but this FMU has %d continuous states", what, (unsigned long)nx, rf_model.nx);
        return fmi2Error;
    }
    if (nx > 0 && !x) {
        RF_ERR(fname, "the array is NULL but %s = %lu", what, (unsigned long)nx);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    size_t i;
    RF_BEGIN_ME(fmi2SetContinuousStates);
    if (rf_check_nx(S, "fmi2SetContinuousStates", x, nx, "nx") != fmi2OK) return fmi2Error;
    for (i = 0; i < nx; i++) {
        if (!isfinite(x[i])) {
            RF_ERR("fmi2SetContinuousStates", "x[%lu] (%s) = %g is not finite; states unchanged", (unsigned long)i,
                     rf_var_name(RF_ARRAY_X, (int)i), x[i]);
            return fmi2Error;
        }
    }
    if (nx > 0) memcpy(S->d.x, x, sizeof(double) * nx);
    rf_core_touch(&S->d);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    fmi2Status status = fmi2OK;
    RF_BEGIN_ME(fmi2GetDerivatives);
    if (rf_check_nx(S, "fmi2GetDerivatives", derivatives, nx, "nx") != fmi2OK) return fmi2Error;
    CALL(rf_ensure_xd(S, "fmi2GetDerivatives"));
    if (nx > 0) memcpy(derivatives, S->d.xd, sizeof(double) * nx);
END:
    return status;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    RF_BEGIN_ME(fmi2GetEventIndicators);
    (void)eventIndicators;
    if (ni != 0) {
        RF_ERR("fmi2GetEventIndicators", "ni = %lu, but this FMU has 0 event indicators", (unsigned long)ni);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    fmi2Status status = fmi2OK;
    RF_BEGIN_ME(fmi2GetContinuousStates);
    if (rf_check_nx(S, "fmi2GetContinuousStates", x, nx, "nx") != fmi2OK) return fmi2Error;
    CALL(rf_ensure_x(S, "fmi2GetContinuousStates"));
    if (nx > 0) memcpy(x, S->d.x, sizeof(double) * nx);
END:
    return status;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    RF_BEGIN_ME(fmi2GetNominalsOfContinuousStates);
    if (rf_check_nx(S, "fmi2GetNominalsOfContinuousStates", x_nominal, nx, "nx") != fmi2OK) return fmi2Error;
    if (nx > 0) memcpy(x_nominal, rf_model.x_nominal, sizeof(double) * nx);
    return fmi2OK;
}
