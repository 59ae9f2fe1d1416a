/* One communication step of a co-simulation master, for any FMI 2.0 Co-Simulation FMU:
 * fmi2SetReal of the inputs, fmi2DoStep, fmi2GetReal of the outputs, in this order, made
 * through the FMU's own functions (the pointers that the FMU's loader found).
 *
 * This file is not part of the Quadrotor FMU: it is the master's side (fmu/plant.py,
 * Plant.exchanger), built beside the FMU by fmu/build.py (build_exchange). It makes the
 * same three calls with the same arguments as three calls from Python would, in one call
 * from Python: each foreign call from Python costs about 0.3 us of conversions and of
 * giving up and taking back the interpreter's lock, more than a tenth of the plant's
 * step. Where it cannot be built, Plant makes the three calls itself.
 */
#include <stddef.h>

#include "fmi2Functions.h"

/* What one exchange needs, set up once per (instance, inputs, outputs). */
typedef struct {
    fmi2SetRealTYPE *set_real;
    fmi2DoStepTYPE *do_step;
    fmi2GetRealTYPE *get_real;
    fmi2Component component;
    const fmi2ValueReference *set_vrs;
    size_t n_set;
    const fmi2Real *set_values;
    const fmi2ValueReference *get_vrs;
    size_t n_get;
    fmi2Real *get_values;
} qc_exchange_t;

/* The step from t to t + h. Returns 0 when every call's status was fmi2OK or
 * fmi2Warning; else 256 * (1 + the call: 0 fmi2SetReal, 1 fmi2DoStep, 2 fmi2GetReal) +
 * that call's status, and the calls after it are not made. */
__attribute__((visibility("default")))
int qc_exchange(const qc_exchange_t *x, fmi2Real t, fmi2Real h)
{
    fmi2Status s = x->set_real(x->component, x->set_vrs, x->n_set, x->set_values);
    if (s > fmi2Warning) return 256 + (int)s;
    s = x->do_step(x->component, t, h, fmi2True);
    if (s > fmi2Warning) return 512 + (int)s;
    s = x->get_real(x->component, x->get_vrs, x->n_get, x->get_values);
    if (s > fmi2Warning) return 768 + (int)s;
    return 0;
}
