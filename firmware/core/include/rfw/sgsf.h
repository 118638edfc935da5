/*
 * rfw/sgsf.h - generic static-gain state feedback (thesis 7.2.2-7.2.3).
 *
 * States (thesis-errata item 3): s = [u v w p q r x y z phi theta psi],
 * SI units (m, m/s, rad, rad/s); u v w are the velocity in the yaw-aligned
 * frame. Inputs: [u_T u_A u_E u_R] in motor-command units, u_T added to the
 * base thrust. Law, with reference r (zero except x y z psi):
 *     xi_s = s - r                    (positions/velocities yaw-rotated)
 *     xi_i = integral of (r - s) dt   (backward rule)
 *     u    = -K_s xi_s - K_i xi_i     (K = [K_s | K_i], 4 x 24)
 * This is u = -K xi for the augmented system of 7.2.3, whose integrator
 * states obey d/dt xi_i = -(s - r). With it, the thesis's K_s and five of
 * its six integral gains are stabilising; see rfw_sgsf_default_gains.
 */
#ifndef RFW_SGSF_H
#define RFW_SGSF_H

#include "rfw/types.h"

#ifdef __cplusplus
extern "C" {
#endif

#define RFW_SGSF_STATES 12
#define RFW_SGSF_COLS 24
#define RFW_SGSF_INPUTS 4

/* State indices. */
enum {
    RFW_S_U = 0, RFW_S_V, RFW_S_W, RFW_S_P, RFW_S_Q, RFW_S_R,
    RFW_S_X, RFW_S_Y, RFW_S_Z, RFW_S_PHI, RFW_S_THETA, RFW_S_PSI
};

typedef struct {
    float k[RFW_SGSF_INPUTS][RFW_SGSF_COLS];
    /* Integrals of (r - s); position and velocity ones are kept in the
     * inertial frame and rotated by the current yaw when used, so that an
     * inertial disturbance estimate stays valid while the vehicle yaws. */
    float integ[RFW_SGSF_STATES];
    /* Last update, for logging. */
    float xi[RFW_SGSF_COLS];
    float u[RFW_SGSF_INPUTS];
} rfw_sgsf;

/* The measured state and the reference for one update. */
typedef struct {
    rfw_vec3 pos_m;     /* NED inertial position */
    rfw_vec3 vel_m_s;   /* NED inertial velocity */
    rfw_vec3 rate_rad_s; /* body p q r */
    float roll, pitch, yaw; /* rad */
} rfw_sgsf_state;

typedef struct {
    rfw_vec3 pos_m;
    float yaw;
} rfw_sgsf_ref;

/* Writes the defaults: K_s and K_i of thesis 7.2.3.2, except K_i[u_A][phi]
 * which is -1000 instead of the printed +1000 (docs/firmware.md: with the
 * printed sign the roll integral is positive feedback, the characteristic
 * polynomial of the roll loop has a negative constant term). */
void rfw_sgsf_default_gains(float k[RFW_SGSF_INPUTS][RFW_SGSF_COLS]);
/* Loads default gains and clears the integrators. */
void rfw_sgsf_init(rfw_sgsf *c);
/* Clears the integrators. */
void rfw_sgsf_reset(rfw_sgsf *c);
/* One update over dt_s; writes u[4] (u[0] is the thrust correction). */
void rfw_sgsf_update(rfw_sgsf *c, const rfw_sgsf_state *s, const rfw_sgsf_ref *r,
                     float dt_s, float u[RFW_SGSF_INPUTS]);
/* Bumpless transfer: shifts one integrator per input so that the last
 * update's output c->u becomes target. For each input, in order u_T..u_R,
 * the unrotated integrator column with the largest |K_i| that no earlier
 * input took is used; an input with no such column keeps its output. */
void rfw_sgsf_absorb(rfw_sgsf *c, const float target[RFW_SGSF_INPUTS]);

#ifdef __cplusplus
}
#endif
#endif
