/*
 * rfw/localization.h - distributed range-only localization (thesis ch. 8).
 *
 * Forward-Euler (eq. 8.10) integration of the primal-dual dynamics, eq. 8.9,
 * for agent i:
 *   mu_dot  = |p_hat - p|^2 - (a - r)^2                         (8.9a)
 *   a_dot   = 2 (2 mu_dot + mu)(a - r) - 2 a                    (8.9b)
 *   x_dot   = -2 (2 mu_dot + mu)(x_hat - x) - (L alpha)_i
 *             - 2 k1 (L x_hat)_i                                 (8.9c, d, e)
 *   alpha_dot = (L x_hat)_i                                      (8.9f, g, h)
 * with (L v)_i = e_i^T L v = deg_i v_i - sum over current neighbours v_j,
 * deg_i being the number of neighbours currently in the table. Every
 * derivative is evaluated at step n before any state is advanced.
 *
 * Bias estimation (bias_mode, off by default): a constant range bias b joins
 * eq. 8.7 as one more primal variable, the measured range being read as
 * r - b, so (a - r) becomes (a - r + b) in 8.9a-e and
 *   b_dot   = bias_gain * gate * (2 (2 mu_dot + mu)(a - r + b) - 2 K (L b)_i)
 * (the negated gradient of 8.7 in b; b carries no a^2 cost, so it takes over
 * the part of the residual that persists while a keeps the fast part). The
 * gate (1 without one) is below, at bias_gate_*. The
 * consensus term, K = RFW_LOC_BIAS_K, is there only in the shared mode (one
 * bias for all agents); in the own mode each agent has its own b. b is held
 * within +-RFW_LOC_BIAS_MAX_M. Observability (docs/localization.md, "Bias
 * estimation"): an own b is told apart from the range only where the
 * bearings to the target change in all three directions, never with every
 * agent static; a shared b whenever the bearings do not all lie on one circle
 * of the unit sphere (on a planar layout with the target in its plane, the
 * height is then determined only to second order).
 */
#ifndef RFW_LOCALIZATION_H
#define RFW_LOCALIZATION_H

#include "rfw/types.h"

