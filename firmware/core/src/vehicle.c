#include "rfw/vehicle.h"
#include "rfw/wire.h"

#include <math.h>
#include <string.h>

#define RAD2DEG 57.2957795f
#define DEG2RAD 0.0174532925f
#define NO_BYTE 0xFFu

/* ------------------------------------------------------------------ config */

void rfw_pid_default_gains(rfw_pid_gains g[RFW_PID_COUNT])
{
    /* Table 7.1. Columns are labelled p q r phi theta psi Y X Z. */
    static const float t[RFW_PID_COUNT][4] = {
        /* kp        ki       kd        i_limit */
        {-20.0f, -1.0f, -22.0f, 40.0f},          /* x */
        {20.0f, 1.0f, 22.0f, 40.0f},             /* y */
        {-10000.0f, -2000.0f, -15000.0f, 10000.0f}, /* z */
        {6.0f, 1.0f, 0.0f, 20.0f},               /* roll angle */
        {6.0f, 1.0f, 0.0f, 20.0f},               /* pitch angle */
        {6.0f, 0.0f, 0.35f, 360.0f},             /* yaw angle: ki 0.0, figure 4.1 says 2.0 */
        {250.0f, 500.0f, 2.5f, 33.3f},           /* roll rate */
        {250.0f, 500.0f, 2.5f, 33.3f},           /* pitch rate */
        {70.0f, 16.7f, 0.0f, 166.7f},            /* yaw rate */
    };
    int i;
    for (i = 0; i < RFW_PID_COUNT; i++) {
        g[i].kp = t[i][0];
        g[i].ki = t[i][1];
        g[i].kd = t[i][2];
        g[i].i_limit = t[i][3];
    }
}

size_t rfw_vehicle_size(void)
{
    return sizeof(rfw_vehicle);
}

size_t rfw_config_size(void)
{
    return sizeof(rfw_config);
}

void rfw_config_default(rfw_config *c)
{
    memset(c, 0, sizeof *c);
    c->controller = RFW_CTRL_PID;
    c->thrust_comp = RFW_THRUST_COMP_SCALE;
    c->thrust_ctrl_enabled = 1;
    c->position_timeout_ms = 300;
    c->position_cutoff_ms = 10000;
    c->fallback_descent_m_s = 0.3f;
    c->mahony_kp = 0.8f;
    c->mahony_ki = 0.002f;
    rfw_pid_default_gains(c->pid);
    rfw_sgsf_default_gains(c->sgsf_k);
    c->computation = RFW_COMP_LOCALIZATION;
    c->computation_rate_hz = 100;
    rfw_loc_default_params(&c->loc);
    c->neighbour_timeout_ms = 1000;
    c->address_id = 0xE7u; /* factory address E7E7E7E7E7 */
}

static int gains_valid(const rfw_pid_gains *g)
{
    return rfw_is_finite(g->kp) && rfw_is_finite(g->ki) && rfw_is_finite(g->kd) &&
           rfw_is_finite(g->i_limit) && g->i_limit >= 0.0f;
}

int rfw_init(rfw_vehicle *v, const rfw_config *cfg)
{
    int i, j;
    if ((unsigned)cfg->controller > 2u ||
        (unsigned)cfg->thrust_comp > 2u ||
        cfg->thrust_ctrl_enabled > 1 || cfg->position_timeout_ms == 0 ||
        cfg->position_cutoff_ms < cfg->position_timeout_ms ||
        !rfw_is_finite(cfg->fallback_descent_m_s) || cfg->fallback_descent_m_s < 0.05f ||
        cfg->fallback_descent_m_s > 2.0f || !rfw_is_finite(cfg->mahony_kp) ||
        !rfw_is_finite(cfg->mahony_ki) || (unsigned)cfg->computation > 1u ||
        cfg->computation_rate_hz < 1 ||
        cfg->computation_rate_hz > 1000 || !rfw_loc_params_valid(&cfg->loc) ||
        cfg->neighbour_timeout_ms == 0) {
        return RFW_EINVAL;
    }
    for (i = 0; i < RFW_PID_COUNT; i++) {
        if (!gains_valid(&cfg->pid[i])) {
            return RFW_EINVAL;
        }
    }
    for (i = 0; i < RFW_SGSF_INPUTS; i++) {
        for (j = 0; j < RFW_SGSF_COLS; j++) {
            if (!rfw_is_finite(cfg->sgsf_k[i][j])) {
                return RFW_EINVAL;
            }
        }
    }
    memset(v, 0, sizeof *v);
    v->cfg = *cfg;
    rfw_mahony_init(&v->mahony, cfg->mahony_kp, cfg->mahony_ki);
    v->ctrl = cfg->controller;
    v->thrust_ctrl_enabled = cfg->thrust_ctrl_enabled;
    for (i = 0; i < RFW_PID_COUNT; i++) {
        rfw_pid_init(&v->pid[i], &cfg->pid[i]);
    }
    rfw_sgsf_init(&v->sgsf);
    memcpy(v->sgsf.k, cfg->sgsf_k, sizeof v->sgsf.k);
    v->thrust_scale = 1.0f;
    v->frame_period_s = RFW_OUTER_DT_S;
    v->xy.cos_off = 1.0f; /* no yaw offset known until the first position */
    v->mode = RFW_MODE_IDLE;
    v->comp = cfg->computation;
    v->comp_rate_hz = cfg->computation_rate_hz;
    v->comp_encoding = RFW_ENC_F32;
    v->comp_scale_exp = 0;
    rfw_loc_init(&v->loc, &cfg->loc, v->pos_m);
    return RFW_OK;
}

/* ------------------------------------------------------------- controllers */

static void reset_pids(rfw_vehicle *v)
{
    int i;
    for (i = 0; i < RFW_PID_COUNT; i++) {
        rfw_pid_reset(&v->pid[i]);
    }
    v->roll_ref_deg = 0.0f;
    v->pitch_ref_deg = 0.0f;
    v->yaw_rate_ref_dps = 0.0f;
    v->roll_rate_ref_dps = 0.0f;
    v->pitch_rate_ref_dps = 0.0f;
    v->z_thrust = 0.0f;
    v->z_bump = 0.0f;
    v->z_handback = 0;
    v->outer_phase = 0;
}

static void reset_controllers(rfw_vehicle *v)
{
    reset_pids(v);
    rfw_sgsf_reset(&v->sgsf);
}

/* Back from a gap in the positions: the position loops' last errors are from
 * before it, so a derivative across it would see the whole distance flown
 * blind as one 10 ms step (15000 thrust units per cm in z), and the bumpless
 * transfer would then fold that kick into the z integrator, where it stays
 * after the derivative has gone. The first step back skips the derivative. */
static void forget_position_errors(rfw_vehicle *v)
{
    v->pid[RFW_PID_X].has_prev = 0;
    v->pid[RFW_PID_Y].has_prev = 0;
    v->pid[RFW_PID_Z].has_prev = 0;
    v->pid[RFW_PID_YAW].has_prev = 0;
}

/* The height the z loop flies on stale positions (choose_z_feedback): the
 * vertical estimate, no lower than the floor (z = 0, as the fallback takes
 * it). The sim's floor, like a landing that ends at rest, stops the vehicle
 * without an impact in the accelerometer, so the estimate goes on sinking
 * through it; flown as it is, that pushed a vehicle that had touched down
 * at 0.38 m/s 10 cm back up (chaos seed 200, cf2, with the dongle gone). */
static float blind_height(const rfw_vehicle *v)
{
    return v->vz.z_m < 0.0f ? v->vz.z_m : 0.0f;
}

/* Table 7.1's z PID with its derivative split in two: the setpoint's change
 * over one outer step, as printed, and the vehicle's speed measured on the
 * positions themselves. Positions come at about the loop's 100 Hz but not in
 * step with it: with their arrivals near a step boundary, one step holds two
 * new positions and the next none, and the printed one-step derivative of the
 * error alternated between 0 and twice the speed (+-7500 units at 0.5 m/s).
 * Under a battery sag the high half was clipped at full command, so the mean
 * thrust fell short of what the loop asked for and a vehicle that could just
 * hold itself sank faster (chaos seed 924: 0.36 to 0.59 m/s, the motors at
 * full every other step). Here the height change is divided by the number of
 * positions it spans times their mean interval, and a step without a new
 * position keeps the last speed. With one position per step at 100 Hz this is
 * the printed derivative. The vertical estimate (z_blind) moves every step, so
 * it keeps the printed form; each switch between the two starts afresh. */
static float z_loop(rfw_vehicle *v, float z)
{
    rfw_pid *p = &v->pid[RFW_PID_Z];
    uint32_t seen = v->count.position_rx;
    uint32_t frames = seen - v->z_frames_seen;
    int had_prev = p->has_prev;
    float out;
    v->z_frames_seen = seen;
    if (v->z_blind) {
        return rfw_pid_update(p, v->sp.z - z, RFW_OUTER_DT_S);
    }
    if (!had_prev) {
        v->z_speed_m_s = 0.0f;
        v->z_frame_m = z;
    } else if (frames > 0u) {
        v->z_speed_m_s = (z - v->z_frame_m) / ((float)frames * v->frame_period_s);
        v->z_frame_m = z;
    }
    out = rfw_pid_update(p, v->sp.z - z, RFW_OUTER_DT_S);
    if (had_prev) {
        p->d_term = p->g.kd * ((v->sp.z - v->z_sp_prev) / RFW_OUTER_DT_S - v->z_speed_m_s);
        out = p->p_term + p->i_term + p->d_term;
        p->output = out;
    }
    v->z_sp_prev = v->sp.z;
    return out;
}

