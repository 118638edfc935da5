/* Host cost of the core's hot paths. clock_gettime is fine here: the bench
 * is not part of the core. */
#include "rfw/rfw.h"

#include <stdio.h>
#include <string.h>
#include <time.h>

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static rfw_vehicle v;
static volatile uint32_t sink;

static void arm(rfw_controller_type ctrl)
{
    rfw_config cfg;
    uint8_t b[19], r[RFW_MAX_PAYLOAD];
    size_t rl;
    rfw_config_default(&cfg);
    cfg.controller = ctrl;
    rfw_init(&v, &cfg);
    rfw_put_f32(b, 0.01f);
    rfw_put_f32(b + 4, -0.02f);
    rfw_put_f32(b + 8, -1.0f);
    rfw_put_f32(b + 12, 0.1f);
    rfw_handle_packet(&v, 0, 12, 0, b, 16, r, &rl);
    rfw_put_f32(b, 0.0f);
    rfw_put_f32(b + 4, 0.0f);
    rfw_put_f32(b + 8, -1.0f);
    rfw_put_f32(b + 12, 0.0f);
    rfw_put_u16(b + 16, 40000);
    b[18] = 1;
    rfw_handle_packet(&v, 0, 12, 1, b, 19, r, &rl);
}

static double bench_step(rfw_controller_type ctrl, long n)
{
    rfw_imu_sample imu = {{0.3f, -0.2f, 0.1f}, {0.01f, -0.02f, 0.99f}, 3.8f};
    rfw_motor_out m;
    double t0, t1;
    long i;
    arm(ctrl);
    t0 = now_ns();
    for (i = 0; i < n; i++) {
        /* keep the watchdog fed: time stands still at 1 ms */
        rfw_step_500hz(&v, 1000, &imu, &m);
        sink += m.m[0];
    }
    t1 = now_ns();
    if (v.mode != RFW_MODE_FLY) {
        printf("bench: vehicle not flying (mode %d)\n", (int)v.mode);
    }
    return (t1 - t0) / (double)n;
}

static double bench_loc(long n)
{
    rfw_localization l;
    rfw_loc_params p;
    rfw_vec3 own = {1.0f, 0.5f, -1.0f}, g = {0.0f, 0.0f, -1.0f};
    rfw_loc_shared nb[2] = {{0.1f, 0.0f, -1.0f, 0.0f, 0.0f, 0.0f},
                            {-0.1f, 0.1f, -0.9f, 0.0f, 0.0f, 0.0f}};
    double t0, t1;
    long i;
    rfw_loc_default_params(&p);
    rfw_loc_init(&l, &p, g);
    t0 = now_ns();
    for (i = 0; i < n; i++) {
        rfw_loc_step(&l, own, 1.2f, nb, 2);
        /* keep the state bounded and the loop honest */
        if (i % 1024 == 0) {
            rfw_loc_init(&l, &p, g);
        }
    }
    t1 = now_ns();
    sink += (uint32_t)(l.s.x_hat > 0.0f);
    return (t1 - t0) / (double)n;
}

static double bench_comp_step(long n)
{
    uint8_t pkt[RFW_MAX_PAYLOAD], r[RFW_MAX_PAYLOAD];
    uint8_t en[2] = {0, 1}, rate[3] = {2, 0xE8, 0x03};
    size_t len, rl;
    double t0, t1;
    long i;
    arm(RFW_CTRL_PID);
    rfw_handle_packet(&v, 0, 11, 2, rate, 3, r, &rl);
    rfw_handle_packet(&v, 0, 11, 2, en, 2, r, &rl);
    rfw_set_range(&v, 0, 1.2f);
    memset(pkt, 0, sizeof pkt);
    pkt[0] = 1;
    pkt[1] = 1;
    rfw_handle_packet(&v, 0, 11, 1, pkt, 30, r, &rl);
    pkt[1] = 3;
    rfw_handle_packet(&v, 0, 11, 1, pkt, 30, r, &rl);
    t0 = now_ns();
    for (i = 0; i < n; i++) {
        /* 1 ms apart at 1000 Hz; neighbours refreshed twice a second so the
         * table always holds two (the refresh is amortised in the figure) */
        uint64_t t = (uint64_t)i * 1000u;
        if (i % 500 == 0) {
            pkt[0] = 1;
            pkt[1] = 1;
            rfw_handle_packet(&v, t, 11, 1, pkt, 30, r, &rl);
            pkt[1] = 3;
            rfw_handle_packet(&v, t, 11, 1, pkt, 30, r, &rl);
        }
        sink += (uint32_t)rfw_computation_step(&v, t, pkt, &len);
        memset(pkt + 2, 0, 28);
    }
    t1 = now_ns();
    return (t1 - t0) / (double)n;
}

static double min2(double a, double b)
{
    return a < b ? a : b;
}

int main(void)
{
    long n = 1000000;
    double pid = 1e30, sgsf = 1e30, loc = 1e30, comp = 1e30;
    int rep;
    bench_step(RFW_CTRL_PID, n / 10); /* warm up */
    /* best of 5: the host is shared, the minimum is the least disturbed */
    for (rep = 0; rep < 5; rep++) {
        pid = min2(pid, bench_step(RFW_CTRL_PID, n));
        sgsf = min2(sgsf, bench_step(RFW_CTRL_SGSF, n));
        loc = min2(loc, bench_loc(n * 5));
        comp = min2(comp, bench_comp_step(n));
    }
    printf("500 Hz control step, PID : %7.1f ns\n", pid);
    printf("500 Hz control step, SGSF: %7.1f ns\n", sgsf);
    printf("localization step (eq. 8.9, 2 neighbours): %7.1f ns\n", loc);
    printf("computation step (table scan + step + packet): %7.1f ns\n", comp);
    printf("(best of 5 runs of %ld iterations; sink %u)\n", n, (unsigned)sink);
    return 0;
}
