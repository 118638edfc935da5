/*
 * rfw_app.c - adapts the portable core (firmware/core) to the Crazyflie
 * firmware's out-of-tree app layer.
 *
 * Target: bitcraze/crazyflie-firmware 2023.11 and later (Kbuild out-of-tree
 * builds, out-of-tree controller taking a stabilizerStep_t); built and
 * host-tested against a 2026.08 snapshot (docs/firmware.md). Written from the
 * firmware's public headers; no firmware code is copied.
 *
 * What runs where:
 *   - system task, before the boot self-test: controllerOutOfTreeInit sets up
 *     the core, the lock and the CRTP callbacks, so controllerOutOfTreeTest
 *     passes before appMain can run (appMain starts only after the test).
 *   - CRTP rx task: the port 10/11/12 callbacks call rfw_handle_packet and
 *     send its reply (ports 10 and 11 only, as docs/protocol.md says).
 *   - stabilizer task (1 kHz): the out-of-tree controller runs
 *     rfw_step_500hz on every other tick and hands the mixer inputs to the
 *     firmware's legacy power distribution, which implements eq. 5.3 with
 *     the same motor numbering (m1 front-right ... m4 front-left).
 *   - app task (appMain), every RFW_APP_TICK_MS at most: the computation
 *     (its packet goes out on port 11 channel 1 or 3, with the telemetry
 *     record of opcode 5 when one is due), the log mirror, and the
 *     supervisor keep-alive (below).
 *   - param task: writes to rfw.ctrlType, rfw.thrustCtrl, comp.enable and
 *     comp.rate are forwarded to the core as the port 10/11 packets a ground
 *     station would send; a value the core refuses is put back.
 * The core is not reentrant, so every call holds one mutex. The holders are
 * all short (a few microseconds for a packet, ~30 us for a control step)
 * and FreeRTOS mutexes inherit priority, so the stabilizer's wait is
 * bounded by one packet's handling.
 *
 * Supervisor keep-alive: the stock supervisor locks the motors until reboot
 * when a flying vehicle has had no commander setpoint for 2 s. The core takes
 * its commands on port 12, not from the stock commander, so the app task
 * feeds the commander an all-disabled setpoint at the lowest priority
 * (COMMANDER_PRIORITY_LOWEST) every tick while the core is not in its CUT
 * mode. The out-of-tree controller ignores the stock setpoint; the keep-alive
 * only tells the supervisor that the vehicle is commanded. Once the core's
 * own 300 ms / 2 s position watchdog has cut the motors the keep-alive stops,
 * so the stock 2 s commander watchdog then also stops the motors (and locks
 * them until reboot). The core's watchdog is what cuts first: it does not
 * depend on the keep-alive.
 */
#include <stdbool.h>
#include <stdint.h>
#include <string.h>

#include "FreeRTOS.h"
#include "semphr.h"
#include "task.h"

#include "app.h"
#include "configblock.h"
#include "controller.h"
#include "crtp.h"
#include "commander.h"
#include "log.h"
#include "param.h"
#include "pm.h"
#include "stabilizer_types.h"
#include "usec_time.h"

#include "rfw/rfw.h"

/* Which Loco ranging log variable holds the distance to the target node
 * (thesis 8.4: the anchor is used "in reverse" as the target). */
#ifndef RFW_APP_RANGE_LOG_GROUP
#define RFW_APP_RANGE_LOG_GROUP "ranging"
#endif
#ifndef RFW_APP_RANGE_LOG_NAME
#define RFW_APP_RANGE_LOG_NAME "distance0"
#endif

/* The app task's period at most (ms): the keep-alive and the log mirror
 * refresh at least this often, far inside the supervisor's 500 ms warning. */
#ifndef RFW_APP_TICK_MS
#define RFW_APP_TICK_MS 10u
#endif

/* A computation step's packet is queued only while fewer packets than this
 * wait in the CRTP TX queue (the simulator's COMPUTATION_TX_MAX_QUEUED). */
#define RFW_COMP_TX_MAX_QUEUED 2

