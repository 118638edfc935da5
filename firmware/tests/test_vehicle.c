#include "test.h"
#include "util.h"

#include <stdlib.h>
#include <string.h>

static rfw_vehicle veh;

static void step_n(rfw_vehicle *v, uint64_t *now, int n, const rfw_imu_sample *imu,
                   rfw_motor_out *m)
{
    int i;
    for (i = 0; i < n; i++) {
        *now += 2000u;
        rfw_step_500hz(v, *now, imu, m);
    }
}

/* Steps n times with mocap arriving every 5th step (100 Hz). */
static void fly_n(rfw_vehicle *v, uint64_t *now, int n, const rfw_imu_sample *imu,
                  rfw_motor_out *m, float x, float y, float z, float yaw)
{
    int i;
    for (i = 0; i < n; i++) {
        if (i % 5 == 0) {
            send_position(v, *now, x, y, z, yaw);
        }
        step_n(v, now, 1, imu, m);
    }
}

static int max_motor_jump(const rfw_motor_out *a, const rfw_motor_out *b)
{
    int i, j = 0;
    for (i = 0; i < 4; i++) {
        int d = abs((int)a->m[i] - (int)b->m[i]);
        j = d > j ? d : j;
    }
    return j;
}

static void test_idle_until_armed(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    rfw_config_default(&cfg);
    rfw_init(&veh, &cfg);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 10, &imu, &m);
    CHECK(m.m[0] == 0 && veh.mode == RFW_MODE_IDLE); /* no position, no setpoint */
    send_position(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f);
    step_n(&veh, &now, 10, &imu, &m);
    CHECK(m.m[0] == 0 && veh.mode == RFW_MODE_IDLE); /* no setpoint */
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 0, 0);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(m.m[0] == 0 && veh.mode == RFW_MODE_IDLE); /* base thrust 0 */
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 30000, 0);
    step_n(&veh, &now, 10, &imu, &m);
    CHECK(m.m[0] == 0 && veh.mode == RFW_MODE_IDLE && !veh.armed); /* no ARM flag */
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 30000, RFW_SP_FLAG_ARM);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY && m.m[0] > 29000);
    /* an armed vehicle is steered by setpoints without the flag */
    send_setpoint(&veh, now, 0.1f, 0.0f, -1.0f, 0.0f, 31000, 0);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY && veh.sp.base_thrust == 31000);
    /* base thrust 0 is "on the ground": off and disarmed, and the stream
     * that follows does not restart it */
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 0, 0);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_IDLE && !veh.armed && m.m[0] == 0);
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 30000, 0);
    step_n(&veh, &now, 10, &imu, &m);
    CHECK(veh.mode == RFW_MODE_IDLE && m.m[0] == 0);
}

/* A reboot in flight (rfw_init again, as the boot does) while the ground
 * station goes on streaming positions and the flight's setpoints: the
 * motors stay off until a setpoint asks for a takeoff (RFW_SP_FLAG_ARM). */
static void test_no_arm_after_boot_without_a_takeoff(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    int i;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 10, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY && m.m[0] > 0);
    rfw_init(&veh, &cfg);
    for (i = 0; i < 50; i++) {
        send_position(&veh, now, 0.0f, 0.0f, -0.8f, 0.0f);
        send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 40000, 0);
        step_n(&veh, &now, 5, &imu, &m);
        CHECK(veh.mode == RFW_MODE_IDLE && !veh.armed && m.m[0] == 0);
    }
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 40000, RFW_SP_FLAG_ARM);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY && m.m[0] > 0);
}

/* Rate and roll/pitch loops every step, yaw and x y z every 5th. */
static void test_loop_rates(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    float ix0, ir0;
    int i;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    send_position(&veh, 0, -0.1f, 0.0f, -1.0f, 0.0f); /* 10 cm behind */
    imu_at(&imu, DEG(2.0f), 0.0f, 0.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 1, &imu, &m);
    for (i = 1; i <= 10; i++) {
        ix0 = veh.pid[RFW_PID_X].integ;
        ir0 = veh.pid[RFW_PID_ROLL].integ;
        step_n(&veh, &now, 1, &imu, &m);
        if (i % 5 == 0) {
            CHECK_NEAR(veh.pid[RFW_PID_X].integ - ix0, 0.01f * 0.1f, 1e-6);
        } else {
            CHECK_NEAR(veh.pid[RFW_PID_X].integ - ix0, 0.0f, 0.0);
        }
        CHECK(veh.pid[RFW_PID_ROLL].integ < ir0); /* every step */
    }
}

/* Eq. 7.3 as used: nose east, setpoint east = ahead => pitch down. */
static void test_pid_yaw_rotation(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    rfw_config_default(&cfg);
    rfw_init(&veh, &cfg);
    send_position(&veh, 0, 0.0f, 0.0f, -1.0f, PI_F / 2.0f);
    send_setpoint(&veh, 0, 0.0f, 0.5f, -1.0f, PI_F / 2.0f, 40000, RFW_SP_FLAG_RESET | RFW_SP_FLAG_ARM);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK_NEAR(veh.pitch_ref_deg, -20.0f * 0.5f + -1.0f * 0.5f * 0.01f, 1e-3);
    CHECK_NEAR(veh.roll_ref_deg, 0.0f, 1e-3);
}

/* Passing the point opposite the yaw setpoint flips the wrapped error
 * from +180 to -180 deg: no derivative kick. */
