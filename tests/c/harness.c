/* harness.c: robustness and leak harness for the Quadrotor FMU (FMI 2.0).
 *
 *     harness <binaries/linux64/Quadrotor.so> [cycles=1000] [doSteps per CS cycle=4]
 *
 * Compiled against the FMU's own sources/ folder (fmi2FunctionTypes.h for the API types,
 * the generated variables.h for the value references VR_<name> and the GUID QC_GUID):
 *
 *     gcc -std=c99 -g -O1 -Wall -I <fmu>/sources -o harness harness.c -ldl -lm
 *
 * The library is loaded with dlopen(). Each cycle instantiates the FMU (Model Exchange
 * every 10th cycle, else Co-Simulation), sets parameters, initializes, steps with
 * changing motor commands, reads every output, gets / sets / serializes / deserializes
 * the FMU state, and then makes a series of bad calls. Every bad call must return
 * fmi2Error (fmi2Instantiate: NULL), must log at least one error message that names the
 * variable (or the function) concerned, and must leave the instance such that fmi2Reset
 * brings it back: after each bad call the instance is reset, initialized and stepped
 * again. Memory comes from calloc/free through counting wrappers, so even without
 * valgrind a leak of FMU-allocated memory is caught: nothing may be live at the end of a
 * cycle.
 *
 * The logger formats nothing from its varargs: it only counts the messages and keeps
 * their text. Diagnostics go to stderr; the only line written to stdout is the final
 * summary ("harness: OK ..." or "harness: FAILED ..."), so the caller can check that the
 * FMU itself writes nothing to stdout. Exit status: 0 when every check passed, 1 when any
 * check failed, 2 for a usage or loading problem.
 */
#define _POSIX_C_SOURCE 200809L

#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h"
#include "variables.h"

#define T_STEP (1.0 / 14.0) /* the paper's sampling period: one communication step */

/* ---- the FMI functions, from dlsym ------------------------------------------------ */

#define FMI2_FUNCTIONS(X)                                                                 \
    X(GetTypesPlatform) X(GetVersion) X(SetDebugLogging) X(Instantiate) X(FreeInstance)   \
    X(SetupExperiment) X(EnterInitializationMode) X(ExitInitializationMode) X(Terminate)  \
    X(Reset) X(GetReal) X(GetInteger) X(GetBoolean) X(GetString) X(SetReal)               \
    X(SetInteger) X(SetBoolean) X(SetString) X(GetFMUstate) X(SetFMUstate)                \
    X(FreeFMUstate) X(SerializedFMUstateSize) X(SerializeFMUstate)                        \
    X(DeSerializeFMUstate) X(GetDirectionalDerivative) X(EnterEventMode)                  \
    X(NewDiscreteStates) X(EnterContinuousTimeMode) X(CompletedIntegratorStep)            \
    X(SetTime) X(SetContinuousStates) X(GetDerivatives) X(GetEventIndicators)             \
    X(GetContinuousStates) X(GetNominalsOfContinuousStates) X(SetRealInputDerivatives)    \
    X(GetRealOutputDerivatives) X(DoStep) X(CancelStep) X(GetStatus) X(GetRealStatus)     \
    X(GetIntegerStatus) X(GetBooleanStatus) X(GetStringStatus)

static struct {
#define X_DECLARE(n) fmi2##n##TYPE *n;
    FMI2_FUNCTIONS(X_DECLARE)
#undef X_DECLARE
} F;

/* ---- bookkeeping ------------------------------------------------------------------ */

static int g_cycle = -1;
static long g_good, g_bad, g_failed;
static long g_live, g_allocs; /* FMU allocations: live now, made in all */
static unsigned char g_reported[16384];

static const char *status_name(fmi2Status s) {
    switch (s) {
    case fmi2OK: return "fmi2OK";
    case fmi2Warning: return "fmi2Warning";
    case fmi2Discard: return "fmi2Discard";
    case fmi2Error: return "fmi2Error";
    case fmi2Fatal: return "fmi2Fatal";
    case fmi2Pending: return "fmi2Pending";
    default: return "(not a status)";
    }
}

static void summary(FILE *out, const char *verdict) {
    fprintf(out,
            "harness: %s: %d cycles, %ld good calls, %ld bad calls rejected, %ld checks "
            "failed, %ld FMU allocations\n",
            verdict, g_cycle + 1, g_good, g_bad, g_failed, g_allocs);
    fflush(out);
}

/* A failed check: counted, and reported once per source line (the harness goes on). */
static void check_failed(int line, const char *fmt, ...) {
    va_list ap;
    g_failed++;
    if (line >= 0 && line < (int)sizeof g_reported) {
        if (g_reported[line]) return;
        g_reported[line] = 1;
    }
    fprintf(stderr, "harness.c:%d: cycle %d: ", line, g_cycle);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fputc('\n', stderr);
}

/* A failed good call: what follows would be meaningless, so stop. */
static void fatal(int line, const char *fmt, ...) {
    va_list ap;
    fprintf(stderr, "harness.c:%d: cycle %d: FATAL: ", line, g_cycle);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fputc('\n', stderr);
    g_failed++;
    summary(stdout, "FAILED");
    exit(1);
}

#define CHECK(cond, ...)                                                                  \
    do {                                                                                  \
        if (!(cond)) check_failed(__LINE__, __VA_ARGS__);                                 \
    } while (0)

/* ---- callbacks -------------------------------------------------------------------- */

typedef struct {
    long total;
    long by_status[fmi2Pending + 1];
    long bad_env;      /* componentEnvironment was not the one given */
    long bad_status;   /* a status outside the enum */
    long bad_category; /* an error message not in category logStatusError */
    long null_text;    /* NULL message, category or instance name */
    long percent;      /* a '%' in a message (the FMU promises to keep them out) */
    char since[4096];  /* the messages since the last log_mark(), one a line */
    size_t since_len;
    char last_instance[64];
} LogState;

static LogState g_log;

/* The logger: formats nothing from its varargs, only counts and keeps the text. */
static void logger(fmi2ComponentEnvironment env, fmi2String instanceName, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    LogState *L = (LogState *)env;
    size_t n;
    if (L != &g_log) {
        g_log.bad_env++;
        L = &g_log;
    }
    L->total++;
    if ((int)status < (int)fmi2OK || (int)status > (int)fmi2Pending)
        L->bad_status++;
    else
        L->by_status[status]++;
    if (!instanceName || !category || !message) {
        L->null_text++;
        return;
    }
    if (status == fmi2Error && strcmp(category, "logStatusError") != 0) L->bad_category++;
    strncpy(L->last_instance, instanceName, sizeof L->last_instance - 1);
    L->last_instance[sizeof L->last_instance - 1] = '\0';
    if (strchr(message, '%')) L->percent++;
    n = strlen(message);
    if (L->since_len + n + 2 < sizeof L->since) {
        memcpy(L->since + L->since_len, message, n);
        L->since_len += n;
        L->since[L->since_len++] = '\n';
        L->since[L->since_len] = '\0';
    }
}