static rfw_vehicle vehicle;
/* Static, not on a task stack: the config is 588 bytes on the M4. */
static rfw_config config;
static SemaphoreHandle_t lock;
static StaticSemaphore_t lock_buf;
/* Written once by controllerOutOfTreeInit, read by every task. */
static volatile bool ready;
/* The highest free count the CRTP TX queue has shown: its size, once it has
 * been empty (app task only). */
static int tx_free_max;

/* What the log and param TOC entries point at (the log task reads these
 * words without the lock; each is a naturally aligned scalar). Refreshed by
 * the app task every RFW_APP_TICK_MS. */
static rfw_log log_snap;
static rfw_state state_snap;
static struct {
    uint8_t mode;       /* rfw_mode: 0 idle, 1 fly, 2 fallback, 3 cut */
    uint8_t ctrl;       /* rfw_controller_type in use */
    uint8_t thrust_ctrl;
    float pos[3];       /* m, NED (mocap) */
    float vel[3];       /* m/s, NED */
    float att[3];       /* roll, pitch, yaw (rad) */
    float rate[3];      /* body p, q, r (rad/s) */
    float sp[4];        /* x, y, z (m, NED), yaw (rad) */
    uint16_t base_thrust;
    float refs[6];      /* roll, pitch (deg), yaw rate (deg/s), roll, pitch rate (deg/s), z thrust */
    float pid[RFW_PID_COUNT];
    float u[4];         /* u_T, u_A, u_E, u_R */
    float thrust_scale;
    uint32_t rejected;
    uint32_t wd_fallbacks;
    uint32_t wd_cuts;
    uint8_t keepalive;  /* 1 while the supervisor keep-alive is being sent */
    float loc[3];       /* target estimate (m, NED) */
    float range_m;
    float bias_m;       /* range-bias estimate (m) */
    uint8_t neighbours;
    uint32_t comp_steps;
    uint32_t comp_tx_skipped;
} obs;
/* Param mirrors: what a param read returns; the core stays the owner. */
static struct {
    uint8_t ctrl_type;
    uint8_t thrust_ctrl;
    uint8_t comp_enable;
    uint16_t comp_rate;
} prm;

static void send_reply(uint8_t port, uint8_t channel, const uint8_t *data, size_t len)
{
    CRTPPacket p;
    memset(&p, 0, sizeof p);
    /* header: port in the high nibble, link bits 0, channel in bits 0-1 */
    p.header = (uint8_t)(((port & 0x0Fu) << 4) | (channel & 0x03u));
    p.size = (uint8_t)len;
    memcpy(p.data, data, len);
    /* Non-blocking: a full tx queue drops the reply rather than stalling
     * the rx task; the ground station retries requests that expect one. */
    crtpSendPacket(&p);
}

static void refresh_params_locked(void)
{
    prm.ctrl_type = (uint8_t)vehicle.ctrl;
    prm.thrust_ctrl = vehicle.thrust_ctrl_enabled;
    prm.comp_enable = vehicle.comp_enabled;
    prm.comp_rate = vehicle.comp_rate_hz;
}

static void on_packet(CRTPPacket *pk)
{
    uint8_t reply[RFW_MAX_PAYLOAD];
    size_t reply_len = 0;
    if (!ready) {
        return;
    }
    xSemaphoreTake(lock, portMAX_DELAY);
    (void)rfw_handle_packet(&vehicle, usecTimestamp(), pk->port, pk->channel, pk->data,
                            pk->size, reply, &reply_len);
    /* Ports 10 and 11 may change what the params mirror. Refreshed here and
     * in the param callbacks only, never by the app task, so a param write
     * cannot be overwritten between its store and its callback. */
    refresh_params_locked();
    xSemaphoreGive(lock);
    if (reply_len > 0) {
        send_reply(pk->port, pk->channel, reply, reply_len);
    }
}

/* ---- out-of-tree controller: the stabilizer hook ---------------------- */

static int16_t sat16(float v)
{
    if (v > 32767.0f) {
        return 32767;
    }
    if (v < -32768.0f) {
        return -32768;
    }
    return (int16_t)v;
}

/* Runs in the system task before the boot self-test (and again if the
 * controller is re-selected at run time: the core is set up only once, so
 * a re-selection never resets a flying vehicle). */