#ifdef __cplusplus
extern "C" {
#endif

#define RFW_MAX_AGENTS 16
#define RFW_MAX_TDMA_SLOT 16
/* The bias estimate is clamped to this magnitude, m: a UWB ranging bias is
 * tens of cm, and the clamp keeps an unobservable estimate bounded. */
#define RFW_LOC_BIAS_MAX_M 1.0f
/* Bias estimation modes (docs/localization.md, "Bias estimation"). */
#define RFW_LOC_BIAS_OFF 0    /* eq. 8.9 as the thesis has it */
#define RFW_LOC_BIAS_OWN 1    /* each agent its own bias, from its own ranges */
#define RFW_LOC_BIAS_SHARED 2 /* one bias for all, agreed with the neighbours */
/* Consensus penalty on the biases in the shared mode, as k1 for x_hat. */
#define RFW_LOC_BIAS_K 1.0f
/* Largest accepted bias_gain (relative to the other primal variables' 1). */
#define RFW_LOC_BIAS_GAIN_MAX 10.0f
/* Longest accepted bias_hold_s, s of the algorithm's own time. */
#define RFW_LOC_BIAS_HOLD_MAX_S 60.0f
/* Largest accepted gate values (the gate's speed, m/s; its residual, m). */
#define RFW_LOC_BIAS_GATE_SPEED_MAX_M_S 10.0f
#define RFW_LOC_BIAS_GATE_RESIDUAL_MAX_M 10.0f

/* The six shared variables of 8.4.2. */
typedef struct {
    float x_hat, y_hat, z_hat; /* estimate of the target, m, NED */
    float alpha, beta, gamma;  /* duals of L x_hat = 0 etc. */
} rfw_loc_shared;

typedef struct {
    float step_h;    /* Euler step, s of the algorithm's own time */
    float k1, k2, k3; /* consensus penalty gains */
    uint8_t agent;   /* this agent's number, < RFW_MAX_AGENTS */
    uint8_t tdma_slot; /* UWB TDMA slot, < RFW_MAX_TDMA_SLOT */
    uint8_t bias_mode; /* RFW_LOC_BIAS_*: off (default), own, shared */
    float bias_gain;   /* the bias's rate, 0 <= g <= RFW_LOC_BIAS_GAIN_MAX */
    /* The gain schedule: the bias stays where it is for the first bias_hold_s
     * of the algorithm's own time (steps times h) after a restart, then moves
     * at bias_gain. 0 <= hold <= RFW_LOC_BIAS_HOLD_MAX_S. Why: the estimates
     * start at the agents' own positions, and until they have moved towards
     * the target the residual is mostly their position error, which an early
     * bias absorbs (docs/localization.md, "A gain schedule"). */
    float bias_hold_s;
    /* The gate (docs/localization.md, "A gate on the bias"): the bias moves
     * at bias_gain * f_v * f_e, where
     *   f_v = v0^2 / (v0^2 + |x_hat_dot|^2),  v0 = bias_gate_speed_m_s,
     *   f_e = 1 / (1 + (e / e0)^4),           e0 = bias_gate_residual_m,
     * x_hat_dot being the step's d_shared[0..2] (m/s of algorithm time) and
     * e = |p_hat - p| - (r - b) the range residual (m). A 0 turns its factor
     * off. Why: while the estimate still moves, or cannot yet explain the
     * range to within e0, much of the residual is its own position error, and
     * a bias that takes it up settles on a wrong fit; with coplanar agents a
     * target off their plane and a point in it with a larger bias fit the
     * ranges almost equally. 0 <= v0 <= RFW_LOC_BIAS_GATE_SPEED_MAX_M_S,
     * 0 <= e0 <= RFW_LOC_BIAS_GATE_RESIDUAL_MAX_M. */
    float bias_gate_speed_m_s;
    float bias_gate_residual_m;
} rfw_loc_params;

typedef struct {
    rfw_loc_params prm;
    rfw_loc_shared s;  /* shared with neighbours */
    float a, mu;       /* private primal and dual */
    float bias;        /* estimate of this agent's range bias, m (0 when off) */
    float lb;          /* (L bias)_i in the shared mode, else 0 */
    float run_s;       /* algorithm time since the restart, counted up to
                        * bias_hold_s only (so it cannot lose precision) */
    /* Last step's terms, for logging and term-by-term tests. */
    float mu_dot, a_dot, bias_dot;
    float bias_gate;   /* the gate's factor f_v * f_e, 0-1 (1 without one) */
    float d_shared[6]; /* derivatives of x y z alpha beta gamma */
    float lx[3];       /* (L x_hat)_i, (L y_hat)_i, (L z_hat)_i */
    float la[3];       /* (L alpha)_i, (L beta)_i, (L gamma)_i */
    float degree;
} rfw_localization;

/* Defaults: h = 0.01 (8.5.1), k1 = k2 = k3 = 1, agent 0, slot 0, no bias
 * estimation, no hold, no gate. */
void rfw_loc_default_params(rfw_loc_params *p);
/* Sets params and restarts the state with the estimate at initial_guess and
 * a = mu = alpha = beta = gamma = bias = 0 (and the hold's clock at 0). */
void rfw_loc_init(rfw_localization *l, const rfw_loc_params *p, rfw_vec3 initial_guess);
/* One Euler step. own: this agent's position (m, NED); range_m: its measured
 * distance to the target; nb: the n_nb neighbours' shared variables. */
void rfw_loc_step(rfw_localization *l, rfw_vec3 own, float range_m,
                  const rfw_loc_shared *nb, int n_nb);
/* The same with the neighbours' bias estimates (nb_bias[j] for nb[j]), used
 * in the shared mode; nb_bias may be 0 (no bias consensus term). */
void rfw_loc_step_bias(rfw_localization *l, rfw_vec3 own, float range_m,
                       const rfw_loc_shared *nb, int n_nb, const float *nb_bias);
/* Nonzero when the params satisfy docs/protocol.md (h > 0, finite gains
 * >= 0, agent < 16, slot < 16, 0 <= bias_gain <= RFW_LOC_BIAS_GAIN_MAX,
 * 0 <= bias_hold_s <= RFW_LOC_BIAS_HOLD_MAX_S, the gate's values within
 * 0..RFW_LOC_BIAS_GATE_*_MAX). */
int rfw_loc_params_valid(const rfw_loc_params *p);

#ifdef __cplusplus
}
#endif
#endif