static void test_yaw_wrap_no_kick(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    rfw_config_default(&cfg);
    rfw_init(&veh, &cfg);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    send_position(&veh, 0, 0.0f, 0.0f, -1.0f, DEG(-1.5f));
    send_setpoint(&veh, 0, 0.0f, 0.0f, -1.0f, DEG(179.0f), 40000, RFW_SP_FLAG_RESET | RFW_SP_FLAG_ARM);
    step_n(&veh, &now, 5, &imu, &m); /* error -179.5 deg (wrapped) */
    send_position(&veh, now, 0.0f, 0.0f, -1.0f, DEG(0.5f));
    step_n(&veh, &now, 5, &imu, &m); /* error +178.5 deg: moved 2 deg */
    CHECK_NEAR(veh.pid[RFW_PID_YAW].d_term, 0.35f * -2.0f / 0.01f, 0.5);
}

static void select_ctrl(rfw_vehicle *v, uint64_t now, uint8_t t)
{
    uint8_t b[2], r[RFW_MAX_PAYLOAD];
    size_t rl;
    b[0] = 1;
    b[1] = t;
    CHECK(send(v, now, 10, 0, b, 2, r, &rl) == RFW_OK);
    CHECK(rl == 3 && r[0] == 1 && r[1] == t && r[2] == 0);
}

/* Hovering slightly off the setpoint with a small tilt, so every loop has
 * a non-zero output and integrators hold trim; switching controllers must
 * not move the motors more than one step of natural evolution does. */
static void test_bumpless_switch_in_hover(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m, prev;
    uint64_t now = 0;
    int natural, jump;
    float raw_gap;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, DEG(1.0f), DEG(-0.5f), 0.0f, 0.0f, 0.0f);
    fly_n(&veh, &now, 1000, &imu, &m, 0.03f, -0.02f, -0.96f, 0.05f); /* 2 s of PID */
    prev = m;
    step_n(&veh, &now, 1, &imu, &m);
    natural = max_motor_jump(&prev, &m);
    prev = m;
    select_ctrl(&veh, now, RFW_CTRL_SGSF);
    step_n(&veh, &now, 1, &imu, &m);
    jump = max_motor_jump(&prev, &m);
    raw_gap = fabsf(veh.u_raw.u_a - veh.u.u_a) + fabsf(veh.u_raw.u_t - veh.u.u_t);
    printf("  PID->SGSF: natural step %d, switch step %d, unseeded gap %.0f\n", natural,
           jump, (double)raw_gap);
    CHECK(jump <= natural + 2);
    CHECK(raw_gap > 500.0f); /* without the transfer it would jump */
    CHECK(veh.ctrl == RFW_CTRL_SGSF);
    fly_n(&veh, &now, 500, &imu, &m, 0.03f, -0.02f, -0.96f, 0.05f); /* 1 s of SGSF */
    prev = m;
    step_n(&veh, &now, 1, &imu, &m);
    natural = max_motor_jump(&prev, &m);
    prev = m;
    select_ctrl(&veh, now, RFW_CTRL_PID);
    step_n(&veh, &now, 1, &imu, &m);
    jump = max_motor_jump(&prev, &m);
    printf("  SGSF->PID: natural step %d, switch step %d\n", natural, jump);
    CHECK(jump <= natural + 2);
    /* and it stays smooth over the following outer-loop ticks */
    prev = m;
    step_n(&veh, &now, 5, &imu, &m);
    CHECK(max_motor_jump(&prev, &m) < 200);
}

static void test_thrust_controller_enable(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m, prev;
    uint64_t now = 0;
    uint8_t b[1], r[RFW_MAX_PAYLOAD];
    size_t rl;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 35000);
    send_position(&veh, 0, 0.0f, 0.0f, -0.9f, 0.0f); /* 10 cm low */
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    b[0] = 0;
    CHECK(send(&veh, 0, 10, 2, b, 1, r, &rl) == RFW_OK && rl == 2 && r[0] == 0 && r[1] == 0);
    step_n(&veh, &now, 50, &imu, &m);
    CHECK_NEAR(veh.u.u_t, 35000.0f, 0.0); /* base thrust, unmodified */
    prev = m;
    b[0] = 1;
    CHECK(send(&veh, now, 10, 2, b, 1, r, &rl) == RFW_OK && r[0] == 1 && r[1] == 0);
    step_n(&veh, &now, 1, &imu, &m);
    /* The loop's output is added from a clean state (no seed): 10 cm low at
     * kp = -10000 per m is +1000 on the base thrust, at once. */
    CHECK_NEAR(veh.u.u_t, 36000.0f, 20.0);
    CHECK(max_motor_jump(&prev, &m) > 500);
    fly_n(&veh, &now, 100, &imu, &m, 0.0f, 0.0f, -0.9f, 0.0f);
    CHECK(veh.mode == RFW_MODE_FLY);
    CHECK(veh.u.u_t > 36000.0f); /* the integrator adds to it */
}

static void test_reset_flag(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    int i;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    send_position(&veh, 0, 0.2f, 0.1f, -0.9f, 0.1f);
    imu_at(&imu, DEG(3.0f), 0.0f, 5.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 100, &imu, &m);
    CHECK(veh.pid[RFW_PID_Z].integ != 0.0f && veh.pid[RFW_PID_ROLL_RATE].integ != 0.0f);
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 40000, RFW_SP_FLAG_RESET | 0xF0u);
    for (i = 0; i < RFW_PID_COUNT; i++) {
        CHECK(veh.pid[i].integ == 0.0f && veh.pid[i].has_prev == 0);
    }
    step_n(&veh, &now, 1, &imu, &m);
    for (i = 0; i < RFW_PID_COUNT; i++) {
        CHECK(veh.pid[i].d_term == 0.0f); /* no derivative kick after reset */
    }
}

/* Hovers 1 s at 1 m with mocap at 100 Hz, 2 cm off (the loops hold some trim,
 * but with no physics in the loop nothing winds up to its integral limit),
 * then steps until the watchdog falls back; returns the last position time. */
