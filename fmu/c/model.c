/* model.c: the physics of the four-rotor rotorcraft (Castillo, Dzul, Lozano).
 *
 * Equation numbers refer to the paper, shared as four-rotor-mini-rotorcraft.md.
 *
 * Frames. The inertial frame I has z up (figure 2). The attitude is given by the Euler
 * angles eta = (psi, theta, phi), and the body-to-inertial rotation is
 *
 *     R(eta) = Rz(psi) Rx(-phi) Ry(-theta)
 *
 * (yaw about z, then roll about the new x axis, then pitch about the resulting y axis;
 * positive pitch tilts the thrust towards -x, positive roll towards +y). The paper's
 * printed R is, with its (1,2) entry corrected to c_theta s_psi, the transpose of a
 * rotation, used as if it were one; that is why (13) has no psi in it. This model
 * rotates the thrust physically, R e3 u, and at psi = 0 its translation is exactly
 * (18)-(20).
 *
 * Motors. 2 (front, +x) and 4 (rear, -x) turn counter-clockwise seen from above,
 * 1 (+y) and 3 (-y) clockwise. f_i = k w_i^2 (5), reaction couple of magnitude
 * b w_i^2 opposite to the rotor's spin. Erratum of (7): in the paper's (7) the labels
 * of the roll and yaw moments are swapped; the moments are
 *     yaw   = sum of motor couples,  pitch = (f2 - f4) l,  roll = (f3 - f1) l.
 * These act about the body axes: M_b = ((f1 - f3) l, (f4 - f2) l, sum tau_Mi), and the
 * generalized forces of (14) are tau = W(eta)^T M_b, which equal the corrected (7) at
 * level attitude.
 *
 * Rotation. Newton-Euler in body rates, I w_dot = M_b - w x (I w), with the Euler
 * rates eta_dot = W(eta)^-1 w. With J(eta) = W^T I W this is the Lagrangian form
 * (14), J eta_ddot + C(eta, eta_dot) eta_dot = tau (tests/test_rotation.py checks it
 * against an integration of (14) itself). The model integrates the real rigid body;
 * the cancellation (15) belongs to the controller.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "config.h"

#define R_(vr) (md->r[vr])

/* Index of each state in the state vector s (the order of QC_STATE_VR). */
enum { S_X, S_Y, S_Z, S_VX, S_VY, S_VZ, S_PSI, S_THETA, S_PHI, S_P, S_Q, S_R, S_W1 };

/* Height below which a descending vehicle is taken to touch the ground. */
#define CONTACT_EPS 1e-9

static void logf_(const ModelContext *ctx, int is_error, const char *cat, const char *fmt, ...) {
    char msg[320];
    va_list ap;
    if (!ctx || !ctx->log) return;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    ctx->log(ctx->env, is_error, cat, msg);
}

void model_set_start_values(ModelData *md) {
    int i;
    for (i = 0; i < NR; i++) {
        double s = QC_REAL_INFO[i].start;
        md->r[i] = isnan(s) ? 0.0 : s;
    }
    md->in_contact = fmi2False;
    md->dirty = 1;
}

int model_check_parameters(const ModelData *md, const ModelContext *ctx) {
    if (R_(VR_w_min) > R_(VR_w_max)) {
        logf_(ctx, 1, "logStatusError", "w_min = %g rad/s is above w_max = %g rad/s",
              R_(VR_w_min), R_(VR_w_max));
        return 0;
    }
    return 1;
}

/* Motor speed command i, bounded by the motor's limits. */
static double command(const ModelData *md, int i) {
    double w = md->r[VR_w1_cmd + i];
    if (w < R_(VR_w_min)) w = R_(VR_w_min);
    if (w > R_(VR_w_max)) w = R_(VR_w_max);
    return w;
}

/* Speed of motor i for state s: the lag state, or the command itself without lag. */
static double motor_speed(const ModelData *md, const double *s, int i) {
    return R_(VR_tau_motor) > 0.0 ? s[S_W1 + i] : command(md, i);
}

typedef struct {
    double f[4];   /* thrusts (5) */
    double u;      /* total thrust (5) */
    double M[3];   /* moments about the body axes (7) */
} Applied;

