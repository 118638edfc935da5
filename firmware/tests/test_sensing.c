/* Appendix A: one test per firmware inconsistency 1-5, plus the two ground
 * station ones (6, 7) whose fix lives in what the firmware expects. */
#include "test.h"
#include "util.h"

#include <string.h>

static rfw_vec3 v3(float x, float y, float z)
{
    rfw_vec3 v;
    v.x = x;
    v.y = y;
    v.z = z;
    return v;
}

/* Inconsistency 1: the chip's x is left and z up; the body frame is NED. */
static void test_a1_sensor_to_body_axes(void)
{
    float s[3];
    rfw_vec3 b, st;
    /* level at rest: the chip reads +1 g on its z (up) axis */
    float level[3] = {0.0f, 0.0f, 1.0f};
    b = rfw_sensor_to_body(level);
    CHECK_NEAR(b.x, 0.0f, 0.0);
    CHECK_NEAR(b.y, 0.0f, 0.0);
    CHECK_NEAR(b.z, -1.0f, 0.0); /* specific force points up = -z in NED */
    st = rfw_sensor_to_body_stock(level);
    CHECK_NEAR(st.z, 1.0f, 0.0); /* stock: a z-up frame, roll of 180 deg */

    /* each body rate, expressed on the physical chip axes, comes back */
    body_to_sensor(v3(10.0f, 0.0f, 0.0f), s);
    b = rfw_sensor_to_body(s);
    CHECK_NEAR(b.x, 10.0f, 0.0);
    body_to_sensor(v3(0.0f, 10.0f, 0.0f), s);
    b = rfw_sensor_to_body(s);
    st = rfw_sensor_to_body_stock(s);
    CHECK_NEAR(b.y, 10.0f, 0.0);
    CHECK_NEAR(st.y, -10.0f, 0.0); /* why stock negated q (inconsistency 5) */
    body_to_sensor(v3(0.0f, 0.0f, 10.0f), s);
    b = rfw_sensor_to_body(s);
    st = rfw_sensor_to_body_stock(s);
    CHECK_NEAR(b.z, 10.0f, 0.0);
    CHECK_NEAR(st.z, -10.0f, 0.0); /* why stock negated u_R (inconsistency 4) */
}

/* Inconsistency 2: the filter must be fed gravity, -a. */
static void test_a2_mahony_fed_gravity(void)
{
    rfw_imu_sample imu;
    rfw_mahony good, bad;
    rfw_vec3 a, g, zero = v3(0.0f, 0.0f, 0.0f);
    rfw_euler eg, eb;
    int i;
    imu_at(&imu, DEG(-8.0f), DEG(10.0f), 0.0f, 0.0f, 0.0f);
    a = rfw_sensor_to_body(imu.acc_g);
    g = v3(-a.x, -a.y, -a.z);
    rfw_mahony_init(&good, 0.8f, 0.002f);
    rfw_mahony_init(&bad, 0.8f, 0.002f);
    for (i = 0; i < 5000; i++) { /* 10 s at 500 Hz */
        rfw_mahony_update(&good, zero, g, 0.002f);
        rfw_mahony_update(&bad, zero, a, 0.002f);
    }
    eg = rfw_quat_to_euler(good.q);
    eb = rfw_quat_to_euler(bad.q);
    CHECK_NEAR(eg.pitch, DEG(10.0f), DEG(0.2f));
    CHECK_NEAR(eg.roll, DEG(-8.0f), DEG(0.2f));
    /* fed the raw accelerometer, the estimate ends near upside down */
    CHECK(fabsf(eb.roll) > DEG(90.0f) || fabsf(eb.pitch - DEG(10.0f)) > DEG(30.0f));
}

/* Inconsistency 3: pitch = asin(-2(q1 q3 - q0 q2)). */
static void test_a3_pitch_sign(void)
{
    /* nose up by 10 deg: rotation of +10 deg about body y */
    rfw_quat q;
    rfw_euler e;
    float bxz;
    q.w = cosf(DEG(5.0f));
    q.x = 0.0f;
    q.y = sinf(DEG(5.0f));
    q.z = 0.0f;
    /* the body x axis in NED, R e_x, must point up (negative z) */
    bxz = 2.0f * (q.x * q.z - q.w * q.y);
    CHECK(bxz < 0.0f);
    e = rfw_quat_to_euler(q);
    CHECK_NEAR(e.pitch, DEG(10.0f), 1e-5);
    CHECK_NEAR(rfw_quat_pitch_stock(q), DEG(-10.0f), 1e-5);
    /* round trip through a general attitude */
    q = rfw_euler_to_quat(DEG(20.0f), DEG(-35.0f), DEG(120.0f));
    e = rfw_quat_to_euler(q);
    CHECK_NEAR(e.roll, DEG(20.0f), 1e-5);
    CHECK_NEAR(e.pitch, DEG(-35.0f), 1e-5);
    CHECK_NEAR(e.yaw, DEG(120.0f), 1e-5);
}