static uint64_t hover_then_fall_back(rfw_vehicle *v, const rfw_config *cfg, uint64_t *now,
                                     const rfw_imu_sample *imu, rfw_motor_out *m)
{
    rfw_motor_out prev;
    uint64_t last;
    int i;
    fly_setup(v, cfg, 40000);
    for (i = 0; i < 100; i++) {
        send_position(v, *now, 0.02f, 0.0f, -1.0f, 0.0f);
        step_n(v, now, 5, imu, m);
    }
    last = v->pos_rx_us;
    while (*now + 2000u < last + 300000u) {
        step_n(v, now, 1, imu, m);
    }
    CHECK(v->mode == RFW_MODE_FLY);
    prev = *m;
    step_n(v, now, 1, imu, m);
    CHECK(v->mode == RFW_MODE_FALLBACK);
    printf("  fallback entry jump %d\n", max_motor_jump(&prev, m));
    /* Two things move the motors at entry. The descent loop starts at the
     * hover command, its proportional term on the speed error at once:
     * standing still, 0.3 m/s short of the descent rate, that is
     * 0.15 x 0.3 = 4.5 % under hover, 1800 units of 40000, on every motor.
     * And PID's own loops fly the fallback, unseeded: the rate loop's P
     * response to the attitude reference going from the position loop's
     * 0.43 deg to the hold's 0 (6 x 250 x 0.43 / 2 = 320), with no derivative
     * kick, adds or takes up to that much per motor. */
    CHECK(m->m[0] < prev.m[0]);
    CHECK(max_motor_jump(&prev, m) > 1400 && max_motor_jump(&prev, m) < 2200);
    CHECK_NEAR(v->roll_ref_deg, 0.0f, 0.0);
    CHECK_NEAR(v->pitch_ref_deg, 0.0f, 0.0);
    CHECK(v->hover_u_t > 39000.0f && v->hover_u_t < 41000.0f);
    return last;
}

/* No position for 300 ms: level, descend under control; an IMU that says
 * "not moving" while the command is under hover starts a floor probe, and an
 * accelerometer that stays at 1 g while the probe takes thrust off is the
 * floor: motors off, disarmed, counted as a landing, and no restart without
 * a new setpoint. */
static void test_watchdog_fallback_touchdown(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0, entry;
    rfw_config_default(&cfg);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    (void)hover_then_fall_back(&veh, &cfg, &now, &imu, &m);
    entry = veh.fb.t0_us;
    /* 1 m at 0.3 m/s: a budget of 1.5 x 1 / 0.3 + 2 = 7 s */
    CHECK_NEAR((double)(veh.fb.deadline_us - entry) * 1e-6, 7.0, 0.05);
    step_n(&veh, &now, 250, &imu, &m);
    /* standing still at first: the loop takes thrust off to start descending */
    CHECK(veh.mode == RFW_MODE_FALLBACK && veh.fb.delta < 0.0f);
    CHECK(veh.u.u_t < veh.fb.hover_u_t && m.m[0] > 0);
    /* the estimate never moves (no physics): past the settle time it reads
     * as standing on the floor */
    while (veh.mode == RFW_MODE_FALLBACK && now < entry + 6000000u) {
        step_n(&veh, &now, 1, &imu, &m);
    }
    CHECK(veh.mode == RFW_MODE_IDLE && !veh.armed);
    /* still for 0.3 s past the settle time, then the probe: the command down
     * to 0.5 of hover at 0.5 per s while the accelerometer stays at 1 g, and
     * 0.2 s more */
    CHECK(veh.fb.probes == 1);
    CHECK(now >= entry + RFW_FB_SETTLE_US + RFW_FB_STILL_US + RFW_FB_PROBE_US);
    CHECK(now <= entry + 3000000u);
    CHECK(m.m[0] == 0 && m.m[1] == 0 && m.m[2] == 0 && m.m[3] == 0);
    CHECK(veh.count.watchdog_landings == 1 && veh.count.watchdog_cuts == 0);
    /* position comes back: stays off; a setpoint of the old flight (a ground
     * station that has not yet seen the touchdown) does not re-arm it, a
     * takeoff does */
    send_position(&veh, now, 0.1f, 0.0f, -1.0f, 0.0f);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(m.m[0] == 0);
    send_setpoint(&veh, now, 0.0f, 0.0f, -0.9f, 0.0f, 40000, 0);
    step_n(&veh, &now, 5, &imu, &m);
    CHECK(veh.mode == RFW_MODE_IDLE && !veh.armed && m.m[0] == 0);
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 40000, RFW_SP_FLAG_ARM);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY && m.m[0] > 0);
    CHECK(veh.count.watchdog_fallbacks == 1);
}

/* An IMU that says "falling" (0.8 g of specific force): the loop adds thrust,
 * up to its limit, and never sees a touchdown; the budget cuts the motors at
 * 7 s (1 m), and position_cutoff_ms caps it sooner when smaller. */