void controllerOutOfTreeInit(void)
{
    if (ready) {
        return;
    }
    rfw_config_default(&config);
    /* Packed position data (port 12 channel 2) is keyed by the address's low byte. */
    config.address_id = (uint8_t)(configblockGetRadioAddress() & 0xFFu);
    if (rfw_init(&vehicle, &config) != RFW_OK) {
        /* The defaults are in range; if not, the self-test fails (not ready). */
        return;
    }
    lock = xSemaphoreCreateMutexStatic(&lock_buf);
    if (lock == NULL) {
        return;
    }
    refresh_params_locked();
    crtpRegisterPortCB(RFW_PORT_CONTROLLER, on_packet);
    crtpRegisterPortCB(RFW_PORT_COMPUTATION, on_packet);
    crtpRegisterPortCB(RFW_PORT_COMMANDER, on_packet);
    ready = true;
}

bool controllerOutOfTreeTest(void)
{
    return ready;
}

void controllerOutOfTree(control_t *control, const setpoint_t *setpoint,
                         const sensorData_t *sensors, const state_t *state,
                         const stabilizerStep_t stabilizerStep)
{
    static rfw_mixer_in last;
    (void)setpoint; /* the thesis commander (port 12) replaces the stock one */
    (void)state;    /* the core runs its own Mahony filter (appendix A fixes) */

    /* The stabilizer runs at 1 kHz; the core's loops are timed for 500 Hz. */
    if (ready && RATE_DO_EXECUTE(RATE_500_HZ, stabilizerStep)) {
        rfw_imu_sample imu;
        rfw_motor_out motors;
        /* The stock sensor layer has already applied its x_b = -y_s,
         * y_b = x_s, z_b = z_s mapping (a z-up frame). Undo it so the core
         * sees chip axes and applies the correct conversion itself. */
        imu.acc_g[0] = sensors->acc.y;
        imu.acc_g[1] = -sensors->acc.x;
        imu.acc_g[2] = sensors->acc.z;
        imu.gyro_dps[0] = sensors->gyro.y;
        imu.gyro_dps[1] = -sensors->gyro.x;
        imu.gyro_dps[2] = sensors->gyro.z;
        imu.vbat_v = pmGetBatteryVoltage();
        xSemaphoreTake(lock, portMAX_DELAY);
        rfw_step_500hz(&vehicle, usecTimestamp(), &imu, &motors);
        rfw_get_mixer_input(&vehicle, &last);
        xSemaphoreGive(lock);
    }
    /* Legacy mode: the power distribution computes
     *   m1 = T - R/2 + P/2 + Y, m2 = T - R/2 - P/2 - Y,
     *   m3 = T + R/2 - P/2 + Y, m4 = T + R/2 + P/2 - Y,
     * which is eq. 5.3 with R = u_A, P = u_E, Y = u_R. Build the firmware
     * without its own battery compensation (docs in firmware/README.md), or
     * select RFW_THRUST_COMP_NONE in the core, so it is applied once. */
    control->controlMode = controlModeLegacy;
    control->thrust = last.u_t > 0.0f ? last.u_t : 0.0f;
    control->roll = sat16(last.u_a);
    control->pitch = sat16(last.u_e);
    control->yaw = sat16(last.u_r);
}

/* ---- app task: the computation, the log mirror, the keep-alive --------- */

