/*
 * Host tests of the app inside the Crazyflie firmware: app/rfw_app.c is
 * compiled here (included below, so the test can read its state) against the
 * firmware's real headers, linked with the firmware's real supervisor
 * (src/modules/src/supervisor.c and supervisor_state_machine.c, compiled from
 * the firmware tree), and given the smallest fakes of the other firmware
 * functions it calls (fakes.c).
 *
 * Time is simulated: the fake vTaskDelayUntil is where the app task sleeps,
 * so it runs the 1 kHz stabilizer loop (supervisor, out-of-tree controller,
 * power distribution, as src/modules/src/stabilizer.c orders them) for each
 * tick the app task sleeps, lets a scripted ground station send its packets
 * through the CRTP callbacks the app registered, and ends a scenario with a
 * longjmp. Each scenario runs in its own process (fork), booted from scratch,
 * because the firmware's and the app's state are file-static.
 */
#include "../../app/rfw_app.c"

#include <setjmp.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/wait.h>
#include <unistd.h>

#include "supervisor.h"

#include "../util.h"
#include "fakes.h"

static int failed;
#define EXPECT(cond)                                                                   \
    do {                                                                               \
        if (!(cond)) {                                                                 \
            printf("  FAIL %s:%d: %s (t = %u ms)\n", __FILE__, __LINE__, #cond,        \
                   (unsigned)fake_tick);                                               \
            failed = 1;                                                                \
        }                                                                              \
    } while (0)

/* ---- the simulated firmware around the app ------------------------------ */

static jmp_buf scenario_end;
static uint32_t end_tick;
static void (*each_tick)(void);
static stabilizerStep_t step = 1; /* stabilizer.c starts at 1 */
static control_t control;
static uint32_t ratios[4];

uint16_t motorsGetRatio(uint32_t id) { return (uint16_t)ratios[id]; }

static uint32_t clamp_ratio(float v)
{
    if (v < 0.0f) {
        return 0;
    }
    return v > 65535.0f ? 65535u : (uint32_t)v;
}

/* The stock legacy power distribution (eq. 5.3), enough for the supervisor's
 * "thrust over idle" test. */
static void power_distribution(void)
{
    const float r = (float)control.roll / 2.0f;
    const float p = (float)control.pitch / 2.0f;
    const float y = (float)control.yaw;
    ratios[0] = clamp_ratio(control.thrust - r + p + y);
    ratios[1] = clamp_ratio(control.thrust - r - p - y);
    ratios[2] = clamp_ratio(control.thrust + r - p + y);
    ratios[3] = clamp_ratio(control.thrust + r + p - y);
}

/* The accelerometer's z reading (g): 1 level at rest or hovering; a
 * scenario sets less to make the core believe it is falling. */
static float fake_acc_z = 1.0f;

static void stabilizer_tick(void)
{
    sensorData_t sensors;
    state_t state;
    memset(&sensors, 0, sizeof sensors);
    memset(&state, 0, sizeof state);
    sensors.acc.z = fake_acc_z;
    supervisorUpdate(&sensors, &fake_commander_setpoint, step);
    controllerOutOfTree(&control, &fake_commander_setpoint, &sensors, &state, step);
    if (supervisorAreMotorsAllowedToRun()) {
        power_distribution();
    } else {
        memset(ratios, 0, sizeof ratios);
    }
    step++;
}

void vTaskDelayUntil(TickType_t *const prev, const TickType_t increment)
{
    TickType_t i;
    for (i = 0; i < increment; i++) {
        fake_tick++;
        if (each_tick != NULL) {
            each_tick();
        }
        stabilizer_tick();
        if (fake_tick >= end_tick) {
            longjmp(scenario_end, 1);
        }
    }
    *prev += increment;
}

/* Boots as system.c does: stabilizerInit -> controllerInit(OutOfTree) ->
 * controllerOutOfTreeInit, then the self-test, and only then the app task. */
static void boot(void)
{
    controllerOutOfTreeInit();
    EXPECT(fake_app_main_started == 0);
    EXPECT(controllerOutOfTreeTest());
}

static void run_app_until(uint32_t t_ms, void (*hook)(void))
{
    end_tick = t_ms;
    each_tick = hook;
    if (setjmp(scenario_end) == 0) {
        fake_app_main_started = 1;
        appMain();
    }
}