static void run_outer_pid(rfw_vehicle *v)
{
    float cy = cosf(v->yaw_mocap), sy = sinf(v->yaw_mocap);
    float ex = v->sp.x - v->pos_m.x;
    float ey = v->sp.y - v->pos_m.y;
    float z = v->z_blind ? blind_height(v) : v->pos_m.z;
    float eyaw = rfw_wrap_pi(v->sp.yaw - v->yaw_mocap) * RAD2DEG;
    /* Eq. 7.3 prints R_z(psi); projecting an inertial error on the body axes
     * needs its transpose (docs/firmware.md, "Yaw rotation"). */
    float exb = cy * ex + sy * ey;
    float eyb = -sy * ex + cy * ey;
    v->pitch_ref_deg = rfw_pid_update(&v->pid[RFW_PID_X], exb, RFW_OUTER_DT_S);
    v->roll_ref_deg = rfw_pid_update(&v->pid[RFW_PID_Y], eyb, RFW_OUTER_DT_S);
    v->z_thrust = z_loop(v, z);
    {
        /* The wrapped error jumps by 360 deg when the vehicle passes the
         * point opposite its setpoint; unwrap the previous error so that
         * the derivative sees the real 2-deg change, not a 358-deg kick. */
        rfw_pid *py = &v->pid[RFW_PID_YAW];
        if (py->has_prev) {
            float d = eyaw - py->prev_error;
            if (d > 180.0f) {
                py->prev_error += 360.0f;
            } else if (d < -180.0f) {
                py->prev_error -= 360.0f;
            }
        }
        v->yaw_rate_ref_dps = rfw_pid_update(py, eyaw, RFW_OUTER_DT_S);
    }
}

/* Roll/pitch angle loops and the three rate loops (500 Hz). */
static void run_inner_pid(rfw_vehicle *v, rfw_mixer_in *u)
{
    v->roll_rate_ref_dps = rfw_pid_update(&v->pid[RFW_PID_ROLL],
                                          v->roll_ref_deg - v->att.roll * RAD2DEG,
                                          RFW_INNER_DT_S);
    v->pitch_rate_ref_dps = rfw_pid_update(&v->pid[RFW_PID_PITCH],
                                           v->pitch_ref_deg - v->att.pitch * RAD2DEG,
                                           RFW_INNER_DT_S);
    u->u_a = rfw_pid_update(&v->pid[RFW_PID_ROLL_RATE],
                            v->roll_rate_ref_dps - v->gyro_rad_s.x * RAD2DEG, RFW_INNER_DT_S);
    u->u_e = rfw_pid_update(&v->pid[RFW_PID_PITCH_RATE],
                            v->pitch_rate_ref_dps - v->gyro_rad_s.y * RAD2DEG, RFW_INNER_DT_S);
    u->u_r = rfw_pid_update(&v->pid[RFW_PID_YAW_RATE],
                            v->yaw_rate_ref_dps - v->gyro_rad_s.z * RAD2DEG, RFW_INNER_DT_S);
}

static float base_thrust(const rfw_vehicle *v)
{
    return (float)v->sp.base_thrust;
}

static void run_controller(rfw_vehicle *v, rfw_mixer_in *u)
{
    float base = base_thrust(v);
    u->u_t = base;
    u->u_a = 0.0f;
    u->u_e = 0.0f;
    u->u_r = 0.0f;
    if (v->ctrl == RFW_CTRL_PID) {
        if (v->outer_phase == 0) {
            run_outer_pid(v);
        }
        v->outer_phase = (v->outer_phase + 1u) % RFW_OUTER_DIVIDER;
        run_inner_pid(v, u);
        if (v->thrust_ctrl_enabled) {
            u->u_t = base + v->z_thrust + v->z_bump;
        }
        v->z_bump *= 1.0f - RFW_INNER_DT_S / RFW_HANDBACK_BUMP_TAU_S;
    } else if (v->ctrl == RFW_CTRL_SGSF) {
        rfw_sgsf_state s;
        rfw_sgsf_ref r;
        float out[RFW_SGSF_INPUTS];
        s.pos_m = v->pos_m;
        s.vel_m_s = v->vel_m_s;
        if (v->z_blind) {
            s.pos_m.z = blind_height(v);
            s.vel_m_s.z = v->vz.z_m < 0.0f ? v->vz.vz_m_s : 0.0f;
        }
        s.rate_rad_s = v->gyro_rad_s;
        s.roll = v->att.roll;
        s.pitch = v->att.pitch;
        s.yaw = v->yaw_mocap;
        r.pos_m.x = v->sp.x;
        r.pos_m.y = v->sp.y;
        r.pos_m.z = v->sp.z;
        r.yaw = v->sp.yaw;
        rfw_sgsf_update(&v->sgsf, &s, &r, RFW_INNER_DT_S, out);
        if (v->thrust_ctrl_enabled) {
            u->u_t = base + out[0];
        }
        u->u_a = out[1];
        u->u_e = out[2];
        u->u_r = out[3];
    }
}

/* An alpha-beta tracker of one attitude command: level and trend per step,
 * so a ramp is followed without lag and step-to-step noise is smoothed. */
static void track_one(float x, float *level, float *trend)
{
    const float alpha = RFW_INNER_DT_S / RFW_TRANSFER_LP_TAU_S;
    const float beta = 0.5f * alpha * alpha;
    float pred = *level + *trend;
    float r = x - pred;
    *level = pred + alpha * r;
    *trend += beta * r;
}

static void track_command(rfw_vehicle *v, const rfw_mixer_in *u)
{
    track_one(u->u_a, &v->u_lp.u_a, &v->u_trend.u_a);
    track_one(u->u_e, &v->u_lp.u_e, &v->u_trend.u_e);
    track_one(u->u_r, &v->u_lp.u_r, &v->u_trend.u_r);
}

/* Bumpless transfer: move the new controller's integrators so that its
 * output equals what was applied: the thrust of the previous step, the
 * attitude commands as track_command sees them. Only integrators of
 * loops that feed the mixer directly are touched. */
static void transfer(rfw_vehicle *v, rfw_mixer_in *u, int pid_inner_only)
{
    rfw_mixer_in matched;
    matched.u_t = v->u.u_t;
    matched.u_a = v->u_lp.u_a + v->u_trend.u_a;
    matched.u_e = v->u_lp.u_e + v->u_trend.u_e;
    matched.u_r = v->u_lp.u_r + v->u_trend.u_r;
    if (v->ctrl == RFW_CTRL_PID || pid_inner_only) {
        if (!pid_inner_only && v->thrust_ctrl_enabled && v->z_handback) {
            /* Back from the fallback: the z integrator still holds the trim it
             * had in FLY before it (the fallback does not run the z loop), and
             * keeps it. Folding the step into it would keep the proportional
             * term of the first error as a lasting offset: the ground
             * station's landing ramp 14 cm under the vehicle, -1400 units,
             * became +1400 in the integrator, and with the ramp on the floor
             * the vehicle hovered 9-11 cm up with its setpoint on the floor,
             * the integrator unwinding at 2000 units per metre-second (chaos
             * seeds 65 and 827). The step decays instead. */
            v->z_bump += matched.u_t - u->u_t;
            u->u_t = matched.u_t;
        } else if (!pid_inner_only && v->thrust_ctrl_enabled) {
            v->z_thrust += rfw_pid_absorb(&v->pid[RFW_PID_Z], matched.u_t - u->u_t);
            u->u_t = base_thrust(v) + v->z_thrust;
        }
        v->z_handback = 0;
        u->u_a += rfw_pid_absorb(&v->pid[RFW_PID_ROLL_RATE], matched.u_a - u->u_a);
        u->u_e += rfw_pid_absorb(&v->pid[RFW_PID_PITCH_RATE], matched.u_e - u->u_e);
        u->u_r += rfw_pid_absorb(&v->pid[RFW_PID_YAW_RATE], matched.u_r - u->u_r);
    } else if (v->ctrl == RFW_CTRL_SGSF) {
        float target[RFW_SGSF_INPUTS];
        float base = base_thrust(v);
        target[0] = v->thrust_ctrl_enabled ? matched.u_t - base : v->sgsf.u[0];
        target[1] = matched.u_a;
        target[2] = matched.u_e;
        target[3] = matched.u_r;
        rfw_sgsf_absorb(&v->sgsf, target);
        if (v->thrust_ctrl_enabled) {
            u->u_t = base + v->sgsf.u[0];
        }
        u->u_a = v->sgsf.u[1];
        u->u_e = v->sgsf.u[2];
        u->u_r = v->sgsf.u[3];
    }
    /* The new controller starts from the matched commands, with a trend of
     * its own still to learn. */
    v->u_lp = matched;
    memset(&v->u_trend, 0, sizeof v->u_trend);
}

/* -------------------------------------------------- vertical estimator */

static float clampf(float x, float lo, float hi)
{
    return x < lo ? lo : (x > hi ? hi : x);
}

/* The third row of R (body to NED) from the Mahony quaternion: no trig.
 * Its z component is cos(roll) cos(pitch). */
static rfw_vec3 world_z_row(const rfw_vehicle *v)
{
    const rfw_quat q = v->mahony.q;
    rfw_vec3 r;
    r.x = 2.0f * (q.x * q.z - q.w * q.y);
    r.y = 2.0f * (q.w * q.x + q.y * q.z);
    r.z = q.w * q.w - q.x * q.x - q.y * q.y + q.z * q.z;
    return r;
}

/* World-z (NED, down) acceleration from the body specific force and the
 * attitude: the third row of R times f, plus gravity. */