/* Filter end to end through the vehicle: a held tilt is estimated with the
 * right signs from raw chip readings (fixes 1-3 together). */
static void test_a123_vehicle_attitude(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    int i;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    imu_at(&imu, DEG(5.0f), DEG(-7.0f), 0.0f, 0.0f, 0.0f);
    for (i = 0; i < 5000; i++) {
        rfw_step_500hz(&v, (uint64_t)i * 2000u, &imu, &m);
    }
    CHECK_NEAR(v.att.roll, DEG(5.0f), DEG(0.2f));
    CHECK_NEAR(v.att.pitch, DEG(-7.0f), DEG(0.2f));
    CHECK_NEAR(v.att.yaw, 0.0f, DEG(1.0f)); /* no magnetometer: transient drift */
}

/* Runs one step flying with the given body rates; returns the mixer input. */
static rfw_vehicle fv;
static rfw_mixer_in fly_with_rates(float p, float q, float r, rfw_motor_out *m)
{
    rfw_vehicle *vp = &fv;
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_config_default(&cfg);
    fly_setup(vp, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, p, q, r);
    rfw_step_500hz(vp, 2000, &imu, m);
    return vp->u;
}

/* Inconsistency 4: positive yaw-rate error gives positive u_R, unnegated. */
static void test_a4_yaw_mixer_sign(void)
{
    rfw_motor_out m;
    rfw_mixer_in u = fly_with_rates(0.0f, 0.0f, -20.0f, &m); /* yawing left */
    CHECK(u.u_r > 0.0f);
    /* e = ref - r with r = -20 deg/s; P + backward-rule I, no D on step 1 */
    CHECK_NEAR(u.u_r, 70.0f * (fv.yaw_rate_ref_dps + 20.0f) +
                          16.7f * (fv.yaw_rate_ref_dps + 20.0f) * 0.002f, 0.05);
    /* the counter-clockwise pair m1, m3 speeds up: yaw torque to the right */
    CHECK(m.m[0] > m.m[1] && m.m[2] > m.m[3]);
}

/* Inconsistency 5: q enters its PID unnegated. */
static void test_a5_q_rate_sign(void)
{
    rfw_motor_out m;
    rfw_mixer_in u = fly_with_rates(0.0f, -20.0f, 0.0f, &m); /* nose dropping */
    CHECK(u.u_e > 0.0f);
    CHECK_NEAR(u.u_e, 250.0f * (fv.pitch_rate_ref_dps + 20.0f) +
                          500.0f * (fv.pitch_rate_ref_dps + 20.0f) * 0.002f, 0.05);
    CHECK(m.m[0] > m.m[1] && m.m[3] > m.m[2]); /* front motors up */
    u = fly_with_rates(-20.0f, 0.0f, 0.0f, &m);   /* rolling left */
    CHECK(u.u_a > 0.0f);
    CHECK(m.m[2] > m.m[1] && m.m[3] > m.m[0]); /* left motors up */
}

/* Inconsistencies 6 and 7 (ground station): the firmware takes the mocap
 * yaw in NED without negation, and x drives pitch, y drives roll. */
static void test_a67_yaw_and_xy_mapping(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    send_position(&v, 0, 0.0f, 0.0f, -1.0f, 0.0f);
    send_setpoint(&v, 0, 1.0f, 0.0f, -1.0f, 0.2f, 40000, RFW_SP_FLAG_RESET | RFW_SP_FLAG_ARM);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    rfw_step_500hz(&v, 2000, &imu, &m);
    CHECK(v.yaw_rate_ref_dps > 0.0f); /* target yaw to the right: yaw right */
    CHECK(v.pitch_ref_deg < 0.0f);    /* target ahead: nose down */
    CHECK_NEAR(v.roll_ref_deg, 0.0f, 1e-6);
    send_setpoint(&v, 4000, 0.0f, 1.0f, -1.0f, 0.0f, 40000, RFW_SP_FLAG_RESET);
    rfw_step_500hz(&v, 4000, &imu, &m);
    CHECK(v.roll_ref_deg > 0.0f); /* target to the right: roll right */
    CHECK_NEAR(v.pitch_ref_deg, 0.0f, 1e-6);
}

void suite_sensing(void)
{
    RUN(test_a1_sensor_to_body_axes);
    RUN(test_a2_mahony_fed_gravity);
    RUN(test_a3_pitch_sign);
    RUN(test_a123_vehicle_attitude);
    RUN(test_a4_yaw_mixer_sign);
    RUN(test_a5_q_rate_sign);
    RUN(test_a67_yaw_and_xy_mapping);
}
