/* The smallest fakes of the firmware functions that app/rfw_app.c and the
 * firmware's supervisor.c call, declared by the firmware's own headers. */
#include <stdarg.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "FreeRTOS.h"
#include "semphr.h"
#include "task.h"

#include "commander.h"
#include "configblock.h"
#include "console.h"
#include "crtp.h"
#include "crtp_commander_high_level.h"
#include "crtp_supervisor.h"
#include "deck_supervisor.h"
#include "eprintf.h"
#include "log.h"
#include "planner.h"
#include "pm.h"
#include "power_distribution.h"
#include "usec_time.h"

#include "fakes.h"

uint32_t fake_tick;
int fake_app_main_started;
setpoint_t fake_commander_setpoint;
int fake_drop_keepalive;
uint32_t fake_keepalive_count;
uint32_t fake_keepalive_last_tick;
uint32_t fake_keepalive_max_gap_ticks;
int fake_keepalive_priority = -1;

static CrtpCallback callbacks[16];
static int mutex_held;

static void fake_fail(const char *what)
{
    printf("  FAIL fake: %s\n", what);
    fflush(stdout);
    abort();
}

/* ---- FreeRTOS: one mutex, no real tasks (the test sequences them) ------- */
TickType_t xTaskGetTickCount(void) { return fake_tick; }

QueueHandle_t xQueueCreateMutexStatic(const uint8_t ucQueueType, StaticQueue_t *pxStaticQueue)
{
    (void)ucQueueType;
    return (QueueHandle_t)pxStaticQueue;
}

BaseType_t xQueueSemaphoreTake(QueueHandle_t xQueue, TickType_t xTicksToWait)
{
    (void)xQueue;
    (void)xTicksToWait;
    if (mutex_held) {
        fake_fail("the app took its mutex twice (a deadlock on the vehicle)");
    }
    mutex_held = 1;
    return pdTRUE;
}

BaseType_t xQueueGenericSend(QueueHandle_t xQueue, const void *const pvItemToQueue,
                             TickType_t xTicksToWait, const BaseType_t xCopyPosition)
{
    (void)xQueue;
    (void)pvItemToQueue;
    (void)xTicksToWait;
    (void)xCopyPosition;
    if (!mutex_held) {
        fake_fail("the app gave a mutex it does not hold");
    }
    mutex_held = 0;
    return pdTRUE;
}

void vTaskDelay(const TickType_t xTicksToDelay)
{
    (void)xTicksToDelay;
    fake_fail("vTaskDelay: appMain waited for a core that the boot should have set up");
}

/* ---- CRTP ---------------------------------------------------------------- */
void crtpRegisterPortCB(int port, CrtpCallback cb)
{
    if (port < 0 || port > 15) {
        fake_fail("crtpRegisterPortCB: port out of range");
    }
    callbacks[port] = cb;
}

int fake_tx_free = 200;
uint32_t fake_computation_sent;

int crtpSendPacket(CRTPPacket *p)
{
    if (p->port == 11 && (p->channel == 1 || p->channel == 3)) {
        fake_computation_sent++;
    }
    return pdTRUE;
}

int crtpGetFreeTxQueuePackets(void) { return fake_tx_free; }

int fake_port_registered(uint8_t port) { return port < 16 && callbacks[port] != NULL; }

void fake_deliver(CRTPPacket *p)
{
    if (callbacks[p->port] == NULL) {
        fake_fail("a packet for a port with no callback");
    }
    callbacks[p->port](p);
}

/* ---- commander: records what the supervisor will see ------------------- */
void commanderSetSetpoint(setpoint_t *setpoint, int priority)
{
    if (fake_drop_keepalive) {
        return;
    }
    if (fake_keepalive_count > 0 && fake_tick - fake_keepalive_last_tick > fake_keepalive_max_gap_ticks) {
        fake_keepalive_max_gap_ticks = fake_tick - fake_keepalive_last_tick;
    }
    setpoint->timestamp = fake_tick;
    fake_commander_setpoint = *setpoint;
    fake_keepalive_count++;
    fake_keepalive_last_tick = fake_tick;
    fake_keepalive_priority = priority;
}

/* ---- the rest the app reads --------------------------------------------- */
uint64_t configblockGetRadioAddress(void) { return 0xE7E7E7E7E7ull; }
float pmGetBatteryVoltage(void) { return 4.0f; }
uint64_t usecTimestamp(void) { return (uint64_t)fake_tick * 1000u; }
int fake_range_deck;
logVarId_t logGetVarId(const char *group, const char *name)
{
    (void)group;
    (void)name;
    return fake_range_deck ? 1u : 0xFFFFu; /* without the Loco deck: no range */
}
float logGetFloat(logVarId_t varid)
{
    if (!fake_range_deck || varid != 1u) {
        fake_fail("logGetFloat of an invalid id");
    }
    return 1.5f;
}

/* ---- what supervisor.c reads ---------------------------------------------- */
uint32_t powerDistributionGetIdleThrust(void) { return 0; }
int powerDistributionMotorType(uint32_t id)
{
    (void)id;
    return 1;
}
bool crtpSupervisorIsEmergencyStopRequested(void) { return false; }
uint32_t crtpSupervisorGetEmergencyStopWatchdogNotificationTick(void) { return 0; }
bool crtpCommanderHighLevelIsTrajectoryFinished(void) { return false; }
enum trajectory_state crtpCommanderHighLevelGetPlannerState(void) { return TRAJECTORY_STATE_IDLE; }
bool deckSupervisorHasFault(void) { return false; }
int consolePutchar(int ch) { return ch; }
int eprintf(putc_t putcf, const char *fmt, ...)
{
    (void)putcf;
    (void)fmt;
    return 0;
}
