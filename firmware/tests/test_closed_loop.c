/* Closed-loop check of every sign in the chain: a rigid-body model built
 * from the thesis's linearised input gains (eq. 7.6: p' = 0.0092 u_A,
 * q' = 0.0091 u_E, r' = 0.0029 u_R, thrust 0.0003 m/s^2 per unit along
 * -z_body) flown by the core through its real interfaces: chip-frame IMU
 * samples in, port 12 packets at 100 Hz, motor commands out and un-mixed. */
#include "test.h"
#include "util.h"

#include <stdlib.h>
#include <string.h>

typedef struct {
    float mf[4];     /* motor commands after the motor lag */
    rfw_vec3 p, v;   /* NED */
    rfw_quat q;      /* body -> NED */
    rfw_vec3 w;      /* body rates, rad/s */
} body;

static rfw_vec3 rotate(rfw_quat q, rfw_vec3 a)
{
    /* R(q) a */
    float ww = q.w, x = q.x, y = q.y, z = q.z;
    rfw_vec3 r;
    r.x = (ww * ww + x * x - y * y - z * z) * a.x + 2.0f * (x * y - ww * z) * a.y +
          2.0f * (x * z + ww * y) * a.z;
    r.y = 2.0f * (x * y + ww * z) * a.x + (ww * ww - x * x + y * y - z * z) * a.y +
          2.0f * (y * z - ww * x) * a.z;
    r.z = 2.0f * (x * z - ww * y) * a.x + 2.0f * (y * z + ww * x) * a.y +
          (ww * ww - x * x - y * y + z * z) * a.z;
    return r;
}

static void body_step(body *b, const rfw_motor_out *m, float dt, rfw_imu_sample *imu)
{
    /* First-order motor response, tau = 0.0703 s (table 6.2a): without
     * it the stock rate-loop D gain would chatter at the Nyquist rate. */
    const float tau = 0.0703f;
    float m1, m2, m3, m4, ut, ua, ue, ur;
    int k;
    for (k = 0; k < 4; k++) {
        b->mf[k] += ((float)m->m[k] - b->mf[k]) * dt / tau;
    }
    m1 = b->mf[0];
    m2 = b->mf[1];
    m3 = b->mf[2];
    m4 = b->mf[3];
    ut = (m1 + m2 + m3 + m4) / 4.0f;
    ua = (m3 + m4 - m1 - m2) / 2.0f;
    ue = (m1 + m4 - m2 - m3) / 2.0f;
    ur = (m1 + m3 - m2 - m4) / 4.0f;
    rfw_vec3 f = {0.0f, 0.0f, -0.0003f * ut}, a, wd;
    rfw_quat q = b->q, d;
    float n;
    a = rotate(q, f);
    a.z += 9.81f;
    b->v.x += a.x * dt;
    b->v.y += a.y * dt;
    b->v.z += a.z * dt;
    b->p.x += b->v.x * dt;
    b->p.y += b->v.y * dt;
    b->p.z += b->v.z * dt;
    b->w.x += 0.0092f * ua * dt;
    b->w.y += 0.0091f * ue * dt;
    b->w.z += 0.0029f * ur * dt;
    d.w = 0.5f * (-q.x * b->w.x - q.y * b->w.y - q.z * b->w.z);
    d.x = 0.5f * (q.w * b->w.x + q.y * b->w.z - q.z * b->w.y);
    d.y = 0.5f * (q.w * b->w.y - q.x * b->w.z + q.z * b->w.x);
    d.z = 0.5f * (q.w * b->w.z + q.x * b->w.y - q.y * b->w.x);
    q.w += d.w * dt;
    q.x += d.x * dt;
    q.y += d.y * dt;
    q.z += d.z * dt;
    n = 1.0f / sqrtf(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z);
    q.w *= n;
    q.x *= n;
    q.y *= n;
    q.z *= n;
    b->q = q;
    /* The IMU, on the chip's axes. The accelerometer reports the
     * quasi-static reading -R^T [0 0 1] g: an ideal thrust-only body would
     * read thrust along z_b whatever its tilt, which tells the filter
     * nothing; real rotors add drag terms that make tilt observable. */
    {
        rfw_quat qc = {q.w, -q.x, -q.y, -q.z};
        rfw_vec3 down = {0.0f, 0.0f, 1.0f}, gb = rotate(qc, down);
        rfw_vec3 sf = {-gb.x, -gb.y, -gb.z};
        rfw_vec3 wd_dps;
        wd = b->w;
        wd_dps.x = wd.x * 57.2957795f;
        wd_dps.y = wd.y * 57.2957795f;
        wd_dps.z = wd.z * 57.2957795f;
        body_to_sensor(sf, imu->acc_g);
        body_to_sensor(wd_dps, imu->gyro_dps);
        imu->vbat_v = 3.7f;
    }
}