static void refresh_log_locked(void)
{
    unsigned i;
    rfw_get_log(&vehicle, &log_snap);
    rfw_get_state(&vehicle, &state_snap);
    obs.pos[0] = state_snap.pos_m.x;
    obs.pos[1] = state_snap.pos_m.y;
    obs.pos[2] = state_snap.pos_m.z;
    obs.vel[0] = state_snap.vel_m_s.x;
    obs.vel[1] = state_snap.vel_m_s.y;
    obs.vel[2] = state_snap.vel_m_s.z;
    obs.att[0] = state_snap.attitude.roll;
    obs.att[1] = state_snap.attitude.pitch;
    obs.att[2] = state_snap.attitude.yaw;
    obs.rate[0] = state_snap.rate_rad_s.x;
    obs.rate[1] = state_snap.rate_rad_s.y;
    obs.rate[2] = state_snap.rate_rad_s.z;
    obs.refs[0] = log_snap.roll_ref_deg;
    obs.refs[1] = log_snap.pitch_ref_deg;
    obs.refs[2] = log_snap.yaw_rate_ref_dps;
    obs.refs[3] = log_snap.roll_rate_ref_dps;
    obs.refs[4] = log_snap.pitch_rate_ref_dps;
    obs.refs[5] = log_snap.z_thrust;
    obs.mode = (uint8_t)log_snap.mode;
    obs.ctrl = (uint8_t)log_snap.controller;
    obs.thrust_ctrl = vehicle.thrust_ctrl_enabled;
    obs.sp[0] = log_snap.setpoint.x;
    obs.sp[1] = log_snap.setpoint.y;
    obs.sp[2] = log_snap.setpoint.z;
    obs.sp[3] = log_snap.setpoint.yaw;
    obs.base_thrust = log_snap.setpoint.base_thrust;
    for (i = 0; i < RFW_PID_COUNT; i++) {
        obs.pid[i] = log_snap.pid_out[i];
    }
    obs.u[0] = log_snap.u.u_t;
    obs.u[1] = log_snap.u.u_a;
    obs.u[2] = log_snap.u.u_e;
    obs.u[3] = log_snap.u.u_r;
    obs.thrust_scale = log_snap.thrust_scale;
    obs.rejected = vehicle.count.rejected;
    obs.wd_fallbacks = vehicle.count.watchdog_fallbacks;
    obs.wd_cuts = vehicle.count.watchdog_cuts;
    obs.loc[0] = log_snap.loc.x_hat;
    obs.loc[1] = log_snap.loc.y_hat;
    obs.loc[2] = log_snap.loc.z_hat;
    obs.range_m = log_snap.loc_range_m;
    obs.bias_m = log_snap.loc_bias_m;
    obs.neighbours = log_snap.loc_neighbours;
    obs.comp_steps = vehicle.comp_steps;
}

/* The keep-alive setpoint: zero-initialised, every axis modeDisable. */
static setpoint_t keepalive_sp;

void appMain(void)
{
    logVarId_t range_id;
    TickType_t last_wake;
    TickType_t last_house = 0;
    bool first = true;
    const uint32_t tick_us = 1000000u / configTICK_RATE_HZ;

    /* Ready once controllerOutOfTreeInit has run: before the self-test when
     * the out-of-tree controller is the boot controller (app-config), else
     * when it is selected at run time (stabilizer.controller). */
    while (!ready) {
        vTaskDelay(M2T(100));
    }
    range_id = logGetVarId(RFW_APP_RANGE_LOG_GROUP, RFW_APP_RANGE_LOG_NAME);
    last_wake = xTaskGetTickCount();
    for (;;) {
        uint8_t pkt[RFW_MAX_PAYLOAD];
        size_t len = 0;
        uint32_t period_us;
        TickType_t period_ticks;
        int send_it;
        bool keepalive = false;
        TickType_t now;
        bool house;

        xSemaphoreTake(lock, portMAX_DELAY);
        if (logVarIdIsValid(range_id)) {
            rfw_set_range(&vehicle, usecTimestamp(), logGetFloat(range_id));
        }
        send_it = rfw_computation_step(&vehicle, usecTimestamp(), pkt, &len);
        period_us = rfw_computation_period_us(&vehicle);
        /* The log mirror and the keep-alive every RFW_APP_TICK_MS, however
         * fast the computation runs. */
        now = xTaskGetTickCount();
        house = first || (TickType_t)(now - last_house) >= M2T(RFW_APP_TICK_MS);
        if (house) {
            refresh_log_locked();
            keepalive = vehicle.mode != RFW_MODE_CUT;
        }
        xSemaphoreGive(lock);

        if (house) {
            first = false;
            last_house = now;
            obs.keepalive = keepalive ? 1u : 0u;
            if (keepalive) {
                memset(&keepalive_sp, 0, sizeof keepalive_sp);
                commanderSetSetpoint(&keepalive_sp, COMMANDER_PRIORITY_LOWEST);
            }
        }
        if (send_it && len > 0) {
            /* A state queued behind a backlog (the uplink short of acks) would
             * reach the neighbours late, up to the whole queue; skip it, and the
             * next step's, fresher, goes instead. The queue's free count is at its
             * highest when it is empty. */
            int free_now = crtpGetFreeTxQueuePackets();
            if (free_now > tx_free_max) {
                tx_free_max = free_now;
            }
            if (tx_free_max - free_now < RFW_COMP_TX_MAX_QUEUED) {
                /* the core names the channel: 1 for f32, 3 for a compact state
                 * or a telemetry record (skipped, a record is lost like a log
                 * packet in a full queue) */
                send_reply(RFW_PORT_COMPUTATION, (uint8_t)send_it, pkt, len);
            } else {
                obs.comp_tx_skipped++;
            }
        }
        /* The core decides when a step is due; waking at its period (at most
         * RFW_APP_TICK_MS, at least one tick) keeps it on time. */
        if (period_us > RFW_APP_TICK_MS * 1000u) {
            period_us = RFW_APP_TICK_MS * 1000u;
        }
        period_ticks = (TickType_t)(period_us / tick_us);
        if (period_ticks == 0) {
            period_ticks = 1;
        }
        vTaskDelayUntil(&last_wake, period_ticks);
    }
}