/* ---- a ground station: mocap position at 100 Hz and a hover setpoint ---- */

static uint32_t gs_quiet_from = UINT32_MAX; /* the ground station's last tick */

static void gs_send(uint8_t port, uint8_t channel, const uint8_t *data, uint8_t len)
{
    CRTPPacket p;
    memset(&p, 0, sizeof p);
    p.header = (uint8_t)((port << 4) | channel);
    p.size = len;
    memcpy(p.data, data, len);
    fake_deliver(&p);
}

static void ground_station(void)
{
    uint8_t b[19];
    if (fake_tick >= gs_quiet_from || fake_tick % 10 != 0) {
        return;
    }
    enc_position(b, 0.0f, 0.0f, -1.0f, 0.0f);
    gs_send(12, 0, b, 16);
    if (fake_tick % 100 == 0) {
        enc_setpoint(b, 0.0f, 0.0f, -1.0f, 0.0f, 40000, fake_tick == 100 ? RFW_SP_FLAG_RESET | RFW_SP_FLAG_ARM : 0);
        gs_send(12, 1, b, 19);
    }
}

/* ---- the scenarios ------------------------------------------------------ */

/* The boot self-test passes with the out-of-tree controller as the boot
 * controller, before appMain has run; the callbacks are in place then. */
static void boot_self_test_passes_before_app_main(void)
{
    EXPECT(!controllerOutOfTreeTest());
    boot();
    EXPECT(fake_port_registered(RFW_PORT_CONTROLLER));
    EXPECT(fake_port_registered(RFW_PORT_COMPUTATION));
    EXPECT(fake_port_registered(RFW_PORT_COMMANDER));
    /* A run-time re-selection of the controller does not reset the core. */
    vehicle.count.position_rx = 7;
    controllerOutOfTreeInit();
    EXPECT(vehicle.count.position_rx == 7);
}

static uint32_t keepalive_at_cut;
static uint32_t cut_tick;
static int allowed_at_cut;

static void watch_cut(void)
{
    ground_station();
    if (cut_tick == 0 && vehicle.mode == RFW_MODE_CUT) {
        cut_tick = fake_tick;
        keepalive_at_cut = fake_keepalive_count;
        allowed_at_cut = supervisorAreMotorsAllowedToRun();
    }
}

/* While the core flies, a stock setpoint keeps arriving at the lowest
 * priority and the real supervisor stays in Flying (no lock) for 20 s. */
static void keepalive_while_the_core_flies(void)
{
    boot();
    run_app_until(20000, ground_station);
    EXPECT(vehicle.mode == RFW_MODE_FLY);
    EXPECT(supervisorIsFlying());
    EXPECT(!supervisorIsLocked());
    EXPECT(supervisorAreMotorsAllowedToRun());
    EXPECT(ratios[0] > 0 && ratios[1] > 0 && ratios[2] > 0 && ratios[3] > 0);
    EXPECT(fake_keepalive_priority == COMMANDER_PRIORITY_LOWEST);
    EXPECT(fake_keepalive_max_gap_ticks <= RFW_APP_TICK_MS);
    EXPECT(fake_keepalive_count >= 20000 / RFW_APP_TICK_MS - 1);
    /* The log mirror (what cflib reads) reports the core's real state. */
    EXPECT(obs.mode == RFW_MODE_FLY && obs.keepalive == 1);
    EXPECT(obs.base_thrust == 40000);
    EXPECT(obs.pos[2] == -1.0f);
    EXPECT(obs.u[0] > 0.0f && obs.wd_cuts == 0);
}

/* watch_cut, and the accelerometer reads 0.8 g once the ground station is quiet. */
static void falling_when_quiet(void)
{
    if (fake_tick >= gs_quiet_from) {
        fake_acc_z = 0.8f;
    }
    watch_cut();
}

/* The ground station goes quiet at 5 s and the accelerometer reads 0.8 g
 * (falling, as far as the core can tell): the core's watchdog falls back at
 * 300 ms, descends (never seeing the floor) and cuts the motors when its
 * budget from its height estimate (1 m: 1.5 x 1 / 0.3 + 2 = 7 s) is spent, while
 * the supervisor still allows them (the core cuts, not the supervisor); the
 * keep-alive stops at the cut. */