static void test_watchdog_budget_cut(void)
{
    rfw_config cfg;
    rfw_imu_sample imu, falling;
    rfw_motor_out m;
    uint64_t now = 0, entry, last;
    int i;
    rfw_config_default(&cfg);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    falling = imu;
    for (i = 0; i < 3; i++) {
        falling.acc_g[i] *= 0.8f;
    }
    (void)hover_then_fall_back(&veh, &cfg, &now, &imu, &m);
    entry = veh.fb.t0_us;
    step_n(&veh, &now, 450, &falling, &m);
    CHECK(veh.vz.vz_m_s > 1.7f && veh.vz.z_m < -0.1f); /* 0.2 g for 0.9 s */
    CHECK(veh.fb.delta > 0.3f && veh.fb.delta <= RFW_FB_DELTA_MAX);
    CHECK(veh.u.u_t > veh.fb.hover_u_t && veh.fb.probes == 0);
    while (now + 2000u < entry + 7000000u) {
        step_n(&veh, &now, 1, &falling, &m);
    }
    CHECK(veh.mode == RFW_MODE_FALLBACK && m.m[0] > 0);
    /* the estimate passed the floor long ago: probed, and each time the
     * accelerometer said "in the air" */
    CHECK(veh.vz.z_m > 0.0f && veh.fb.probes > 2);
    step_n(&veh, &now, 1, &falling, &m);
    CHECK(veh.mode == RFW_MODE_CUT && !veh.armed);
    CHECK(m.m[0] == 0 && m.m[1] == 0 && m.m[2] == 0 && m.m[3] == 0);
    CHECK(veh.count.watchdog_cuts == 1 && veh.count.watchdog_landings == 0);
    /* positions and the old flight's setpoints back: still off */
    send_position(&veh, now, 0.0f, 0.0f, -0.5f, 0.0f);
    send_setpoint(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f, 40000, 0);
    step_n(&veh, &now, 5, &falling, &m);
    CHECK(veh.mode == RFW_MODE_CUT && m.m[0] == 0);

    rfw_config_default(&cfg);
    cfg.position_cutoff_ms = 3000;
    now = 0;
    last = hover_then_fall_back(&veh, &cfg, &now, &imu, &m);
    while (now + 2000u < last + 3000000u) {
        step_n(&veh, &now, 1, &falling, &m);
    }
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    step_n(&veh, &now, 1, &falling, &m);
    CHECK(veh.mode == RFW_MODE_CUT);
}

/* Hovers 1 s at 1 m at the 40000 hover (learnt), then steps with no
 * positions until the step before the fallback. */
static void hover_until_fallback_is_due(rfw_vehicle *v, uint64_t *now, const rfw_imu_sample *imu,
                                        rfw_motor_out *m, uint16_t last_base)
{
    rfw_config cfg;
    uint64_t last;
    int i;
    rfw_config_default(&cfg);
    fly_setup(v, &cfg, 40000);
    for (i = 0; i < 100; i++) {
        send_position(v, *now, 0.0f, 0.0f, -1.0f, 0.0f);
        step_n(v, now, 5, imu, m);
    }
    send_setpoint(v, *now, v->sp.x, v->sp.y, v->sp.z, v->sp.yaw, last_base, 0);
    last = v->pos_rx_us;
    while (*now + 2000u < last + 300000u) {
        step_n(v, now, 1, imu, m);
    }
    CHECK(v->mode == RFW_MODE_FLY);
}

/* Chaos seed 2: positions lost 9 cm over the floor, descending at 0.44 m/s,
 * the last command 11 % under hover (a z loop on a stale position, and one
 * step's noise). The descent loop starts from the hover command and brakes
 * towards its 0.3 m/s at once; taking over the last command (as it did) kept
 * it under hover, and the vehicle reached the floor at 0.67 m/s. */
static void test_watchdog_fallback_starts_at_the_hover_command(void)
{
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    hover_until_fallback_is_due(&veh, &now, &imu, &m, 36000);
    CHECK_NEAR(veh.u.u_t, 36000.0f, 0.0);
    veh.vz.vz_m_s = 0.44f; /* what the estimator held in seed 2 */
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    /* learnt: 1 s at 40000, then 0.3 s at 36000 (1 s low-pass) */
    CHECK(veh.fb.hover_u_t > 38500.0f && veh.fb.hover_u_t < 39200.0f);
    printf("  entry command %.0f, hover %.0f\n", (double)veh.u.u_t, (double)veh.fb.hover_u_t);
    /* hover x (1 + 0.15 x (0.44 - 0.3)) */
    CHECK_NEAR(veh.u.u_t / veh.fb.hover_u_t, 1.021f, 0.002);
    step_n(&veh, &now, 50, &imu, &m);
    CHECK(veh.u.u_t > veh.fb.hover_u_t); /* still braking 0.1 s later */
}

/* Positions lost while the vehicle still climbs at 1.5 m/s (cut off right
 * after a take-off): the proportional term brakes at once (0.73 of hover);
 * while the climb slows (the accelerometer says 0.7 g) the integral holds
 * instead of winding down to its limit; and the budget grows with the height
 * the vehicle climbs to after the entry, so it does not run out in the air. */
static void test_watchdog_fallback_entered_in_a_climb(void)
{
    rfw_imu_sample imu, braking;
    rfw_motor_out m;
    uint64_t now = 0, deadline0;
    float z0;
    int i;
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    braking = imu;
    for (i = 0; i < 3; i++) {
        braking.acc_g[i] *= 0.7f;
    }
    hover_until_fallback_is_due(&veh, &now, &imu, &m, 40000);
    veh.vz.vz_m_s = -1.5f;
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    CHECK_NEAR(veh.u.u_t / veh.fb.hover_u_t, 1.0f + RFW_FB_KP * (-1.5f - 0.3f), 0.002);
    deadline0 = veh.fb.deadline_us;
    z0 = veh.vz.z_m;
    step_n(&veh, &now, 200, &braking, &m); /* 0.4 s: from -1.5 to about -0.3 m/s */
    CHECK(veh.vz.vz_m_s < 0.0f && veh.vz.vz_m_s > -0.5f);
    /* one step integrated at the entry (the accelerometer still at 1 g) */
    CHECK(fabsf(veh.fb.integral) < RFW_FB_KI * 1.8f * RFW_INNER_DT_S * 1.01f);
    printf("  climbed %.2f m after the entry; budget +%.2f s\n", (double)(z0 - veh.vz.z_m),
           (double)(veh.fb.deadline_us - deadline0) * 1e-6);
    /* 1.5 x (height gained) / 0.3 m/s */
    CHECK_NEAR((double)(veh.fb.deadline_us - deadline0) * 1e-6, 5.0 * (double)(z0 - veh.vz.z_m),
               0.05);
    CHECK(veh.fb.deadline_us > deadline0 + 1000000u);
}

