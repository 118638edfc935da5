/*
 * rfw_layout.c - sizeof/offsetof probes for the structs that sim's FFI module
 * mirrors with #[repr(C)], so a Rust test can prove the two layouts agree
 * (an edit to a header that is not mirrored fails `cargo test`, not a flight),
 * read-only accessors for the few rfw_vehicle fields that rfw_log lacks
 * (rfw_vehicle stays opaque to Rust), and a partial rfw_get_log for the
 * telemetry read on every tick. Not part of the firmware: it is
 * compiled only into the simulator.
 */
#include "rfw/rfw.h"

#include <stddef.h>

size_t rfw_sim_layout(unsigned what);
uint8_t rfw_sim_thrust_ctrl_enabled(const rfw_vehicle *v);
uint32_t rfw_sim_computation_steps(const rfw_vehicle *v);
void rfw_sim_counters(const rfw_vehicle *v, rfw_counters *out);
void rfw_sim_telemetry_log(const rfw_vehicle *v, rfw_log *log);

uint8_t rfw_sim_thrust_ctrl_enabled(const rfw_vehicle *v)
{
    return v->thrust_ctrl_enabled;
}

uint32_t rfw_sim_computation_steps(const rfw_vehicle *v)
{
    return v->comp_steps;
}

void rfw_sim_counters(const rfw_vehicle *v, rfw_counters *out)
{
    *out = v->count;
}

/* rfw_get_log for the stock emulation's telemetry, which reads the core on every 500 Hz tick:
 * the same fields but the PID terms (p, i, d), the SGSF vectors and the localization's a and
 * mu, which it never reads and which keep what the caller put there; and no clearing of the
 * whole struct first. A field added to rfw_log and rfw_get_log must be added here too, or the
 * telemetry (and the log variables the sim serves from it) reads it as 0. */
void rfw_sim_telemetry_log(const rfw_vehicle *v, rfw_log *log)
{
    int i, n = 0;
    log->mode = v->mode;
    log->controller = v->ctrl;
    log->setpoint = v->sp;
    log->roll_ref_deg = v->roll_ref_deg;
    log->pitch_ref_deg = v->pitch_ref_deg;
    log->yaw_rate_ref_dps = v->yaw_rate_ref_dps;
    log->roll_rate_ref_dps = v->roll_rate_ref_dps;
    log->pitch_rate_ref_dps = v->pitch_rate_ref_dps;
    log->z_thrust = v->z_thrust;
    for (i = 0; i < RFW_PID_COUNT; i++) {
        log->pid_out[i] = v->pid[i].output;
    }
    log->u = v->u;
    log->thrust_scale = v->thrust_scale;
    for (i = 0; i < 4; i++) {
        log->motors[i] = v->motors.m[i];
    }
    log->loc = v->loc.s;
    log->loc_range_m = v->range_m;
    log->loc_bias_m = v->loc.bias;
    for (i = 0; i < RFW_MAX_AGENTS; i++) {
        n += v->nb[i].valid ? 1 : 0;
    }
    log->loc_neighbours = (uint8_t)n;
}

size_t rfw_sim_layout(unsigned what)
{
    switch (what) {
    case 0: return sizeof(rfw_config);
    case 1: return sizeof(rfw_imu_sample);
    case 2: return sizeof(rfw_motor_out);
    case 3: return sizeof(rfw_log);
    case 4: return sizeof(rfw_state);
    case 5: return offsetof(rfw_config, pid);
    case 6: return offsetof(rfw_config, sgsf_k);
    case 7: return offsetof(rfw_config, loc);
    case 8: return offsetof(rfw_config, address_id);
    case 9: return offsetof(rfw_log, motors);
    case 10: return offsetof(rfw_log, loc_neighbours);
    case 11: return offsetof(rfw_state, mode);
    case 12: return sizeof(rfw_setpoint);
    case 13: return offsetof(rfw_log, u);
    case 14: { struct probe { char c; rfw_vehicle v; }; return offsetof(struct probe, v); }
    case 15: return sizeof(rfw_counters);
    default: return 0;
    }
}
