#include "rfw/sgsf.h"
#include "rfw/sensing.h"

#include <math.h>
#include <string.h>

void rfw_sgsf_default_gains(float k[RFW_SGSF_INPUTS][RFW_SGSF_COLS])
{
    memset(k, 0, sizeof(float) * RFW_SGSF_INPUTS * RFW_SGSF_COLS);
    /* K_s */
    k[0][RFW_S_W] = -8345.0f;
    k[0][RFW_S_Z] = -18000.0f;
    k[1][RFW_S_V] = 1500.0f;
    k[1][RFW_S_P] = 2400.0f;
    k[1][RFW_S_Y] = 5119.0f;
    k[1][RFW_S_PHI] = 8173.0f;
    k[2][RFW_S_U] = -1500.0f;
    k[2][RFW_S_Q] = 2340.0f;
    k[2][RFW_S_X] = -5000.0f;
    k[2][RFW_S_THETA] = 6825.0f;
    k[3][RFW_S_R] = 5952.0f;
    k[3][RFW_S_PSI] = 40000.0f;
    /* K_i */
    k[0][12 + RFW_S_Z] = 5000.0f;
    k[1][12 + RFW_S_Y] = -1000.0f;
    k[1][12 + RFW_S_PHI] = -1000.0f; /* printed +1000, see header */
    k[2][12 + RFW_S_X] = 1000.0f;
    k[2][12 + RFW_S_THETA] = -1000.0f;
    k[3][12 + RFW_S_PSI] = -500.0f;
}

void rfw_sgsf_reset(rfw_sgsf *c)
{
    memset(c->integ, 0, sizeof c->integ);
    memset(c->xi, 0, sizeof c->xi);
    memset(c->u, 0, sizeof c->u);
}

void rfw_sgsf_init(rfw_sgsf *c)
{
    rfw_sgsf_default_gains(c->k);
    rfw_sgsf_reset(c);
}

void rfw_sgsf_update(rfw_sgsf *c, const rfw_sgsf_state *s, const rfw_sgsf_ref *r,
                     float dt_s, float u[RFW_SGSF_INPUTS])
{
    float cy = cosf(s->yaw), sy = sinf(s->yaw);
    float ex = s->pos_m.x - r->pos_m.x;
    float ey = s->pos_m.y - r->pos_m.y;
    float ez = s->pos_m.z - r->pos_m.z;
    float epsi = rfw_wrap_pi(s->yaw - r->yaw);
    float *xi = c->xi;
    int i, j;

    /* Pseudo-nonlinear extension (7.1.3): express inertial errors along the
     * yaw-aligned axes, R_z(psi)^T e. */
    xi[RFW_S_U] = cy * s->vel_m_s.x + sy * s->vel_m_s.y;
    xi[RFW_S_V] = -sy * s->vel_m_s.x + cy * s->vel_m_s.y;
    xi[RFW_S_W] = s->vel_m_s.z;
    xi[RFW_S_P] = s->rate_rad_s.x;
    xi[RFW_S_Q] = s->rate_rad_s.y;
    xi[RFW_S_R] = s->rate_rad_s.z;
    xi[RFW_S_X] = cy * ex + sy * ey;
    xi[RFW_S_Y] = -sy * ex + cy * ey;
    xi[RFW_S_Z] = ez;
    xi[RFW_S_PHI] = s->roll;
    xi[RFW_S_THETA] = s->pitch;
    xi[RFW_S_PSI] = epsi;

    /* Backward rule on (r - s), inertial frame for positions/velocities. */
    c->integ[RFW_S_U] -= dt_s * s->vel_m_s.x;
    c->integ[RFW_S_V] -= dt_s * s->vel_m_s.y;
    c->integ[RFW_S_W] -= dt_s * s->vel_m_s.z;
    c->integ[RFW_S_P] -= dt_s * s->rate_rad_s.x;
    c->integ[RFW_S_Q] -= dt_s * s->rate_rad_s.y;
    c->integ[RFW_S_R] -= dt_s * s->rate_rad_s.z;
    c->integ[RFW_S_X] -= dt_s * ex;
    c->integ[RFW_S_Y] -= dt_s * ey;
    c->integ[RFW_S_Z] -= dt_s * ez;
    c->integ[RFW_S_PHI] -= dt_s * s->roll;
    c->integ[RFW_S_THETA] -= dt_s * s->pitch;
    c->integ[RFW_S_PSI] -= dt_s * epsi;

    xi[12 + RFW_S_U] = cy * c->integ[RFW_S_U] + sy * c->integ[RFW_S_V];
    xi[12 + RFW_S_V] = -sy * c->integ[RFW_S_U] + cy * c->integ[RFW_S_V];
    xi[12 + RFW_S_W] = c->integ[RFW_S_W];
    for (i = RFW_S_P; i <= RFW_S_R; i++) {
        xi[12 + i] = c->integ[i];
    }
    xi[12 + RFW_S_X] = cy * c->integ[RFW_S_X] + sy * c->integ[RFW_S_Y];
    xi[12 + RFW_S_Y] = -sy * c->integ[RFW_S_X] + cy * c->integ[RFW_S_Y];
    for (i = RFW_S_Z; i <= RFW_S_PSI; i++) {
        xi[12 + i] = c->integ[i];
    }

    for (i = 0; i < RFW_SGSF_INPUTS; i++) {
        float acc = 0.0f;
        for (j = 0; j < RFW_SGSF_COLS; j++) {
            acc -= c->k[i][j] * xi[j];
        }
        c->u[i] = acc;
        u[i] = acc;
    }
}

/* Shifting a yaw-rotated integral would need the inverse rotation of a pair;
 * only the integrators that enter xi unrotated are candidates, which covers
 * every non-zero K_i entry of the defaults except x and y. */
static int sgsf_absorbable(int col)
{
    return col == RFW_S_W || (col >= RFW_S_P && col <= RFW_S_R) || col >= RFW_S_Z;
}

void rfw_sgsf_absorb(rfw_sgsf *c, const float target[RFW_SGSF_INPUTS])
{
    int used[RFW_SGSF_STATES] = {0};
    int i, j, m;
    for (i = 0; i < RFW_SGSF_INPUTS; i++) {
        int best = -1;
        float best_abs = 0.0f;
        float delta, shift;
        for (j = 0; j < RFW_SGSF_STATES; j++) {
            float a = fabsf(c->k[i][12 + j]);
            if (!used[j] && sgsf_absorbable(j) && a > best_abs) {
                best_abs = a;
                best = j;
            }
        }
        if (best < 0) {
            continue;
        }
        used[best] = 1;
        /* Recomputed per input, so shifts made for earlier inputs that leak
         * into this row through a shared column are accounted for. */
        delta = target[i] - c->u[i];
        shift = -delta / c->k[i][12 + best];
        c->integ[best] += shift;
        c->xi[12 + best] += shift;
        for (m = 0; m < RFW_SGSF_INPUTS; m++) {
            c->u[m] -= c->k[m][12 + best] * shift;
        }
    }
}