/* The vertical estimator learns a constant accelerometer bias from the
 * positions while they come, and holds speed zero in a steady hover. */
static void test_vertical_estimator_learns_the_bias(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    int i;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    /* 0.05 m/s^2 more specific force than gravity: reads as climbing */
    for (i = 0; i < 3; i++) {
        imu.acc_g[i] *= 1.0f + 0.05f / RFW_GRAVITY_M_S2;
    }
    for (i = 0; i < 1000; i++) { /* 10 s */
        send_position(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f);
        step_n(&veh, &now, 5, &imu, &m);
    }
    CHECK_NEAR(veh.vz.bias_m_s2, -0.05f, 0.002);
    CHECK_NEAR(veh.vz.vz_m_s, 0.0f, 0.002);
    CHECK_NEAR(veh.vz.z_m, -1.0f, 0.002);
    CHECK_NEAR(veh.vz.az_m_s2, 0.0f, 0.002);

    /* Tilted at rest (roll 10, pitch -5 deg): the rotation to the world z
     * axis takes gravity out exactly, so nothing is taken for a bias. */
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, DEG(10.0f), DEG(-5.0f), 0.0f, 0.0f, 0.0f);
    now = 0;
    for (i = 0; i < 1000; i++) {
        send_position(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f);
        step_n(&veh, &now, 5, &imu, &m);
    }
    CHECK_NEAR(veh.att.roll, DEG(10.0f), DEG(0.2f));
    CHECK_NEAR(veh.vz.bias_m_s2, 0.0f, 0.005);
    CHECK_NEAR(veh.vz.vz_m_s, 0.0f, 0.002);
}

/* Positions stop while the vehicle sinks (chaos seeds 200, 207, 471, 869):
 * for the 300 ms before the fallback the z loop flew the last position,
 * whose error no longer changed, so the command froze while the vehicle sped
 * up. Once the position is 50 ms old the loop flies the vertical estimate:
 * the accelerometer says it falls, and the command rises, without a kick at
 * the switch. */
static void test_z_loop_flies_the_estimate_on_stale_positions(void)
{
    rfw_config cfg;
    rfw_imu_sample imu, sinking;
    rfw_motor_out m;
    uint64_t now = 0;
    float u0, prev, jump = 0.0f;
    int i;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    sinking = imu;
    for (i = 0; i < 3; i++) {
        sinking.acc_g[i] *= 0.9f; /* 1 m/s^2 down */
    }
    fly_n(&veh, &now, 500, &imu, &m, veh.sp.x, veh.sp.y, veh.sp.z, veh.sp.yaw);
    u0 = prev = veh.u.u_t;
    for (i = 0; i < 100; i++) { /* 4 ms after the last position, then 200 ms blind */
        step_n(&veh, &now, 1, &sinking, &m);
        if (fabsf(veh.u.u_t - prev) > jump) {
            jump = fabsf(veh.u.u_t - prev);
        }
        prev = veh.u.u_t;
    }
    CHECK(veh.mode == RFW_MODE_FLY);
    CHECK(veh.z_blind);
    printf("  command %.0f -> %.0f after 0.2 s sinking blind (largest step %.0f)\n", (double)u0,
           (double)veh.u.u_t, (double)jump);
    /* 0.15 m/s down after 0.15 s blind: the derivative alone is 2250 */
    CHECK(veh.u.u_t > u0 + 2000.0f);
    CHECK(jump < 1000.0f);
    /* A fresh position: back on it. */
    send_position(&veh, now, veh.sp.x, veh.sp.y, veh.sp.z, veh.sp.yaw);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(!veh.z_blind);

    /* Positions lost 1 cm over the floor at 0.37 m/s down, then at rest on
     * it (the accelerometer at 1 g): the estimate sinks on through the
     * floor, and the loop must not push up after it (a 10 cm hop). */
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    send_setpoint(&veh, now, 0.0f, 0.0f, -0.1f, 0.0f, 40000, 0);
    fly_n(&veh, &now, 500, &imu, &m, 0.0f, 0.0f, -0.01f, 0.0f);
    veh.vz.vz_m_s = 0.37f;
    u0 = veh.u.u_t;
    step_n(&veh, &now, 140, &imu, &m); /* 0.28 s, short of the fallback */
    CHECK(veh.mode == RFW_MODE_FLY);
    CHECK(veh.vz.z_m > 0.05f); /* the estimate is under the floor */
    printf("  on the floor: command %.0f -> %.0f\n", (double)u0, (double)veh.u.u_t);
    CHECK(veh.u.u_t < u0 + 500.0f);
}

/* Position returning during the fallback resumes control without a jump. */
static void test_watchdog_recovery(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m, prev;
    uint64_t now = 0;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 250, &imu, &m); /* 0.5 s without position */
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    prev = m;
    send_position(&veh, now, 0.0f, 0.0f, -1.0f, 0.0f);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY);
    CHECK(max_motor_jump(&prev, &m) <= 2);
}

/* Position returning during the fallback with no setpoint since it began: the
 * old setpoint is stale (the ground station went quiet before the fallback),
 * so the vehicle holds where the position says it is. A setpoint sent during
 * the fallback is flown as usual, without a derivative kick. */