/* RFW_TRACE=1 prints the flight every 0.2 s; RFW_YAW=<rad> changes the yaw setpoint. */
static rfw_vehicle cv;

/* Flies from an offset start to the setpoint; returns the final error. */
static void sgsf_write(rfw_vehicle *v, uint8_t row, uint8_t col, float k)
{
    uint8_t b[8], r[RFW_MAX_PAYLOAD];
    size_t rl;
    b[0] = 2;
    b[1] = row;
    b[2] = col;
    b[3] = 1;
    rfw_put_f32(b + 4, k);
    CHECK(send(v, 0, 10, 1, b, 8, r, &rl) == RFW_OK);
}

static float fly(uint8_t ctrl, int soften_xy, float seconds, float *yaw_err, float *max_tilt)
{
    rfw_config cfg;
    body b;
    rfw_imu_sample imu;
    rfw_motor_out m;
    rfw_euler e;
    uint8_t sel[2] = {1, 0}, r[RFW_MAX_PAYLOAD];
    size_t rl;
    uint64_t now = 0;
    int i, n = (int)(seconds * 500.0f);
    const float sx = 0.0f, sy = 0.0f, sz = -1.0f;
    const float syaw = getenv("RFW_YAW") ? (float)atof(getenv("RFW_YAW")) : 0.5f;
    float ex, ey, ez;

    memset(&b, 0, sizeof b);
    b.p.x = 0.3f;
    b.p.y = -0.2f;
    b.p.z = -0.8f;
    b.q.w = 1.0f;
    rfw_config_default(&cfg);
    cfg.thrust_comp = RFW_THRUST_COMP_NONE;
    rfw_init(&cv, &cfg);
    sel[1] = ctrl;
    send(&cv, 0, 10, 0, sel, 2, r, &rl);
    if (soften_xy) {
        /* halve K_s's x and y position gains over the wire (see below) */
        sgsf_write(&cv, 2, RFW_S_X, -2500.0f);
        sgsf_write(&cv, 1, RFW_S_Y, 2560.0f);
    }
    memset(&m, 0, sizeof m);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    /* let the filter settle on the ground before arming */
    for (i = 0; i < 500; i++) {
        now += 2000u;
        rfw_step_500hz(&cv, now, &imu, &m);
    }
    /* hover thrust of the model: 9.81 / 0.0003 */
    send_setpoint(&cv, now, sx, sy, sz, syaw, 32700, RFW_SP_FLAG_RESET | RFW_SP_FLAG_ARM);
    *max_tilt = 0.0f;
    for (i = 0; i < n; i++) {
        if (i % 5 == 0) {
            e = rfw_quat_to_euler(b.q);
            send_position(&cv, now, b.p.x, b.p.y, b.p.z, e.yaw);
        }
        now += 2000u;
        rfw_step_500hz(&cv, now, &imu, &m);
        body_step(&b, &m, 0.002f, &imu);
        e = rfw_quat_to_euler(b.q);
        if (getenv("RFW_TRACE") && i % 100 == 0) {
            printf("t=%.1f p=(%.3f %.3f %.3f) v=(%.2f %.2f %.2f) rpy=(%.1f %.1f %.1f) est=(%.1f %.1f) u=(%.0f %.0f %.0f %.0f) refs r%.1f p%.1f\n",
                   (double)i * 0.002, (double)b.p.x, (double)b.p.y, (double)b.p.z, (double)b.v.x,
                   (double)b.v.y, (double)b.v.z, (double)(e.roll * 57.3f), (double)(e.pitch * 57.3f),
                   (double)(e.yaw * 57.3f), (double)(cv.att.roll * 57.3f), (double)(cv.att.pitch * 57.3f),
                   (double)cv.u.u_t, (double)cv.u.u_a, (double)cv.u.u_e, (double)cv.u.u_r,
                   (double)cv.roll_ref_deg, (double)cv.pitch_ref_deg);
        }
        if (fabsf(e.roll) > *max_tilt) {
            *max_tilt = fabsf(e.roll);
        }
        if (fabsf(e.pitch) > *max_tilt) {
            *max_tilt = fabsf(e.pitch);
        }
    }
    e = rfw_quat_to_euler(b.q);
    *yaw_err = fabsf(rfw_wrap_pi(e.yaw - syaw));
    ex = b.p.x - sx;
    ey = b.p.y - sy;
    ez = b.p.z - sz;
    return sqrtf(ex * ex + ey * ey + ez * ez);
}

