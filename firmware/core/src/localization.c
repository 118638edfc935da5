#include "rfw/localization.h"
#include "rfw/wire.h"

#include <math.h>

void rfw_loc_default_params(rfw_loc_params *p)
{
    p->step_h = 0.01f;
    p->k1 = 1.0f;
    p->k2 = 1.0f;
    p->k3 = 1.0f;
    p->agent = 0;
    p->tdma_slot = 0;
    p->bias_mode = RFW_LOC_BIAS_OFF;
    p->bias_gain = 0.0f;
    p->bias_hold_s = 0.0f;
    p->bias_gate_speed_m_s = 0.0f;
    p->bias_gate_residual_m = 0.0f;
}

void rfw_loc_init(rfw_localization *l, const rfw_loc_params *p, rfw_vec3 g)
{
    int i;
    l->prm = *p;
    l->s.x_hat = g.x;
    l->s.y_hat = g.y;
    l->s.z_hat = g.z;
    l->s.alpha = 0.0f;
    l->s.beta = 0.0f;
    l->s.gamma = 0.0f;
    l->a = 0.0f;
    l->mu = 0.0f;
    l->mu_dot = 0.0f;
    l->a_dot = 0.0f;
    l->bias = 0.0f;
    l->bias_dot = 0.0f;
    l->bias_gate = 1.0f;
    l->lb = 0.0f;
    l->run_s = 0.0f;
    for (i = 0; i < 6; i++) {
        l->d_shared[i] = 0.0f;
    }
    for (i = 0; i < 3; i++) {
        l->lx[i] = 0.0f;
        l->la[i] = 0.0f;
    }
    l->degree = 0.0f;
}

int rfw_loc_params_valid(const rfw_loc_params *p)
{
    return rfw_is_finite(p->step_h) && p->step_h > 0.0f && rfw_is_finite(p->k1) &&
           p->k1 >= 0.0f && rfw_is_finite(p->k2) && p->k2 >= 0.0f &&
           rfw_is_finite(p->k3) && p->k3 >= 0.0f && p->agent < RFW_MAX_AGENTS &&
           p->tdma_slot < RFW_MAX_TDMA_SLOT && rfw_is_finite(p->bias_gain) &&
           p->bias_gain >= 0.0f && p->bias_gain <= RFW_LOC_BIAS_GAIN_MAX &&
           p->bias_mode <= RFW_LOC_BIAS_SHARED && rfw_is_finite(p->bias_hold_s) &&
           p->bias_hold_s >= 0.0f && p->bias_hold_s <= RFW_LOC_BIAS_HOLD_MAX_S &&
           rfw_is_finite(p->bias_gate_speed_m_s) && p->bias_gate_speed_m_s >= 0.0f &&
           p->bias_gate_speed_m_s <= RFW_LOC_BIAS_GATE_SPEED_MAX_M_S &&
           rfw_is_finite(p->bias_gate_residual_m) && p->bias_gate_residual_m >= 0.0f &&
           p->bias_gate_residual_m <= RFW_LOC_BIAS_GATE_RESIDUAL_MAX_M;
}

void rfw_loc_step(rfw_localization *l, rfw_vec3 own, float range_m,
                  const rfw_loc_shared *nb, int n_nb)
{
    rfw_loc_step_bias(l, own, range_m, nb, n_nb, 0);
}

/* The gate's factor, f_v * f_e (localization.h, bias_gate_*): 1 with no
 * gate, in [0, 1] otherwise; a non-finite speed or residual (a diverged
 * estimate) closes it. */
static float bias_gate(const rfw_localization *l, float dx, float dy, float dz, float range_m)
{
    float f = 1.0f;
    float v0 = l->prm.bias_gate_speed_m_s, e0 = l->prm.bias_gate_residual_m;
    if (v0 > 0.0f) {
        float v2 = l->d_shared[0] * l->d_shared[0] + l->d_shared[1] * l->d_shared[1] +
                   l->d_shared[2] * l->d_shared[2];
        f *= v0 * v0 / (v0 * v0 + v2);
    }
    if (e0 > 0.0f) {
        float e = (sqrtf(dx * dx + dy * dy + dz * dz) - (range_m - l->bias)) / e0;
        f *= 1.0f / (1.0f + e * e * e * e);
    }
    return f >= 0.0f && f <= 1.0f ? f : 0.0f; /* also catches NaN */
}