static float world_az(const rfw_vehicle *v)
{
    rfw_vec3 r = world_z_row(v);
    float fz = r.x * v->acc_g.x + r.y * v->acc_g.y + r.z * v->acc_g.z;
    float az = RFW_GRAVITY_M_S2 * (fz + 1.0f);
    return rfw_is_finite(az) ? clampf(az, -4.0f * RFW_GRAVITY_M_S2, 4.0f * RFW_GRAVITY_M_S2)
                             : 0.0f;
}

/* Predict with the accelerometer every step; correct with each new position
 * (a fixed-gain observer on z, vz and the bias, gains from a triple pole). */
static void vz_update(rfw_vehicle *v)
{
    rfw_vz_est *e = &v->vz;
    const float w = RFW_VZ_OBSERVER_W;
    e->az_m_s2 = world_az(v) - e->bias_m_s2;
    if (e->valid) {
        e->z_m += e->vz_m_s * RFW_INNER_DT_S + 0.5f * e->az_m_s2 * RFW_INNER_DT_S * RFW_INNER_DT_S;
        e->vz_m_s += e->az_m_s2 * RFW_INNER_DT_S;
    }
    if (!v->have_pos || v->pos_rx_us == e->fused_us) {
        return;
    }
    if (!e->valid || v->pos_rx_us < e->fused_us ||
        v->pos_rx_us - e->fused_us > (uint64_t)v->cfg.position_timeout_ms * 1000u) {
        /* First position, or back after a gap: take the height, keep what
         * was learnt of the speed and bias only if it was valid. */
        e->z_m = v->pos_m.z;
        if (!e->valid) {
            e->vz_m_s = 0.0f;
            e->bias_m_s2 = 0.0f;
        }
        e->valid = 1;
    } else {
        float dt = clampf((float)(v->pos_rx_us - e->fused_us) * 1e-6f, 0.0f, 0.05f);
        float r = v->pos_m.z - e->z_m;
        e->z_m += 3.0f * w * dt * r;
        e->vz_m_s += 3.0f * w * w * dt * r;
        e->bias_m_s2 -= w * w * w * dt * r;
        e->bias_m_s2 = clampf(e->bias_m_s2, -2.0f, 2.0f);
    }
    e->fused_us = v->pos_rx_us;
}

/* World x/y specific force (m/s^2, bias not removed): the first two rows of
 * R (body to the Mahony frame) times f, turned by the yaw offset into the
 * mocap frame. Gravity has no horizontal part, so this is the horizontal
 * acceleration, drag included (the accelerometer feels it). */
static void world_axy(const rfw_vehicle *v, float a[2])
{
    const rfw_quat q = v->mahony.q;
    const rfw_vec3 f = v->acc_g;
    float mx = (1.0f - 2.0f * (q.y * q.y + q.z * q.z)) * f.x + 2.0f * (q.x * q.y - q.w * q.z) * f.y +
               2.0f * (q.x * q.z + q.w * q.y) * f.z;
    float my = 2.0f * (q.x * q.y + q.w * q.z) * f.x + (1.0f - 2.0f * (q.x * q.x + q.z * q.z)) * f.y +
               2.0f * (q.y * q.z - q.w * q.x) * f.z;
    float ax = RFW_GRAVITY_M_S2 * (v->xy.cos_off * mx + v->xy.sin_off * my);
    float ay = RFW_GRAVITY_M_S2 * (-v->xy.sin_off * mx + v->xy.cos_off * my);
    const float lim = 4.0f * RFW_GRAVITY_M_S2;
    a[0] = rfw_is_finite(ax) ? clampf(ax, -lim, lim) : 0.0f;
    a[1] = rfw_is_finite(ay) ? clampf(ay, -lim, lim) : 0.0f;
}

/* The horizontal twin of vz_update: predict with the accelerometer every
 * step, correct with each new position. */
static void xy_update(rfw_vehicle *v)
{
    rfw_xy_est *e = &v->xy;
    const float w = RFW_XY_OBSERVER_W;
    float a[2];
    int i;
    world_axy(v, a);
    if (e->valid) {
        for (i = 0; i < 2; i++) {
            float ai = a[i] - e->bias_m_s2[i];
            e->p_m[i] += e->v_m_s[i] * RFW_INNER_DT_S + 0.5f * ai * RFW_INNER_DT_S * RFW_INNER_DT_S;
            e->v_m_s[i] += ai * RFW_INNER_DT_S;
        }
    }
    if (!v->have_pos || v->pos_rx_us == e->fused_us) {
        return;
    }
    e->cos_off = cosf(e->yaw_off);
    e->sin_off = sinf(e->yaw_off);
    if (!e->valid || v->pos_rx_us < e->fused_us ||
        v->pos_rx_us - e->fused_us > (uint64_t)v->cfg.position_timeout_ms * 1000u) {
        e->p_m[0] = v->pos_m.x;
        e->p_m[1] = v->pos_m.y;
        if (!e->valid) {
            e->v_m_s[0] = e->v_m_s[1] = 0.0f;
            e->bias_m_s2[0] = e->bias_m_s2[1] = 0.0f;
        }
        e->valid = 1;
    } else {
        float dt = clampf((float)(v->pos_rx_us - e->fused_us) * 1e-6f, 0.0f, 0.05f);
        float meas[2];
        meas[0] = v->pos_m.x;
        meas[1] = v->pos_m.y;
        for (i = 0; i < 2; i++) {
            float r = meas[i] - e->p_m[i];
            e->p_m[i] += 3.0f * w * dt * r;
            e->v_m_s[i] += 3.0f * w * w * dt * r;
            e->bias_m_s2[i] = clampf(e->bias_m_s2[i] - w * w * w * dt * r, -3.0f, 3.0f);
        }
    }
    e->fused_us = v->pos_rx_us;
}

/* The hover command, learnt in FLY: u_T scaled to 1 g of specific force
 * along the body z axis (thrust ~ command^2), low-passed. Only off the floor
 * (mocap 5 cm up at least): on it the floor carries what the rotors do not,
 * and the accelerometer reads 1 g whatever the command. */
static void learn_hover(rfw_vehicle *v)
{
    float f = clampf(-v->acc_g.z, 0.5f, 2.0f);
    if (!v->have_pos || v->pos_m.z > -RFW_HOVER_MIN_HEIGHT_M) {
        return;
    }
    float h = v->u.u_t / sqrtf(f);
    const float a = RFW_INNER_DT_S / RFW_HOVER_TAU_S;
    if (!rfw_is_finite(h) || h <= 0.0f) {
        return;
    }
    v->hover_u_t = v->hover_u_t > 0.0f ? v->hover_u_t + a * (h - v->hover_u_t) : h;
}

/* The descent budget for a fallback that has seen the height `height` (m
 * above the floor, taken in 0..RFW_FB_HEIGHT_MAX_M), counted from its entry. */
static uint64_t fallback_deadline(const rfw_fallback *f, float height, float rate)
{
    float budget_s = RFW_FB_BUDGET_FACTOR * height / rate + RFW_FB_BUDGET_EXTRA_S;
    return f->t0_us + (uint64_t)(budget_s * 1e6f);
}

/* Entering FALLBACK: the descent loop starts from rest at the hover command,
 * its proportional term acting on the speed error at once. It does not take
 * over the last command applied: that came from a z loop flying a position
 * up to 300 ms old, plus one step's noise (chaos seed 2: 11 % under hover,
 * 9 cm up, and the loop too slow to undo it before the floor), and a vehicle
 * still climbing out of its take-off kept climbing on it. The budget is set
 * from the height the estimator holds (floor at z = 0). */
static void fallback_enter(rfw_vehicle *v, uint64_t now_us)
{
    rfw_fallback *f = &v->fb;
    float height = v->vz.valid ? clampf(-v->vz.z_m, 0.0f, RFW_FB_HEIGHT_MAX_M) : RFW_FB_HEIGHT_MAX_M;
    memset(f, 0, sizeof *f);
    f->t0_us = now_us;
    f->height_m = height;
    f->deadline_us = fallback_deadline(f, height, v->cfg.fallback_descent_m_s);
    f->thrust0 = v->u.u_t;
    f->force_g = 1.0f;
    f->hover_u_t = v->hover_u_t > 0.0f ? v->hover_u_t : v->u.u_t;
}

/* The floor probe: once the estimated height reaches the floor (z >= 0), or
 * the speed estimate has stood still under a command below hover, take
 * thrust off at a fixed rate and ask the accelerometer. Under thrust
 * below the weight a vehicle in the air accelerates down (its specific
 * force falls with the command); one on the floor does not (the floor
 * carries the rest: 1 g). Returns 1 while the probe commands the thrust. */
static int fallback_probe(rfw_vehicle *v, uint64_t now_us)
{
    rfw_fallback *f = &v->fb;
    if (f->probe_us == 0) {
        int still = f->still_since_us != 0 && now_us - f->still_since_us >= RFW_FB_STILL_US;
        int at_floor = v->vz.valid && v->vz.z_m >= 0.0f;
        if (!(still || at_floor) || now_us < f->next_probe_us) {
            return 0;
        }
        f->probe_us = now_us;
        f->probe_delta0 = f->delta;
        f->probes++;
    }
    f->delta = clampf(f->probe_delta0 - RFW_FB_PROBE_RATE * (float)(now_us - f->probe_us) * 1e-6f,
                      -RFW_FB_DELTA_MAX, RFW_FB_DELTA_MAX);
    if (f->force_g < RFW_FB_PROBE_AIR_G) {
        /* Still flying: back to the rate loop from this command, bumplessly. */
        float e = v->vz.vz_m_s - v->cfg.fallback_descent_m_s;
        f->integral = clampf(f->delta - RFW_FB_KP * e, -RFW_FB_INTEGRAL_MAX, RFW_FB_INTEGRAL_MAX);
        f->probe_us = 0;
        f->still_since_us = 0;
        f->next_probe_us = now_us + RFW_FB_REPROBE_US;
        return 0;
    }
    if (f->delta <= -RFW_FB_DELTA_MAX && f->force_g > RFW_FB_PROBE_GROUND_G) {
        /* The command at its floor (0.49 of the hover thrust) and no fall: the
         * floor carries the rest. */
        if (f->still_since_us == 0) {
            f->still_since_us = now_us;
        }
        if (now_us - f->still_since_us >= RFW_FB_PROBE_US) {
            f->touchdown = 1;
        }
    }
    return 1;
}