/* ---- params: forwarded to the core as port 10/11 packets --------------- */

/* Every param callback: the new value goes to the core as the port 10/11
 * packet a ground station would send, and the mirrors are read back from
 * the core, so a value it refused reads back as the one in use. */
static void forward_param(uint8_t port, uint8_t channel, const uint8_t *payload, size_t len)
{
    uint8_t reply[RFW_MAX_PAYLOAD];
    size_t reply_len = 0;
    xSemaphoreTake(lock, portMAX_DELAY);
    (void)rfw_handle_packet(&vehicle, usecTimestamp(), port, channel, payload, len, reply,
                            &reply_len);
    refresh_params_locked();
    xSemaphoreGive(lock);
}

static void on_param_ctrl_type(void)
{
    const uint8_t p[2] = {0x01 /* select */, prm.ctrl_type};
    forward_param(RFW_PORT_CONTROLLER, 0, p, sizeof p);
}

static void on_param_thrust_ctrl(void)
{
    const uint8_t p[1] = {prm.thrust_ctrl};
    forward_param(RFW_PORT_CONTROLLER, 2, p, sizeof p);
}

static void on_param_comp_enable(void)
{
    const uint8_t p[2] = {0x00 /* opcode 0: enable */, prm.comp_enable};
    forward_param(RFW_PORT_COMPUTATION, 2, p, sizeof p);
}

static void on_param_comp_rate(void)
{
    /* opcode 2: rate, u16 little-endian */
    const uint8_t p[3] = {0x02, (uint8_t)(prm.comp_rate & 0xFFu), (uint8_t)(prm.comp_rate >> 8)};
    forward_param(RFW_PORT_COMPUTATION, 2, p, sizeof p);
}

/* ---- TOC: the same groups, names and types as the simulator's
 * (crates/sim/src/crazyflie/logging.rs and params.rs; a sim test reads this
 * file and checks it). ---- */