void rfw_loc_step_bias(rfw_localization *l, rfw_vec3 own, float range_m,
                       const rfw_loc_shared *nb, int n_nb, const float *nb_bias)
{
    const rfw_loc_shared *me = &l->s;
    float dx = me->x_hat - own.x;
    float dy = me->y_hat - own.y;
    float dz = me->z_hat - own.z;
    /* With bias estimation off, bias stays 0 and this is eq. 8.9 exactly. */
    float da = l->a - range_m + l->bias;
    float deg = (float)n_nb;
    float sx = 0.0f, sy = 0.0f, sz = 0.0f, sa = 0.0f, sb = 0.0f, sg = 0.0f;
    float pd, h = l->prm.step_h, lb = 0.0f;
    int j, held;

    for (j = 0; j < n_nb; j++) {
        sx += nb[j].x_hat;
        sy += nb[j].y_hat;
        sz += nb[j].z_hat;
        sa += nb[j].alpha;
        sb += nb[j].beta;
        sg += nb[j].gamma;
    }
    l->degree = deg;
    l->lx[0] = deg * me->x_hat - sx;
    l->lx[1] = deg * me->y_hat - sy;
    l->lx[2] = deg * me->z_hat - sz;
    l->la[0] = deg * me->alpha - sa;
    l->la[1] = deg * me->beta - sb;
    l->la[2] = deg * me->gamma - sg;
    if (l->prm.bias_mode == RFW_LOC_BIAS_SHARED && nb_bias) {
        lb = deg * l->bias;
        for (j = 0; j < n_nb; j++) {
            lb -= nb_bias[j];
        }
    }
    l->lb = lb;

    l->mu_dot = dx * dx + dy * dy + dz * dz - da * da;
    pd = 2.0f * l->mu_dot + l->mu;
    l->a_dot = 2.0f * pd * da - 2.0f * l->a;
    l->d_shared[0] = -2.0f * pd * dx - l->la[0] - 2.0f * l->prm.k1 * l->lx[0];
    l->d_shared[1] = -2.0f * pd * dy - l->la[1] - 2.0f * l->prm.k2 * l->lx[1];
    l->d_shared[2] = -2.0f * pd * dz - l->la[2] - 2.0f * l->prm.k3 * l->lx[2];
    l->d_shared[3] = l->lx[0];
    l->d_shared[4] = l->lx[1];
    l->d_shared[5] = l->lx[2];
    /* While held, the bias keeps its value (0 after a restart). */
    held = l->run_s < l->prm.bias_hold_s;
    l->bias_gate = l->prm.bias_mode == RFW_LOC_BIAS_OFF ? 1.0f : bias_gate(l, dx, dy, dz, range_m);
    l->bias_dot = l->prm.bias_mode == RFW_LOC_BIAS_OFF || held
                      ? 0.0f
                      : l->prm.bias_gain * l->bias_gate *
                            (2.0f * pd * da - 2.0f * RFW_LOC_BIAS_K * lb);
    if (held) {
        l->run_s += h;
    }

    l->a += h * l->a_dot;
    l->mu += h * l->mu_dot;
    if (l->prm.bias_mode != RFW_LOC_BIAS_OFF) {
        float b = l->bias + h * l->bias_dot;
        if (!(b <= RFW_LOC_BIAS_MAX_M)) { /* also catches NaN */
            b = b < -RFW_LOC_BIAS_MAX_M ? -RFW_LOC_BIAS_MAX_M : RFW_LOC_BIAS_MAX_M;
        }
        l->bias = b < -RFW_LOC_BIAS_MAX_M ? -RFW_LOC_BIAS_MAX_M : b;
    }
    l->s.x_hat += h * l->d_shared[0];
    l->s.y_hat += h * l->d_shared[1];
    l->s.z_hat += h * l->d_shared[2];
    l->s.alpha += h * l->d_shared[3];
    l->s.beta += h * l->d_shared[4];
    l->s.gamma += h * l->d_shared[5];
}