static void test_watchdog_recovery_holds_without_a_new_setpoint(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 250, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    send_position(&veh, now, -0.6f, 0.1f, -0.4f, 0.2f);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY);
    CHECK_NEAR(veh.sp.x, -0.6f, 1e-6);
    CHECK_NEAR(veh.sp.y, 0.1f, 1e-6);
    CHECK_NEAR(veh.sp.z, -0.4f, 1e-6);
    CHECK_NEAR(veh.sp.yaw, 0.2f, 1e-6);
    CHECK(veh.sp.base_thrust == 40000);

    fly_setup(&veh, &cfg, 40000);
    now = 0;
    step_n(&veh, &now, 250, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    send_setpoint(&veh, now, 0.3f, 0.0f, -0.8f, 0.0f, 40000, 0);
    send_position(&veh, now, -0.6f, 0.1f, -0.4f, 0.2f);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY);
    CHECK_NEAR(veh.sp.x, 0.3f, 1e-6);
    CHECK_NEAR(veh.sp.z, -0.8f, 1e-6);
    /* The outer loops' derivative skips the error from before the fallback:
     * 0.9 m of x error is the proportional term's 18 deg, not a 2000-deg kick. */
    printf("  pitch reference after the fallback %.1f deg\n", (double)veh.pitch_ref_deg);
    CHECK(veh.pitch_ref_deg > -30.0f && veh.pitch_ref_deg < 0.0f);
}

/* Positions stop while the vehicle moves forward at 0.5 m/s (mocap says so;
 * the level, still IMU says it does not accelerate). The horizontal
 * estimator carries the speed into the fallback, which holds the point it
 * entered at: nose up, to brake, on the estimated heading (yaw 90 deg: the
 * motion north is to the vehicle's left, so it rolls right). In the
 * fallback the accelerometer no longer corrects the attitude: one that
 * reads a 10-degree tilt (all a manoeuvre's thrust, seen without drag)
 * leaves the estimate where the gyro keeps it. */
static void test_fallback_brakes_and_trusts_the_gyro(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    float x = 0.0f;
    const float yaw = 1.5707963f;
    int i;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    send_setpoint(&veh, 0, 0.0f, 0.0f, -1.0f, yaw, 40000, 0);
    /* 10 s: the estimator (poles at 2 rad/s) has settled from the start */
    for (i = 0; i < 5000; i++) {
        if (i % 5 == 0) {
            send_position(&veh, now, x, 0.0f, -1.0f, yaw);
            x += 0.5f * 0.01f;
        }
        step_n(&veh, &now, 1, &imu, &m);
    }
    CHECK_NEAR(veh.xy.v_m_s[0], 0.5f, 0.02);
    CHECK_NEAR(veh.xy.v_m_s[1], 0.0f, 0.02);
    while (veh.mode == RFW_MODE_FLY) {
        step_n(&veh, &now, 1, &imu, &m);
    }
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    /* it went on at 0.5 m/s for the 300 ms the core flew blind */
    CHECK_NEAR(veh.xy.hold_m[0], x - 0.005f + 0.15f, 0.02);
    printf("  fallback entry: roll ref %.2f, pitch ref %.2f deg\n", (double)veh.roll_ref_deg,
           (double)veh.pitch_ref_deg);
    /* at the hold point, 0.5 m/s too fast: 3 x 0.5 = 1.5 m/s^2, atan(1.5 / g) */
    CHECK_NEAR(veh.roll_ref_deg, 8.69f, 0.2);
    CHECK_NEAR(veh.pitch_ref_deg, 0.0f, 0.5);
    imu_at(&imu, 0.0f, DEG(10.0f), 0.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 250, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    printf("  estimated pitch after 0.5 s of a 10-degree accelerometer: %.3f deg\n",
           (double)(veh.att.pitch * 57.29578f));
    CHECK_NEAR(veh.att.pitch, 0.0f, DEG(0.05f));
}

/* Position returning after the fallback has come down 20 cm: the first
 * step's z error is 20 cm away from the last one before the gap. A derivative
 * across the gap (0.2 m in one 10 ms step) would be a kick of 300000 units,
 * folded into the z integrator by the bumpless transfer, and the thrust would
 * collapse on the next step. Below its setpoint, the vehicle must push up. */
static void test_watchdog_recovery_after_a_descent(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    rfw_config_default(&cfg);
    cfg.thrust_comp = RFW_THRUST_COMP_NONE;
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    fly_n(&veh, &now, 100, &imu, &m, 0.0f, 0.0f, -1.0f, 0.0f);
    step_n(&veh, &now, 250, &imu, &m); /* 0.5 s without position */
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    fly_n(&veh, &now, 50, &imu, &m, 0.0f, 0.0f, -0.8f, 0.0f);
    CHECK(veh.mode == RFW_MODE_FLY);
    printf("  back 20 cm low: u_T %.0f, z integral %.3f\n", (double)veh.u.u_t,
           (double)veh.pid[RFW_PID_Z].integ);
    /* Bumpless from the fallback's last command (near the 40000 hover), then
     * up with the integrator; not a collapse towards 0 nor a jump to full. */
    CHECK(veh.u.u_t > 0.9f * 40000.0f);
    CHECK(veh.u.u_t < 1.2f * 40000.0f);
}

/* Position returning during the fallback 14 cm above the ground station's
 * setpoint (its landing ramp went on while the fallback came down more
 * slowly): the hand-back is bumpless, but the z integrator keeps the trim
 * it had in FLY, so once the vehicle has reached its setpoint the command is
 * back at the base thrust plus that trim. The integrator used to take the first error's
 * proportional term (-1400) in as +1400, and at its setpoint on the floor the
 * vehicle hovered 9-11 cm up (chaos seeds 65 and 827). */
static void test_watchdog_recovery_above_the_setpoint_keeps_the_trim(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    float trim, u_fb, u_back, u_after;
    rfw_config_default(&cfg);
    cfg.thrust_comp = RFW_THRUST_COMP_NONE;
    fly_setup(&veh, &cfg, 40000);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    /* 2 s of hover 2 cm under the setpoint: the integrator takes up a trim */
    fly_n(&veh, &now, 1000, &imu, &m, 0.0f, 0.0f, -0.98f, 0.0f);
    trim = veh.pid[RFW_PID_Z].i_term;
    CHECK(trim > 50.0f);
    step_n(&veh, &now, 250, &imu, &m); /* 0.5 s without position */
    CHECK(veh.mode == RFW_MODE_FALLBACK);
    u_fb = veh.u.u_t;
    send_setpoint(&veh, now, 0.0f, 0.0f, -0.56f, 0.0f, 40000, 0);
    send_position(&veh, now, 0.0f, 0.0f, -0.70f, 0.0f);
    step_n(&veh, &now, 1, &imu, &m);
    CHECK(veh.mode == RFW_MODE_FLY);
    u_back = veh.u.u_t;
    /* Bumpless at the hand-back. */
    CHECK(fabsf(u_back - u_fb) < 5.0f);
    /* At its setpoint for 1 s: the base thrust and the trim of before. */
    fly_n(&veh, &now, 500, &imu, &m, 0.0f, 0.0f, -0.56f, 0.0f);
    u_after = veh.u.u_t;
    printf("  trim %.0f, fallback %.0f, hand-back %.0f, 1 s at the setpoint %.0f\n",
           (double)trim, (double)u_fb, (double)u_back, (double)u_after);
    CHECK(fabsf(u_after - (40000.0f + trim)) < 60.0f);
}

/* Descending at 0.5 m/s, one 100 Hz position per outer step: once in step
 * with the loop, and once out of step with it (two positions 2 ms apart in
 * one 10 ms step, none in the next), as radiod's broadcasts met the loop in
 * chaos seed 924. Both give the z derivative of the speed (kd 15000 units
 * per m/s); the printed one-step form gave 0 and twice it in turn, 15 000
 * units apart. */
static void z_derivative_range(int out_of_step, float *d_min, float *d_max)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    float z = -1.0f;
    int i;
    rfw_config_default(&cfg);
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    fly_setup(&veh, &cfg, 40000);
    *d_min = 1e9f;
    *d_max = -1e9f;
    for (i = 0; i < 400; i++) {
        int due = out_of_step ? (i % 10 == 3 || i % 10 == 4) : (i % 5 == 0);
        if (due) {
            z += 0.005f;
            send_position(&veh, now, 0.0f, 0.0f, z, 0.0f);
        }
        step_n(&veh, &now, 1, &imu, &m);
        if (i >= 200 && i % 5 == 0) {
            float d = veh.pid[RFW_PID_Z].d_term;
            *d_min = d < *d_min ? d : *d_min;
            *d_max = d > *d_max ? d : *d_max;
        }
    }
}