LOG_GROUP_START(rfw)
LOG_ADD(LOG_UINT8, mode, &obs.mode)
LOG_ADD(LOG_UINT8, ctrl, &obs.ctrl)
LOG_ADD(LOG_UINT8, thrustCtrl, &obs.thrust_ctrl)
LOG_ADD(LOG_FLOAT, x, &obs.pos[0])
LOG_ADD(LOG_FLOAT, y, &obs.pos[1])
LOG_ADD(LOG_FLOAT, z, &obs.pos[2])
LOG_ADD(LOG_FLOAT, vx, &obs.vel[0])
LOG_ADD(LOG_FLOAT, vy, &obs.vel[1])
LOG_ADD(LOG_FLOAT, vz, &obs.vel[2])
LOG_ADD(LOG_FLOAT, roll, &obs.att[0])
LOG_ADD(LOG_FLOAT, pitch, &obs.att[1])
LOG_ADD(LOG_FLOAT, yaw, &obs.att[2])
LOG_ADD(LOG_FLOAT, p, &obs.rate[0])
LOG_ADD(LOG_FLOAT, q, &obs.rate[1])
LOG_ADD(LOG_FLOAT, r, &obs.rate[2])
LOG_ADD(LOG_FLOAT, spX, &obs.sp[0])
LOG_ADD(LOG_FLOAT, spY, &obs.sp[1])
LOG_ADD(LOG_FLOAT, spZ, &obs.sp[2])
LOG_ADD(LOG_FLOAT, spYaw, &obs.sp[3])
LOG_ADD(LOG_UINT16, baseThrust, &obs.base_thrust)
LOG_ADD(LOG_FLOAT, rollRef, &obs.refs[0])
LOG_ADD(LOG_FLOAT, pitchRef, &obs.refs[1])
LOG_ADD(LOG_FLOAT, yawRateRef, &obs.refs[2])
LOG_ADD(LOG_FLOAT, rollRateRef, &obs.refs[3])
LOG_ADD(LOG_FLOAT, pitchRateRef, &obs.refs[4])
LOG_ADD(LOG_FLOAT, zThrust, &obs.refs[5])
LOG_ADD(LOG_FLOAT, pidX, &obs.pid[RFW_PID_X])
LOG_ADD(LOG_FLOAT, pidY, &obs.pid[RFW_PID_Y])
LOG_ADD(LOG_FLOAT, pidZ, &obs.pid[RFW_PID_Z])
LOG_ADD(LOG_FLOAT, pidRoll, &obs.pid[RFW_PID_ROLL])
LOG_ADD(LOG_FLOAT, pidPitch, &obs.pid[RFW_PID_PITCH])
LOG_ADD(LOG_FLOAT, pidYaw, &obs.pid[RFW_PID_YAW])
LOG_ADD(LOG_FLOAT, pidRollRate, &obs.pid[RFW_PID_ROLL_RATE])
LOG_ADD(LOG_FLOAT, pidPitchRate, &obs.pid[RFW_PID_PITCH_RATE])
LOG_ADD(LOG_FLOAT, pidYawRate, &obs.pid[RFW_PID_YAW_RATE])
LOG_ADD(LOG_FLOAT, uT, &obs.u[0])
LOG_ADD(LOG_FLOAT, uA, &obs.u[1])
LOG_ADD(LOG_FLOAT, uE, &obs.u[2])
LOG_ADD(LOG_FLOAT, uR, &obs.u[3])
LOG_ADD(LOG_FLOAT, thrustScale, &obs.thrust_scale)
LOG_ADD(LOG_UINT32, rejected, &obs.rejected)
LOG_ADD(LOG_UINT32, wdFallbacks, &obs.wd_fallbacks)
LOG_ADD(LOG_UINT32, wdCuts, &obs.wd_cuts)
LOG_ADD(LOG_UINT8, keepAlive, &obs.keepalive)
LOG_GROUP_STOP(rfw)

LOG_GROUP_START(comp)
LOG_ADD(LOG_FLOAT, xHat, &obs.loc[0])
LOG_ADD(LOG_FLOAT, yHat, &obs.loc[1])
LOG_ADD(LOG_FLOAT, zHat, &obs.loc[2])
LOG_ADD(LOG_FLOAT, range, &obs.range_m)
LOG_ADD(LOG_FLOAT, bias, &obs.bias_m)
LOG_ADD(LOG_UINT8, neighbours, &obs.neighbours)
LOG_ADD(LOG_UINT32, steps, &obs.comp_steps)
LOG_ADD(LOG_UINT32, txSkipped, &obs.comp_tx_skipped)
LOG_GROUP_STOP(comp)

PARAM_GROUP_START(rfw)
PARAM_ADD_WITH_CALLBACK(PARAM_UINT8, ctrlType, &prm.ctrl_type, &on_param_ctrl_type)
PARAM_ADD_WITH_CALLBACK(PARAM_UINT8, thrustCtrl, &prm.thrust_ctrl, &on_param_thrust_ctrl)
PARAM_GROUP_STOP(rfw)

PARAM_GROUP_START(comp)
PARAM_ADD_WITH_CALLBACK(PARAM_UINT8, enable, &prm.comp_enable, &on_param_comp_enable)
PARAM_ADD_WITH_CALLBACK(PARAM_UINT16, rate, &prm.comp_rate, &on_param_comp_rate)
PARAM_GROUP_STOP(comp)
