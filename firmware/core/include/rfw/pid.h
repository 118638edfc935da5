/*
 * rfw/pid.h - the discrete PID of thesis 7.1.1-7.1.2 (eq. 7.2).
 *
 * Integral: right-sided rectangle (backward) rule, i_k = i_{k-1} + T_s e_k,
 * saturated to +-i_limit. The limit bounds the integral state (error x
 * seconds), as in the stock firmware whose gains table 7.1 reuses; the
 * integral's contribution is therefore ki * i, at most |ki| * i_limit.
 * Derivative: backward difference (e_k - e_{k-1}) / T_s, suppressed on the
 * first update after a reset so that a reset never produces a kick.
 */
#ifndef RFW_PID_H
#define RFW_PID_H

#include "rfw/types.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Gains in the loop's own units (docs/firmware.md, "Units"). */
typedef struct {
    float kp;
    float ki;
    float kd;
    float i_limit; /* >= 0, bound on the integral state */
} rfw_pid_gains;

typedef struct {
    rfw_pid_gains g;
    float integ;      /* integral state, |integ| <= i_limit */
    float prev_error; /* e_{k-1}, valid only when has_prev */
    int has_prev;     /* 0 right after a reset: no derivative term */
    /* The last update's terms, kept for logging. */
    float error;
    float p_term, i_term, d_term, output;
} rfw_pid;

/* Sets the gains and resets the state. */
void rfw_pid_init(rfw_pid *pid, const rfw_pid_gains *gains);
/* Replaces the gains, keeping the integral (clamped to the new limit). */
void rfw_pid_set_gains(rfw_pid *pid, const rfw_pid_gains *gains);
/* Clears the integral and arms the derivative skip. */
void rfw_pid_reset(rfw_pid *pid);
/* One update with error e over sample time dt_s; returns the output. */
float rfw_pid_update(rfw_pid *pid, float error, float dt_s);
/* Shifts the integral so that the output of the last update would have been
 * `delta` larger, within the integral limit; returns the shift actually
 * applied to the output. Used for bumpless transfer (docs/firmware.md). */
float rfw_pid_absorb(rfw_pid *pid, float delta);

#ifdef __cplusplus
}
#endif
#endif