static void applied(const ModelData *md, const double *s, Applied *a) {
    int i;
    double w2[4];
    a->u = 0.0;
    for (i = 0; i < 4; i++) {
        double w = motor_speed(md, s, i);
        w2[i] = w * w;
        a->f[i] = R_(VR_k) * w2[i]; /* (5): f_i = k w_i^2 >= 0 */
        a->u += a->f[i];
    }
    /* (7), corrected: roll (f3 - f1) l and pitch (f2 - f4) l in the paper's sign,
     * i.e. (f1 - f3) l and (f4 - f2) l about the body x and y axes; yaw: the couples of
     * clockwise 1, 3 (+b w^2) and counter-clockwise 2, 4 (-b w^2). */
    a->M[0] = R_(VR_l) * (a->f[0] - a->f[2]);
    a->M[1] = R_(VR_l) * (a->f[3] - a->f[1]);
    a->M[2] = R_(VR_b) * (w2[0] - w2[1] + w2[2] - w2[3]);
}

/* Euler rates from body rates: eta_dot = W(eta)^-1 w, where w = W(eta) eta_dot with
 *   W = [ s_th c_ph   0  -c_th ]
 *       [ -s_ph      -1   0    ]
 *       [ c_th c_ph   0   s_th ]   (columns: psi, theta, phi), det W = -c_ph. */
static void euler_rates(double theta, double phi, const double w[3], double eta_dot[3]) {
    double sth = sin(theta), cth = cos(theta), sph = sin(phi), cph = cos(phi);
    double psi_dot = (sth * w[0] + cth * w[2]) / cph;
    eta_dot[0] = psi_dot;
    eta_dot[1] = -w[1] - sph * psi_dot;
    eta_dot[2] = sth * w[2] - cth * w[0];
}

void model_derivatives(const ModelData *md, const double *s, double *ds) {
    int i;
    Applied a;
    applied(md, s, &a);

    for (i = 0; i < 4; i++) {
        double tau = R_(VR_tau_motor);
        ds[S_W1 + i] = tau > 0.0 ? (command(md, i) - s[S_W1 + i]) / tau : 0.0;
    }

    if (md->in_contact) {
        /* Resting on the ground: the contact holds the pose until lift-off. */
        for (i = 0; i < S_W1; i++) ds[i] = 0.0;
        return;
    }

    {
        const double m = R_(VR_m), g = R_(VR_g);
        const double psi = s[S_PSI], th = s[S_THETA], ph = s[S_PHI];
        const double cps = cos(psi), sps = sin(psi), cth = cos(th), sth = sin(th);
        const double cph = cos(ph), sph = sin(ph);
        /* (13) with the thrust rotated by the full attitude: R e3 u. At psi = 0 the
         * three lines are (18), (19), (20). */
        const double dx = -cps * sth - sps * cth * sph;
        const double dy = -sps * sth + cps * cth * sph;
        const double dz = cth * cph;
        const double w[3] = {s[S_P], s[S_Q], s[S_R]};
        const double I[3] = {R_(VR_Ixx), R_(VR_Iyy), R_(VR_Izz)};

        ds[S_X] = s[S_VX];
        ds[S_Y] = s[S_VY];
        ds[S_Z] = s[S_VZ];
        ds[S_VX] = (a.u * dx + R_(VR_F_ext_x)) / m;
        ds[S_VY] = (a.u * dy + R_(VR_F_ext_y)) / m;
        ds[S_VZ] = (a.u * dz + R_(VR_F_ext_z)) / m - g;

        euler_rates(th, ph, w, &ds[S_PSI]);

        /* Newton-Euler: I w_dot = M - w x (I w), equivalent to (14). */
        ds[S_P] = (a.M[0] - (I[2] - I[1]) * w[1] * w[2]) / I[0];
        ds[S_Q] = (a.M[1] - (I[0] - I[2]) * w[2] * w[0]) / I[1];
        ds[S_R] = (a.M[2] - (I[1] - I[0]) * w[0] * w[1]) / I[2];
    }
}

