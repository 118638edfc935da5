#include "rfw/mixer.h"

void rfw_mix(const rfw_mixer_in *in, float m[4])
{
    float ha = 0.5f * in->u_a;
    float he = 0.5f * in->u_e;
    m[0] = in->u_t - ha + he + in->u_r;
    m[1] = in->u_t - ha - he - in->u_r;
    m[2] = in->u_t + ha - he + in->u_r;
    m[3] = in->u_t + ha + he - in->u_r;
}

float rfw_thrust_scale(float vbat_v)
{
    if (!(vbat_v > 0.0f)) {
        return 1.0f;
    }
    if (vbat_v < RFW_THRUST_SCALE_LINEAR_MIN_V) {
        /* Below the line's range a motor needs its duty in proportion to
         * 1/V to keep its speed (thrust ~ (duty V)^2), and the line falls
         * behind: at 2.6 V it gives 1.30 where 1.40 keeps the thrust of
         * 3.2 V. Continue from the line's last point with 1/V. */
        return (1.0f + (RFW_NOMINAL_VBAT_V - RFW_THRUST_SCALE_LINEAR_MIN_V) / RFW_NOMINAL_VBAT_V) *
               (RFW_THRUST_SCALE_LINEAR_MIN_V / vbat_v);
    }
    return 1.0f + (RFW_NOMINAL_VBAT_V - vbat_v) / RFW_NOMINAL_VBAT_V;
}

float rfw_thrust_stock_remap(float cmd, float vbat_v)
{
    float t, volts, pct;
    if (!(vbat_v > 0.0f)) {
        return cmd;
    }
    if (cmd < 0.0f) {
        cmd = 0.0f;
    }
    t = cmd / 65536.0f * 60.0f;
    volts = -0.0006239f * t * t + 0.088f * t;
    pct = volts / vbat_v;
    if (pct > 1.0f) {
        pct = 1.0f;
    }
    return pct * 65535.0f;
}

uint16_t rfw_motor_clamp(float cmd)
{
    if (!(cmd > 0.0f)) {
        return 0;
    }
    if (cmd >= 65535.0f) {
        return 65535u;
    }
    return (uint16_t)(cmd + 0.5f);
}