static void core_cuts_when_its_descent_budget_is_spent(void)
{
    const uint32_t last_packet = 4990; /* the last position before 5000 */
    const uint32_t entry = last_packet + 300;
    boot();
    gs_quiet_from = 5000;
    run_app_until(entry + 6300, falling_when_quiet);
    EXPECT(vehicle.mode == RFW_MODE_FALLBACK);
    EXPECT(control.thrust > 0.0f);
    EXPECT(supervisorAreMotorsAllowedToRun());
    run_app_until(entry + 9000, falling_when_quiet);
    EXPECT(cut_tick != 0);
    /* 1 m less what it "fell" in the 300 ms before the fallback: 0.92 m, 6.6 s */
    EXPECT(cut_tick >= entry + 6400 && cut_tick <= entry + 7000);
    EXPECT(allowed_at_cut); /* the supervisor had not stopped the motors */
    EXPECT(vehicle.mode == RFW_MODE_CUT);
    EXPECT(control.thrust == 0.0f);
    EXPECT(ratios[0] == 0 && ratios[1] == 0 && ratios[2] == 0 && ratios[3] == 0);
    /* At most the tick that was under way when the core cut. */
    EXPECT(fake_keepalive_count <= keepalive_at_cut + 1);
    EXPECT(fake_keepalive_last_tick <= cut_tick + RFW_APP_TICK_MS);
    EXPECT(obs.mode == RFW_MODE_CUT && obs.keepalive == 0);
    EXPECT(obs.wd_fallbacks == 1 && obs.wd_cuts == 1);
    /* With no keep-alive the stock supervisor then stops the motors too. */
    EXPECT(!supervisorAreMotorsAllowedToRun());
    fake_acc_z = 1.0f;
}

/* The same quiet ground station with the accelerometer at rest (1 g): the
 * core's descent loop takes thrust off and the IMU says it is not moving,
 * which is the floor: motors off (IDLE, disarmed, a landing counted, not a
 * cut), and the keep-alive goes on as before a take-off. */
static void core_lands_when_the_imu_says_it_stopped(void)
{
    const uint32_t entry = 4990 + 300;
    boot();
    gs_quiet_from = 5000;
    run_app_until(entry + 1000, ground_station);
    EXPECT(vehicle.mode == RFW_MODE_FALLBACK && control.thrust > 0.0f);
    run_app_until(entry + 3500, ground_station);
    EXPECT(vehicle.mode == RFW_MODE_IDLE && !vehicle.armed);
    EXPECT(vehicle.count.watchdog_landings == 1 && vehicle.count.watchdog_cuts == 0);
    EXPECT(control.thrust == 0.0f);
    EXPECT(obs.mode == RFW_MODE_IDLE && obs.keepalive == 1);
    EXPECT(supervisorAreMotorsAllowedToRun() && !supervisorIsLocked());
}

/* The control case: the same flight with the keep-alive dropped locks the
 * real supervisor (so the keep-alive is what prevents it). */
static void without_keepalive_the_supervisor_locks(void)
{
    boot();
    fake_drop_keepalive = 1;
    run_app_until(6000, ground_station);
    EXPECT(vehicle.mode == RFW_MODE_FLY);
    EXPECT(supervisorIsLocked());
    EXPECT(!supervisorAreMotorsAllowedToRun());
}

/* A param write (what the param task does: store, then the callback) goes
 * to the core as its port-10/11 packet; a refused value reads back as the
 * core's; a ground-station packet updates what the params read. */
static void params_are_forwarded_to_the_core(void)
{
    uint8_t sel[2] = {0x01, RFW_CTRL_BYPASS};
    boot();
    EXPECT(prm.ctrl_type == RFW_CTRL_PID && vehicle.ctrl == RFW_CTRL_PID);
    prm.ctrl_type = RFW_CTRL_SGSF;
    on_param_ctrl_type();
    EXPECT(vehicle.ctrl == RFW_CTRL_SGSF && prm.ctrl_type == RFW_CTRL_SGSF);
    prm.ctrl_type = 9; /* no such controller: refused */
    on_param_ctrl_type();
    EXPECT(vehicle.ctrl == RFW_CTRL_SGSF && prm.ctrl_type == RFW_CTRL_SGSF);
    prm.comp_rate = 50;
    on_param_comp_rate();
    EXPECT(vehicle.comp_rate_hz == 50 && prm.comp_rate == 50);
    prm.comp_rate = 0; /* out of 1..1000: refused */
    on_param_comp_rate();
    EXPECT(vehicle.comp_rate_hz == 50 && prm.comp_rate == 50);
    prm.comp_enable = 1;
    on_param_comp_enable();
    EXPECT(vehicle.comp_enabled == 1 && prm.comp_enable == 1);
    prm.thrust_ctrl = 0;
    on_param_thrust_ctrl();
    EXPECT(vehicle.thrust_ctrl_enabled == 0 && prm.thrust_ctrl == 0);
    gs_send(RFW_PORT_CONTROLLER, 0, sel, sizeof sel);
    EXPECT(vehicle.ctrl == RFW_CTRL_BYPASS && prm.ctrl_type == RFW_CTRL_BYPASS);
}

