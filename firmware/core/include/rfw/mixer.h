/*
 * rfw/mixer.h - thrust compensation (thesis 5.3.1) and input mixing (5.3.2).
 *
 * Motor numbering follows the mixer of eq. 5.3 read in the NED body frame
 * (thesis-errata items 1 and 2; X layout, arms at 45 degrees):
 *   m1 front-right (+x,+y)  spins counter-clockwise seen from above
 *   m2 rear-right  (-x,+y)  clockwise
 *   m3 rear-left   (-x,-y)  counter-clockwise
 *   m4 front-left  (+x,-y)  clockwise
 * so positive u_A rolls right (left motors m3,m4 speed up), positive u_E
 * pitches nose up (front motors m1,m4 speed up) and positive u_R yaws nose
 * right (the counter-clockwise pair m1,m3 speeds up; its reaction torque is
 * clockwise seen from above, i.e. positive about z-down).
 */
#ifndef RFW_MIXER_H
#define RFW_MIXER_H

#include "rfw/types.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Motor commands on the stock 0..65535 PWM ratio scale. */
typedef struct {
    uint16_t m[4];
} rfw_motor_out;

/* The mixer's inputs, in motor-command units. */
typedef struct {
    float u_t, u_a, u_e, u_r;
} rfw_mixer_in;

#define RFW_NOMINAL_VBAT_V 3.7f

/* Eq. 5.3 as the firmware implements it, including the 1/2 on u_A and u_E.
 * The thesis calls it a firmware quirk. Its prose says "u_A and u_R" but the
 * printed matrix (and the stock firmware) halve u_A and u_E; we follow the
 * matrix. The factor only rescales the roll/pitch gains, and table 7.1 and
 * K_s were tuned with it, so it is kept. Outputs are not clamped. */
void rfw_mix(const rfw_mixer_in *in, float m[4]);
/* The lowest voltage of the range eq. 5.2a is given for (5.3.1: 3.2-4.1 V). */
#define RFW_THRUST_SCALE_LINEAR_MIN_V 3.2f

/* Eq. 5.2a: s = 1 + (3.7 - V_b) / 3.7 from 3.2 V up; below, s(3.2) * 3.2 / V_b
 * (a deep sag: the duty that keeps a motor's speed goes as 1/V). Returns 1 for
 * vbat_v <= 0 (unknown). */
float rfw_thrust_scale(float vbat_v);
/* Stock remap of one motor command (0..65535) for a supply voltage:
 * thrust = c/65536*60, volts = -0.0006239 t^2 + 0.088 t, ratio = min(volts/V,1).
 * Returns the command on the 0..65535 scale. */
float rfw_thrust_stock_remap(float cmd, float vbat_v);
/* Clamps to 0..65535 and rounds to the nearest integer; NaN gives 0. */
uint16_t rfw_motor_clamp(float cmd);

#ifdef __cplusplus
}
#endif
#endif