static void test_z_derivative_is_the_speed_whatever_the_arrival_phase(void)
{
    float lo, hi;
    z_derivative_range(0, &lo, &hi);
    printf("  z derivative in step %.0f..%.0f\n", (double)lo, (double)hi);
    CHECK_NEAR(lo, 7500.0f, 1.0);
    CHECK_NEAR(hi, 7500.0f, 1.0);
    z_derivative_range(1, &lo, &hi);
    printf("  z derivative out of step %.0f..%.0f\n", (double)lo, (double)hi);
    CHECK_NEAR(lo, 7500.0f, 150.0);
    CHECK_NEAR(hi, 7500.0f, 150.0);
}

/* Chaos seed 924: a sagged battery leaves little thrust above the hover
 * command to brake a descent, so the fallback descends slower, and its
 * budget (1.5 x height / rate + 2 s) grows with it and never shrinks. */
static double expected_budget_s(const rfw_vehicle *v, float height)
{
    float margin = 1.0f - v->fb.hover_u_t * v->thrust_scale / 65535.0f;
    float frac = margin / RFW_FB_MARGIN_FULL;
    frac = frac > 1.0f ? 1.0f : frac < RFW_FB_RATE_MIN_FRAC ? RFW_FB_RATE_MIN_FRAC : frac;
    return 1.5 * (double)height / (0.3 * (double)frac) + 2.0;
}

static void test_fallback_descends_slower_without_thrust_margin(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    double at_full, at_sag, at_deep;
    rfw_config_default(&cfg);
    cfg.thrust_comp = RFW_THRUST_COMP_SCALE;
    imu_at(&imu, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f);
    (void)hover_then_fall_back(&veh, &cfg, &now, &imu, &m);
    step_n(&veh, &now, 5, &imu, &m);
    /* 3.7 V: plenty of margin, the configured rate, 7 s for 1 m */
    at_full = (double)(veh.fb.deadline_us - veh.fb.t0_us) * 1e-6;
    CHECK(veh.thrust_scale >= 1.0f && veh.thrust_scale < 1.2f);
    CHECK_NEAR(at_full, 7.0, 0.05);
    imu.vbat_v = 2.6f;
    step_n(&veh, &now, 5, &imu, &m);
    at_sag = (double)(veh.fb.deadline_us - veh.fb.t0_us) * 1e-6;
    printf("  budget %.2f s at 3.7 V, %.2f s at 2.6 V (scale %.2f)\n", at_full, at_sag,
           (double)veh.thrust_scale);
    CHECK(veh.thrust_scale > 1.35f);
    CHECK(at_sag > at_full + 0.5);
    CHECK_NEAR(at_sag, expected_budget_s(&veh, 1.0f), 0.05);
    imu.vbat_v = 2.0f;
    step_n(&veh, &now, 5, &imu, &m);
    at_deep = (double)(veh.fb.deadline_us - veh.fb.t0_us) * 1e-6;
    /* the floor of the rate: a quarter of it, 1.5 / 0.075 + 2 = 22 s */
    CHECK_NEAR(at_deep, 22.0, 0.05);
    imu.vbat_v = 3.7f;
    step_n(&veh, &now, 5, &imu, &m);
    CHECK_NEAR((double)(veh.fb.deadline_us - veh.fb.t0_us) * 1e-6, at_deep, 1e-6);
}