/* Entering FALLBACK: hold the point the horizontal estimator is at. */
static void hold_enter(rfw_vehicle *v)
{
    v->xy.hold_m[0] = v->xy.p_m[0];
    v->xy.hold_m[1] = v->xy.p_m[1];
}

/* The fallback's attitude references: a PD on the dead-reckoned position
 * and velocity back to the hold point, as an acceleration turned into a
 * roll/pitch reference on the estimated heading (nose down to go forward,
 * right side down to go right), at most RFW_FB_TILT_MAX_DEG. Level instead
 * at the floor (the height estimate within RFW_HOVER_MIN_HEIGHT_M of it, or
 * a floor probe running): a vehicle that may be standing must not be tilted
 * against the floor by a dead-reckoned speed the floor has already taken
 * away. A vehicle that was never positioned (it cannot have flown) gets
 * level too. */
static void hold_attitude(rfw_vehicle *v)
{
    const rfw_xy_est *e = &v->xy;
    const float a_max = RFW_GRAVITY_M_S2 * tanf(RFW_FB_TILT_MAX_DEG * DEG2RAD);
    float ax, ay, n, heading, c, s;
    v->roll_ref_deg = 0.0f;
    v->pitch_ref_deg = 0.0f;
    if (!e->valid || v->fb.probe_us != 0 ||
        (v->vz.valid && v->vz.z_m > -RFW_HOVER_MIN_HEIGHT_M)) {
        return;
    }
    ax = -RFW_FB_HOLD_KP * (e->p_m[0] - e->hold_m[0]) - RFW_FB_HOLD_KD * e->v_m_s[0];
    ay = -RFW_FB_HOLD_KP * (e->p_m[1] - e->hold_m[1]) - RFW_FB_HOLD_KD * e->v_m_s[1];
    /* The specific force the estimated attitude must show for that: the
     * bias is what it shows at no acceleration (the tilt error's share). */
    ax += e->bias_m_s2[0];
    ay += e->bias_m_s2[1];
    n = sqrtf(ax * ax + ay * ay);
    if (!rfw_is_finite(n)) {
        return;
    }
    if (n > a_max) {
        ax *= a_max / n;
        ay *= a_max / n;
    }
    /* Mahony yaw less its offset: the mocap heading, carried on by the gyro. */
    heading = v->att.yaw - e->yaw_off;
    c = cosf(heading);
    s = sinf(heading);
    v->pitch_ref_deg = -atanf((c * ax + s * ay) / RFW_GRAVITY_M_S2) * RAD2DEG;
    v->roll_ref_deg = atanf((-s * ax + c * ay) / RFW_GRAVITY_M_S2) * RAD2DEG;
}

/* The hold's attitude through the PID attitude and rate loops, and a PI loop on
 * the estimated descent rate around the hover command. Also keeps the
 * condition that starts a floor probe besides the height: the estimate says
 * stopped while the command is under hover (a landing's impact stops the
 * estimate; a hover command learnt too high does the same in the air, so
 * only the probe decides). */
/* The fallback's descent rate. A descent can only be braked with the thrust
 * above the hover command, and a sagging battery takes that away: in chaos
 * seed 924 the hover command, scaled for 2.6 V, was 90-95 % of full, the
 * fallback reached its 0.34 m/s, and from the hand-back on all four motors at
 * full could not stop it: 0.51 m/s at the floor, where a descent begun
 * slowly would have met it at about 0.4. So the rate is the configured one
 * while RFW_FB_MARGIN_FULL of the range is left above the hover command, and
 * shrinks in proportion below that, to RFW_FB_RATE_MIN_FRAC of it. */
static float fallback_rate(const rfw_vehicle *v)
{
    float rate = v->cfg.fallback_descent_m_s;
    float margin = 1.0f - v->fb.hover_u_t * v->thrust_scale / 65535.0f;
    if (!rfw_is_finite(margin)) {
        return rate;
    }
    return rate * clampf(margin / RFW_FB_MARGIN_FULL, RFW_FB_RATE_MIN_FRAC, 1.0f);
}

static void fallback_control(rfw_vehicle *v, uint64_t now_us, rfw_mixer_in *u)
{
    rfw_fallback *f = &v->fb;
    float rate = fallback_rate(v);
    float e = v->vz.vz_m_s - rate;
    float tilt = clampf(world_z_row(v).z, 0.7f, 1.0f);
    float force = rfw_is_finite(v->acc_g.z) ? -v->acc_g.z : 1.0f;
    f->force_g += (RFW_INNER_DT_S / RFW_FB_FORCE_TAU_S) * (force - f->force_g);
    if (v->vz.valid && v->vz.vz_m_s < 0.0f) {
        /* Still climbing after the entry (cut off in a take-off's climb): the
         * budget is for the highest point, or it runs out in the air. */
        float h = clampf(-v->vz.z_m, 0.0f, RFW_FB_HEIGHT_MAX_M);
        f->height_m = h > f->height_m ? h : f->height_m;
    }
    {
        /* A slower descent needs a longer budget: the budget is for the
         * highest height at the slowest rate yet, never shortened. */
        uint64_t d = fallback_deadline(f, f->height_m, rate);
        f->deadline_us = d > f->deadline_us ? d : f->deadline_us;
    }
    if (v->vz.vz_m_s > 0.5f * rate) {
        f->descending = 1;
    }
    if (!fallback_probe(v, now_us)) {
        /* The integral is for the hover command's error. While the speed
         * error already shrinks at RFW_FB_AZ_CLOSING_M_S2 or more (the
         * proportional term braking a climb, say) it holds: integrated there,
         * a 1.5 m/s climb wound it to its limit and the descent after the
         * apex reached 0.84 m/s. */
        float az = v->vz.az_m_s2;
        int closing = (e < 0.0f && az > RFW_FB_AZ_CLOSING_M_S2) ||
                      (e > 0.0f && az < -RFW_FB_AZ_CLOSING_M_S2);
        if (!closing) {
            f->integral = clampf(f->integral + RFW_FB_KI * e * RFW_INNER_DT_S,
                                 -RFW_FB_INTEGRAL_MAX, RFW_FB_INTEGRAL_MAX);
        }
        f->delta = clampf(RFW_FB_KP * e + f->integral, -RFW_FB_DELTA_MAX, RFW_FB_DELTA_MAX);
        if ((f->descending || now_us - f->t0_us >= RFW_FB_SETTLE_US) &&
            v->vz.vz_m_s < RFW_FB_STILL_FRAC * rate && f->delta < 0.0f) {
            if (f->still_since_us == 0) {
                f->still_since_us = now_us;
            }
        } else {
            f->still_since_us = 0;
        }
    }
    hold_attitude(v);
    v->yaw_rate_ref_dps = 0.0f;
    run_inner_pid(v, u);
    u->u_t = f->hover_u_t * (1.0f + f->delta) / sqrtf(tilt);
}

/* ---------------------------------------------------------------- stepping */

static void motors_off(rfw_vehicle *v, rfw_motor_out *out)
{
    int i;
    memset(&v->u, 0, sizeof v->u);
    memset(&v->u_lp, 0, sizeof v->u_lp);
    memset(&v->u_trend, 0, sizeof v->u_trend);
    memset(&v->u_raw, 0, sizeof v->u_raw);
    for (i = 0; i < 4; i++) {
        v->motor_cmd[i] = 0.0f;
        v->motors.m[i] = 0;
    }
    *out = v->motors;
}

static void update_mode(rfw_vehicle *v, uint64_t now_us)
{
    uint64_t age_us = v->have_pos && now_us >= v->pos_rx_us ? now_us - v->pos_rx_us : UINT64_MAX;
    uint64_t timeout_us = (uint64_t)v->cfg.position_timeout_ms * 1000u;
    uint64_t cutoff_us = (uint64_t)v->cfg.position_cutoff_ms * 1000u;
    int can_fly = v->armed && v->sp.base_thrust > 0;

    switch (v->mode) {
    case RFW_MODE_IDLE:
    case RFW_MODE_CUT:
        if (can_fly && age_us < timeout_us) {
            reset_controllers(v);
            v->mode = RFW_MODE_FLY;
        }
        break;
    case RFW_MODE_FLY:
        if (!can_fly) {
            v->mode = RFW_MODE_IDLE;
        } else if (age_us >= timeout_us) {
            v->mode = RFW_MODE_FALLBACK;
            fallback_enter(v, now_us);
            hold_enter(v);
            v->count.watchdog_fallbacks++;
            /* PID flies the fallback's attitude and rate loops itself: their
             * integrators go on holding the trim, and a seed would only
             * cancel the new attitude reference (at a manoeuvre's tilt it
             * held the vehicle over for seconds). Another controller's
             * output is taken over by seeding the reset rate loops. */
            if (v->ctrl != RFW_CTRL_PID) {
                reset_pids(v);
                v->seed_pending = 1;
            } else {
                /* The reference changes at once: no derivative kick from it
                 * (a 13-degree change was 97 000 units for one step). */
                v->pid[RFW_PID_ROLL_RATE].has_prev = 0;
                v->pid[RFW_PID_PITCH_RATE].has_prev = 0;
                v->pid[RFW_PID_YAW_RATE].has_prev = 0;
            }
        }
        break;
    case RFW_MODE_FALLBACK:
        if (!can_fly) {
            v->mode = RFW_MODE_IDLE;
        } else if (age_us < timeout_us) {
            v->mode = RFW_MODE_FLY;
            if (!v->fb.fresh_sp) {
                /* No setpoint since the fallback began: the last one is from before
                 * the ground station went quiet, and the vehicle has drifted and
                 * descended since. Hold where it is instead of flying back to it
                 * (a low vehicle thrown at a stale point can hit the floor). */
                v->sp.x = v->pos_m.x;
                v->sp.y = v->pos_m.y;
                v->sp.z = v->pos_m.z;
                v->sp.yaw = rfw_wrap_pi(v->yaw_mocap);
            }
            if (v->ctrl != RFW_CTRL_PID) {
                rfw_sgsf_reset(&v->sgsf);
            }
            forget_position_errors(v);
            v->outer_phase = 0;
            v->seed_pending = 1;
            v->z_handback = v->ctrl == RFW_CTRL_PID;
        } else if (v->fb.touchdown) {
            /* On the floor: motors off and disarmed, as after a cut, but
             * this one is a landing. */
            v->mode = RFW_MODE_IDLE;
            v->armed = 0;
            v->count.watchdog_landings++;
        } else if (age_us >= cutoff_us || now_us >= v->fb.deadline_us) {
            v->mode = RFW_MODE_CUT;
            v->armed = 0;
            v->count.watchdog_cuts++;
        }
        break;
    }
}

