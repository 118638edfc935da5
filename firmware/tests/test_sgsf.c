#include "test.h"
#include "util.h"

#include <string.h>

static void test_sgsf_defaults_are_thesis(void)
{
    float k[4][24];
    int nz = 0, i, j;
    rfw_sgsf_default_gains(k);
    CHECK_NEAR(k[0][RFW_S_W], -8345.0f, 0.0);
    CHECK_NEAR(k[0][RFW_S_Z], -18000.0f, 0.0);
    CHECK_NEAR(k[1][RFW_S_V], 1500.0f, 0.0);
    CHECK_NEAR(k[1][RFW_S_P], 2400.0f, 0.0);
    CHECK_NEAR(k[1][RFW_S_Y], 5119.0f, 0.0);
    CHECK_NEAR(k[1][RFW_S_PHI], 8173.0f, 0.0);
    CHECK_NEAR(k[2][RFW_S_U], -1500.0f, 0.0);
    CHECK_NEAR(k[2][RFW_S_Q], 2340.0f, 0.0);
    CHECK_NEAR(k[2][RFW_S_X], -5000.0f, 0.0);
    CHECK_NEAR(k[2][RFW_S_THETA], 6825.0f, 0.0);
    CHECK_NEAR(k[3][RFW_S_R], 5952.0f, 0.0);
    CHECK_NEAR(k[3][RFW_S_PSI], 40000.0f, 0.0); /* last column multiplies yaw */
    CHECK_NEAR(k[0][12 + RFW_S_Z], 5000.0f, 0.0);
    CHECK_NEAR(k[1][12 + RFW_S_Y], -1000.0f, 0.0);
    CHECK_NEAR(k[1][12 + RFW_S_PHI], -1000.0f, 0.0); /* printed +1000 */
    CHECK_NEAR(k[2][12 + RFW_S_X], 1000.0f, 0.0);
    CHECK_NEAR(k[2][12 + RFW_S_THETA], -1000.0f, 0.0);
    CHECK_NEAR(k[3][12 + RFW_S_PSI], -500.0f, 0.0);
    for (i = 0; i < 4; i++) {
        for (j = 0; j < 24; j++) {
            nz += k[i][j] != 0.0f;
        }
    }
    CHECK(nz == 18);
}

/* Each axis with PD on the angle (or height) plus the integral:
 * x'' = b u,  u = -K_d x' - K_p x - K_i int(r - x) with r = 0
 * => s^3 + b K_d s^2 + b K_p s - b K_i = 0. Routh-Hurwitz for a cubic:
 * all coefficients positive and a2 a1 > a0. b from B_s (eq. 7.6). */
static int cubic_stable(float b, float kd, float kp, float ki)
{
    float a2 = b * kd, a1 = b * kp, a0 = -b * ki;
    return a2 > 0.0f && a1 > 0.0f && a0 > 0.0f && a2 * a1 > a0;
}

static void test_sgsf_integral_signs_stabilise(void)
{
    float k[4][24];
    rfw_sgsf_default_gains(k);
    /* height: w' = -0.0003 u_T, z' = w */
    CHECK(cubic_stable(-0.0003f, k[0][RFW_S_W], k[0][RFW_S_Z], k[0][12 + RFW_S_Z]));
    CHECK(cubic_stable(0.0092f, k[1][RFW_S_P], k[1][RFW_S_PHI], k[1][12 + RFW_S_PHI]));
    CHECK(cubic_stable(0.0091f, k[2][RFW_S_Q], k[2][RFW_S_THETA], k[2][12 + RFW_S_THETA]));
    CHECK(cubic_stable(0.0029f, k[3][RFW_S_R], k[3][RFW_S_PSI], k[3][12 + RFW_S_PSI]));
    /* the printed K_i(u_A, phi) = +1000 fails the same test */
    CHECK(!cubic_stable(0.0092f, k[1][RFW_S_P], k[1][RFW_S_PHI], 1000.0f));
}

static rfw_sgsf_state still(void)
{
    rfw_sgsf_state s;
    memset(&s, 0, sizeof s);
    return s;
}

/* u = -K_s (s - r) - K_i int(r - s): a vehicle below its setpoint gets
 * more thrust, one to the right rolls left, one ahead pitches up. */