/* At a 1 kHz computation rate the app task wakes every tick, but the
 * keep-alive (and the log mirror) still go out every RFW_APP_TICK_MS. */
static void keepalive_rate_is_bounded_at_a_fast_computation(void)
{
    boot();
    prm.comp_rate = 1000;
    on_param_comp_rate();
    EXPECT(rfw_computation_period_us(&vehicle) == 1000u);
    run_app_until(2000, ground_station);
    EXPECT(fake_keepalive_max_gap_ticks == RFW_APP_TICK_MS);
    EXPECT(fake_keepalive_count <= 2000 / RFW_APP_TICK_MS + 1);
    EXPECT(fake_keepalive_count >= 2000 / RFW_APP_TICK_MS - 1);
    EXPECT(supervisorIsFlying() && !supervisorIsLocked());
}

/* The computation's packet is queued only while fewer than
 * RFW_COMP_TX_MAX_QUEUED packets wait in the TX queue; otherwise that step is
 * skipped and counted. */
static void a_computation_state_never_queues_behind_a_backlog(void)
{
    uint32_t sent;
    boot();
    fake_range_deck = 1;
    prm.comp_enable = 1;
    on_param_comp_enable();
    fake_tx_free = 200;
    run_app_until(1000, ground_station);
    sent = fake_computation_sent;
    EXPECT(sent >= 80 && obs.comp_tx_skipped == 0);
    fake_tx_free = 200 - RFW_COMP_TX_MAX_QUEUED; /* the uplink is behind */
    run_app_until(2000, ground_station);
    EXPECT(fake_computation_sent == sent && obs.comp_tx_skipped >= 80);
    fake_tx_free = 200 - RFW_COMP_TX_MAX_QUEUED + 1;
    run_app_until(3000, ground_station);
    EXPECT(fake_computation_sent >= sent + 80);
    fake_range_deck = 0;
}

typedef struct {
    const char *name;
    void (*fn)(void);
} scenario;

int main(void)
{
    static const scenario all[] = {
        {"boot_self_test_passes_before_app_main", boot_self_test_passes_before_app_main},
        {"keepalive_while_the_core_flies", keepalive_while_the_core_flies},
        {"core_cuts_when_its_descent_budget_is_spent", core_cuts_when_its_descent_budget_is_spent},
        {"core_lands_when_the_imu_says_it_stopped", core_lands_when_the_imu_says_it_stopped},
        {"without_keepalive_the_supervisor_locks", without_keepalive_the_supervisor_locks},
        {"params_are_forwarded_to_the_core", params_are_forwarded_to_the_core},
        {"keepalive_rate_is_bounded_at_a_fast_computation",
         keepalive_rate_is_bounded_at_a_fast_computation},
        {"a_computation_state_never_queues_behind_a_backlog",
         a_computation_state_never_queues_behind_a_backlog},
    };
    int passed = 0, nfailed = 0;
    size_t i;
    for (i = 0; i < sizeof all / sizeof all[0]; i++) {
        int status = 0;
        pid_t pid;
        fflush(stdout);
        pid = fork();
        if (pid < 0) {
            perror("fork");
            return 2;
        }
        if (pid == 0) {
            all[i].fn();
            fflush(stdout);
            _exit(failed ? 1 : 0);
        }
        if (waitpid(pid, &status, 0) == pid && WIFEXITED(status) && WEXITSTATUS(status) == 0) {
            passed++;
            printf("ok   oot/%s\n", all[i].name);
        } else {
            nfailed++;
            printf("FAIL oot/%s\n", all[i].name);
        }
    }
    printf("%d passed, %d failed\n", passed, nfailed);
    return nfailed == 0 ? 0 : 1;
}