static void log_mark(void) {
    g_log.since_len = 0;
    g_log.since[0] = '\0';
}

static void *alloc_cb(size_t nobj, size_t size) {
    void *p = calloc(nobj, size);
    if (p) {
        g_live++;
        g_allocs++;
    }
    return p;
}

static void free_cb(void *p) {
    if (p) g_live--;
    free(p);
}

static fmi2CallbackFunctions g_cb = {logger, alloc_cb, free_cb, NULL, &g_log};

/* ---- checking calls --------------------------------------------------------------- */

static int is_ident(char ch) {
    return (ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || (ch >= '0' && ch <= '9') ||
           ch == '_';
}

/* Does text hold word, not as part of a longer identifier? */
static int has_word(const char *text, const char *word) {
    size_t n = strlen(word);
    const char *p = text;
    while ((p = strstr(p, word)) != NULL) {
        if ((p == text || !is_ident(p[-1])) && !is_ident(p[n])) return 1;
        p++;
    }
    return 0;
}

typedef struct {
    fmi2Component c;
    char name[40];
    fmi2Type type;
    int ground;       /* starts at rest on the ground (z0 = 0, motors off) */
    int stop_defined; /* fmi2SetupExperiment with a stop time */
    double t0, stop, t, hs, m, hover;
} Inst;

static void ok_result(int line, const char *call, fmi2Status st, long errors_before) {
    g_good++;
    if (st != fmi2OK)
        fatal(line, "%s returned %s, expected fmi2OK; messages: %s", call, status_name(st),
              g_log.since);
    if (g_log.by_status[fmi2Error] != errors_before)
        fatal(line, "%s returned fmi2OK but logged an error: %s", call, g_log.since);
}

/* A bad call: fmi2Error, at least one error message, naming `word` where given, from the
 * instance I (NULL: a call without an instance, which has nothing to log with). */
static void bad_result(int line, const char *call, fmi2Status st, long errors_before,
                       const Inst *I, const char *word) {
    g_bad++;
    if (st != fmi2Error) {
        check_failed(line, "bad call %s returned %s, expected fmi2Error", call,
                     status_name(st));
        return;
    }
    if (!I) return;
    if (g_log.by_status[fmi2Error] == errors_before) {
        check_failed(line, "bad call %s returned fmi2Error but logged no error message", call);
        return;
    }
    if (word && !has_word(g_log.since, word))
        check_failed(line, "bad call %s: the message does not name '%s': %s", call, word,
                     g_log.since);
    if (strcmp(g_log.last_instance, I->name) != 0)
        check_failed(line, "bad call %s: message from instance '%s', expected '%s'", call,
                     g_log.last_instance, I->name);
}

#define OK(call)                                                                          \
    do {                                                                                  \
        long e_ = g_log.by_status[fmi2Error];                                             \
        log_mark();                                                                       \
        ok_result(__LINE__, #call, (call), e_);                                           \
    } while (0)

#define BAD(inst, word, call)                                                             \
    do {                                                                                  \
        long e_ = g_log.by_status[fmi2Error];                                             \
        log_mark();                                                                       \
        bad_result(__LINE__, #call, (call), e_, (inst), (word));                          \
    } while (0)

/* A bad call on I, then fmi2Reset, initialization and a step must work again. */
static void recover(Inst *I);
#define BAD_R(inst, word, call)                                                           \
    do {                                                                                  \
        BAD(inst, word, call);                                                            \
        recover(inst);                                                                    \
    } while (0)

/* ---- good-path helpers ------------------------------------------------------------ */

static double g_start[NR]; /* start values, read from a probe instance */

static const fmi2ValueReference VR_CMD[4] = {VR_w1_cmd, VR_w2_cmd, VR_w3_cmd, VR_w4_cmd};

static double get1(Inst *I, fmi2ValueReference vr) {
    double v = NAN;
    OK(F.GetReal(I->c, &vr, 1, &v));
    return v;
}

static void set1(Inst *I, fmi2ValueReference vr, double v) { OK(F.SetReal(I->c, &vr, 1, &v)); }

static int get_contact(Inst *I) {
    fmi2ValueReference vb = VB_in_contact;
    fmi2Boolean b = 2;
    OK(F.GetBoolean(I->c, &vb, 1, &b));
    CHECK(b == fmi2True || b == fmi2False, "in_contact = %d is not a Boolean", b);
    return b == fmi2True;
}

/* Every Real variable; all must be finite. */
static void get_all(Inst *I, double out[NR]) {
    fmi2ValueReference vr[NR];
    int i;
    for (i = 0; i < NR; i++) {
        vr[i] = (fmi2ValueReference)i;
        out[i] = NAN;
    }
    OK(F.GetReal(I->c, vr, NR, out));
    for (i = 0; i < NR; i++)
        CHECK(isfinite(out[i]), "variable with value reference %d = %g is not finite", i,
              out[i]);
}

static void set_cmds(Inst *I, double w1, double w2, double w3, double w4) {
    const double w[4] = {w1, w2, w3, w4};
    OK(F.SetReal(I->c, VR_CMD, 4, w));
}

/* Motor commands of communication step k: around hover, different for each motor. */
static void cmds_for(Inst *I, int k) {
    const double f = I->ground ? 1.08 : 1.0;
    set_cmds(I, I->hover * (f + 0.01 * sin(k + 0.0)), I->hover * (f + 0.01 * sin(k + 1.0)),
             I->hover * (f + 0.01 * sin(k + 2.0)), I->hover * (f + 0.01 * sin(k + 3.0)));
}

static void set_params(Inst *I) {
    const fmi2ValueReference vr[6] = {VR_m, VR_z0, VR_w_init, VR_solver_step, VR_tau_motor,
                                      VR_psi0};
    const double v[6] = {I->m, I->ground ? 0.0 : 2.0, I->ground ? 0.0 : I->hover, I->hs,
                         0.02, 0.1};
    OK(F.SetReal(I->c, vr, 6, v));
}

static void event_iteration(Inst *I) {
    fmi2EventInfo ei;
    int k = 0;
    do {
        memset(&ei, 0xff, sizeof ei);
        OK(F.NewDiscreteStates(I->c, &ei));
        if (++k > 10) fatal(__LINE__, "fmi2NewDiscreteStates keeps asking for iterations");
    } while (ei.newDiscreteStatesNeeded == fmi2True);
    CHECK(ei.newDiscreteStatesNeeded == fmi2False && ei.terminateSimulation == fmi2False &&
              (ei.nextEventTimeDefined == fmi2False || ei.nextEventTimeDefined == fmi2True),
          "fmi2NewDiscreteStates filled in an odd event info");
}

/* From Instantiated to Step Complete (CS) or Continuous-Time Mode (ME). */
static void initialize(Inst *I) {
    double z;
    OK(F.SetupExperiment(I->c, fmi2True, 1e-6, I->t0, I->stop_defined, I->stop));
    set_params(I);
    OK(F.EnterInitializationMode(I->c));
    if (I->ground)
        set_cmds(I, 0.0, 0.0, 0.0, 0.0);
    else
        set_cmds(I, I->hover, I->hover, I->hover, I->hover);
    OK(F.ExitInitializationMode(I->c));
    I->t = I->t0;
    z = get1(I, VR_z);
    CHECK(z == (I->ground ? 0.0 : 2.0), "after initialization z = %g", z);
    CHECK(get_contact(I) == I->ground, "after initialization in_contact = %d, expected %d",
          !I->ground, I->ground);
    if (I->type == fmi2ModelExchange) {
        event_iteration(I);
        OK(F.EnterContinuousTimeMode(I->c));
    }
}

static void check_time(Inst *I) {
    double t = NAN;
    OK(F.GetRealStatus(I->c, fmi2LastSuccessfulTime, &t));
    CHECK(fabs(t - I->t) < 1e-9, "fmi2LastSuccessfulTime = %.17g, expected %.17g", t, I->t);
}

static void cs_step(Inst *I, double h) {
    OK(F.DoStep(I->c, I->t, h, fmi2False));
    I->t += h;
    check_time(I);
}

/* n explicit Euler steps of Model Exchange with event handling; returns the events. */
static int me_steps(Inst *I, int n, double h) {
    double x[NX], dx[NX], z[NZ], zprev[NZ];
    int k, i, events = 0;
    OK(F.GetEventIndicators(I->c, zprev, NZ));
    for (k = 0; k < n; k++) {
        fmi2Boolean enter = 2, term = 2;
        int crossed = 0;
        OK(F.GetContinuousStates(I->c, x, NX));
        OK(F.GetDerivatives(I->c, dx, NX));
        for (i = 0; i < NX; i++) x[i] += h * dx[i];
        I->t += h;
        OK(F.SetTime(I->c, I->t));
        OK(F.SetContinuousStates(I->c, x, NX));
        OK(F.GetEventIndicators(I->c, z, NZ));
        OK(F.CompletedIntegratorStep(I->c, fmi2True, &enter, &term));
        CHECK(term == fmi2False && (enter == fmi2False || enter == fmi2True),
              "fmi2CompletedIntegratorStep: enterEventMode %d, terminateSimulation %d", enter,
              term);
        for (i = 0; i < NZ; i++) {
            CHECK(isfinite(z[i]), "event indicator %d = %g", i, z[i]);
            if ((zprev[i] > 0.0) != (z[i] > 0.0)) crossed = 1;
        }
        if (crossed || enter == fmi2True) {
            OK(F.EnterEventMode(I->c));
            event_iteration(I);
            OK(F.EnterContinuousTimeMode(I->c));
            OK(F.GetEventIndicators(I->c, z, NZ));
            events++;
        }
        memcpy(zprev, z, sizeof z);
    }
    return events;
}

static void recover(Inst *I) {
    OK(F.Reset(I->c));
    initialize(I);
    if (I->type == fmi2CoSimulation)
        cs_step(I, 2.0 * I->hs);
    else
        me_steps(I, 1, 1e-3);
}

static void name_instance(Inst *I, const char *kind, int cycle) {
    snprintf(I->name, sizeof I->name, "%s-%d", kind, cycle);
}

static void setup_inst(Inst *I, fmi2Type type, int cycle, int logging) {
    I->type = type;
    I->ground = (cycle / 3) % 2 == 0;
    I->t0 = 0.25 * (cycle % 4);
    I->stop_defined = cycle % 4 == 1;
    I->stop = I->t0 + 2.0;
    I->m = 0.45 + 0.05 * (cycle % 4);
    I->hover = sqrt(I->m * g_start[VR_g] / (4.0 * g_start[VR_k]));
    /* the default solver step, or twice it */
    I->hs = cycle % 2 ? g_start[VR_solver_step] : 2.0 * g_start[VR_solver_step];
    I->c = F.Instantiate(I->name, type, QC_GUID, "file:///nonexistent/resources", &g_cb,
                         fmi2False, logging);
    g_good++;
    if (!I->c) fatal(__LINE__, "fmi2Instantiate of %s failed: %s", I->name, g_log.since);
}

/* ---- FMU state -------------------------------------------------------------------- */

static unsigned g_rand = 12345u;
static unsigned char next_byte(void) {
    g_rand = g_rand * 1103515245u + 12345u;
    return (unsigned char)(g_rand >> 16);
}

/* Take one communication step (CS) or a few Euler steps (ME) with fixed commands, and
 * return every variable afterwards. */
static void advance(Inst *I, double out[NR]) {
    set_cmds(I, I->hover * 1.01, I->hover * 0.99, I->hover * 1.02, I->hover * 0.98);
    if (I->type == fmi2CoSimulation)
        cs_step(I, T_STEP);
    else
        me_steps(I, 5, 1e-3);
    get_all(I, out);
}

static void fmu_state_checks(Inst *I) {
    fmi2FMUstate s1 = NULL, s2 = NULL, s3 = NULL;
    double a[NR], b[NR], c[NR], t1 = I->t, t_fmu = NAN;
    size_t n = 0, n2 = 0, i;
    fmi2Byte *bytes, *bytes2, *junk;

    OK(F.GetRealStatus(I->c, fmi2LastSuccessfulTime, &t_fmu));
    OK(F.GetFMUstate(I->c, &s1));
    CHECK(s1 != NULL, "fmi2GetFMUstate gave a NULL state");
    advance(I, a);
    OK(F.SetFMUstate(I->c, s1));
    I->t = t1;
    check_time(I);
    advance(I, b);
    CHECK(memcmp(a, b, sizeof a) == 0, "a step after fmi2SetFMUstate differs from the first");

    OK(F.SerializedFMUstateSize(I->c, s1, &n));
    CHECK(n > 0, "fmi2SerializedFMUstateSize = 0");
    bytes = (fmi2Byte *)malloc(n + 16);
    bytes2 = (fmi2Byte *)malloc(n + 16);
    junk = (fmi2Byte *)malloc(n + 16);
    if (!bytes || !bytes2 || !junk) fatal(__LINE__, "out of memory");
    OK(F.SerializeFMUstate(I->c, s1, bytes, n));
    OK(F.DeSerializeFMUstate(I->c, bytes, n, &s2));
    CHECK(s2 != NULL && s2 != s1, "fmi2DeSerializeFMUstate gave no new state");
    OK(F.SetFMUstate(I->c, s2));
    I->t = t1;
    advance(I, c);
    CHECK(memcmp(a, c, sizeof a) == 0, "a step after deserializing differs from the first");
    /* A round trip gives the same bytes (and, under valgrind, all of them initialized). */
    OK(F.SerializedFMUstateSize(I->c, s2, &n2));
    CHECK(n2 == n, "serialized sizes differ: %u, %u", (unsigned)n, (unsigned)n2);
    OK(F.SerializeFMUstate(I->c, s2, bytes2, n));
    CHECK(memcmp(bytes, bytes2, n) == 0, "serialize(deserialize(bytes)) != bytes");
    /* Overwrite existing states: get into s1, deserialize into s2. */
    OK(F.GetFMUstate(I->c, &s1));
    OK(F.DeSerializeFMUstate(I->c, bytes, n, &s2));

    /* Bad bytes: each must be refused without allocating a state. */
    for (i = 0; i < n + 16; i++) junk[i] = (fmi2Byte)next_byte();
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, junk, n, &s3));
    memset(junk, 0, n + 16);
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, junk, n, &s3));
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, bytes, n - 1, &s3));
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, bytes, 0, &s3));
    memcpy(junk, bytes, n);
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, junk, n + 16, &s3));
    junk[0] ^= 0x5a; /* a corrupted header */
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, junk, n, &s3));
    CHECK(s3 == NULL, "a refused fmi2DeSerializeFMUstate still made a state");
    /* Co-Simulation: a state whose time no longer agrees with its start time and step
     * count (found in the bytes by its value) is refused by both ways in. */
    if (I->type == fmi2CoSimulation) {
        size_t at = 0, matches = 0;
        const double moved = t_fmu + 1.0;
        for (i = 0; i + sizeof t_fmu <= n; i++)
            if (memcmp(bytes + i, &t_fmu, sizeof t_fmu) == 0) matches++, at = i;
        CHECK(matches == 1, "the time %.17g occurs %u times in the state", t_fmu,
              (unsigned)matches);
        if (matches == 1) {
            memcpy(junk, bytes, n);
            memcpy(junk + at, &moved, sizeof moved);
            BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, junk, n, &s3));
            CHECK(s3 == NULL, "a refused fmi2DeSerializeFMUstate still made a state");
            BAD_R(I, "fmi2SetFMUstate", F.SetFMUstate(I->c, (fmi2FMUstate)junk));
        }
    }
    for (i = 0; i < n + 16; i++) junk[i] = (fmi2Byte)next_byte();
    BAD_R(I, "fmi2SetFMUstate", F.SetFMUstate(I->c, (fmi2FMUstate)junk));
    s3 = (fmi2FMUstate)junk; /* not a state of the FMU: must not be overwritten */
    BAD_R(I, "fmi2GetFMUstate", F.GetFMUstate(I->c, &s3));
    CHECK(s3 == (fmi2FMUstate)junk, "fmi2GetFMUstate replaced a foreign state pointer");
    s3 = NULL;
    BAD_R(I, "fmi2SerializeFMUstate", F.SerializeFMUstate(I->c, s1, bytes2, n - 1));
    /* NULL pointers */
    BAD_R(I, "fmi2GetFMUstate", F.GetFMUstate(I->c, NULL));
    BAD_R(I, "fmi2SetFMUstate", F.SetFMUstate(I->c, NULL));
    BAD_R(I, "fmi2SerializedFMUstateSize", F.SerializedFMUstateSize(I->c, s1, NULL));
    BAD_R(I, "fmi2SerializeFMUstate", F.SerializeFMUstate(I->c, NULL, bytes2, n));
    BAD_R(I, "fmi2SerializeFMUstate", F.SerializeFMUstate(I->c, s1, NULL, n));
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, NULL, n, &s3));
    BAD_R(I, "fmi2DeSerializeFMUstate", F.DeSerializeFMUstate(I->c, bytes, n, NULL));
    CHECK(s3 == NULL, "a refused fmi2DeSerializeFMUstate still made a state");

    /* After a reset, and after an error, fmi2SetFMUstate brings back the saved state. */
    OK(F.SetFMUstate(I->c, s2));
    I->t = t1;
    advance(I, b);
    CHECK(memcmp(a, b, sizeof a) == 0, "a step after reset + fmi2SetFMUstate differs");
    {
        const fmi2ValueReference vr = VR_w1_cmd;
        const double nan = NAN;
        BAD(I, "w1_cmd", F.SetReal(I->c, &vr, 1, &nan));
    }
    OK(F.SetFMUstate(I->c, s2));
    I->t = t1;
    advance(I, b);
    CHECK(memcmp(a, b, sizeof a) == 0, "a step after error + fmi2SetFMUstate differs");

    OK(F.FreeFMUstate(I->c, &s1));
    OK(F.FreeFMUstate(I->c, &s2));
    CHECK(s1 == NULL && s2 == NULL, "fmi2FreeFMUstate did not clear the pointer");
    OK(F.FreeFMUstate(I->c, &s1)); /* freeing NULL is allowed */
    free(bytes);
    free(bytes2);
    free(junk);
}