void model_get_state(const ModelData *md, double *s) {
    int i;
    for (i = 0; i < NX; i++) s[i] = md->r[QC_STATE_VR[i]];
}

void model_set_state(ModelData *md, const double *s) {
    int i;
    for (i = 0; i < NX; i++) md->r[QC_STATE_VR[i]] = s[i];
    md->dirty = 1;
}

void model_initialize_state(ModelData *md, const ModelContext *ctx) {
    int i;
    double w[3], eta_dot[3];
    const double th = R_(VR_theta0), ph = R_(VR_phi0);
    const double sth = sin(th), cth = cos(th), sph = sin(ph), cph = cos(ph);

    R_(VR_x) = R_(VR_x0);
    R_(VR_y) = R_(VR_y0);
    R_(VR_z) = R_(VR_z0);
    R_(VR_vx) = R_(VR_vx0);
    R_(VR_vy) = R_(VR_vy0);
    R_(VR_vz) = R_(VR_vz0);
    R_(VR_psi) = R_(VR_psi0);
    R_(VR_theta) = th;
    R_(VR_phi) = ph;
    eta_dot[0] = R_(VR_psi_dot0);
    eta_dot[1] = R_(VR_theta_dot0);
    eta_dot[2] = R_(VR_phi_dot0);
    /* body rates w = W(eta) eta_dot */
    w[0] = sth * cph * eta_dot[0] - cth * eta_dot[2];
    w[1] = -sph * eta_dot[0] - eta_dot[1];
    w[2] = cth * cph * eta_dot[0] + sth * eta_dot[2];
    R_(VR_p) = w[0];
    R_(VR_q) = w[1];
    R_(VR_r) = w[2];
    for (i = 0; i < 4; i++) {
        double wi = R_(VR_w_init);
        if (wi < R_(VR_w_min)) wi = R_(VR_w_min);
        if (wi > R_(VR_w_max)) wi = R_(VR_w_max);
        md->r[VR_w1 + i] = wi;
    }
    md->in_contact = fmi2False;
    model_update_contact(md, ctx);
    md->dirty = 1;
}

static double net_vertical_force(const ModelData *md, const double *s) {
    Applied a;
    applied(md, s, &a);
    return a.u * cos(s[S_THETA]) * cos(s[S_PHI]) + R_(VR_F_ext_z) - R_(VR_m) * R_(VR_g);
}

/* Ground contact: touch-down and lift-off. Returns 1 if the state changed. */
int model_update_contact(ModelData *md, const ModelContext *ctx) {
    int changed = 0;
    double s[NX];
    model_get_state(md, s);
    if (!md->in_contact && s[S_Z] < CONTACT_EPS && (s[S_Z] < 0.0 || s[S_VZ] <= 0.0)) {
        /* Touch-down: an inelastic impact; the vehicle comes to rest level on its skids. */
        if (ctx && (s[S_VZ] < 0.0 || s[S_THETA] != 0.0 || s[S_PHI] != 0.0))
            logf_(ctx, 0, "logEvents", "touch-down at vz = %g m/s, tilt %g rad", s[S_VZ],
                  fabs(s[S_THETA]) + fabs(s[S_PHI]));
        s[S_Z] = 0.0;
        s[S_VX] = s[S_VY] = s[S_VZ] = 0.0;
        s[S_THETA] = s[S_PHI] = 0.0;
        s[S_P] = s[S_Q] = s[S_R] = 0.0;
        md->in_contact = fmi2True;
        changed = 1;
    }
    if (md->in_contact) {
        double f = net_vertical_force(md, s);
        if (f > 0.0) {
            md->in_contact = fmi2False;
            changed = 1;
            logf_(ctx, 0, "logEvents", "lift-off with net vertical force %g N", f);
        }
    }
    if (changed) model_set_state(md, s);
    return changed;
}

/* Event indicators for Model Exchange: in flight z0 = z (touch-down when it turns
 * negative); on the ground z1 = the net vertical force (lift-off when it turns positive). */
void model_event_indicators(const ModelData *md, double *z) {
    double s[NX];
    model_get_state(md, s);
    if (md->in_contact) {
        z[0] = 1.0;
        z[1] = net_vertical_force(md, s);
    } else {
        z[0] = s[S_Z];
        z[1] = -1.0;
    }
}

