#include "test.h"
#include "rfw/pid.h"

static rfw_pid make(float kp, float ki, float kd, float lim)
{
    rfw_pid p;
    rfw_pid_gains g;
    g.kp = kp;
    g.ki = ki;
    g.kd = kd;
    g.i_limit = lim;
    rfw_pid_init(&p, &g);
    return p;
}

/* Eq. 7.2: backward-rule integral uses the current error, backward
 * difference derivative. Values worked by hand with T_s = 0.01. */
static void test_pid_discrete_form(void)
{
    rfw_pid p = make(2.0f, 10.0f, 0.5f, 100.0f);
    float u1 = rfw_pid_update(&p, 1.0f, 0.01f);
    float u2;
    /* step 1: P = 2, I = 10 * (0.01 * 1) = 0.1, D skipped (first step) */
    CHECK_NEAR(u1, 2.1f, 1e-6);
    CHECK_NEAR(p.d_term, 0.0f, 0.0);
    u2 = rfw_pid_update(&p, 3.0f, 0.01f);
    /* step 2: P = 6, I = 10 * 0.04 = 0.4, D = 0.5 * (3 - 1) / 0.01 = 100 */
    CHECK_NEAR(p.p_term, 6.0f, 1e-6);
    CHECK_NEAR(p.i_term, 0.4f, 1e-6);
    CHECK_NEAR(p.d_term, 100.0f, 1e-3);
    CHECK_NEAR(u2, 106.4f, 1e-3);
}

static void test_pid_integral_saturation(void)
{
    rfw_pid p = make(0.0f, 2.0f, 0.0f, 0.5f);
    int i;
    for (i = 0; i < 1000; i++) {
        rfw_pid_update(&p, 10.0f, 0.01f);
    }
    CHECK_NEAR(p.integ, 0.5f, 1e-6);
    CHECK_NEAR(p.output, 1.0f, 1e-6);
    for (i = 0; i < 1000; i++) {
        rfw_pid_update(&p, -10.0f, 0.01f);
    }
    CHECK_NEAR(p.integ, -0.5f, 1e-6);
    /* Unwinding starts immediately: no hidden windup beyond the limit. */
    rfw_pid_update(&p, 10.0f, 0.01f);
    CHECK_NEAR(p.integ, -0.4f, 1e-6);
}

static void test_pid_reset_no_derivative_kick(void)
{
    rfw_pid p = make(1.0f, 1.0f, 1.0f, 10.0f);
    rfw_pid_update(&p, 5.0f, 0.01f);
    rfw_pid_update(&p, 5.0f, 0.01f);
    CHECK(p.integ > 0.0f);
    rfw_pid_reset(&p);
    CHECK_NEAR(p.integ, 0.0f, 0.0);
    /* error jumps from 5 to -3: without the skip D would be -800 */
    rfw_pid_update(&p, -3.0f, 0.01f);
    CHECK_NEAR(p.d_term, 0.0f, 0.0);
    CHECK_NEAR(p.output, -3.0f + 1.0f * (-0.03f), 1e-6);
    rfw_pid_update(&p, -2.0f, 0.01f);
    CHECK_NEAR(p.d_term, 100.0f, 1e-3);
}

static void test_pid_gain_change_clamps_integral(void)
{
    rfw_pid p = make(0.0f, 1.0f, 0.0f, 10.0f);
    rfw_pid_gains g = {0.0f, 1.0f, 0.0f, 1.0f};
    int i;
    for (i = 0; i < 500; i++) {
        rfw_pid_update(&p, 1.0f, 0.01f);
    }
    CHECK_NEAR(p.integ, 5.0f, 1e-4);
    rfw_pid_set_gains(&p, &g);
    CHECK_NEAR(p.integ, 1.0f, 0.0);
}

static void test_pid_absorb(void)
{
    rfw_pid p = make(1.0f, -2.0f, 0.0f, 10.0f);
    float applied;
    rfw_pid_update(&p, 1.0f, 0.01f);
    applied = rfw_pid_absorb(&p, 3.0f);
    CHECK_NEAR(applied, 3.0f, 1e-5);
    CHECK_NEAR(p.output, 1.0f - 0.02f + 3.0f, 1e-5);
    /* limited by i_limit: at most |ki| * (10 - integ) more */
    applied = rfw_pid_absorb(&p, -1000.0f);
    CHECK_NEAR(p.integ, 10.0f, 1e-5);
    CHECK(applied > -1000.0f);
}

void suite_pid(void)
{
    RUN(test_pid_discrete_form);
    RUN(test_pid_integral_saturation);
    RUN(test_pid_reset_no_derivative_kick);
    RUN(test_pid_gain_change_clamps_integral);
    RUN(test_pid_absorb);
}