/* In the air the accelerometer reads gravity only when the vehicle does not
 * accelerate; in a manoeuvre it reads mostly thrust, along body z (all of
 * it without drag), and Mahony's correction pulls the estimate towards
 * level while the vehicle is still over. With positions the error stays
 * bounded (the position loops close around it, and the horizontal
 * estimator's bias takes in its steady part); without them nothing would:
 * in a fallback entered at 13 degrees the estimate read level with the
 * vehicle still 7 degrees over. So once positions are RFW_TILT_ACC_MAX_AGE_US
 * old the gyro alone carries the attitude, less the bias the filter holds,
 * until they are back. On the ground (IDLE, CUT) the vehicle is at rest
 * and the correction always runs. */
static int position_fresh(const rfw_vehicle *v, uint64_t now_us)
{
    return v->have_pos && now_us >= v->pos_rx_us &&
           now_us - v->pos_rx_us < RFW_TILT_ACC_MAX_AGE_US;
}

static int tilt_from_accelerometer(const rfw_vehicle *v, uint64_t now_us)
{
    if (v->mode != RFW_MODE_FLY && v->mode != RFW_MODE_FALLBACK) {
        return 1;
    }
    return position_fresh(v, now_us);
}

/* In FLY the z loop flies the last position until the watchdog's fallback,
 * 300 ms later. A position that no longer moves holds the loop's error, so
 * its derivative, which brakes a descent, drops to zero and its command
 * freezes: a vehicle sinking at 0.36 m/s 14 cm up (radiod's landing when a
 * dongle was unplugged, chaos seed 200), or under a battery sag with the
 * derivative holding it up (seeds 207, 471, 869: 0.5 m/s, the command fell
 * by 7000 units), sped up unseen and met the floor at 0.5-0.7 m/s before the
 * fallback could brake. So once the last position is as old as the tilt
 * filter's limit, the z loop flies the vertical estimator's height (the
 * accelerometer, dead-reckoned from the last position fused) until a fresh
 * position comes. Both switches skip one derivative: the two heights differ
 * by what was flown since the last position, and a derivative across that
 * would be a kick (15000 units per cm). With positions nothing changes. */
static void choose_z_feedback(rfw_vehicle *v, uint64_t now_us)
{
    uint8_t blind = v->mode == RFW_MODE_FLY && v->vz.valid && !position_fresh(v, now_us);
    if (blind != v->z_blind) {
        v->pid[RFW_PID_Z].has_prev = 0;
        v->z_blind = blind;
    }
}

void rfw_step_500hz(rfw_vehicle *v, uint64_t now_us, const rfw_imu_sample *imu,
                    rfw_motor_out *out)
{
    rfw_vec3 g;
    rfw_mixer_in u;
    float m[4];
    int i;

    v->steps++;
    /* Sensing (5.2): chip frame -> NED body, gravity = -acc (fixes 1, 2). */
    v->gyro_rad_s = rfw_sensor_to_body(imu->gyro_dps);
    v->gyro_rad_s.x *= DEG2RAD;
    v->gyro_rad_s.y *= DEG2RAD;
    v->gyro_rad_s.z *= DEG2RAD;
    v->acc_g = rfw_sensor_to_body(imu->acc_g);
    g.x = -v->acc_g.x;
    g.y = -v->acc_g.y;
    g.z = -v->acc_g.z;
    if (!rfw_is_finite(g.x) || !rfw_is_finite(g.y) || !rfw_is_finite(g.z)) {
        g.x = g.y = g.z = 0.0f;
    }
    if (!tilt_from_accelerometer(v, now_us)) {
        g.x = g.y = g.z = 0.0f;
    }
    if (rfw_is_finite(v->gyro_rad_s.x) && rfw_is_finite(v->gyro_rad_s.y) &&
        rfw_is_finite(v->gyro_rad_s.z)) {
        rfw_mahony_update(&v->mahony, v->gyro_rad_s, g, RFW_INNER_DT_S);
    } else {
        v->gyro_rad_s.x = v->gyro_rad_s.y = v->gyro_rad_s.z = 0.0f;
    }
    v->att = rfw_quat_to_euler(v->mahony.q);
    v->vbat_v = imu->vbat_v;
    vz_update(v);
    xy_update(v);

    update_mode(v, now_us);
    if (v->mode == RFW_MODE_IDLE || v->mode == RFW_MODE_CUT) {
        reset_controllers(v);
        v->seed_pending = 0;
        motors_off(v, out);
        return;
    }

    if (v->mode == RFW_MODE_FALLBACK) {
        fallback_control(v, now_us, &u);
        v->u_raw = u;
        if (v->seed_pending) {
            transfer(v, &u, 1);
            v->seed_pending = 0;
        }
    } else {
        choose_z_feedback(v, now_us);
        run_controller(v, &u);
        v->u_raw = u;
        if (v->seed_pending) {
            transfer(v, &u, 0);
            v->seed_pending = 0;
        }
    }
    v->u = u;
    track_command(v, &u);
    if (v->mode == RFW_MODE_FLY) {
        learn_hover(v);
    }

    /* Thrust compensation (5.3.1) and mixing (5.3.2). */
    v->thrust_scale = 1.0f;
    if (v->cfg.thrust_comp == RFW_THRUST_COMP_SCALE) {
        v->thrust_scale = rfw_thrust_scale(v->vbat_v);
        u.u_t *= v->thrust_scale;
    }
    rfw_mix(&u, m);
    for (i = 0; i < 4; i++) {
        if (v->cfg.thrust_comp == RFW_THRUST_COMP_STOCK) {
            m[i] = rfw_thrust_stock_remap(m[i] < 0.0f ? 0.0f : m[i], v->vbat_v);
        }
        v->motor_cmd[i] = m[i];
        v->motors.m[i] = rfw_motor_clamp(m[i]);
    }
    *out = v->motors;
}

/* ------------------------------------------------------------- port 10 */

static int reply3(uint8_t *r, size_t *rl, uint8_t a, uint8_t b, uint8_t c)
{
    r[0] = a;
    r[1] = b;
    r[2] = c;
    *rl = 3;
    return c;
}

static int reply2(uint8_t *r, size_t *rl, uint8_t a, uint8_t b)
{
    r[0] = a;
    r[1] = b;
    *rl = 2;
    return b;
}

static void select_controller(rfw_vehicle *v, rfw_controller_type t)
{
    if (t == v->ctrl) {
        return;
    }
    v->ctrl = t;
    if (t == RFW_CTRL_PID) {
        reset_pids(v);
    } else if (t == RFW_CTRL_SGSF) {
        rfw_sgsf_reset(&v->sgsf);
    }
    /* Bypass has no state to seed: switching to it is not bumpless. */
    v->seed_pending = (uint8_t)(t != RFW_CTRL_BYPASS);
}

static int port10_ch0(rfw_vehicle *v, const uint8_t *p, size_t len, uint8_t *r, size_t *rl)
{
    uint8_t op = len > 0 ? p[0] : NO_BYTE;
    if (op == 0x00 && len == 1) {
        (void)reply2(r, rl, 0x00, (uint8_t)v->ctrl);
        return RFW_OK;
    }
    if (op == 0x01 && len == 2) {
        if (p[1] > (uint8_t)RFW_CTRL_SGSF) {
            return reply3(r, rl, 0x01, (uint8_t)v->ctrl, RFW_EINVAL);
        }
        select_controller(v, (rfw_controller_type)p[1]);
        return reply3(r, rl, 0x01, (uint8_t)v->ctrl, RFW_OK);
    }
    return reply3(r, rl, op, (uint8_t)v->ctrl, RFW_EINVAL);
}