static void test_sgsf_sign_convention(void)
{
    rfw_sgsf c;
    rfw_sgsf_state s = still();
    rfw_sgsf_ref r;
    float u[4];
    memset(&r, 0, sizeof r);
    rfw_sgsf_init(&c);
    s.pos_m.z = 0.1f; /* 10 cm below (NED) */
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    CHECK_NEAR(u[0], 18000.0f * 0.1f + 5000.0f * 0.1f * 0.002f, 0.01);
    rfw_sgsf_init(&c);
    s = still();
    s.pos_m.y = 0.1f;
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    CHECK(u[1] < 0.0f);
    rfw_sgsf_init(&c);
    s = still();
    s.pos_m.x = 0.1f;
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    CHECK(u[2] > 0.0f);
    rfw_sgsf_init(&c);
    s = still();
    s.yaw = 0.1f;
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    CHECK(u[3] < 0.0f);
}

/* Pseudo-nonlinear extension: with the nose pointing east (psi = 90 deg),
 * a setpoint 1 m east is 1 m ahead: pitch down (u_E < 0), no roll. */
static void test_sgsf_yaw_rotation(void)
{
    rfw_sgsf c;
    rfw_sgsf_state s = still();
    rfw_sgsf_ref r;
    float u[4];
    memset(&r, 0, sizeof r);
    rfw_sgsf_init(&c);
    s.yaw = PI_F / 2.0f;
    r.yaw = PI_F / 2.0f;
    r.pos_m.y = 1.0f;
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    CHECK_NEAR(c.xi[RFW_S_X], -1.0f, 1e-5);
    CHECK_NEAR(c.xi[RFW_S_Y], 0.0f, 1e-5);
    CHECK(u[2] < 0.0f);
    CHECK_NEAR(u[1], 0.0f, 1.0);
    /* the integral is kept inertial and rotated on use */
    CHECK_NEAR(c.integ[RFW_S_Y], 0.002f, 1e-7);
    CHECK_NEAR(c.xi[12 + RFW_S_X], 0.002f, 1e-6);
    /* velocity east at 90 deg yaw is forward velocity u */
    s.vel_m_s.y = 0.5f;
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    CHECK_NEAR(c.xi[RFW_S_U], 0.5f, 1e-5);
    CHECK_NEAR(c.xi[RFW_S_V], 0.0f, 1e-5);
}

static void test_sgsf_absorb_reaches_target(void)
{
    rfw_sgsf c;
    rfw_sgsf_state s = still();
    rfw_sgsf_ref r;
    float u[4], target[4] = {1234.0f, -50.0f, 75.0f, 10.0f};
    memset(&r, 0, sizeof r);
    rfw_sgsf_init(&c);
    s.pos_m.x = 0.05f;
    s.roll = 0.02f;
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    rfw_sgsf_absorb(&c, target);
    CHECK_NEAR(c.u[0], 1234.0f, 1e-2);
    CHECK_NEAR(c.u[1], -50.0f, 1e-2);
    CHECK_NEAR(c.u[2], 75.0f, 1e-2);
    CHECK_NEAR(c.u[3], 10.0f, 1e-2);
    /* the next update continues from there, without a jump */
    rfw_sgsf_update(&c, &s, &r, 0.002f, u);
    CHECK_NEAR(u[0], 1234.0f, 1.0);
    CHECK_NEAR(u[1], -50.0f, 1.0);
}

/* Velocity is the backward difference of the mocap positions (7.2.2). */
static void test_velocity_numerical_derivative(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    send_position(&v, 1000000, 0.0f, 0.0f, -1.0f, 0.0f);
    send_position(&v, 1010000, 0.01f, -0.02f, -1.005f, 0.0f);
    CHECK_NEAR(v.vel_m_s.x, 1.0f, 1e-3);
    CHECK_NEAR(v.vel_m_s.y, -2.0f, 1e-3);
    CHECK_NEAR(v.vel_m_s.z, -0.5f, 1e-3);
    /* after a gap longer than the watchdog timeout, no stale derivative */
    send_position(&v, 2000000, 0.5f, 0.0f, -1.0f, 0.0f);
    CHECK_NEAR(v.vel_m_s.x, 0.0f, 0.0);
}

void suite_sgsf(void)
{
    RUN(test_sgsf_defaults_are_thesis);
    RUN(test_sgsf_integral_signs_stabilise);
    RUN(test_sgsf_sign_convention);
    RUN(test_sgsf_yaw_rotation);
    RUN(test_sgsf_absorb_reaches_target);
    RUN(test_velocity_numerical_derivative);
}