void model_rk4_step(ModelData *md, double h) {
    double s[NX], k1[NX], k2[NX], k3[NX], k4[NX], tmp[NX];
    int i;
    model_get_state(md, s);
    model_derivatives(md, s, k1);
    for (i = 0; i < NX; i++) tmp[i] = s[i] + 0.5 * h * k1[i];
    model_derivatives(md, tmp, k2);
    for (i = 0; i < NX; i++) tmp[i] = s[i] + 0.5 * h * k2[i];
    model_derivatives(md, tmp, k3);
    for (i = 0; i < NX; i++) tmp[i] = s[i] + h * k3[i];
    model_derivatives(md, tmp, k4);
    for (i = 0; i < NX; i++) s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    if (R_(VR_tau_motor) <= 0.0)
        for (i = 0; i < 4; i++) s[S_W1 + i] = command(md, i);
    model_set_state(md, s);
}

/* A state that is not finite, absurdly large, or at the Euler singularity is an error. */
int model_check_state(const ModelData *md, const ModelContext *ctx) {
    static const double limit[NX] = {1e7, 1e7, 1e7, 1e4, 1e4, 1e4, 1e6, 1e6, 1e6,
                                     1e4, 1e4, 1e4, 1e6, 1e6, 1e6, 1e6};
    int i;
    for (i = 0; i < NX; i++) {
        double v = md->r[QC_STATE_VR[i]];
        if (!isfinite(v) || fabs(v) > limit[i]) {
            logf_(ctx, 1, "logStatusError", "state %s diverged: %g (limit %g) at t = %.9g s",
                  QC_REAL_INFO[QC_STATE_VR[i]].name, v, limit[i], md->time);
            return 0;
        }
    }
    if (fabs(cos(R_(VR_phi))) < 1e-6) {
        logf_(ctx, 1, "logStatusError",
              "state phi = %g rad reached the Euler-angle singularity |phi| = pi/2 "
              "(at t = %.9g s)", R_(VR_phi), md->time);
        return 0;
    }
    return 1;
}

void model_calculate_values(ModelData *md) {
    double s[NX], ds[NX], tau[3];
    Applied a;
    int i;
    model_get_state(md, s);
    model_derivatives(md, s, ds);
    applied(md, s, &a);

    R_(VR_ax) = ds[S_VX];
    R_(VR_ay) = ds[S_VY];
    R_(VR_az) = ds[S_VZ];
    {
        const double w[3] = {s[S_P], s[S_Q], s[S_R]};
        double eta_dot[3];
        euler_rates(s[S_THETA], s[S_PHI], w, eta_dot);
        R_(VR_psi_dot) = eta_dot[0];
        R_(VR_theta_dot) = eta_dot[1];
        R_(VR_phi_dot) = eta_dot[2];
    }
    R_(VR_der_p) = ds[S_P];
    R_(VR_der_q) = ds[S_Q];
    R_(VR_der_r) = ds[S_R];
    for (i = 0; i < 4; i++) {
        md->r[VR_der_w1 + i] = ds[S_W1 + i];
        md->r[VR_w1 + i] = motor_speed(md, s, i);
    }
    {
        /* Generalized forces of (14): tau = W(eta)^T M_b (columns of W as above). */
        const double sth = sin(s[S_THETA]), cth = cos(s[S_THETA]);
        const double sph = sin(s[S_PHI]), cph = cos(s[S_PHI]);
        tau[0] = sth * cph * a.M[0] - sph * a.M[1] + cth * cph * a.M[2];
        tau[1] = -a.M[1];
        tau[2] = -cth * a.M[0] + sth * a.M[2];
    }
    R_(VR_u) = a.u;
    R_(VR_tau_psi) = tau[0];
    R_(VR_tau_theta) = tau[1];
    R_(VR_tau_phi) = tau[2];
    R_(VR_M_x) = a.M[0];
    R_(VR_M_y) = a.M[1];
    R_(VR_M_z) = a.M[2];
    md->dirty = 0;
}
