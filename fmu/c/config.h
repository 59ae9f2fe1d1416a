/* config.h: what the FMI layer (fmi2Functions.c) and the physics (model.c) share.
 *
 * The value references and the variable table come from variables.h, which the
 * build writes from fmu/variables.py together with modelDescription.xml, so the two
 * cannot disagree.
 */
#ifndef QUADROTOR_CONFIG_H
#define QUADROTOR_CONFIG_H

#include "fmi2Functions.h"
#include "variables.h"

#define MODEL_IDENTIFIER Quadrotor

/* Causality of a variable in the table of variables.h. */
enum { QC_PARAMETER = 0, QC_INPUT = 1, QC_OUTPUT = 2, QC_LOCAL = 3 };

typedef struct {
    const char *name;
    int causality;
    double start; /* NAN where the variable has no start value */
    double min;   /* -HUGE_VAL where unbounded */
    double max;   /* +HUGE_VAL where unbounded */
} VarInfo;

extern const VarInfo QC_REAL_INFO[NR];
extern const char *const QC_BOOLEAN_NAMES[NB];
extern const fmi2ValueReference QC_STATE_VR[NX];
extern const fmi2ValueReference QC_DERIVATIVE_VR[NX];

/* Everything that makes up the model's state, by value: fmi2GetFMUstate is a copy. */
typedef struct {
    double r[NR];            /* every Real variable, indexed by its value reference */
    fmi2Boolean in_contact;  /* resting on the ground at z = 0 */
    double t0;               /* start time */
    long long nsteps;        /* Co-Simulation: whole solver steps of the grid since t0 */
    double off;              /* Co-Simulation: time past grid point nsteps, in [0, solver_step) */
    double time;             /* t0 + nsteps * solver_step + off (CS); the set time (ME) */
    int dirty;               /* outputs must be recomputed before a get */
} ModelData;

/* Messages from the physics to the FMI layer's logger. */
typedef void (*ModelLogger)(void *env, int is_error, const char *category, const char *msg);

typedef struct {
    ModelLogger log;
    void *env;
} ModelContext;

/* model.c */
void model_set_start_values(ModelData *md);
int  model_check_parameters(const ModelData *md, const ModelContext *ctx);
void model_initialize_state(ModelData *md, const ModelContext *ctx);
void model_calculate_values(ModelData *md);
void model_derivatives(const ModelData *md, const double *s, double *ds);
void model_get_state(const ModelData *md, double *s);
void model_set_state(ModelData *md, const double *s);
void model_rk4_step(ModelData *md, double h);
int  model_update_contact(ModelData *md, const ModelContext *ctx);
void model_event_indicators(const ModelData *md, double *z);
int  model_check_state(const ModelData *md, const ModelContext *ctx);

#endif
