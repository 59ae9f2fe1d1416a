/* fmi2Functions.c: the FMI 2.0 API (Co-Simulation and Model Exchange) over model.c.
 *
 * Every call checks its instance, its mode (a mask of the states in which the standard
 * allows it) and its arguments; a bad call is logged by name and returns fmi2Error, and
 * the instance moves to the error state, from which fmi2SetFMUstate, fmi2Reset, the
 * getters and fmi2FreeInstance lead on. Nothing is written to stdout. All state lives in
 * the instance, so any number of instances can share one loaded library.
 */
#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "config.h"

typedef enum {
    ModelInstantiated = 1 << 0,
    ModelInitializationMode = 1 << 1,
    ModelEventMode = 1 << 2,
    ModelContinuousTimeMode = 1 << 3,
    ModelStepComplete = 1 << 4,
    ModelTerminated = 1 << 5,
    ModelError = 1 << 6
} ModelMode;

#define ANY_STATE                                                                         \
    (ModelInstantiated | ModelInitializationMode | ModelEventMode |                         \
     ModelContinuousTimeMode | ModelStepComplete | ModelTerminated | ModelError)
#define MASK_GET                                                                          \
    (ModelInitializationMode | ModelEventMode | ModelContinuousTimeMode |                   \
     ModelStepComplete | ModelTerminated | ModelError)
#define MASK_SET                                                                          \
    (ModelInstantiated | ModelInitializationMode | ModelEventMode |                         \
     ModelContinuousTimeMode | ModelStepComplete)
#define MASK_ME_GET                                                                       \
    (ModelInitializationMode | ModelEventMode | ModelContinuousTimeMode | ModelTerminated | \
     ModelError)

#define MAGIC 0x51434d31u /* "QCM1": tag of a serialized FMU state */

/* A step count above 2^53 could not be converted to a double exactly. */
#define MAX_NSTEPS (1LL << 53)

typedef struct {
    ModelData d;   /* the model: by value, copied whole by fmi2GetFMUstate */
    ModelMode mode;
    fmi2Boolean stop_time_defined;
    double stop_time;
    /* not part of the FMU state: */
    char *name;
    fmi2Type type;
    fmi2CallbackFunctions cb;
    fmi2Boolean logging_on;
} Instance;

typedef struct {
    unsigned magic;
    unsigned size;
    char guid[48];
    fmi2Type type;
    ModelData d;
    ModelMode mode;
    fmi2Boolean stop_time_defined;
    double stop_time;
} SavedState;

/* Co-Simulation time. The solver grid is t0 + n * solver_step, with n an integer; the time
 * is grid point nsteps plus the offset off past it (0 on the grid), so it never drifts. */
static double grid_point(const ModelData *d, long long n) {
    return d->t0 + (double)n * d->r[VR_solver_step];
}

static double cs_time(const ModelData *d) { return grid_point(d, d->nsteps) + d->off; }

/* ---- logging ---------------------------------------------------------------------- */

static void emit(Instance *c, fmi2Status status, const char *category, const char *msg) {
    char clean[400];
    size_t i;
    if (!c || !c->cb.logger) return;
    if (!c->logging_on && status == fmi2OK) return;
    /* The host's logger may treat the message as a printf format: keep '%' out. */
    for (i = 0; i + 1 < sizeof clean && msg[i]; i++) clean[i] = msg[i] == '%' ? '_' : msg[i];
    clean[i] = '\0';
    c->cb.logger(c->cb.componentEnvironment, c->name ? c->name : "Quadrotor", status, category,
                 clean);
}

static void logmsg(Instance *c, fmi2Status status, const char *fmt, ...) {
    char msg[400];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    emit(c, status,
         status == fmi2Error ? "logStatusError"
         : status == fmi2Warning ? "logStatusWarning"
                                : "logEvents",
         msg);
}

static void model_log(void *env, int is_error, const char *category, const char *msg) {
    Instance *c = (Instance *)env;
    emit(c, is_error ? fmi2Error : (strcmp(category, "logStatusWarning") == 0 ? fmi2Warning
                                                                              : fmi2OK),
         category, msg);
}

