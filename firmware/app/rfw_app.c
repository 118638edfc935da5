/*
 * rfw_app.c - adapts the portable core (firmware/core) to the Crazyflie
 * firmware's out-of-tree app layer.
 *
 * Target: bitcraze/crazyflie-firmware 2023.11 (Kbuild out-of-tree builds,
 * out-of-tree controller taking a stabilizerStep_t). Written from the
 * firmware's public headers (app.h, crtp.h, controller.h, stabilizer_types.h,
 * pm.h, usec_time.h, log.h, configblock.h); no firmware code is copied. Not built or flown
 * here: no firmware checkout is available, so this file is reviewed only.
 *
 * What runs where:
 *   - CRTP rx task: the port 10/11/12 callbacks call rfw_handle_packet and
 *     send its reply (ports 10 and 11 only, as docs/protocol.md says).
 *   - stabilizer task (1 kHz): the out-of-tree controller runs
 *     rfw_step_500hz on every other tick and hands the mixer inputs to the
 *     firmware's legacy power distribution, which implements eq. 5.3 with
 *     the same motor numbering (m1 front-right ... m4 front-left).
 *   - app task (appMain): the computation at its own rate; its packet goes
 *     out on port 11 channel 1 for the ground station to forward.
 * The core is not reentrant, so every call holds one mutex. The holders are
 * all short (a few microseconds for a packet, ~30 us for a control step)
 * and FreeRTOS mutexes inherit priority, so the stabilizer's wait is
 * bounded by one packet's handling.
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
#include "log.h"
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

static rfw_vehicle vehicle;
static SemaphoreHandle_t lock;
static StaticSemaphore_t lock_buf;
static bool ready;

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

void controllerOutOfTreeInit(void)
{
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

/* ---- app task: the computation ---------------------------------------- */

void appMain(void)
{
    rfw_config cfg;
    logVarId_t range_id;
    TickType_t last_wake;

    rfw_config_default(&cfg);
    /* Packed position data (port 12 channel 2) is keyed by the address's low byte. */
    cfg.address_id = (uint8_t)(configblockGetRadioAddress() & 0xFFu);
    rfw_init(&vehicle, &cfg);
    lock = xSemaphoreCreateMutexStatic(&lock_buf);

    crtpRegisterPortCB(RFW_PORT_CONTROLLER, on_packet);
    crtpRegisterPortCB(RFW_PORT_COMPUTATION, on_packet);
    crtpRegisterPortCB(RFW_PORT_COMMANDER, on_packet);
    ready = true;

    range_id = logGetVarId(RFW_APP_RANGE_LOG_GROUP, RFW_APP_RANGE_LOG_NAME);
    last_wake = xTaskGetTickCount();
    for (;;) {
        uint8_t pkt[RFW_MAX_PAYLOAD];
        size_t len = 0;
        uint32_t period_us;
        TickType_t period_ticks;
        int send_it;

        xSemaphoreTake(lock, portMAX_DELAY);
        if (logVarIdIsValid(range_id)) {
            rfw_set_range(&vehicle, usecTimestamp(), logGetFloat(range_id));
        }
        send_it = rfw_computation_step(&vehicle, usecTimestamp(), pkt, &len);
        period_us = rfw_computation_period_us(&vehicle);
        xSemaphoreGive(lock);

        if (send_it && len > 0) {
            send_reply(RFW_PORT_COMPUTATION, 1, pkt, len);
        }
        /* The core decides when a step is due; waking at the rate's period
         * (at least one tick, 1 kHz on the Crazyflie) keeps it on time. */
        period_ticks = (TickType_t)(period_us / (1000000u / configTICK_RATE_HZ));
        if (period_ticks == 0) {
            period_ticks = 1;
        }
        vTaskDelayUntil(&last_wake, period_ticks);
    }
}
