#include "test.h"
#include "util.h"

/* Eq. 5.3, column by column. */
static void test_mixer_eq_5_3(void)
{
    rfw_mixer_in u;
    float m[4];
    u.u_t = 30000.0f;
    u.u_a = 0.0f;
    u.u_e = 0.0f;
    u.u_r = 0.0f;
    rfw_mix(&u, m);
    CHECK_NEAR(m[0], 30000.0f, 0.0);
    CHECK_NEAR(m[3], 30000.0f, 0.0);
    u.u_t = 0.0f;
    u.u_a = 1000.0f; /* column (-1/2, -1/2, +1/2, +1/2) */
    rfw_mix(&u, m);
    CHECK_NEAR(m[0], -500.0f, 0.0);
    CHECK_NEAR(m[1], -500.0f, 0.0);
    CHECK_NEAR(m[2], 500.0f, 0.0);
    CHECK_NEAR(m[3], 500.0f, 0.0);
    u.u_a = 0.0f;
    u.u_e = 1000.0f; /* column (+1/2, -1/2, -1/2, +1/2) */
    rfw_mix(&u, m);
    CHECK_NEAR(m[0], 500.0f, 0.0);
    CHECK_NEAR(m[1], -500.0f, 0.0);
    CHECK_NEAR(m[2], -500.0f, 0.0);
    CHECK_NEAR(m[3], 500.0f, 0.0);
    u.u_e = 0.0f;
    u.u_r = 1000.0f; /* column (+1, -1, +1, -1): no 1/2 on yaw */
    rfw_mix(&u, m);
    CHECK_NEAR(m[0], 1000.0f, 0.0);
    CHECK_NEAR(m[1], -1000.0f, 0.0);
    CHECK_NEAR(m[2], 1000.0f, 0.0);
    CHECK_NEAR(m[3], -1000.0f, 0.0);
    /* a general point against the full matrix */
    u.u_t = 40000.0f;
    u.u_a = 200.0f;
    u.u_e = -300.0f;
    u.u_r = 50.0f;
    rfw_mix(&u, m);
    CHECK_NEAR(m[0], 40000.0f - 100.0f - 150.0f + 50.0f, 1e-3);
    CHECK_NEAR(m[1], 40000.0f - 100.0f + 150.0f - 50.0f, 1e-3);
    CHECK_NEAR(m[2], 40000.0f + 100.0f + 150.0f + 50.0f, 1e-3);
    CHECK_NEAR(m[3], 40000.0f + 100.0f - 150.0f - 50.0f, 1e-3);
}

/* Eq. 5.2 over the battery range of 5.3.1 (3.2 V to 4.1 V). */
static void test_thrust_scale_eq_5_2(void)
{
    float vb;
    for (vb = 3.2f; vb <= 4.1f; vb += 0.1f) {
        float s = 1.0f + (3.7f - vb) / 3.7f;
        CHECK_NEAR(rfw_thrust_scale(vb), s, 1e-6);
    }
    CHECK_NEAR(rfw_thrust_scale(3.7f), 1.0f, 1e-7);
    CHECK_NEAR(rfw_thrust_scale(3.2f), 1.135135f, 1e-5);
    CHECK_NEAR(rfw_thrust_scale(4.1f), 0.891892f, 1e-5);
    CHECK_NEAR(rfw_thrust_scale(0.0f), 1.0f, 0.0); /* unknown voltage */
    /* the thesis's point: full command at 3.7 V stays full */
    CHECK(rfw_motor_clamp(65535.0f * rfw_thrust_scale(3.7f)) == 65535u);
}

/* Below eq. 5.2's range (a deep sag) the scale goes as 1/V from its value at
 * 3.2 V, so scale times voltage, what a motor's speed follows, holds. */
static void test_thrust_scale_below_its_range(void)
{
    float s32 = rfw_thrust_scale(3.2f);
    float vb;
    for (vb = 2.0f; vb < 3.2f; vb += 0.1f) {
        CHECK_NEAR(rfw_thrust_scale(vb) * vb, s32 * 3.2f, 1e-4);
    }
    CHECK_NEAR(rfw_thrust_scale(2.6f), 1.397090f, 1e-5);
    CHECK_NEAR(rfw_thrust_scale(3.19999f), s32, 1e-4); /* continuous at 3.2 V */
}

/* The stock curve of 5.3.1, and its ceiling below full thrust. */
static void test_thrust_stock_remap(void)
{
    float c = 32768.0f, t = 30.0f;
    float volts = -0.0006239f * t * t + 0.088f * t; /* 2.07849 V */
    CHECK_NEAR(rfw_thrust_stock_remap(c, 3.7f), volts / 3.7f * 65535.0f, 0.05);
    /* full command at 3.7 V: 60 -> 3.0339 V -> 82 %: never full speed */
    CHECK_NEAR(rfw_thrust_stock_remap(65535.0f, 3.7f),
               (-0.0006239f * 60.0f * 60.0f + 0.088f * 60.0f) / 3.7f * 65535.0f, 5.0);
    CHECK(rfw_thrust_stock_remap(65535.0f, 3.2f) < 65535.0f * 0.96f);
    CHECK_NEAR(rfw_thrust_stock_remap(0.0f, 3.7f), 0.0f, 0.0);
}

/* Through the vehicle: the flag selects where compensation acts. */
static void test_thrust_comp_flag_in_vehicle(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    int mode;
    for (mode = 0; mode < 3; mode++) {
        rfw_config_default(&cfg);
        cfg.controller = RFW_CTRL_BYPASS;
        cfg.thrust_comp = (rfw_thrust_comp)mode;
        fly_setup(&v, &cfg, 30000);
        imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
        imu.vbat_v = 3.4f;
        rfw_step_500hz(&v, 2000, &imu, &m);
        if (mode == RFW_THRUST_COMP_NONE) {
            CHECK(m.m[0] == 30000u);
        } else if (mode == RFW_THRUST_COMP_SCALE) {
            CHECK(m.m[0] == rfw_motor_clamp(30000.0f * (1.0f + 0.3f / 3.7f)));
        } else {
            CHECK(m.m[0] == rfw_motor_clamp(rfw_thrust_stock_remap(30000.0f, 3.4f)));
        }
        CHECK(m.m[0] == m.m[1] && m.m[1] == m.m[2] && m.m[2] == m.m[3]);
    }
}

static void test_motor_clamp(void)
{
    CHECK(rfw_motor_clamp(-5.0f) == 0u);
    CHECK(rfw_motor_clamp(70000.0f) == 65535u);
    CHECK(rfw_motor_clamp(0.0f / 0.0f) == 0u);
    CHECK(rfw_motor_clamp(1000.4f) == 1000u);
}

void suite_mixer(void)
{
    RUN(test_mixer_eq_5_3);
    RUN(test_thrust_scale_eq_5_2);
    RUN(test_thrust_scale_below_its_range);
    RUN(test_thrust_stock_remap);
    RUN(test_thrust_comp_flag_in_vehicle);
    RUN(test_motor_clamp);
}