static int port10_ch1(rfw_vehicle *v, const uint8_t *p, size_t len, uint8_t *r, size_t *rl)
{
    uint8_t which = len > 0 ? p[0] : NO_BYTE;
    if (which == (uint8_t)RFW_CTRL_PID) {
        uint8_t idx = len > 1 ? p[1] : NO_BYTE;
        rfw_pid_gains g;
        if (len != 18) {
            return reply3(r, rl, which, idx, RFW_EINVAL);
        }
        if (idx >= RFW_PID_COUNT) {
            return reply3(r, rl, which, idx, RFW_ERANGE);
        }
        g.kp = rfw_get_f32(p + 2);
        g.ki = rfw_get_f32(p + 6);
        g.kd = rfw_get_f32(p + 10);
        g.i_limit = rfw_get_f32(p + 14);
        if (!gains_valid(&g)) {
            return reply3(r, rl, which, idx, RFW_EINVAL);
        }
        rfw_pid_set_gains(&v->pid[idx], &g);
        return reply3(r, rl, which, idx, RFW_OK);
    }
    if (which == (uint8_t)RFW_CTRL_SGSF) {
        uint8_t row = len > 1 ? p[1] : NO_BYTE;
        uint8_t col = len > 2 ? p[2] : NO_BYTE;
        uint8_t n = len > 3 ? p[3] : 0;
        float k[6];
        unsigned i;
        r[0] = which;
        r[1] = row;
        r[2] = col;
        *rl = 4;
        if (len < 4 || n < 1 || n > 6 || len != 4u + 4u * (size_t)n) {
            r[3] = RFW_EINVAL;
            return RFW_EINVAL;
        }
        if (row >= RFW_SGSF_INPUTS || (unsigned)col + n > RFW_SGSF_COLS) {
            r[3] = RFW_ERANGE;
            return RFW_ERANGE;
        }
        for (i = 0; i < n; i++) {
            k[i] = rfw_get_f32(p + 4 + 4 * i);
            if (!rfw_is_finite(k[i])) {
                r[3] = RFW_EINVAL;
                return RFW_EINVAL;
            }
        }
        for (i = 0; i < n; i++) {
            v->sgsf.k[row][col + i] = k[i];
        }
        r[3] = RFW_OK;
        return RFW_OK;
    }
    /* Bypass has no parameters; anything else is not a controller. */
    return reply3(r, rl, which, len > 1 ? p[1] : NO_BYTE, RFW_EINVAL);
}

static int port10_ch2(rfw_vehicle *v, const uint8_t *p, size_t len, uint8_t *r, size_t *rl)
{
    if (len != 1 || p[0] > 1) {
        return reply2(r, rl, v->thrust_ctrl_enabled, RFW_EINVAL);
    }
    if (p[0] != v->thrust_ctrl_enabled) {
        v->thrust_ctrl_enabled = p[0];
        /* The height loop starts from a clean state and its output is added
         * to the base thrust (thesis B, port 10 ch 2). No bumpless seed: this
         * is the takeoff's hand-over, where the vehicle is still climbing on
         * the table's thrust; a seed would cancel the loop's braking and
         * hold the climb thrust in the integrator (a 0.3 m overshoot that
         * takes seconds to unwind). The final step's base thrust is the
         * ground station's hover trim. */
        if (v->thrust_ctrl_enabled) {
            rfw_pid_reset(&v->pid[RFW_PID_Z]);
            v->sgsf.integ[RFW_S_Z] = 0.0f;
            v->outer_phase = 0;
        }
    }
    return reply2(r, rl, v->thrust_ctrl_enabled, RFW_OK);
}

/* ------------------------------------------------------------- port 11 */

static void comp_enable(rfw_vehicle *v, uint8_t en)
{
    if (en && !v->comp_enabled) {
        /* Starting each agent at its own position keeps the first steps'
         * range residuals small (docs/firmware.md, localization). */
        rfw_vec3 guess = v->pos_m;
        rfw_loc_init(&v->loc, &v->loc.prm, guess);
        v->comp_started = 0;
        v->comp_steps = 0;
    }
    v->comp_enabled = en;
}

static int port11_ch0(rfw_vehicle *v, const uint8_t *p, size_t len, uint8_t *r, size_t *rl)
{
    if (len != 1 || p[0] != 0x00) {
        return reply2(r, rl, len > 0 ? p[0] : NO_BYTE, RFW_EINVAL);
    }
    r[0] = 0x00;
    r[1] = (uint8_t)v->comp;
    r[2] = v->comp_enabled;
    rfw_put_u16(r + 3, v->comp_rate_hz);
    *rl = 5;
    return RFW_OK;
}

/* A neighbour's state (x, y, z, alpha, beta, gamma in f[0..5]) and its range
 * (negative: not carried), unless it is this vehicle's own echoed back. */
static void store_neighbour(rfw_vehicle *v, uint64_t now_us, uint8_t agent, const float *f,
                            float range_m)
{
    rfw_neighbour *nb = &v->nb[agent];
    if (agent == v->loc.prm.agent) {
        return; /* our own state echoed back: not a neighbour */
    }
    nb->valid = 1;
    nb->last_rx_us = now_us;
    nb->s.x_hat = f[0];
    nb->s.y_hat = f[1];
    nb->s.z_hat = f[2];
    nb->s.alpha = f[3];
    nb->s.beta = f[4];
    nb->s.gamma = f[5];
    nb->range_m = range_m;
    nb->has_bias = 0;
    v->count.neighbour_rx++;
}

static int port11_ch1(rfw_vehicle *v, uint64_t now_us, const uint8_t *p, size_t len)
{
    float f[7];
    int i;
    if (len < 2 || p[0] != (uint8_t)v->comp || v->comp != RFW_COMP_LOCALIZATION) {
        return RFW_EINVAL;
    }
    if (len != 30 || p[1] >= RFW_MAX_AGENTS) {
        return RFW_EINVAL;
    }
    for (i = 0; i < 7; i++) {
        f[i] = rfw_get_f32(p + 2 + 4 * i);
        if (!rfw_is_finite(f[i])) {
            v->count.nonfinite++;
            return RFW_EINVAL;
        }
    }
    store_neighbour(v, now_us, p[1], f, f[6]);
    /* The shared bias mode is set fleet-wide, so a neighbour's last field is
     * its bias estimate exactly when ours is sent there too. */
    v->nb[p[1]].has_bias = v->loc.prm.bias_mode == RFW_LOC_BIAS_SHARED;
    return RFW_OK;
}

/* Channel 3 to the vehicle: 1-2 neighbours' states in a 16-bit encoding. The
 * whole packet is checked before any state is stored, so a bad item changes
 * nothing. */
static int port11_ch3(rfw_vehicle *v, uint64_t now_us, const uint8_t *p, size_t len)
{
    float f[RFW_PACKED_STATES_MAX][6];
    uint8_t src[RFW_PACKED_STATES_MAX];
    size_t n, i, k;
    int8_t e;
    if (len < 3 || p[0] != (uint8_t)v->comp || v->comp != RFW_COMP_LOCALIZATION) {
        return RFW_EINVAL;
    }
    e = (int8_t)p[2];
    if (p[1] == RFW_ENC_F32 || !rfw_encoding_valid(p[1], e)) {
        return RFW_EINVAL;
    }
    if (len < 3 + RFW_PACKED_STATE_BYTES || (len - 3) % RFW_PACKED_STATE_BYTES != 0) {
        return RFW_EINVAL;
    }
    n = (len - 3) / RFW_PACKED_STATE_BYTES;
    if (n > RFW_PACKED_STATES_MAX) {
        return RFW_EINVAL;
    }
    for (i = 0; i < n; i++) {
        const uint8_t *it = p + 3 + i * RFW_PACKED_STATE_BYTES;
        if (it[0] >= RFW_MAX_AGENTS) {
            return RFW_EINVAL;
        }
        for (k = 0; k < 6; k++) {
            if (!rfw_decode16(p[1], e, rfw_get_u16(it + 1 + 2 * k), &f[i][k])) {
                v->count.nonfinite++;
                return RFW_EINVAL;
            }
        }
        src[i] = it[0];
    }
    for (i = 0; i < n; i++) {
        store_neighbour(v, now_us, src[i], f[i], -1.0f);
    }
    return RFW_OK;
}

