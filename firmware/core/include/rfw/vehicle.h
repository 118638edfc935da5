/*
 * rfw/vehicle.h - the top-level on-board core: one struct holding every
 * piece of state, driven by three entry points.
 *
 *   rfw_handle_packet()      a CRTP packet for ports 10-12 arrived
 *   rfw_step_500hz()         one stabilizer tick: sensing, control, mixer
 *   rfw_computation_step()   the computation task's tick (port 11)
 *
 * Nothing here reads a clock, allocates, or blocks: `now_us` is passed in by
 * the caller (the app shim on the Crazyflie, the simulator on a host). The
 * core is not reentrant; on the vehicle the shim serialises the calls (see
 * firmware/app/rfw_app.c). All fields are public so that a simulator can
 * inspect them, but the accessors at the end are the stable logging API.
 */
#ifndef RFW_VEHICLE_H
#define RFW_VEHICLE_H

#include "rfw/types.h"
#include "rfw/pid.h"
#include "rfw/sensing.h"
#include "rfw/mixer.h"
#include "rfw/sgsf.h"
#include "rfw/localization.h"

#ifdef __cplusplus
extern "C" {
#endif

/* PID indices, as on the wire (docs/protocol.md, thesis figure 4.1). */
enum {
    RFW_PID_X = 0, RFW_PID_Y, RFW_PID_Z,
    RFW_PID_ROLL, RFW_PID_PITCH, RFW_PID_YAW,
    RFW_PID_ROLL_RATE, RFW_PID_PITCH_RATE, RFW_PID_YAW_RATE,
    RFW_PID_COUNT
};

#define RFW_INNER_DT_S 0.002f /* 500 Hz: rate loops, roll/pitch angle, SGSF */
/* A controller switch matches the attitude commands (u_A, u_E, u_R) as they
 * were on average over about this long, not on the last step: in flight
 * with mocap noise PID's commands swing by hundreds of units from one step
 * to the next, and an integrator seeded with one such sample keeps it as a
 * steady offset. */
#define RFW_TRANSFER_LP_TAU_S 0.1f
/* Leaving the fallback, the thrust step that makes the hand-back bumpless
 * decays over this time instead of staying in the z integrator. */
#define RFW_HANDBACK_BUMP_TAU_S 0.25f
#define RFW_OUTER_DT_S 0.01f  /* 100 Hz: yaw angle and x, y, z position */
#define RFW_OUTER_DIVIDER 5u
/* The mean interval between positions, which the z loop's measured speed
 * divides by: a running mean of the receive intervals with this gain, each
 * interval clamped to [MIN, MAX] first (docs/firmware.md, "The z loop's
 * derivative"). */
#define RFW_FRAME_PERIOD_GAIN 0.015625f
#define RFW_FRAME_PERIOD_MIN_S 0.001f
#define RFW_FRAME_PERIOD_MAX_S 0.1f

/* The position watchdog's fallback descent (docs/firmware.md, "Port 12 and
 * the position watchdog"). */
#define RFW_GRAVITY_M_S2 9.80665f
#define RFW_VZ_OBSERVER_W 2.0f     /* rad/s: the vertical estimator's triple pole */
#define RFW_FB_KP 0.15f            /* command fraction per m/s of descent-rate error */
#define RFW_FB_KI 0.3f             /* the same per m/s per s */
#define RFW_FB_INTEGRAL_MAX 0.3f   /* |integral|, command fraction */
#define RFW_FB_AZ_CLOSING_M_S2 0.5f /* integral held while the speed error closes this fast */
#define RFW_FB_DELTA_MAX 0.5f      /* |command offset| from hover, fraction */
#define RFW_FB_BUDGET_FACTOR 1.5f  /* descent budget: factor x height / rate ... */
#define RFW_FB_BUDGET_EXTRA_S 2.0f /* ... plus this */
#define RFW_FB_HEIGHT_MAX_M 3.0f   /* height taken at most, for the budget */
#define RFW_FB_STILL_FRAC 0.25f    /* probe when the speed is under this x the rate ... */
#define RFW_FB_STILL_US 300000u    /* ... with the command under hover, this long */
#define RFW_FB_SETTLE_US 1500000u  /* ... (counted after this even if never descending) */
#define RFW_FB_PROBE_RATE 0.5f     /* probe: command fraction off per s, down to -DELTA_MAX */
#define RFW_FB_PROBE_GROUND_G 0.97f /* floor if the specific force stays over this there */
#define RFW_FB_PROBE_AIR_G 0.95f   /* air as soon as it falls under this: probe again later */
#define RFW_FB_PROBE_US 200000u    /* the floor verdict needs this long */
#define RFW_FB_REPROBE_US 500000u  /* wait after an "in the air" verdict */
#define RFW_FB_FORCE_TAU_S 0.02f   /* low-pass of the measured specific force */
/* The descent rate shrinks with the thrust left to brake it (fallback_rate):
 * the configured rate while the hover command, scaled for the battery, leaves
 * this fraction of the motors' range free; in proportion below it, down to
 * RFW_FB_RATE_MIN_FRAC of the rate. */
#define RFW_FB_MARGIN_FULL 0.2f
#define RFW_FB_RATE_MIN_FRAC 0.25f
#define RFW_HOVER_TAU_S 1.0f       /* the hover command's low-pass in FLY ... */
#define RFW_HOVER_MIN_HEIGHT_M 0.05f /* ... learnt only this far off the floor */

/* The fallback's horizontal side (docs/firmware.md, "The fallback's attitude
 * and position hold"). */
#define RFW_TILT_ACC_MAX_AGE_US 50000u /* airborne, the accelerometer corrects the tilt
                                        * only while a position is this fresh */
#define RFW_XY_OBSERVER_W 2.0f   /* rad/s: the horizontal estimator's triple pole */
#define RFW_FB_HOLD_KP 2.0f      /* m/s^2 per m off the hold point */
#define RFW_FB_HOLD_KD 3.0f      /* m/s^2 per m/s */
#define RFW_FB_TILT_MAX_DEG 20.0f /* the hold's attitude reference at most */

/* Setpoint flags (port 12 channel 1). ARM: this setpoint may arm a disarmed
 * vehicle (a takeoff). Without it a setpoint only steers a vehicle that is
 * armed already, so a vehicle that boots, cuts or lands under its fallback
 * stays off whatever setpoints keep arriving, until a ground station asks for
 * a new takeoff. */
#define RFW_SP_FLAG_RESET 0x01u
#define RFW_SP_FLAG_ARM 0x02u

/* Port 11 channel 3: a compact localization state (docs/protocol.md). From the
 * vehicle: [type, encoding, scale_exp, src, 6 values, range] (18 bytes); to it:
 * [type, encoding, scale_exp] and 1-2 items {src, 6 values} of 13 bytes. */
#define RFW_COMPACT_STATE_BYTES 18u
#define RFW_PACKED_STATE_BYTES 13u
#define RFW_PACKED_STATES_MAX 2u
/* Port 11 channel 3 from the vehicle, with the telemetry record on (opcode 5):
 * a compact state followed by the 12-byte record (30 bytes, the CRTP limit),
 * or, when no compact state can carry it, [0x00, record] (13 bytes). The
 * record: [timestamp_ms u24, mode u8, wd_fallbacks u16, wd_cuts u16,
 * base_thrust u16, vbat_mv u16], the counters saturating at 65535. */
#define RFW_TELEMETRY_BYTES 12u
#define RFW_TELEMETRY_ALONE_BYTES 13u
/* Opcode 5's period bounds (ms); 0 turns the record off (the boot default). */
#define RFW_TELEMETRY_PERIOD_MIN_MS 10u
#define RFW_TELEMETRY_PERIOD_MAX_MS 10000u

/* Port 12 channel 2: packed position data, up to 3 vehicles per (broadcast) packet. */
#define RFW_PACKED_POS_BYTES 9u
#define RFW_PACKED_POS_MAX 3u

/* Flight mode, driven by the position watchdog. */
typedef enum {
    RFW_MODE_IDLE = 0,     /* not armed, no position, or base thrust 0: motors off */
    RFW_MODE_FLY = 1,      /* normal control */
    RFW_MODE_FALLBACK = 2, /* position stale: hold on dead reckoning, closed-loop descent */
    RFW_MODE_CUT = 3       /* descent budget spent in the air: motors off until re-armed */
} rfw_mode;

typedef struct {
    rfw_controller_type controller; /* active at start (PID) */
    rfw_thrust_comp thrust_comp;    /* SCALE (eq. 5.2) */
    uint8_t thrust_ctrl_enabled;    /* 1: u_T = base + controller thrust */
    uint32_t position_timeout_ms;   /* 300: start of the fallback */
    uint32_t position_cutoff_ms;    /* 10000: the longest blind flight; the fallback's own
                                     * budget (from the last known height) ends it sooner */
    float fallback_descent_m_s;     /* 0.3: the fallback's target descent rate */
    float mahony_kp, mahony_ki;     /* 0.8, 0.002 */
    rfw_pid_gains pid[RFW_PID_COUNT]; /* table 7.1 */
    float sgsf_k[RFW_SGSF_INPUTS][RFW_SGSF_COLS];
    rfw_computation_type computation; /* installed computation (LOCALIZATION) */
    uint16_t computation_rate_hz;     /* 100 */
    rfw_loc_params loc;
    uint32_t neighbour_timeout_ms;    /* 1000 (thesis 8.4.2) */
    uint8_t address_id;               /* 0xE7: low byte of the radio address, picks this
                                       * vehicle's item out of packed position data */
} rfw_config;

/* The controller's setpoint (port 12 channel 1), NED metres and radians. */
typedef struct {
    float x, y, z, yaw;
    uint16_t base_thrust;
    uint8_t flags;
} rfw_setpoint;

/* What the computation hooks may read (thesis 4.2.3). */
typedef struct {
    int have_position;
    rfw_vec3 pos_m;      /* mocap, NED */
    rfw_vec3 vel_m_s;    /* numerical derivative of pos_m */
    float yaw_mocap;     /* rad */
    rfw_euler attitude;  /* roll, pitch from Mahony, yaw from Mahony (rad) */
    rfw_vec3 rate_rad_s; /* body p q r */
    rfw_mode mode;
} rfw_state;

typedef struct {
    uint8_t valid;
    uint64_t last_rx_us;
    rfw_loc_shared s;
    float range_m; /* as the neighbour sent it on channel 1; -1 from packed
                    * states, which do not carry it. In the shared bias mode
                    * channel 1 carries the sender's bias estimate there
                    * instead (docs/protocol.md, opcode 4). */
    uint8_t has_bias; /* range_m is a bias estimate (shared mode, channel 1) */
} rfw_neighbour;

/* Counters of rejected input, for logging. */
typedef struct {
    uint32_t rejected;       /* packets answered with an error or dropped */
    uint32_t nonfinite;      /* dropped for a NaN/inf field */
    uint32_t position_rx;
    uint32_t setpoint_rx;
    uint32_t neighbour_rx;
    uint32_t watchdog_fallbacks;
    uint32_t watchdog_cuts;      /* fallback ended in the air: budget spent, motors cut */
    uint32_t watchdog_landings;  /* fallback ended on the floor: touchdown, motors off */
} rfw_counters;

/* The fallback's vertical estimator: height, vertical speed and the
 * accelerometer's world-z bias, NED. It runs on every step; positions,
 * while they come, correct it (a fixed-gain observer, triple pole at
 * RFW_VZ_OBSERVER_W rad/s), so at a position loss it holds the speed the
 * vehicle had and a bias learnt in flight. */
typedef struct {
    uint8_t valid;      /* a position has been fused since start */
    uint64_t fused_us;  /* receive time of the last position fused */
    float z_m, vz_m_s;  /* NED: z < 0 above the floor, vz > 0 descending */
    float bias_m_s2;    /* accelerometer world-z bias */
    float az_m_s2;      /* last world-z acceleration, bias removed */
} rfw_vz_est;

/* The fallback's horizontal estimator: position, velocity and the world
 * x/y specific-force bias (NED x, y). The accelerometer, rotated by the
 * Mahony attitude and the heading, predicts; positions, while they come,
 * correct (triple pole at RFW_XY_OBSERVER_W rad/s). The bias takes in
 * what the attitude estimate gets wrong in flight (g times the tilt error)
 * as well as the accelerometer's own. The Mahony yaw is free (the
 * accelerometer cannot see it): yaw_off is its offset from the mocap yaw at
 * the last position, so the heading goes on with the gyro in a fallback. */
typedef struct {
    uint8_t valid;          /* a position has been fused since start */
    uint64_t fused_us;      /* receive time of the last position fused */
    float p_m[2], v_m_s[2]; /* NED x, y */
    float bias_m_s2[2];
    float yaw_off;          /* Mahony yaw - mocap yaw at the last position */
    float cos_off, sin_off; /* of yaw_off, as of the last position fused */
    float hold_m[2];        /* the fallback holds this point (its entry) */
} rfw_xy_est;

/* The fallback's descent controller state (rfw_step_500hz, FALLBACK). */
typedef struct {
    uint64_t t0_us;         /* entry */
    uint64_t deadline_us;   /* budget from the highest height: CUT if still airborne */
    float height_m;         /* the highest height the budget was set from */
    float thrust0;          /* u_T applied at entry */
    float hover_u_t;        /* hover command at entry (learnt in FLY) */
    float integral;         /* PI integral, fraction of hover_u_t */
    float delta;            /* last command offset, fraction of hover_u_t */
    uint8_t descending;     /* the estimate has seen half the target rate */
    uint64_t still_since_us; /* touchdown condition held since (0: not holding) */
    float force_g;          /* low-passed specific force along body -z, g */
    uint64_t probe_us;      /* probing for the floor since (0: not probing) */
    float probe_delta0;     /* command offset when the probe began */
    uint64_t next_probe_us; /* no probe before this */
    uint32_t probes;        /* probes begun in this fallback */
    uint8_t touchdown;      /* the probe found the floor */
    uint8_t fresh_sp;       /* a setpoint arrived since the fallback began */
} rfw_fallback;

typedef struct {
    rfw_config cfg;

    /* sensing */
    rfw_mahony mahony;
    rfw_vec3 gyro_rad_s; /* body */
    rfw_vec3 acc_g;      /* body specific force */
    rfw_euler att;       /* rad */
    float vbat_v;

    /* port 12 inputs */
    uint8_t have_pos;
    uint64_t pos_rx_us;
    rfw_vec3 pos_m;
    float yaw_mocap;
    rfw_vec3 vel_m_s;
    uint8_t have_sp;
    uint8_t armed;
    rfw_setpoint sp;

    /* control */
    rfw_mode mode;
    rfw_controller_type ctrl;
    uint8_t thrust_ctrl_enabled;
    rfw_pid pid[RFW_PID_COUNT];
    float roll_ref_deg, pitch_ref_deg, yaw_rate_ref_dps; /* outer loop outputs */
    float roll_rate_ref_dps, pitch_rate_ref_dps;
    float z_thrust;          /* z loop output, held between 100 Hz ticks */
    rfw_sgsf sgsf;
    uint32_t outer_phase;    /* outer loops run when it is 0 (mod 5) */
    uint8_t seed_pending;    /* bumpless transfer on the next step */
    uint8_t z_blind;         /* the z loop flies the vertical estimate, not the stale position */
    uint8_t z_handback;      /* the pending transfer is the fallback's hand-back to FLY */
    float z_bump;            /* the hand-back's thrust step still added to u_T, decaying */
    /* The z loop's derivative on positions (z_loop): the height of the last
     * position it used, the speed measured over the positions since, the
     * position count it last saw (count.position_rx), its previous setpoint,
     * and the mean interval between positions. */
    float z_frame_m, z_speed_m_s, z_sp_prev;
    uint32_t z_frames_seen;
    float frame_period_s;
    rfw_mixer_in u_raw;      /* controller output before the transfer */
    rfw_mixer_in u;          /* mixer input applied (before compensation) */
    rfw_mixer_in u_lp;       /* u smoothed (RFW_TRANSFER_LP_TAU_S) and its trend per */
    rfw_mixer_in u_trend;    /* step: what a transfer matches on the attitude axes */
    float thrust_scale;
    float motor_cmd[4];      /* after compensation, before clamping */
    rfw_motor_out motors;
    float hover_u_t;         /* hover command learnt in FLY (0: none yet) */
    rfw_vz_est vz;
    rfw_xy_est xy;
    rfw_fallback fb;
    uint32_t steps;

    /* computation (port 11) */
    rfw_computation_type comp;
    uint8_t comp_enabled;
    uint16_t comp_rate_hz;
    uint8_t comp_started;
    uint64_t comp_next_us;
    uint32_t comp_steps;
    uint8_t comp_encoding;   /* RFW_ENC_*: how this vehicle sends its state (F32) */
    int8_t comp_scale_exp;   /* I16's step is 2^comp_scale_exp (0 otherwise) */
    rfw_localization loc;
    uint8_t have_range;
    float range_m;
    rfw_neighbour nb[RFW_MAX_AGENTS];
    uint16_t tel_period_ms;  /* opcode 5: the telemetry record's period (0: off) */
    uint64_t tel_next_us;    /* when the next record is due */

    rfw_counters count;
} rfw_vehicle;

/* sizeof(rfw_vehicle) and sizeof(rfw_config), for FFI callers that treat
 * the structs as opaque, suitably aligned (8-byte) buffers. */
size_t rfw_vehicle_size(void);
size_t rfw_config_size(void);

/* Fills cfg with the defaults listed beside each field. */
void rfw_config_default(rfw_config *cfg);
/* Table 7.1 gains (with the yaw-angle ki of 0.0, not figure 4.1's 2.0). */
void rfw_pid_default_gains(rfw_pid_gains g[RFW_PID_COUNT]);
/* Starts the vehicle idle, motors off. Returns RFW_EINVAL (and leaves v
 * unspecified) if cfg holds an out-of-range value. */
int rfw_init(rfw_vehicle *v, const rfw_config *cfg);

/* Handles one CRTP payload for port 10, 11 or 12. reply_buf must hold
 * RFW_MAX_PAYLOAD bytes; *reply_len is set to the reply's length (0: send
 * nothing, the case for ports 12 and 11/1). Returns RFW_OK or the errno
 * that was put in the reply (or that caused a silent drop); a rejected
 * packet leaves the vehicle's state unchanged except for v->count. Other
 * ports return RFW_ENOENT with no reply. */
int rfw_handle_packet(rfw_vehicle *v, uint64_t now_us, uint8_t port, uint8_t channel,
                      const uint8_t *payload, size_t len, uint8_t *reply_buf,
                      size_t *reply_len);

/* One 500 Hz stabilizer step: sensing, watchdog, controller (outer loops on
 * every 5th call), thrust compensation, mixer. Writes the motor commands. */
void rfw_step_500hz(rfw_vehicle *v, uint64_t now_us, const rfw_imu_sample *imu,
                    rfw_motor_out *out);

/* Runs the installed computation if it is enabled and due at now_us (its
 * own rate, independent of packet arrival). When a packet should be sent to
 * the neighbours, fills out_packet (RFW_MAX_PAYLOAD bytes) and returns its
 * port-11 channel: 1 for the f32 layout, 3 for the compact one (the
 * encoding set by opcode 3; a state that encoding cannot carry goes as f32
 * on channel 1). Else returns 0. With the telemetry record on (opcode 5), a
 * due record rides on the next compact state (30 bytes on channel 3), or
 * goes alone on channel 3 (13 bytes) when no compact state is coming: the
 * computation is off or sends f32, or two computation periods passed
 * without one. So call it at least every 10 ms even with no computation. */
int rfw_computation_step(rfw_vehicle *v, uint64_t now_us, uint8_t *out_packet,
                         size_t *out_len);
/* Microseconds between computation steps at the current rate. */
uint32_t rfw_computation_period_us(const rfw_vehicle *v);

/* Feeds this agent's measured range to the localization target (m). */
void rfw_set_range(rfw_vehicle *v, uint64_t now_us, float range_m);

/* Computation hooks (thesis 4.2.3): read the state, read and modify the
 * setpoint. rfw_set_setpoint changes the target only; it neither arms the
 * vehicle nor resets the controllers (flags are ignored). */
void rfw_get_state(const rfw_vehicle *v, rfw_state *s);
void rfw_get_setpoint(const rfw_vehicle *v, rfw_setpoint *sp);
void rfw_set_setpoint(rfw_vehicle *v, const rfw_setpoint *sp);

/* The mixer inputs of the last step after thrust compensation (u_T times
 * eq. 5.2's scale when that method is selected), i.e. exactly what went
 * into eq. 5.3. For a host whose own power distribution implements eq. 5.3
 * (the stock firmware's legacy mode does) this is what it must be given. */
void rfw_get_mixer_input(const rfw_vehicle *v, rfw_mixer_in *u);

/* Logging accessors. */
typedef struct {
    rfw_mode mode;
    rfw_controller_type controller;
    rfw_setpoint setpoint;
    float roll_ref_deg, pitch_ref_deg, yaw_rate_ref_dps;
    float roll_rate_ref_dps, pitch_rate_ref_dps, z_thrust;
    float pid_out[RFW_PID_COUNT];
    float pid_p[RFW_PID_COUNT], pid_i[RFW_PID_COUNT], pid_d[RFW_PID_COUNT];
    float sgsf_u[RFW_SGSF_INPUTS];
    float sgsf_xi[RFW_SGSF_COLS];
    rfw_mixer_in u;
    float thrust_scale;
    uint16_t motors[4];
    rfw_loc_shared loc;
    float loc_a, loc_mu, loc_range_m;
    float loc_bias_m; /* the range-bias estimate (0 with bias estimation off) */
    uint8_t loc_neighbours;
} rfw_log;
/* Every field of rfw_log, the rest of the struct (padding) zeroed first. */
void rfw_get_log(const rfw_vehicle *v, rfw_log *log);
/* The fields of rfw_log a reader on every control tick needs (the simulator's
 * telemetry): all but pid_p/pid_i/pid_d, sgsf_u/sgsf_xi, loc_a and loc_mu,
 * which keep what the caller put there; nothing is cleared first. rfw_get_log
 * is this plus those fields, so a new rfw_log field goes here, or, when a
 * per-tick reader has no use for it and it costs a copy, in rfw_get_log. */
void rfw_get_log_telemetry(const rfw_vehicle *v, rfw_log *log);

#ifdef __cplusplus
}
#endif
#endif