/* ---- bad calls -------------------------------------------------------------------- */

/* Instantiated: after fmi2Reset, before fmi2EnterInitializationMode. */
static void bad_instantiated(Inst *I) {
    const fmi2ValueReference vm = VR_m, vz0 = VR_z0, vphi0 = VR_phi0, vh = VR_solver_step,
                             vw1 = VR_w1_cmd, vfz = VR_F_ext_z, vx = VR_x;
    const double lo = 1e-4, hi = 2e3, neg = -1.0, two = 2.0, zero = 0.0, nan = NAN,
                 inf = HUGE_VAL, one = 1.0;
    double v[NR];
    fmi2ValueReference all[NR];
    int i;
    for (i = 0; i < NR; i++) {
        all[i] = (fmi2ValueReference)i;
        v[i] = 0.0;
    }

#define IN_INSTANTIATED(word, call)                                                       \
    do {                                                                                  \
        OK(F.Reset(I->c));                                                                \
        BAD_R(I, word, call);                                                             \
    } while (0)
    IN_INSTANTIATED("m", F.SetReal(I->c, &vm, 1, &lo));    /* below min */
    IN_INSTANTIATED("m", F.SetReal(I->c, &vm, 1, &hi));    /* above max */
    IN_INSTANTIATED("m", F.SetReal(I->c, &vm, 1, &nan));
    IN_INSTANTIATED("z0", F.SetReal(I->c, &vz0, 1, &neg)); /* below min 0 */
    IN_INSTANTIATED("phi0", F.SetReal(I->c, &vphi0, 1, &two));
    IN_INSTANTIATED("solver_step", F.SetReal(I->c, &vh, 1, &zero));
    IN_INSTANTIATED("w1_cmd", F.SetReal(I->c, &vw1, 1, &nan));
    IN_INSTANTIATED("F_ext_z", F.SetReal(I->c, &vfz, 1, &inf));
    IN_INSTANTIATED("x", F.SetReal(I->c, &vx, 1, &one)); /* an output */
    IN_INSTANTIATED("fmi2GetReal", F.GetReal(I->c, all, NR, v));
    IN_INSTANTIATED("fmi2ExitInitializationMode", F.ExitInitializationMode(I->c));
    IN_INSTANTIATED("fmi2Terminate", F.Terminate(I->c));
    IN_INSTANTIATED("startTime", F.SetupExperiment(I->c, fmi2False, 0.0, NAN, fmi2False, 0.0));
    IN_INSTANTIATED("stopTime", F.SetupExperiment(I->c, fmi2False, 0.0, 1.0, fmi2True, 0.5));
    if (I->type == fmi2CoSimulation) {
        IN_INSTANTIATED("fmi2DoStep", F.DoStep(I->c, 0.0, T_STEP, fmi2False));
    } else {
        double x[NX];
        IN_INSTANTIATED("fmi2SetTime", F.SetTime(I->c, 0.0));
        IN_INSTANTIATED("fmi2GetDerivatives", F.GetDerivatives(I->c, x, NX));
        IN_INSTANTIATED("fmi2EnterContinuousTimeMode", F.EnterContinuousTimeMode(I->c));
    }
#undef IN_INSTANTIATED

    /* The parameters' check at the end of initialization: w_min > w_max. */
    OK(F.Reset(I->c));
    set1(I, VR_w_min, 900.0);
    set1(I, VR_w_max, 100.0);
    OK(F.EnterInitializationMode(I->c));
    BAD_R(I, "w_min", F.ExitInitializationMode(I->c));

    /* Initialization Mode */
#define IN_INIT(word, call)                                                               \
    do {                                                                                  \
        OK(F.Reset(I->c));                                                                \
        OK(F.EnterInitializationMode(I->c));                                              \
        BAD_R(I, word, call);                                                             \
    } while (0)
    {
        const fmi2ValueReference vw2 = VR_w2_cmd;
        IN_INIT("w2_cmd", F.SetReal(I->c, &vw2, 1, &inf));
        IN_INIT("m", F.SetReal(I->c, &vm, 1, &lo));
        IN_INIT("fmi2EnterInitializationMode", F.EnterInitializationMode(I->c));
        IN_INIT("fmi2SetupExperiment",
                F.SetupExperiment(I->c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
        if (I->type == fmi2CoSimulation)
            IN_INIT("fmi2DoStep", F.DoStep(I->c, 0.0, T_STEP, fmi2False));
        else
            IN_INIT("fmi2SetContinuousStates", F.SetContinuousStates(I->c, v, NX));
    }
#undef IN_INIT
}

/* Calls that are bad in Step Complete / Continuous-Time Mode, for both kinds. */
static void bad_running_common(Inst *I) {
    const fmi2ValueReference vw1 = VR_w1_cmd, vw2 = VR_w2_cmd, vw3 = VR_w3_cmd,
                             vfx = VR_F_ext_x, vm = VR_m, vh = VR_solver_step,
                             vtau = VR_tau_motor, vx = VR_x, vaz = VR_az, vderp = VR_der_p,
                             unknown = 1234567u, vb_unknown = 5u, vb = VB_in_contact;
    const double nan = NAN, inf = HUGE_VAL, ninf = -HUGE_VAL, one = 1.0, w = 500.0;
    double v[4] = {0.0, 0.0, 0.0, 0.0}, before, after;
    fmi2Boolean b = fmi2True;
    fmi2Integer iv = 0;
    fmi2String sv = "x";
    const char *cats[1] = {"logNoSuchCategory"};

    /* NaN and Inf inputs; a rejected call changes nothing. */
    set1(I, VR_w1_cmd, I->hover);
    BAD(I, "w1_cmd", F.SetReal(I->c, &vw1, 1, &nan));
    CHECK(get1(I, VR_w1_cmd) == I->hover, "a rejected fmi2SetReal changed w1_cmd");
    recover(I);
    BAD_R(I, "w2_cmd", F.SetReal(I->c, &vw2, 1, &inf));
    BAD_R(I, "w3_cmd", F.SetReal(I->c, &vw3, 1, &ninf));
    BAD_R(I, "F_ext_x", F.SetReal(I->c, &vfx, 1, &nan));
    {
        const fmi2ValueReference vr2[2] = {VR_w1_cmd, VR_w4_cmd};
        const double v2[2] = {w, NAN};
        before = get1(I, VR_w1_cmd);
        BAD(I, "w4_cmd", F.SetReal(I->c, vr2, 2, v2));
        after = get1(I, VR_w1_cmd);
        CHECK(after == before, "a rejected fmi2SetReal of two values set the first");
        recover(I);
    }
    /* parameters after initialization, outputs, locals, unknown references */
    BAD_R(I, "m", F.SetReal(I->c, &vm, 1, &one));
    BAD_R(I, "solver_step", F.SetReal(I->c, &vh, 1, &one));
    BAD_R(I, "tau_motor", F.SetReal(I->c, &vtau, 1, &one));
    BAD_R(I, "x", F.SetReal(I->c, &vx, 1, &one));
    BAD_R(I, "az", F.SetReal(I->c, &vaz, 1, &one));
    BAD_R(I, "der(p)", F.SetReal(I->c, &vderp, 1, &one));
    BAD_R(I, "1234567", F.SetReal(I->c, &unknown, 1, &one));
    BAD_R(I, "1234567", F.GetReal(I->c, &unknown, 1, v));
    {
        const fmi2ValueReference past = NR, pastb = NB; /* one past the last */
        BAD_R(I, NULL, F.SetReal(I->c, &past, 1, &one));
        BAD_R(I, NULL, F.GetReal(I->c, &past, 1, v));
        BAD_R(I, NULL, F.GetBoolean(I->c, &pastb, 1, &b));
    }
    BAD_R(I, "5", F.GetBoolean(I->c, &vb_unknown, 1, &b));
    BAD_R(I, "in_contact", F.SetBoolean(I->c, &vb, 1, &b));
    BAD_R(I, "fmi2GetInteger", F.GetInteger(I->c, &vw1, 1, &iv));
    BAD_R(I, "fmi2SetInteger", F.SetInteger(I->c, &vw1, 1, &iv));
    BAD_R(I, "fmi2GetString", F.GetString(I->c, &vw1, 1, &sv));
    BAD_R(I, "fmi2SetString", F.SetString(I->c, &vw1, 1, &sv));
    BAD_R(I, "logNoSuchCategory", F.SetDebugLogging(I->c, fmi2True, 1, cats));
    /* NULL where the API takes arrays (zero-length calls with NULL are fine) */
    OK(F.GetReal(I->c, NULL, 0, NULL));
    OK(F.SetReal(I->c, NULL, 0, NULL));
    OK(F.GetBoolean(I->c, NULL, 0, NULL));
    BAD_R(I, "fmi2GetReal", F.GetReal(I->c, NULL, 1, v));
    BAD_R(I, "fmi2GetReal", F.GetReal(I->c, &vw1, 1, NULL));
    BAD_R(I, "fmi2SetReal", F.SetReal(I->c, NULL, 1, v));
    BAD_R(I, "fmi2SetReal", F.SetReal(I->c, &vw1, 1, NULL));
    BAD_R(I, "fmi2GetBoolean", F.GetBoolean(I->c, NULL, 1, &b));
    BAD_R(I, "fmi2GetBoolean", F.GetBoolean(I->c, &vb, 1, NULL));
    BAD_R(I, "fmi2SetBoolean", F.SetBoolean(I->c, NULL, 1, &b));
    BAD_R(I, "fmi2GetInteger", F.GetInteger(I->c, NULL, 1, NULL));
    BAD_R(I, "fmi2SetDebugLogging", F.SetDebugLogging(I->c, fmi2True, 1, NULL));
    BAD_R(I, "fmi2GetRealStatus", F.GetRealStatus(I->c, fmi2LastSuccessfulTime, NULL));
    BAD_R(I, "fmi2GetBooleanStatus", F.GetBooleanStatus(I->c, fmi2Terminated, NULL));
    BAD_R(I, "fmi2SetupExperiment",
          F.SetupExperiment(I->c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
    BAD_R(I, "fmi2EnterInitializationMode", F.EnterInitializationMode(I->c));
}

static void bad_cs(Inst *I) {
    double x[NX], z[NZ];
    fmi2EventInfo ei;
    fmi2Boolean e1, e2;
    const double hs = I->hs;

    bad_running_common(I);

    /* fmi2DoStep: any positive step is taken, multiple of solver_step or not */
    cs_step(I, 1.5 * hs);
    cs_step(I, 0.4 * hs);
    cs_step(I, T_STEP + 0.3 * hs);
    cs_step(I, 1e-3);
    /* step sizes, communication points */
    BAD_R(I, "communicationStepSize", F.DoStep(I->c, I->t, -T_STEP, fmi2False));
    BAD_R(I, "communicationStepSize", F.DoStep(I->c, I->t, 0.0, fmi2False));
    BAD_R(I, "communicationStepSize", F.DoStep(I->c, I->t, NAN, fmi2False));
    BAD_R(I, "communicationStepSize", F.DoStep(I->c, I->t, HUGE_VAL, fmi2False));
    BAD_R(I, "communicationStepSize", F.DoStep(I->c, I->t, 1e300, fmi2False));
    BAD_R(I, "communicationStepSize", F.DoStep(I->c, I->t, 1e20, fmi2False));
    BAD_R(I, "communicationStepSize", F.DoStep(I->c, I->t, 1e4, fmi2False)); /* too long */
    BAD_R(I, "currentCommunicationPoint", F.DoStep(I->c, I->t + T_STEP, T_STEP, fmi2False));
    BAD_R(I, "currentCommunicationPoint", F.DoStep(I->c, I->t - hs, T_STEP, fmi2False));
    BAD_R(I, "currentCommunicationPoint", F.DoStep(I->c, I->t + 0.5 * hs, T_STEP, fmi2False));
    BAD_R(I, "currentCommunicationPoint", F.DoStep(I->c, NAN, T_STEP, fmi2False));
    if (I->stop_defined)
        BAD_R(I, "fmi2DoStep", F.DoStep(I->c, I->t, 2.0, fmi2False)); /* past stop time */

    /* Model Exchange functions on a Co-Simulation instance */
    BAD_R(I, "fmi2SetTime", F.SetTime(I->c, I->t));
    BAD_R(I, "fmi2SetContinuousStates", F.SetContinuousStates(I->c, x, NX));
    BAD_R(I, "fmi2GetDerivatives", F.GetDerivatives(I->c, x, NX));
    BAD_R(I, "fmi2GetEventIndicators", F.GetEventIndicators(I->c, z, NZ));
    BAD_R(I, "fmi2GetContinuousStates", F.GetContinuousStates(I->c, x, NX));
    BAD_R(I, "fmi2GetNominalsOfContinuousStates",
          F.GetNominalsOfContinuousStates(I->c, x, NX));
    BAD_R(I, "fmi2EnterEventMode", F.EnterEventMode(I->c));
    BAD_R(I, "fmi2NewDiscreteStates", F.NewDiscreteStates(I->c, &ei));
    BAD_R(I, "fmi2EnterContinuousTimeMode", F.EnterContinuousTimeMode(I->c));
    BAD_R(I, "fmi2CompletedIntegratorStep",
          F.CompletedIntegratorStep(I->c, fmi2True, &e1, &e2));

    /* after fmi2Terminate */
    OK(F.Terminate(I->c));
    BAD_R(I, "fmi2DoStep", F.DoStep(I->c, I->t, T_STEP, fmi2False));
    OK(F.Terminate(I->c));
    {
        const fmi2ValueReference vw1 = VR_w1_cmd;
        const double w = 100.0;
        BAD_R(I, "fmi2SetReal", F.SetReal(I->c, &vw1, 1, &w));
    }
}

static void bad_me(Inst *I) {
    double x[NX], dx[NX], z[NZ + 1];
    fmi2Boolean e1, e2;
    fmi2EventInfo ei;

    bad_running_common(I);

    BAD_R(I, "fmi2DoStep", F.DoStep(I->c, I->t, T_STEP, fmi2False));
    OK(F.GetContinuousStates(I->c, x, NX));
    x[2] = NAN;
    BAD_R(I, "z", F.SetContinuousStates(I->c, x, NX));
    OK(F.GetContinuousStates(I->c, x, NX));
    x[12] = HUGE_VAL;
    BAD_R(I, "w1", F.SetContinuousStates(I->c, x, NX));
    OK(F.GetContinuousStates(I->c, x, NX));
    BAD_R(I, "fmi2SetContinuousStates", F.SetContinuousStates(I->c, x, NX - 1));
    BAD_R(I, "fmi2SetContinuousStates", F.SetContinuousStates(I->c, NULL, NX));
    BAD_R(I, "fmi2GetDerivatives", F.GetDerivatives(I->c, NULL, NX));
    BAD_R(I, "fmi2GetDerivatives", F.GetDerivatives(I->c, dx, NX + 1));
    BAD_R(I, "fmi2GetEventIndicators", F.GetEventIndicators(I->c, NULL, NZ));
    BAD_R(I, "fmi2GetEventIndicators", F.GetEventIndicators(I->c, z, NZ + 1));
    BAD_R(I, "fmi2GetContinuousStates", F.GetContinuousStates(I->c, NULL, NX));
    BAD_R(I, "fmi2GetContinuousStates", F.GetContinuousStates(I->c, x, 0));
    BAD_R(I, "fmi2GetNominalsOfContinuousStates",
          F.GetNominalsOfContinuousStates(I->c, NULL, NX));
    BAD_R(I, "fmi2CompletedIntegratorStep",
          F.CompletedIntegratorStep(I->c, fmi2True, NULL, &e2));
    BAD_R(I, "fmi2CompletedIntegratorStep",
          F.CompletedIntegratorStep(I->c, fmi2True, &e1, NULL));
    BAD_R(I, "time", F.SetTime(I->c, NAN));
    BAD_R(I, "time", F.SetTime(I->c, -HUGE_VAL));
    BAD_R(I, "fmi2NewDiscreteStates", F.NewDiscreteStates(I->c, &ei)); /* not in CT mode */
    BAD_R(I, "fmi2EnterContinuousTimeMode", F.EnterContinuousTimeMode(I->c));
    /* Event Mode */
    OK(F.EnterEventMode(I->c));
    BAD_R(I, "fmi2NewDiscreteStates", F.NewDiscreteStates(I->c, NULL));
    OK(F.EnterEventMode(I->c));
    BAD_R(I, "fmi2SetContinuousStates", F.SetContinuousStates(I->c, x, NX));
    OK(F.EnterEventMode(I->c));
    BAD_R(I, "fmi2CompletedIntegratorStep",
          F.CompletedIntegratorStep(I->c, fmi2True, &e1, &e2));
}

/* Calls without a usable instance. */
static void bad_without_instance(int cycle) {
    fmi2CallbackFunctions cb;
    fmi2Component c;
    long e0, live = g_live;
    fmi2FMUstate s = NULL;
    const fmi2ValueReference vr = VR_w1_cmd;
    const double v = 1.0;
    double out = 0.0;
    static const char *const wrong = "{00000000-0000-0000-0000-000000000000}";

#define BAD_INSTANTIATE(word, call)                                                       \
    do {                                                                                  \
        e0 = g_log.by_status[fmi2Error];                                                  \
        log_mark();                                                                       \
        g_bad++;                                                                          \
        c = (call);                                                                       \
        if (c) {                                                                          \
            check_failed(__LINE__, "bad call %s returned an instance, expected NULL", #call); \
            F.FreeInstance(c);                                                            \
        } else if (g_log.by_status[fmi2Error] == e0) {                                    \
            check_failed(__LINE__, "bad call %s logged no error message", #call);          \
        } else if ((word) && !strstr(g_log.since, (word))) {                              \
            check_failed(__LINE__, "bad call %s: the message does not name '%s': %s",       \
                         #call, (const char *)(word), g_log.since);                       \
        }                                                                                 \
    } while (0)
    BAD_INSTANTIATE(wrong, F.Instantiate("q", fmi2CoSimulation, wrong, NULL, &g_cb, 0, 0));
    BAD_INSTANTIATE(wrong, F.Instantiate("q", fmi2ModelExchange, wrong, NULL, &g_cb, 0, 1));
    BAD_INSTANTIATE("GUID", F.Instantiate("q", fmi2CoSimulation, NULL, NULL, &g_cb, 0, 0));
    BAD_INSTANTIATE("GUID", F.Instantiate("q", fmi2CoSimulation, "", NULL, &g_cb, 0, 0));
    BAD_INSTANTIATE("name", F.Instantiate(NULL, fmi2CoSimulation, QC_GUID, NULL, &g_cb, 0, 0));
    BAD_INSTANTIATE("name", F.Instantiate("", fmi2CoSimulation, QC_GUID, NULL, &g_cb, 0, 0));
    BAD_INSTANTIATE("type 7", F.Instantiate("q", (fmi2Type)7, QC_GUID, NULL, &g_cb, 0, 0));
#undef BAD_INSTANTIATE
    /* No callbacks to log with: only NULL is required. */
    g_bad += 3;
    CHECK(!F.Instantiate("q", fmi2CoSimulation, QC_GUID, NULL, NULL, 0, 0),
          "fmi2Instantiate without callbacks returned an instance");
    cb = g_cb;
    cb.allocateMemory = NULL;
    CHECK(!F.Instantiate("q", fmi2CoSimulation, QC_GUID, NULL, &cb, 0, 0),
          "fmi2Instantiate without allocateMemory returned an instance");
    cb = g_cb;
    cb.freeMemory = NULL;
    CHECK(!F.Instantiate("q", fmi2CoSimulation, QC_GUID, NULL, &cb, 0, 0),
          "fmi2Instantiate without freeMemory returned an instance");
    CHECK(g_live == live, "a refused fmi2Instantiate leaked %ld allocations", g_live - live);

    /* NULL instance */
    BAD(NULL, NULL, F.DoStep(NULL, 0.0, T_STEP, fmi2False));
    BAD(NULL, NULL, F.SetReal(NULL, &vr, 1, &v));
    BAD(NULL, NULL, F.GetReal(NULL, &vr, 1, &out));
    BAD(NULL, NULL, F.Reset(NULL));
    BAD(NULL, NULL, F.Terminate(NULL));
    BAD(NULL, NULL, F.EnterInitializationMode(NULL));
    BAD(NULL, NULL, F.GetFMUstate(NULL, &s));
    BAD(NULL, NULL, F.SetTime(NULL, 0.0));
    F.FreeInstance(NULL);
    (void)cycle;
}

/* An instance without a logger: errors must still be errors, and nothing crashes. */
static void quiet_instance(int cycle) {
    fmi2CallbackFunctions cb = g_cb;
    Inst I;
    const fmi2ValueReference vr = VR_w1_cmd;
    const double nan = NAN;
    fmi2Component c;
    memset(&I, 0, sizeof I);
    cb.logger = NULL;
    c = F.Instantiate("quiet", fmi2CoSimulation, QC_GUID, NULL, &cb, fmi2False, fmi2True);
    if (!c) fatal(__LINE__, "fmi2Instantiate without a logger failed");
    BAD(NULL, NULL, F.SetReal(c, &vr, 1, &nan));
    BAD(NULL, NULL, F.DoStep(c, 0.0, T_STEP, fmi2False));
    OK(F.Reset(c));
    F.FreeInstance(c);
    CHECK(!F.Instantiate("q", fmi2CoSimulation, "{bad}", NULL, &cb, 0, 0),
          "fmi2Instantiate with a wrong GUID returned an instance");
    (void)cycle;
}

/* ---- cycles ----------------------------------------------------------------------- */

/* fmi2Reset brings back the start values, not the ones set before. */
static void reset_defaults_check(Inst *I) {
    double m, z0;
    set1(I, VR_m, 3.0);
    set1(I, VR_z0, 7.0);
    OK(F.Reset(I->c));
    OK(F.EnterInitializationMode(I->c));
    m = get1(I, VR_m);
    z0 = get1(I, VR_z0);
    CHECK(m == g_start[VR_m] && z0 == g_start[VR_z0],
          "after fmi2Reset m = %g, z0 = %g, not the start values %g, %g", m, z0,
          g_start[VR_m], g_start[VR_z0]);
    OK(F.Reset(I->c));
}

static void cs_cycle(int cycle, int nsteps) {
    Inst I;
    double out[NR];
    int k;
    static const char *const cats[3] = {"logEvents", "logStatusWarning", "logStatusError"};

    memset(&I, 0, sizeof I);
    name_instance(&I, "cs", cycle);
    setup_inst(&I, fmi2CoSimulation, cycle, cycle % 2);
    OK(F.SetDebugLogging(I.c, cycle % 4 == 0, 3, cats));
    reset_defaults_check(&I);
    initialize(&I);
    for (k = 0; k < nsteps; k++) {
        cmds_for(&I, k);
        cs_step(&I, T_STEP);
    }
    /* Steps off the solver grid: an integer-nanosecond 1/14 s (as libcosim steps), and in
     * every other cycle a step that leaves the FMU between two grid points for the state
     * checks below. */
    cs_step(&I, 71428571e-9);
    cs_step(&I, 71428571e-9);
    if (cycle % 2 == 0) cs_step(&I, 0.37 * I.hs);
    get_all(&I, out);
    if (I.ground)
        CHECK(!get_contact(&I) && out[VR_z] > 0.0,
              "did not lift off: in_contact %d, z = %g", get_contact(&I), out[VR_z]);
    else
        CHECK(!get_contact(&I) && fabs(out[VR_z] - 2.0) < 1.0,
              "hover went astray: in_contact %d, z = %g", get_contact(&I), out[VR_z]);
    CHECK(fabs(out[VR_u] - 4.0 * g_start[VR_k] * out[VR_w1] * out[VR_w1]) <
                  0.1 * out[VR_u] + 1e-9,
          "thrust u = %g does not follow the motor speeds", out[VR_u]);

    fmu_state_checks(&I);
    bad_cs(&I);
    bad_instantiated(&I);

    /* Free in different states: Step Complete, Terminated, Error. */
    switch (cycle % 3) {
    case 0: break;
    case 1:
        OK(F.Terminate(I.c));
        get_all(&I, out);
        break;
    default: {
        const double bad = -1.0;
        const fmi2ValueReference vr = VR_m;
        BAD(&I, "m", F.SetReal(I.c, &vr, 1, &bad));
        break;
    }
    }
    F.FreeInstance(I.c);
}

static void me_cycle(int cycle) {
    Inst I, other;
    double out[NR], o1[NR], o2[NR], x[NX], z[NZ];
    int events;

    /* A Co-Simulation instance alive at the same time must not be disturbed. */
    memset(&other, 0, sizeof other);
    name_instance(&other, "cs-other", cycle);
    setup_inst(&other, fmi2CoSimulation, cycle + 1, 0);
    initialize(&other);
    cs_step(&other, T_STEP);
    get_all(&other, o1);

    memset(&I, 0, sizeof I);
    name_instance(&I, "me", cycle);
    setup_inst(&I, fmi2ModelExchange, cycle, 1);
    I.ground = (cycle / 10) % 2 == 0;
    reset_defaults_check(&I);
    initialize(&I);
    if (I.ground) {
        OK(F.GetEventIndicators(I.c, z, NZ));
        CHECK(z[1] < 0.0, "on the ground with motors off, event indicator 1 = %g", z[1]);
        set_cmds(&I, 1.2 * I.hover, 1.2 * I.hover, 1.2 * I.hover, 1.2 * I.hover);
        events = me_steps(&I, 100, 1e-3);
        CHECK(events >= 1 && !get_contact(&I), "no lift-off: %d events, in_contact %d",
              events, get_contact(&I));
    } else {
        me_steps(&I, 50, 1e-3);
        CHECK(!get_contact(&I) && fabs(get1(&I, VR_z) - 2.0) < 0.1, "hover went astray");
    }
    get_all(&I, out);
    OK(F.GetNominalsOfContinuousStates(I.c, x, NX));
    OK(F.GetContinuousStates(I.c, x, NX));
    CHECK(x[2] == out[VR_z], "state z = %g, output z = %g", x[2], out[VR_z]);

    fmu_state_checks(&I);
    bad_me(&I);
    bad_instantiated(&I);
    OK(F.Terminate(I.c));
    OK(F.GetDerivatives(I.c, x, NX));
    F.FreeInstance(I.c);

    get_all(&other, o2);
    CHECK(memcmp(o1, o2, sizeof o1) == 0, "the ME instance changed a CS instance's values");
    F.FreeInstance(other.c);
}

/* Start values of every variable, from a probe instance in Initialization Mode. */
static void read_start_values(void) {
    Inst I;
    fmi2ValueReference vr[NR];
    int i;
    memset(&I, 0, sizeof I);
    strcpy(I.name, "probe");
    I.c = F.Instantiate(I.name, fmi2CoSimulation, QC_GUID, NULL, &g_cb, fmi2False, fmi2False);
    if (!I.c) fatal(__LINE__, "fmi2Instantiate with the right GUID %s failed", QC_GUID);
    for (i = 0; i < NR; i++) vr[i] = (fmi2ValueReference)i;
    OK(F.EnterInitializationMode(I.c));
    OK(F.GetReal(I.c, vr, NR, g_start));
    F.FreeInstance(I.c);
    if (!(g_start[VR_k] > 0.0 && g_start[VR_g] > 0.0 && g_start[VR_solver_step] > 0.0 &&
          fabs(T_STEP / g_start[VR_solver_step] - round(T_STEP / g_start[VR_solver_step])) <
              1e-9))
        fatal(__LINE__, "unexpected start values: k %g, g %g, solver_step %g", g_start[VR_k],
              g_start[VR_g], g_start[VR_solver_step]);
}

int main(int argc, char **argv) {
    void *lib;
    int cycles = 1000, nsteps = 4, cycle, ok = 1;
    char *end;

    if (argc < 2 || argc > 4) {
        fprintf(stderr, "usage: %s <Quadrotor.so> [cycles=1000] [doSteps per cycle=4]\n",
                argv[0]);
        return 2;
    }
    if (argc > 2) {
        cycles = (int)strtol(argv[2], &end, 10);
        if (*end || cycles < 1) {
            fprintf(stderr, "harness: bad cycle count '%s'\n", argv[2]);
            return 2;
        }
    }
    if (argc > 3) {
        nsteps = (int)strtol(argv[3], &end, 10);
        if (*end || nsteps < 1) {
            fprintf(stderr, "harness: bad step count '%s'\n", argv[3]);
            return 2;
        }
    }
    lib = dlopen(argv[1], RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "harness: dlopen: %s\n", dlerror());
        return 2;
    }
#define X_LOAD(n)                                                                         \
    F.n = (fmi2##n##TYPE *)dlsym(lib, "fmi2" #n);                                         \
    if (!F.n) {                                                                           \
        fprintf(stderr, "harness: %s does not export fmi2%s\n", argv[1], #n);             \
        ok = 0;                                                                           \
    }
    FMI2_FUNCTIONS(X_LOAD)
#undef X_LOAD
    if (!ok) return 2;
    if (strcmp(F.GetVersion(), "2.0") != 0 || strcmp(F.GetTypesPlatform(), "default") != 0) {
        fprintf(stderr, "harness: version '%s', types platform '%s'\n", F.GetVersion(),
                F.GetTypesPlatform());
        return 2;
    }

    read_start_values();
    for (cycle = 0; cycle < cycles; cycle++) {
        g_cycle = cycle;
        if (cycle % 10 == 9)
            me_cycle(cycle);
        else
            cs_cycle(cycle, nsteps);
        bad_without_instance(cycle);
        quiet_instance(cycle);
        CHECK(g_live == 0, "%ld FMU allocations live at the end of the cycle", g_live);
        g_live = 0;
    }
    g_cycle = cycles - 1;

    CHECK(g_log.bad_env == 0, "%ld messages with a wrong componentEnvironment", g_log.bad_env);
    CHECK(g_log.bad_status == 0, "%ld messages with an invalid status", g_log.bad_status);
    CHECK(g_log.bad_category == 0, "%ld error messages outside logStatusError",
          g_log.bad_category);
    CHECK(g_log.null_text == 0, "%ld messages with a NULL text", g_log.null_text);
    CHECK(g_log.percent == 0, "%ld messages with a '%%'", g_log.percent);
    dlclose(lib);
    summary(stdout, g_failed ? "FAILED" : "OK");
    return g_failed ? 1 : 0;
}