static int port11_ch2(rfw_vehicle *v, uint64_t now_us, const uint8_t *p, size_t len, uint8_t *r,
                      size_t *rl)
{
    uint8_t op = len > 0 ? p[0] : NO_BYTE;
    if (len == 0) {
        return reply2(r, rl, op, RFW_EINVAL);
    }
    switch (op) {
    case 0x00:
        if (len != 2 || p[1] > 1) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        comp_enable(v, p[1]);
        return reply2(r, rl, op, RFW_OK);
    case 0x01: {
        rfw_loc_params prm;
        if (len < 2 || p[1] != (uint8_t)v->comp || v->comp != RFW_COMP_LOCALIZATION ||
            len != 20) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        prm.step_h = rfw_get_f32(p + 2);
        prm.k1 = rfw_get_f32(p + 6);
        prm.k2 = rfw_get_f32(p + 10);
        prm.k3 = rfw_get_f32(p + 14);
        prm.agent = p[18];
        prm.tdma_slot = p[19];
        prm.bias_mode = v->loc.prm.bias_mode; /* opcode 4's, kept */
        prm.bias_gain = v->loc.prm.bias_gain;
        prm.bias_hold_s = v->loc.prm.bias_hold_s;
        prm.bias_gate_speed_m_s = v->loc.prm.bias_gate_speed_m_s;
        prm.bias_gate_residual_m = v->loc.prm.bias_gate_residual_m;
        if (!rfw_loc_params_valid(&prm)) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        v->loc.prm = prm;
        return reply2(r, rl, op, RFW_OK);
    }
    case 0x02: {
        uint16_t hz;
        if (len != 3) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        hz = rfw_get_u16(p + 1);
        if (hz < 1 || hz > 1000) {
            return reply2(r, rl, op, RFW_ERANGE);
        }
        v->comp_rate_hz = hz;
        return reply2(r, rl, op, RFW_OK);
    }
    case 0x03: {
        int8_t e;
        if (len != 4 || p[1] != (uint8_t)v->comp || v->comp != RFW_COMP_LOCALIZATION) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        e = (int8_t)p[3];
        if (!rfw_encoding_valid(p[2], e)) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        v->comp_encoding = p[2];
        v->comp_scale_exp = e;
        return reply2(r, rl, op, RFW_OK);
    }
    case 0x04: {
        rfw_loc_params prm;
        /* 7 bytes: no hold; 11: with the hold; 19: with the hold and the
         * gate (docs/protocol.md). */
        if ((len != 7 && len != 11 && len != 19) || p[1] != (uint8_t)v->comp ||
            v->comp != RFW_COMP_LOCALIZATION) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        prm = v->loc.prm;
        prm.bias_mode = p[2];
        prm.bias_gain = rfw_get_f32(p + 3);
        prm.bias_hold_s = len >= 11 ? rfw_get_f32(p + 7) : 0.0f;
        prm.bias_gate_speed_m_s = len == 19 ? rfw_get_f32(p + 11) : 0.0f;
        prm.bias_gate_residual_m = len == 19 ? rfw_get_f32(p + 15) : 0.0f;
        if (!rfw_loc_params_valid(&prm)) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        v->loc.prm = prm;
        if (prm.bias_mode == RFW_LOC_BIAS_OFF) {
            /* Off is eq. 8.9 exactly, not a frozen correction. */
            v->loc.bias = 0.0f;
            v->loc.bias_dot = 0.0f;
        }
        return reply2(r, rl, op, RFW_OK);
    }
    case 0x05: {
        uint16_t ms;
        if (len != 3) {
            return reply2(r, rl, op, RFW_EINVAL);
        }
        ms = rfw_get_u16(p + 1);
        if (ms != 0 && (ms < RFW_TELEMETRY_PERIOD_MIN_MS || ms > RFW_TELEMETRY_PERIOD_MAX_MS)) {
            return reply2(r, rl, op, RFW_ERANGE);
        }
        if (ms != v->tel_period_ms) {
            v->tel_next_us = now_us; /* the first record at the next chance */
        }
        v->tel_period_ms = ms;
        return reply2(r, rl, op, RFW_OK);
    }
    default:
        return reply2(r, rl, op, RFW_ENOEXEC);
    }
}

/* ------------------------------------------------------------- port 12 */

/* One mocap sample (port 12 channel 0, or this vehicle's item of channel 2). */
static void accept_position(rfw_vehicle *v, uint64_t now_us, rfw_vec3 pos, float yaw)
{
    /* Backward difference between successive mocap samples (7.2.2);
     * a gap longer than the watchdog timeout makes it meaningless. */
    if (v->have_pos && now_us > v->pos_rx_us &&
        now_us - v->pos_rx_us <= (uint64_t)v->cfg.position_timeout_ms * 1000u) {
        float dt = (float)(now_us - v->pos_rx_us) * 1e-6f;
        v->vel_m_s.x = (pos.x - v->pos_m.x) / dt;
        v->vel_m_s.y = (pos.y - v->pos_m.y) / dt;
        v->vel_m_s.z = (pos.z - v->pos_m.z) / dt;
        v->frame_period_s += RFW_FRAME_PERIOD_GAIN *
                             (clampf(dt, RFW_FRAME_PERIOD_MIN_S, RFW_FRAME_PERIOD_MAX_S) -
                              v->frame_period_s);
    } else {
        v->vel_m_s.x = v->vel_m_s.y = v->vel_m_s.z = 0.0f;
    }
    v->pos_m = pos;
    v->yaw_mocap = rfw_wrap_pi(yaw);
    /* No trig here: this runs in the CRTP and param tasks, whose stacks a
     * cosf's argument reduction would take over the budget (81-82 %); the
     * stabilizer step turns it into cos/sin when it fuses the position. */
    v->xy.yaw_off = rfw_wrap_pi(v->att.yaw - v->yaw_mocap);
    v->have_pos = 1;
    v->pos_rx_us = now_us;
    v->count.position_rx++;
}

/* Channel 2: 1-3 items of {id u8, x, y, z i16 mm, yaw i16 in 1e-4 rad}, broadcast to every
 * vehicle on the channel; each takes the item whose id is its address byte. A packet without
 * this vehicle's item is valid and changes nothing. */
static int port12_packed(rfw_vehicle *v, uint64_t now_us, const uint8_t *p, size_t len)
{
    size_t i;
    if (len == 0 || len > RFW_PACKED_POS_MAX * RFW_PACKED_POS_BYTES ||
        len % RFW_PACKED_POS_BYTES != 0) {
        return RFW_EINVAL;
    }
    for (i = 0; i < len; i += RFW_PACKED_POS_BYTES) {
        const uint8_t *it = p + i;
        if (it[0] == v->cfg.address_id) {
            rfw_vec3 pos;
            pos.x = (float)(int16_t)rfw_get_u16(it + 1) / 1000.0f;
            pos.y = (float)(int16_t)rfw_get_u16(it + 3) / 1000.0f;
            pos.z = (float)(int16_t)rfw_get_u16(it + 5) / 1000.0f;
            accept_position(v, now_us, pos, (float)(int16_t)rfw_get_u16(it + 7) / 10000.0f);
            return RFW_OK;
        }
    }
    return RFW_OK;
}

static int port12(rfw_vehicle *v, uint64_t now_us, uint8_t ch, const uint8_t *p, size_t len)
{
    float f[4];
    int i;
    if (ch == 2) {
        return port12_packed(v, now_us, p, len);
    }
    if (ch > 2) {
        return RFW_ENOENT;
    }
    if ((ch == 0 && len != 16) || (ch == 1 && len != 19)) {
        return RFW_EINVAL;
    }
    for (i = 0; i < 4; i++) {
        f[i] = rfw_get_f32(p + 4 * i);
        if (!rfw_is_finite(f[i])) {
            v->count.nonfinite++;
            return RFW_EINVAL;
        }
    }
    if (ch == 0) {
        rfw_vec3 pos;
        pos.x = f[0];
        pos.y = f[1];
        pos.z = f[2];
        accept_position(v, now_us, pos, f[3]);
        return RFW_OK;
    }
    v->sp.x = f[0];
    v->sp.y = f[1];
    v->sp.z = f[2];
    v->sp.yaw = rfw_wrap_pi(f[3]);
    v->sp.base_thrust = rfw_get_u16(p + 16);
    v->sp.flags = p[18];
    v->have_sp = 1;
    /* Only an explicit takeoff arms (RFW_SP_FLAG_ARM): a stream that goes on
     * after a reboot, a cut or a fallback touchdown must not restart the
     * motors. A base thrust of 0 is "on the ground" and disarms. */
    if (p[18] & RFW_SP_FLAG_ARM) {
        v->armed = 1;
    }
    if (v->sp.base_thrust == 0) {
        v->armed = 0;
    }
    if (v->mode == RFW_MODE_FALLBACK) {
        v->fb.fresh_sp = 1;
    }
    if (p[18] & RFW_SP_FLAG_RESET) {
        reset_controllers(v);
        v->seed_pending = 0;
    }
    v->count.setpoint_rx++;
    return RFW_OK;
}

int rfw_handle_packet(rfw_vehicle *v, uint64_t now_us, uint8_t port, uint8_t channel,
                      const uint8_t *payload, size_t len, uint8_t *reply_buf,
                      size_t *reply_len)
{
    int st;
    *reply_len = 0;
    if (len > RFW_MAX_PAYLOAD) {
        v->count.rejected++;
        return RFW_E2BIG;
    }
    if (payload == NULL && len > 0) {
        v->count.rejected++;
        return RFW_EINVAL;
    }
    switch (port) {
    case RFW_PORT_CONTROLLER:
        if (channel == 0) {
            st = port10_ch0(v, payload, len, reply_buf, reply_len);
        } else if (channel == 1) {
            st = port10_ch1(v, payload, len, reply_buf, reply_len);
        } else if (channel == 2) {
            st = port10_ch2(v, payload, len, reply_buf, reply_len);
        } else {
            st = RFW_ENOENT;
        }
        break;
    case RFW_PORT_COMPUTATION:
        if (channel == 0) {
            st = port11_ch0(v, payload, len, reply_buf, reply_len);
        } else if (channel == 1) {
            st = port11_ch1(v, now_us, payload, len);
        } else if (channel == 2) {
            st = port11_ch2(v, now_us, payload, len, reply_buf, reply_len);
        } else if (channel == 3) {
            st = port11_ch3(v, now_us, payload, len);
        } else {
            st = RFW_ENOENT;
        }
        break;
    case RFW_PORT_COMMANDER:
        st = port12(v, now_us, channel, payload, len);
        break;
    default:
        st = RFW_ENOENT;
        break;
    }
    if (st != RFW_OK) {
        v->count.rejected++;
    }
    return st;
}

/* --------------------------------------------------------- computation */

uint32_t rfw_computation_period_us(const rfw_vehicle *v)
{
    return 1000000u / (uint32_t)v->comp_rate_hz;
}

void rfw_set_range(rfw_vehicle *v, uint64_t now_us, float range_m)
{
    (void)now_us;
    if (rfw_is_finite(range_m) && range_m >= 0.0f) {
        v->range_m = range_m;
        v->have_range = 1;
    }
}

/* This vehicle's state in its 16-bit encoding (channel 3); 0 when a value
 * does not fit, and then the caller sends f32 on channel 1 instead. */
