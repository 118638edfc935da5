/*
 * rfw_layout.c - sizeof/offsetof probes for the structs that sim's FFI module
 * mirrors with #[repr(C)], so a Rust test can prove the two layouts agree
 * (an edit to a header that is not mirrored fails `cargo test`, not a flight),
 * read-only accessors for the few rfw_vehicle fields that rfw_log lacks
 * (rfw_vehicle stays opaque to Rust). Not part of the firmware: it is
 * compiled only into the simulator.
 */
#include "rfw/rfw.h"

#include <stddef.h>

size_t rfw_sim_layout(unsigned what);
uint8_t rfw_sim_thrust_ctrl_enabled(const rfw_vehicle *v);
uint32_t rfw_sim_computation_steps(const rfw_vehicle *v);
void rfw_sim_counters(const rfw_vehicle *v, rfw_counters *out);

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