static void test_closed_loop_pid_hover(void)
{
    float yaw_err, tilt, err = fly(RFW_CTRL_PID, 0, 10.0f, &yaw_err, &tilt);
    printf("  PID : position error %.3f m, yaw error %.3f rad, max tilt %.1f deg\n",
           (double)err, (double)yaw_err, (double)(tilt * 57.3f));
    CHECK(err < 0.05f);
    CHECK(yaw_err < 0.05f);
    CHECK(tilt < DEG(30.0f));
    CHECK(cv.mode == RFW_MODE_FLY);
}

/* The printed K_s rows for x and y are not stable on the drag-free model
 * of eq. 7.6, whatever the sign convention: for x'''' + b K_q x''' +
 * b K_th x'' + b g K_u x' + b g K_x x the Routh condition reduces (for any
 * b) to K_th K_u > K_q K_x, and 6825 * 1500 < 2340 * 5000, 8173 * 1500 <
 * 2400 * 5119. On the vehicle, drag on the translational axes supplies the
 * missing damping (the thesis reports SGSF oscillating more than PID).
 * So the sign test flies K_s with halved position gains. */
static void test_sgsf_xy_rows_need_damping(void)
{
    float k[4][24];
    rfw_sgsf_default_gains(k);
    CHECK(k[2][RFW_S_THETA] * -k[2][RFW_S_U] < k[2][RFW_S_Q] * -k[2][RFW_S_X]);
    CHECK(k[1][RFW_S_PHI] * k[1][RFW_S_V] < k[1][RFW_S_P] * k[1][RFW_S_Y]);
    CHECK(k[2][RFW_S_THETA] * -k[2][RFW_S_U] > k[2][RFW_S_Q] * 2500.0f);
    CHECK(k[1][RFW_S_PHI] * k[1][RFW_S_V] > k[1][RFW_S_P] * 2560.0f);
}

static void test_closed_loop_sgsf_hover(void)
{
    float yaw_err, tilt, err = fly(RFW_CTRL_SGSF, 1, 10.0f, &yaw_err, &tilt);
    printf("  SGSF: position error %.3f m, yaw error %.3f rad, max tilt %.1f deg\n",
           (double)err, (double)yaw_err, (double)(tilt * 57.3f));
    CHECK(err < 0.05f);
    CHECK(yaw_err < 0.05f);
    CHECK(tilt < DEG(30.0f));
    CHECK(cv.mode == RFW_MODE_FLY);
}

void suite_closed_loop(void)
{
    RUN(test_closed_loop_pid_hover);
    RUN(test_sgsf_xy_rows_need_damping);
    RUN(test_closed_loop_sgsf_hover);
}
