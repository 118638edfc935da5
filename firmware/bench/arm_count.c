/* Instruction-count probe for the Cortex-M4 build (see docs/firmware.md):
 * built twice with different N_STEPS and run under qemu-arm; the
 * difference of executed instructions divided by the difference of steps
 * is the cost of one step. Not part of the default targets. */
#include "rfw/rfw.h"

#ifndef N_STEPS
#define N_STEPS 100
#endif
#ifndef WHAT
#define WHAT 0 /* 0: PID step, 1: SGSF step, 2: localization step */
#endif

static rfw_vehicle v;
volatile uint32_t rfw_probe_sink;

int main(void)
{
    rfw_config c;
    rfw_imu_sample s = {{0.3f, -0.2f, 0.1f}, {0.01f, -0.02f, 0.99f}, 3.8f};
    rfw_motor_out m;
    uint8_t b[19], r[RFW_MAX_PAYLOAD];
    size_t n;
    int i;
    rfw_config_default(&c);
    c.controller = WHAT == 1 ? RFW_CTRL_SGSF : RFW_CTRL_PID;
    rfw_init(&v, &c);
    rfw_put_f32(b, 0.01f);
    rfw_put_f32(b + 4, -0.02f);
    rfw_put_f32(b + 8, -1.0f);
    rfw_put_f32(b + 12, 0.1f);
    rfw_handle_packet(&v, 0, 12, 0, b, 16, r, &n);
    rfw_put_f32(b + 8, -1.05f);
    rfw_put_u16(b + 16, 40000);
    b[18] = 1;
    rfw_handle_packet(&v, 0, 12, 1, b, 19, r, &n);
    if (WHAT == 2) {
        rfw_localization l;
        rfw_loc_params p;
        rfw_vec3 own = {1.0f, 0.5f, -1.0f}, g = {0.0f, 0.0f, -1.0f};
        rfw_loc_shared nb[2] = {{0.1f, 0.0f, -1.0f, 0.0f, 0.0f, 0.0f},
                                {-0.1f, 0.1f, -0.9f, 0.0f, 0.0f, 0.0f}};
        rfw_loc_default_params(&p);
        rfw_loc_init(&l, &p, g);
        for (i = 0; i < N_STEPS; i++) {
            rfw_loc_step(&l, own, 1.2f, nb, 2);
        }
        rfw_probe_sink = (uint32_t)(l.s.x_hat > 0.0f);
    } else {
        for (i = 0; i < N_STEPS; i++) {
            rfw_step_500hz(&v, 1000, &s, &m);
            rfw_probe_sink += m.m[0];
        }
    }
    /* Stop here: under qemu-arm a breakpoint ends the run (SIGTRAP), so the
     * trace holds startup + the loop and nothing else. */
    __asm__ volatile("bkpt #0");
    return v.mode == RFW_MODE_FLY ? 0 : 1;
}

#ifdef RFW_PROBE_START
/* Linked with -nostartfiles: qemu's ELF loader has already set up the stack,
 * .data and .bss, which is all the core needs. */
void _start(void);
void _start(void)
{
    (void)main();
    for (;;) {
    }
}
#endif