static int put_compact(const rfw_vehicle *v, uint8_t *out)
{
    const rfw_loc_shared *s = &v->loc.s;
    float f[7];
    uint16_t c[7];
    int k;
    f[0] = s->x_hat;
    f[1] = s->y_hat;
    f[2] = s->z_hat;
    f[3] = s->alpha;
    f[4] = s->beta;
    f[5] = s->gamma;
    f[6] = v->range_m;
    for (k = 0; k < 7; k++) {
        if (!rfw_encode16(v->comp_encoding, v->comp_scale_exp, f[k], &c[k])) {
            return 0;
        }
    }
    out[0] = (uint8_t)RFW_COMP_LOCALIZATION;
    out[1] = v->comp_encoding;
    out[2] = (uint8_t)v->comp_scale_exp;
    out[3] = v->loc.prm.agent;
    for (k = 0; k < 7; k++) {
        rfw_put_u16(out + 4 + 2 * k, c[k]);
    }
    return 1;
}

static uint16_t sat_u16(uint32_t n)
{
    return n > 0xFFFFu ? (uint16_t)0xFFFFu : (uint16_t)n;
}

/* The telemetry record (opcode 5, docs/protocol.md): what radiod's 10 Hz
 * health log block carries, in 12 bytes so that it fits beside a compact
 * state. */
static void put_telemetry(const rfw_vehicle *v, uint64_t now_us, uint8_t *out)
{
    uint32_t ms = (uint32_t)((now_us / 1000u) & 0xFFFFFFu);
    float mv = v->vbat_v * 1000.0f + 0.5f;
    out[0] = (uint8_t)(ms & 0xFFu);
    out[1] = (uint8_t)((ms >> 8) & 0xFFu);
    out[2] = (uint8_t)((ms >> 16) & 0xFFu);
    out[3] = (uint8_t)v->mode;
    rfw_put_u16(out + 4, sat_u16(v->count.watchdog_fallbacks));
    rfw_put_u16(out + 6, sat_u16(v->count.watchdog_cuts));
    rfw_put_u16(out + 8, v->sp.base_thrust);
    /* NaN and negative voltages read 0; !(x >= y) is true for NaN */
    rfw_put_u16(out + 10, !(mv >= 0.0f) ? (uint16_t)0 : mv >= 65535.0f ? (uint16_t)0xFFFFu
                                                                        : (uint16_t)mv);
}

static int comp_state(rfw_vehicle *v, uint64_t now_us, uint8_t *out, size_t *out_len);

int rfw_computation_step(rfw_vehicle *v, uint64_t now_us, uint8_t *out, size_t *out_len)
{
    int ch = comp_state(v, now_us, out, out_len);
    uint64_t period, late_us;
    if (v->tel_period_ms == 0 || now_us < v->tel_next_us) {
        return ch;
    }
    period = (uint64_t)v->tel_period_ms * 1000u;
    if (ch == 3 && *out_len == RFW_COMPACT_STATE_BYTES) {
        put_telemetry(v, now_us, out + RFW_COMPACT_STATE_BYTES);
        *out_len = RFW_COMPACT_STATE_BYTES + RFW_TELEMETRY_BYTES;
    } else if (ch == 0) {
        /* No compact state is expected while the computation is off or
         * sends f32; while one is, wait at most two of its periods. */
        int compact_expected = v->comp == RFW_COMP_LOCALIZATION && v->comp_enabled &&
                               v->have_pos && v->have_range &&
                               v->comp_encoding != RFW_ENC_F32;
        late_us = compact_expected ? 2u * (uint64_t)rfw_computation_period_us(v) : 0u;
        if (now_us < v->tel_next_us + late_us) {
            return 0;
        }
        out[0] = (uint8_t)RFW_COMP_NONE;
        put_telemetry(v, now_us, out + 1);
        *out_len = RFW_TELEMETRY_ALONE_BYTES;
        ch = 3;
    } else {
        return ch; /* an f32 state fills its packet: the record waits */
    }
    v->tel_next_us += period;
    if (v->tel_next_us <= now_us) {
        v->tel_next_us = now_us + period; /* behind by a period: no burst */
    }
    return ch;
}

static int comp_state(rfw_vehicle *v, uint64_t now_us, uint8_t *out, size_t *out_len)
{
    rfw_loc_shared nb[RFW_MAX_AGENTS];
    float nb_bias[RFW_MAX_AGENTS];
    uint64_t period = rfw_computation_period_us(v);
    uint64_t stale_us = (uint64_t)v->cfg.neighbour_timeout_ms * 1000u;
    int n = 0, i;

    *out_len = 0;
    if (v->comp != RFW_COMP_LOCALIZATION || !v->comp_enabled) {
        return 0;
    }
    if (!v->comp_started) {
        v->comp_started = 1;
        v->comp_next_us = now_us;
    }
    if (now_us < v->comp_next_us) {
        return 0;
    }
    v->comp_next_us += period;
    if (v->comp_next_us <= now_us) {
        /* fell behind by more than a period: skip, do not burst */
        v->comp_next_us = now_us + period;
    }
    for (i = 0; i < RFW_MAX_AGENTS; i++) {
        if (v->nb[i].valid && now_us - v->nb[i].last_rx_us > stale_us) {
            v->nb[i].valid = 0;
        }
        if (v->nb[i].valid && i != v->loc.prm.agent) {
            /* A neighbour whose bias we do not have counts as agreeing. */
            nb_bias[n] = v->nb[i].has_bias ? v->nb[i].range_m : v->loc.bias;
            nb[n++] = v->nb[i].s;
        }
    }
    if (!v->have_pos || !v->have_range) {
        return 0;
    }
    rfw_loc_step_bias(&v->loc, v->pos_m, v->range_m, nb, n, nb_bias);
    v->comp_steps++;
    if (v->comp_encoding != RFW_ENC_F32 && put_compact(v, out)) {
        *out_len = RFW_COMPACT_STATE_BYTES;
        return 3;
    }
    out[0] = (uint8_t)RFW_COMP_LOCALIZATION;
    out[1] = v->loc.prm.agent;
    rfw_put_f32(out + 2, v->loc.s.x_hat);
    rfw_put_f32(out + 6, v->loc.s.y_hat);
    rfw_put_f32(out + 10, v->loc.s.z_hat);
    rfw_put_f32(out + 14, v->loc.s.alpha);
    rfw_put_f32(out + 18, v->loc.s.beta);
    rfw_put_f32(out + 22, v->loc.s.gamma);
    rfw_put_f32(out + 26, v->loc.prm.bias_mode == RFW_LOC_BIAS_SHARED ? v->loc.bias : v->range_m);
    *out_len = 30;
    return 1;
}

/* ------------------------------------------------------------- accessors */

void rfw_get_state(const rfw_vehicle *v, rfw_state *s)
{
    s->have_position = v->have_pos;
    s->pos_m = v->pos_m;
    s->vel_m_s = v->vel_m_s;
    s->yaw_mocap = v->yaw_mocap;
    s->attitude = v->att;
    s->rate_rad_s = v->gyro_rad_s;
    s->mode = v->mode;
}

void rfw_get_setpoint(const rfw_vehicle *v, rfw_setpoint *sp)
{
    *sp = v->sp;
}

void rfw_set_setpoint(rfw_vehicle *v, const rfw_setpoint *sp)
{
    if (!rfw_is_finite(sp->x) || !rfw_is_finite(sp->y) || !rfw_is_finite(sp->z) ||
        !rfw_is_finite(sp->yaw)) {
        v->count.nonfinite++;
        return;
    }
    v->sp.x = sp->x;
    v->sp.y = sp->y;
    v->sp.z = sp->z;
    v->sp.yaw = rfw_wrap_pi(sp->yaw);
    v->sp.base_thrust = sp->base_thrust;
    if (v->mode == RFW_MODE_FALLBACK) {
        v->fb.fresh_sp = 1;
    }
}

void rfw_get_mixer_input(const rfw_vehicle *v, rfw_mixer_in *u)
{
    *u = v->u;
    u->u_t *= v->thrust_scale;
}

void rfw_get_log_telemetry(const rfw_vehicle *v, rfw_log *log)
{
    int i, n = 0;
    log->mode = v->mode;
    log->controller = v->ctrl;
    log->setpoint = v->sp;
    log->roll_ref_deg = v->roll_ref_deg;
    log->pitch_ref_deg = v->pitch_ref_deg;
    log->yaw_rate_ref_dps = v->yaw_rate_ref_dps;
    log->roll_rate_ref_dps = v->roll_rate_ref_dps;
    log->pitch_rate_ref_dps = v->pitch_rate_ref_dps;
    log->z_thrust = v->z_thrust;
    for (i = 0; i < RFW_PID_COUNT; i++) {
        log->pid_out[i] = v->pid[i].output;
    }
    log->u = v->u;
    log->thrust_scale = v->thrust_scale;
    for (i = 0; i < 4; i++) {
        log->motors[i] = v->motors.m[i];
    }
    log->loc = v->loc.s;
    log->loc_range_m = v->range_m;
    log->loc_bias_m = v->loc.bias;
    for (i = 0; i < RFW_MAX_AGENTS; i++) {
        n += v->nb[i].valid ? 1 : 0;
    }
    log->loc_neighbours = (uint8_t)n;
}

void rfw_get_log(const rfw_vehicle *v, rfw_log *log)
{
    int i;
    memset(log, 0, sizeof *log);
    rfw_get_log_telemetry(v, log);
    for (i = 0; i < RFW_PID_COUNT; i++) {
        log->pid_p[i] = v->pid[i].p_term;
        log->pid_i[i] = v->pid[i].i_term;
        log->pid_d[i] = v->pid[i].d_term;
    }
    memcpy(log->sgsf_u, v->sgsf.u, sizeof log->sgsf_u);
    memcpy(log->sgsf_xi, v->sgsf.xi, sizeof log->sgsf_xi);
    log->loc_a = v->loc.a;
    log->loc_mu = v->loc.mu;
}