static void test_bypass(void)
{
    rfw_config cfg;
    rfw_imu_sample imu;
    rfw_motor_out m;
    uint64_t now = 0;
    rfw_config_default(&cfg);
    cfg.thrust_comp = RFW_THRUST_COMP_NONE;
    fly_setup(&veh, &cfg, 40000);
    select_ctrl(&veh, 0, RFW_CTRL_BYPASS);
    imu_at(&imu, DEG(10.0f), 0.0f, 50.0f, 0.0f, 0.0f);
    step_n(&veh, &now, 3, &imu, &m);
    CHECK(m.m[0] == 40000 && m.m[1] == 40000 && m.m[2] == 40000 && m.m[3] == 40000);
}

/* Computation hooks: state read, setpoint read and modified. */
static void test_computation_hooks(void)
{
    rfw_config cfg;
    rfw_state s;
    rfw_setpoint sp;
    rfw_config_default(&cfg);
    fly_setup(&veh, &cfg, 40000);
    rfw_get_state(&veh, &s);
    CHECK(s.have_position && s.pos_m.z == -1.0f);
    rfw_get_setpoint(&veh, &sp);
    CHECK(sp.base_thrust == 40000);
    sp.x = 0.5f;
    sp.flags = 0;
    rfw_set_setpoint(&veh, &sp);
    /* the target changes; the flags stay the packet's (the hook neither arms nor resets) */
    CHECK(veh.sp.x == 0.5f && veh.sp.flags == (RFW_SP_FLAG_RESET | RFW_SP_FLAG_ARM));
    sp.y = 0.0f / 0.0f;
    rfw_set_setpoint(&veh, &sp);
    CHECK(veh.sp.y == 0.0f && veh.count.nonfinite == 1);
}

static void test_init_rejects_bad_config(void)
{
    rfw_config cfg;
    rfw_config_default(&cfg);
    CHECK(rfw_init(&veh, &cfg) == RFW_OK);
    cfg.computation_rate_hz = 0;
    CHECK(rfw_init(&veh, &cfg) == RFW_EINVAL);
    rfw_config_default(&cfg);
    cfg.pid[4].kp = 1.0f / 0.0f;
    CHECK(rfw_init(&veh, &cfg) == RFW_EINVAL);
    rfw_config_default(&cfg);
    cfg.position_cutoff_ms = 100;
    CHECK(rfw_init(&veh, &cfg) == RFW_EINVAL);
    rfw_config_default(&cfg);
    cfg.fallback_descent_m_s = 0.0f;
    CHECK(rfw_init(&veh, &cfg) == RFW_EINVAL);
    cfg.fallback_descent_m_s = 0.0f / 0.0f;
    CHECK(rfw_init(&veh, &cfg) == RFW_EINVAL);
}

static void test_default_gains_table_7_1(void)
{
    rfw_pid_gains g[RFW_PID_COUNT];
    rfw_pid_default_gains(g);
    CHECK(g[RFW_PID_X].kp == -20.0f && g[RFW_PID_X].kd == -22.0f);
    CHECK(g[RFW_PID_Y].kp == 20.0f && g[RFW_PID_Y].i_limit == 40.0f);
    CHECK(g[RFW_PID_Z].kp == -10000.0f && g[RFW_PID_Z].ki == -2000.0f);
    CHECK(g[RFW_PID_Z].kd == -15000.0f && g[RFW_PID_Z].i_limit == 10000.0f);
    CHECK(g[RFW_PID_YAW].ki == 0.0f && g[RFW_PID_YAW].kd == 0.35f);
    CHECK(g[RFW_PID_ROLL_RATE].kp == 250.0f && g[RFW_PID_ROLL_RATE].i_limit == 33.3f);
    CHECK(g[RFW_PID_YAW_RATE].ki == 16.7f && g[RFW_PID_YAW_RATE].i_limit == 166.7f);
}

void suite_vehicle(void)
{
    RUN(test_idle_until_armed);
    RUN(test_no_arm_after_boot_without_a_takeoff);
    RUN(test_loop_rates);
    RUN(test_pid_yaw_rotation);
    RUN(test_yaw_wrap_no_kick);
    RUN(test_bumpless_switch_in_hover);
    RUN(test_thrust_controller_enable);
    RUN(test_reset_flag);
    RUN(test_watchdog_fallback_touchdown);
    RUN(test_watchdog_budget_cut);
    RUN(test_watchdog_fallback_starts_at_the_hover_command);
    RUN(test_watchdog_fallback_entered_in_a_climb);
    RUN(test_vertical_estimator_learns_the_bias);
    RUN(test_z_loop_flies_the_estimate_on_stale_positions);
    RUN(test_watchdog_recovery);
    RUN(test_watchdog_recovery_holds_without_a_new_setpoint);
    RUN(test_fallback_brakes_and_trusts_the_gyro);
    RUN(test_watchdog_recovery_after_a_descent);
    RUN(test_watchdog_recovery_above_the_setpoint_keeps_the_trim);
    RUN(test_z_derivative_is_the_speed_whatever_the_arrival_phase);
    RUN(test_fallback_descends_slower_without_thrust_margin);
    RUN(test_bypass);
    RUN(test_computation_hooks);
    RUN(test_init_rejects_bad_config);
    RUN(test_default_gains_table_7_1);
}