static ModelContext context(Instance *c) {
    ModelContext ctx;
    ctx.log = model_log;
    ctx.env = c;
    return ctx;
}

static fmi2Status fail(Instance *c, const char *fmt, ...) {
    char msg[400];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    emit(c, fmi2Error, "logStatusError", msg);
    c->mode = ModelError;
    return fmi2Error;
}

static const char *mode_name(ModelMode m) {
    switch (m) {
    case ModelInstantiated: return "Instantiated";
    case ModelInitializationMode: return "Initialization Mode";
    case ModelEventMode: return "Event Mode";
    case ModelContinuousTimeMode: return "Continuous-Time Mode";
    case ModelStepComplete: return "Step Complete";
    case ModelTerminated: return "Terminated";
    default: return "Error";
    }
}

/* Enter a call: check the instance and the mode. */
#define ENTER(fn, mask)                                                                   \
    Instance *S = (Instance *)c;                                                          \
    if (!S) return fmi2Error;                                                             \
    if (!(S->mode & (mask)))                                                              \
        return fail(S, "%s: not allowed in state %s", fn, mode_name(S->mode));

#define REQUIRE_TYPE(fn, t)                                                               \
    if (S->type != (t))                                                                   \
        return fail(S, "%s: only for %s instances", fn,                                   \
                    (t) == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation");

#define REQUIRE_PTR(fn, p, n)                                                             \
    if ((n) > 0 && !(p)) return fail(S, "%s: %s is NULL", fn, #p);


/* ---- common functions ------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    size_t i;
    ENTER("fmi2SetDebugLogging", ANY_STATE)
    REQUIRE_PTR("fmi2SetDebugLogging", categories, nCategories)
    for (i = 0; i < nCategories; i++) {
        if (!categories[i] || (strcmp(categories[i], "logEvents") != 0 &&
                               strcmp(categories[i], "logStatusWarning") != 0 &&
                               strcmp(categories[i], "logStatusError") != 0))
            return fail(S, "fmi2SetDebugLogging: unknown log category '%s'",
                        categories[i] ? categories[i] : "(null)");
    }
    S->logging_on = loggingOn;
    return fmi2OK;
}

static void reset_instance(Instance *S) {
    memset(&S->d, 0, sizeof S->d);
    model_set_start_values(&S->d);
    S->mode = ModelInstantiated;
    S->stop_time_defined = fmi2False;
    S->stop_time = 0.0;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    Instance *S;
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions) return NULL;
    if (!functions->allocateMemory || !functions->freeMemory) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName ? instanceName : "",
                              fmi2Error, "logStatusError",
                              "fmi2Instantiate: allocateMemory and freeMemory are required");
        return NULL;
    }
    S = (Instance *)functions->allocateMemory(1, sizeof(Instance));
    if (!S) return NULL;
    memset(S, 0, sizeof *S);
    S->cb = *functions;
    S->logging_on = loggingOn;
    if (instanceName && instanceName[0]) {
        size_t n = strlen(instanceName) + 1;
        S->name = (char *)functions->allocateMemory(n, 1);
        if (S->name) memcpy(S->name, instanceName, n);
    }
    if (!instanceName || !instanceName[0]) {
        logmsg(S, fmi2Error, "fmi2Instantiate: missing instance name");
        goto error;
    }
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        logmsg(S, fmi2Error, "fmi2Instantiate: unknown FMU type %d", (int)fmuType);
        goto error;
    }
    if (!fmuGUID || strcmp(fmuGUID, QC_GUID) != 0) {
        logmsg(S, fmi2Error, "fmi2Instantiate: GUID '%s' does not match this binary's '%s'",
               fmuGUID ? fmuGUID : "(null)", QC_GUID);
        goto error;
    }
    S->type = fmuType;
    reset_instance(S);
    return S;
error:
    if (S->name) functions->freeMemory(S->name);
    functions->freeMemory(S);
    return NULL;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *S = (Instance *)c;
    if (!S) return;
    if (S->name) S->cb.freeMemory(S->name);
    S->cb.freeMemory(S);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    ENTER("fmi2SetupExperiment", ModelInstantiated)
    (void)toleranceDefined;
    (void)tolerance;
    if (!isfinite(startTime))
        return fail(S, "fmi2SetupExperiment: startTime = %g is not finite", startTime);
    if (stopTimeDefined && !(isfinite(stopTime) && stopTime >= startTime))
        return fail(S, "fmi2SetupExperiment: stopTime = %g is before startTime = %g",
                    stopTime, startTime);
    S->d.t0 = startTime;
    S->d.time = startTime;
    S->d.nsteps = 0;
    S->d.off = 0.0;
    S->stop_time_defined = stopTimeDefined;
    S->stop_time = stopTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ModelContext ctx;
    ENTER("fmi2EnterInitializationMode", ModelInstantiated)
    ctx = context(S);
    model_initialize_state(&S->d, &ctx);
    S->mode = ModelInitializationMode;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    ModelContext ctx;
    ENTER("fmi2ExitInitializationMode", ModelInitializationMode)
    ctx = context(S);
    if (!model_check_parameters(&S->d, &ctx)) {
        S->mode = ModelError;
        return fmi2Error;
    }
    model_initialize_state(&S->d, &ctx);
    if (!model_check_state(&S->d, &ctx)) {
        S->mode = ModelError;
        return fmi2Error;
    }
    model_calculate_values(&S->d);
    S->mode = S->type == fmi2CoSimulation ? ModelStepComplete : ModelEventMode;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ENTER("fmi2Terminate", ModelEventMode | ModelContinuousTimeMode | ModelStepComplete)
    S->mode = ModelTerminated;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    ENTER("fmi2Reset", ANY_STATE)
    reset_instance(S);
    return fmi2OK;
}

/* ---- getters and setters ---------------------------------------------------------- */

static void refresh(Instance *S) {
    if (!S->d.dirty) return;
    if (S->mode == ModelInstantiated || S->mode == ModelInitializationMode) {
        /* Before the end of initialization the outputs follow the initial-state
         * parameters as they are set. */
        model_initialize_state(&S->d, NULL);
    }
    model_calculate_values(&S->d);
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    size_t i;
    ENTER("fmi2GetReal", MASK_GET)
    REQUIRE_PTR("fmi2GetReal", vr, nvr)
    REQUIRE_PTR("fmi2GetReal", value, nvr)
    for (i = 0; i < nvr; i++)
        if (vr[i] >= NR) return fail(S, "fmi2GetReal: unknown value reference %u", vr[i]);
    if (S->mode != ModelError) refresh(S);
    for (i = 0; i < nvr; i++) value[i] = S->d.r[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    ENTER("fmi2GetInteger", MASK_GET)
    (void)value;
    if (nvr > 0)
        return fail(S, "fmi2GetInteger: unknown value reference %u (the model has no Integer "
                       "variables)", vr ? vr[0] : 0u);
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    size_t i;
    ENTER("fmi2GetBoolean", MASK_GET)
    REQUIRE_PTR("fmi2GetBoolean", vr, nvr)
    REQUIRE_PTR("fmi2GetBoolean", value, nvr)
    for (i = 0; i < nvr; i++) {
        if (vr[i] != VB_in_contact)
            return fail(S, "fmi2GetBoolean: unknown value reference %u", vr[i]);
        value[i] = S->d.in_contact;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    ENTER("fmi2GetString", MASK_GET)
    (void)value;
    if (nvr > 0)
        return fail(S, "fmi2GetString: unknown value reference %u (the model has no String "
                       "variables)", vr ? vr[0] : 0u);
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    size_t i;
    ENTER("fmi2SetReal", MASK_SET)
    REQUIRE_PTR("fmi2SetReal", vr, nvr)
    REQUIRE_PTR("fmi2SetReal", value, nvr)
    /* Check all first, so that a rejected call changes nothing. */
    for (i = 0; i < nvr; i++) {
        const VarInfo *v;
        if (vr[i] >= NR) return fail(S, "fmi2SetReal: unknown value reference %u", vr[i]);
        v = &QC_REAL_INFO[vr[i]];
        if (v->causality == QC_OUTPUT || v->causality == QC_LOCAL)
            return fail(S, "fmi2SetReal: %s is an %s and cannot be set", v->name,
                        v->causality == QC_OUTPUT ? "output" : "internal variable");
        if (v->causality == QC_PARAMETER &&
            !(S->mode & (ModelInstantiated | ModelInitializationMode)))
            return fail(S, "fmi2SetReal: parameter %s can only be set before the end of "
                           "initialization", v->name);
        if (!isfinite(value[i]))
            return fail(S, "fmi2SetReal: %s = %g is not a finite number", v->name, value[i]);
        if (value[i] < v->min || value[i] > v->max)
            return fail(S, "fmi2SetReal: %s = %g is outside [%g, %g]", v->name, value[i],
                        v->min, v->max);
    }
    for (i = 0; i < nvr; i++) S->d.r[vr[i]] = value[i];
    S->d.dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    ENTER("fmi2SetInteger", MASK_SET)
    (void)value;
    if (nvr > 0)
        return fail(S, "fmi2SetInteger: unknown value reference %u (the model has no Integer "
                       "variables)", vr ? vr[0] : 0u);
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    ENTER("fmi2SetBoolean", MASK_SET)
    (void)value;
    if (nvr > 0) {
        if (vr && vr[0] == VB_in_contact)
            return fail(S, "fmi2SetBoolean: in_contact is an output and cannot be set");
        return fail(S, "fmi2SetBoolean: unknown value reference %u", vr ? vr[0] : 0u);
    }
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    ENTER("fmi2SetString", MASK_SET)
    (void)value;
    if (nvr > 0)
        return fail(S, "fmi2SetString: unknown value reference %u (the model has no String "
                       "variables)", vr ? vr[0] : 0u);
    return fmi2OK;
}

/* ---- FMU state -------------------------------------------------------------------- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    SavedState *s;
    ENTER("fmi2GetFMUstate", ANY_STATE)
    REQUIRE_PTR("fmi2GetFMUstate", FMUstate, 1)
    s = (SavedState *)*FMUstate;
    if (!s) {
        s = (SavedState *)S->cb.allocateMemory(1, sizeof(SavedState));
        if (!s) return fail(S, "fmi2GetFMUstate: out of memory");
    } else if (s->magic != MAGIC) {
        return fail(S, "fmi2GetFMUstate: the state to overwrite is not one of this FMU's");
    }
    memset(s, 0, sizeof *s);
    s->magic = MAGIC;
    s->size = (unsigned)sizeof(SavedState);
    strncpy(s->guid, QC_GUID, sizeof s->guid - 1);
    s->type = S->type;
    s->d = S->d;
    s->mode = S->mode;
    s->stop_time_defined = S->stop_time_defined;
    s->stop_time = S->stop_time;
    *FMUstate = s;
    return fmi2OK;
}

static int valid_mode(ModelMode m) {
    switch (m) {
    case ModelInstantiated: case ModelInitializationMode: case ModelEventMode:
    case ModelContinuousTimeMode: case ModelStepComplete: case ModelTerminated: case ModelError:
        return 1;
    default:
        return 0;
    }
}

/* Check a saved state before it is used: its tag, and that its contents are a state that
 * this FMU could have been in (parameters within their bounds, values finite). */
static fmi2Status check_saved(Instance *S, const SavedState *s, const char *fn) {
    int i;
    if (s->magic != MAGIC || s->size != sizeof(SavedState) ||
        strncmp(s->guid, QC_GUID, sizeof s->guid) != 0)
        return fail(S, "%s: the state is not one of this FMU's (wrong tag, size or GUID)", fn);
    if (s->type != S->type)
        return fail(S, "%s: the state is from a %s instance, this one is %s", fn,
                    s->type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation",
                    S->type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation");
    if (!valid_mode(s->mode) || (s->mode == ModelStepComplete && S->type != fmi2CoSimulation) ||
        ((s->mode == ModelEventMode || s->mode == ModelContinuousTimeMode) &&
         S->type != fmi2ModelExchange))
        return fail(S, "%s: the state holds an invalid mode (%d)", fn, (int)s->mode);
    if (!isfinite(s->d.t0) || !isfinite(s->d.time) || s->d.nsteps < 0 ||
        s->d.nsteps > MAX_NSTEPS || !(s->d.off >= 0.0))
        return fail(S, "%s: the state holds an invalid time", fn);
    for (i = 0; i < NR; i++) {
        const VarInfo *v = &QC_REAL_INFO[i];
        double x = s->d.r[i];
        if (isnan(x) || (v->causality != QC_OUTPUT && v->causality != QC_LOCAL &&
                         (!isfinite(x) || x < v->min || x > v->max)))
            return fail(S, "%s: the state holds an invalid value %s = %g", fn, v->name, x);
    }
    /* The times must agree: in Co-Simulation the time is computed from the start time and
     * the step count, so a state that holds another is corrupt (and a changed start time
     * would make the next step catch up on any number of RK4 steps). Model Exchange takes
     * no steps of its own: its time is the one set by the importer. */
    if (S->type == fmi2CoSimulation) {
        double hs = s->d.r[VR_solver_step], t = cs_time(&s->d);
        if (s->d.time != t || !(s->d.off < hs))
            return fail(S, "%s: the state's times disagree: time = %.17g s, but start time "
                           "%.17g s + %lld steps of solver_step = %.17g s + %.17g s past "
                           "that grid point is %.17g s", fn, s->d.time, s->d.t0,
                        s->d.nsteps, hs, s->d.off, t);
    } else if (s->d.nsteps != 0 || s->d.off != 0.0) {
        return fail(S, "%s: the state's times disagree: a Model Exchange state with "
                       "Co-Simulation steps", fn);
    }
    if (s->stop_time_defined && !(isfinite(s->stop_time) && s->stop_time >= s->d.t0))
        return fail(S, "%s: the state's times disagree: stop time %.17g s is before the "
                       "start time %.17g s", fn, s->stop_time, s->d.t0);
    return fmi2OK;
}

static fmi2Status restore(Instance *S, const SavedState *s, const char *fn) {
    if (check_saved(S, s, fn) != fmi2OK) return fmi2Error;
    S->d = s->d;
    S->mode = s->mode;
    S->stop_time_defined = s->stop_time_defined;
    S->stop_time = s->stop_time;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    ENTER("fmi2SetFMUstate", ANY_STATE)
    if (!FMUstate) return fail(S, "fmi2SetFMUstate: FMUstate is NULL");
    return restore(S, (const SavedState *)FMUstate, "fmi2SetFMUstate");
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ENTER("fmi2FreeFMUstate", ANY_STATE)
    if (!FMUstate || !*FMUstate) return fmi2OK;
    S->cb.freeMemory(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    ENTER("fmi2SerializedFMUstateSize", ANY_STATE)
    (void)FMUstate;
    REQUIRE_PTR("fmi2SerializedFMUstateSize", size, 1)
    *size = sizeof(SavedState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte bytes[],
                                 size_t size) {
    ENTER("fmi2SerializeFMUstate", ANY_STATE)
    if (!FMUstate) return fail(S, "fmi2SerializeFMUstate: FMUstate is NULL");
    REQUIRE_PTR("fmi2SerializeFMUstate", bytes, 1)
    if (size < sizeof(SavedState))
        return fail(S, "fmi2SerializeFMUstate: buffer of %u bytes is smaller than %u",
                    (unsigned)size, (unsigned)sizeof(SavedState));
    memcpy(bytes, FMUstate, sizeof(SavedState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    SavedState tmp, *s;
    ENTER("fmi2DeSerializeFMUstate", ANY_STATE)
    REQUIRE_PTR("fmi2DeSerializeFMUstate", serializedState, 1)
    REQUIRE_PTR("fmi2DeSerializeFMUstate", FMUstate, 1)
    if (size != sizeof(SavedState))
        return fail(S, "fmi2DeSerializeFMUstate: %u bytes given, a state has %u",
                    (unsigned)size, (unsigned)sizeof(SavedState));
    memcpy(&tmp, serializedState, sizeof tmp);
    if (check_saved(S, &tmp, "fmi2DeSerializeFMUstate") != fmi2OK) return fmi2Error;
    s = (SavedState *)*FMUstate;
    if (s && s->magic != MAGIC)
        return fail(S, "fmi2DeSerializeFMUstate: the state to overwrite is not one of this "
                       "FMU's");
    if (!s) {
        s = (SavedState *)S->cb.allocateMemory(1, sizeof(SavedState));
        if (!s) return fail(S, "fmi2DeSerializeFMUstate: out of memory");
    }
    *s = tmp;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown[],
                                        size_t nUnknown, const fmi2ValueReference vKnown[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    ENTER("fmi2GetDirectionalDerivative", ANY_STATE)
    (void)vUnknown, (void)nUnknown, (void)vKnown, (void)nKnown, (void)dvKnown,
        (void)dvUnknown;
    return fail(S, "fmi2GetDirectionalDerivative: not provided by this FMU");
}

/* ---- Model Exchange --------------------------------------------------------------- */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    ENTER("fmi2EnterEventMode", ModelEventMode | ModelContinuousTimeMode)
    REQUIRE_TYPE("fmi2EnterEventMode", fmi2ModelExchange)
    S->mode = ModelEventMode;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    ModelContext ctx;
    int changed;
    ENTER("fmi2NewDiscreteStates", ModelEventMode)
    REQUIRE_TYPE("fmi2NewDiscreteStates", fmi2ModelExchange)
    REQUIRE_PTR("fmi2NewDiscreteStates", info, 1)
    ctx = context(S);
    changed = model_update_contact(&S->d, &ctx);
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = changed ? fmi2True : fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    ENTER("fmi2EnterContinuousTimeMode", ModelEventMode)
    REQUIRE_TYPE("fmi2EnterContinuousTimeMode", fmi2ModelExchange)
    S->mode = ModelContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c,
                                       fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation) {
    ModelContext ctx;
    ENTER("fmi2CompletedIntegratorStep", ModelContinuousTimeMode)
    REQUIRE_TYPE("fmi2CompletedIntegratorStep", fmi2ModelExchange)
    REQUIRE_PTR("fmi2CompletedIntegratorStep", enterEventMode, 1)
    REQUIRE_PTR("fmi2CompletedIntegratorStep", terminateSimulation, 1)
    (void)noSetFMUStatePriorToCurrentPoint;
    ctx = context(S);
    if (!model_check_state(&S->d, &ctx)) {
        S->mode = ModelError;
        return fmi2Error;
    }
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    ENTER("fmi2SetTime", ModelEventMode | ModelContinuousTimeMode)
    REQUIRE_TYPE("fmi2SetTime", fmi2ModelExchange)
    if (!isfinite(time)) return fail(S, "fmi2SetTime: time = %g is not finite", time);
    S->d.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    size_t i;
    ENTER("fmi2SetContinuousStates", ModelContinuousTimeMode)
    REQUIRE_TYPE("fmi2SetContinuousStates", fmi2ModelExchange)
    if (nx != NX) return fail(S, "fmi2SetContinuousStates: nx = %u, expected %d", (unsigned)nx, NX);
    REQUIRE_PTR("fmi2SetContinuousStates", x, nx)
    for (i = 0; i < nx; i++)
        if (!isfinite(x[i]))
            return fail(S, "fmi2SetContinuousStates: state %s = %g is not finite",
                        QC_REAL_INFO[QC_STATE_VR[i]].name, x[i]);
    model_set_state(&S->d, x);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    double s[NX];
    ENTER("fmi2GetDerivatives", MASK_ME_GET)
    REQUIRE_TYPE("fmi2GetDerivatives", fmi2ModelExchange)
    if (nx != NX) return fail(S, "fmi2GetDerivatives: nx = %u, expected %d", (unsigned)nx, NX);
    REQUIRE_PTR("fmi2GetDerivatives", derivatives, nx)
    model_get_state(&S->d, s);
    model_derivatives(&S->d, s, derivatives);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    ENTER("fmi2GetEventIndicators", MASK_ME_GET)
    REQUIRE_TYPE("fmi2GetEventIndicators", fmi2ModelExchange)
    if (ni != NZ) return fail(S, "fmi2GetEventIndicators: ni = %u, expected %d", (unsigned)ni, NZ);
    REQUIRE_PTR("fmi2GetEventIndicators", eventIndicators, ni)
    model_event_indicators(&S->d, eventIndicators);
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    ENTER("fmi2GetContinuousStates", MASK_ME_GET)
    REQUIRE_TYPE("fmi2GetContinuousStates", fmi2ModelExchange)
    if (nx != NX) return fail(S, "fmi2GetContinuousStates: nx = %u, expected %d", (unsigned)nx, NX);
    REQUIRE_PTR("fmi2GetContinuousStates", x, nx)
    model_get_state(&S->d, x);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    size_t i;
    ENTER("fmi2GetNominalsOfContinuousStates", ANY_STATE)
    REQUIRE_TYPE("fmi2GetNominalsOfContinuousStates", fmi2ModelExchange)
    if (nx != NX)
        return fail(S, "fmi2GetNominalsOfContinuousStates: nx = %u, expected %d", (unsigned)nx, NX);
    REQUIRE_PTR("fmi2GetNominalsOfContinuousStates", x_nominal, nx)
    for (i = 0; i < nx; i++) x_nominal[i] = 1.0;
    return fmi2OK;
}

/* ---- Co-Simulation ---------------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    ENTER("fmi2SetRealInputDerivatives", ANY_STATE)
    (void)vr, (void)nvr, (void)order, (void)value;
    return fail(S, "fmi2SetRealInputDerivatives: the FMU cannot interpolate inputs");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    ENTER("fmi2GetRealOutputDerivatives", ANY_STATE)
    (void)vr, (void)nvr, (void)order, (void)value;
    return fail(S, "fmi2GetRealOutputDerivatives: the FMU provides no output derivatives");
}

static fmi2Status too_long(Instance *S, double h, double hs) {
    return fail(S, "fmi2DoStep: communicationStepSize = %.17g s is longer than the largest "
                   "step, %.6g s: one fmi2DoStep takes at most %lld RK4 steps of solver_step "
                   "= %.17g s", h, (double)QC_MAX_STEPS_PER_DOSTEP * hs,
                QC_MAX_STEPS_PER_DOSTEP, hs);
}

/* One RK4 sub-step of length h that ends dn grid points further on, off past the last;
 * then the ground contact and the state checks (0 if the state diverged). */
static int substep(Instance *S, double h, long long dn, double off, const ModelContext *ctx) {
    model_rk4_step(&S->d, h);
    S->d.nsteps += dn;
    S->d.off = off;
    S->d.time = cs_time(&S->d);
    model_update_contact(&S->d, ctx);
    return model_check_state(&S->d, ctx);
}

/* Any positive communication step. Sub-steps break at every point of the grid
 * t0 + n * solver_step and at the communication points: from an offset past a grid point
 * a shorter first sub-step reaches the next grid point, then whole solver steps follow, and
 * a shorter last one ends the step past the grid (the offset is kept, so the time stays
 * t0 + n * solver_step + offset and never drifts). A step that starts and ends on the grid
 * (within the tolerance) is whole solver steps only, so a communication step that is a
 * multiple of solver_step is integrated by exactly the same arithmetic as a run of
 * single-solver-step communication steps. */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    ModelContext ctx;
    double hs, tol, t_end, rel, last;
    long long n_rel, count, k;
    ENTER("fmi2DoStep", ModelStepComplete)
    REQUIRE_TYPE("fmi2DoStep", fmi2CoSimulation)
    (void)noSetFMUStatePriorToCurrentPoint;
    hs = S->d.r[VR_solver_step];
    /* A tolerance far below one RK4 step, above the rounding of t = t0 + k h. */
    tol = 1e-6 * hs + 8.0 * DBL_EPSILON * fabs(t);
    if (!isfinite(t) || !isfinite(h))
        return fail(S, "fmi2DoStep: currentCommunicationPoint = %g, communicationStepSize = %g "
                       "must be finite", t, h);
    if (h <= 0.0)
        return fail(S, "fmi2DoStep: communicationStepSize = %g must be positive", h);
    if (fabs(t - S->d.time) > tol)
        return fail(S, "fmi2DoStep: currentCommunicationPoint = %.17g, expected %.17g", t,
                    S->d.time);
    t_end = t + h;
    /* Bounded work: one call takes at most QC_MAX_STEPS_PER_DOSTEP RK4 steps. This first
     * test, in floating point, keeps the integer arithmetic below in range. */
    rel = (t_end - grid_point(&S->d, S->d.nsteps)) / hs; /* grid points to the end */
    if (!(rel < (double)QC_MAX_STEPS_PER_DOSTEP + 2.0)) return too_long(S, h, hs);
    /* Where the step ends: on grid point nsteps + n_rel (last = 0), or last past it. */
    n_rel = llround(rel);
    if (n_rel >= 1 && fabs(grid_point(&S->d, S->d.nsteps + n_rel) - t_end) <= tol) {
        last = 0.0;
    } else {
        n_rel = (long long)floor(rel);
        if (n_rel < 0) n_rel = 0;
        if (grid_point(&S->d, S->d.nsteps + n_rel + 1) <= t_end) n_rel++;
        if (n_rel > 0 && grid_point(&S->d, S->d.nsteps + n_rel) > t_end) n_rel--;
        last = t_end - grid_point(&S->d, S->d.nsteps + n_rel);
        if (!(last > 0.0)) last = 0.0;
        if (!(last < hs)) last = nextafter(hs, 0.0);
    }
    count = n_rel + (last > 0.0 ? 1 : 0);
    if (count > QC_MAX_STEPS_PER_DOSTEP) return too_long(S, h, hs);
    if (S->stop_time_defined && t_end > S->stop_time + tol)
        return fail(S, "fmi2DoStep: the step to %.17g s passes the stop time %.17g s", t_end,
                    S->stop_time);
    ctx = context(S);
    if (n_rel == 0) {
        /* The step ends before the next grid point. A step that, within the tolerance,
         * does not get past the current time leaves the state as it is. */
        if (last > S->d.off && !substep(S, last - S->d.off, 0, last, &ctx)) goto diverged;
    } else {
        k = 0;
        if (S->d.off > 0.0) { /* to the next grid point */
            if (!substep(S, hs - S->d.off, 1, 0.0, &ctx)) goto diverged;
            k = 1;
        }
        for (; k < n_rel; k++)
            if (!substep(S, hs, 1, 0.0, &ctx)) goto diverged;
        if (last > 0.0 && !substep(S, last, 0, last, &ctx)) goto diverged;
    }
    model_calculate_values(&S->d);
    return fmi2OK;
diverged:
    S->mode = ModelError;
    return fmi2Error;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    ENTER("fmi2CancelStep", ANY_STATE)
    return fail(S, "fmi2CancelStep: steps are synchronous and cannot be cancelled");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    ENTER("fmi2GetStatus", ANY_STATE)
    (void)value;
    return fail(S, "fmi2GetStatus: status kind %d not available (steps are synchronous)",
                (int)s);
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    ENTER("fmi2GetRealStatus", ANY_STATE)
    REQUIRE_PTR("fmi2GetRealStatus", value, 1)
    if (s != fmi2LastSuccessfulTime)
        return fail(S, "fmi2GetRealStatus: status kind %d not available", (int)s);
    *value = S->d.time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    ENTER("fmi2GetIntegerStatus", ANY_STATE)
    (void)value;
    return fail(S, "fmi2GetIntegerStatus: status kind %d not available", (int)s);
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    ENTER("fmi2GetBooleanStatus", ANY_STATE)
    REQUIRE_PTR("fmi2GetBooleanStatus", value, 1)
    if (s != fmi2Terminated)
        return fail(S, "fmi2GetBooleanStatus: status kind %d not available", (int)s);
    *value = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    ENTER("fmi2GetStringStatus", ANY_STATE)
    (void)value;
    return fail(S, "fmi2GetStringStatus: status kind %d not available", (int)s);
}
