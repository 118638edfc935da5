#include "test.h"
#include "util.h"

#include <string.h>

/* The worked example used by the two tests below. Agent i at p = (1, 2, -1)
 * with x_hat = (1.5, 1.0, -1.0), a = 0.2, mu = 0.1, measured range r = 1.0,
 * duals (0.3, -0.2, 0.1); k1 = 1, k2 = 2, k3 = 0.5, h = 0.01; neighbours
 *   j1: x_hat (1.0, 1.2, -0.8), duals (0.1, 0.0, -0.1)
 *   j2: x_hat (1.8, 0.6, -1.4), duals (0.4, -0.6,  0.0)             */
static void set_example(rfw_localization *l)
{
    l->s.x_hat = 1.5f;
    l->s.y_hat = 1.0f;
    l->s.z_hat = -1.0f;
    l->s.alpha = 0.3f;
    l->s.beta = -0.2f;
    l->s.gamma = 0.1f;
    l->a = 0.2f;
    l->mu = 0.1f;
}

static const rfw_loc_shared J1 = {1.0f, 1.2f, -0.8f, 0.1f, 0.0f, -0.1f};
static const rfw_loc_shared J2 = {1.8f, 0.6f, -1.4f, 0.4f, -0.6f, 0.0f};

static void check_example(const rfw_localization *l)
{
    /* differences */
    float dx = 1.5f - 1.0f;    /* 0.5 */
    float dy = 1.0f - 2.0f;    /* -1.0 */
    float dz = -1.0f - -1.0f;  /* 0.0 */
    float da = 0.2f - 1.0f;    /* -0.8 */
    /* (8.9a) mu_dot = 0.25 + 1.0 + 0.0 - 0.64 = 0.61 */
    float mu_dot = dx * dx + dy * dy + dz * dz - da * da;
    /* shared factor 2 mu_dot + mu = 1.32 */
    float pd = 2.0f * mu_dot + 0.1f;
    /* (8.9b) a_dot = 2 (1.32)(-0.8) - 2 (0.2) = -2.512 */
    float a_dot = 2.0f * pd * da - 2.0f * 0.2f;
    /* e_i^T L v = deg_i v_i - sum_j v_j, deg_i = 2 */
    float lx = 2.0f * 1.5f - (1.0f + 1.8f);    /* 0.2 */
    float ly = 2.0f * 1.0f - (1.2f + 0.6f);    /* 0.2 */
    float lz = 2.0f * -1.0f - (-0.8f + -1.4f); /* 0.2 */
    float la = 2.0f * 0.3f - (0.1f + 0.4f);    /* 0.1 */
    float lb = 2.0f * -0.2f - (0.0f + -0.6f);  /* 0.2 */
    float lg = 2.0f * 0.1f - (-0.1f + 0.0f);   /* 0.3 */
    /* (8.9c) x_dot = -2 (1.32)(0.5) - 0.1 - 2 (1)(0.2) = -1.82 */
    float xd = -2.0f * pd * dx - la - 2.0f * 1.0f * lx;
    /* (8.9d) y_dot = -2 (1.32)(-1) - 0.2 - 2 (2)(0.2) = 1.64 */
    float yd = -2.0f * pd * dy - lb - 2.0f * 2.0f * ly;
    /* (8.9e) z_dot = 0 - 0.3 - 2 (0.5)(0.2) = -0.5 */
    float zd = -2.0f * pd * dz - lg - 2.0f * 0.5f * lz;

    CHECK_NEAR(mu_dot, 0.61f, 1e-6);
    CHECK_NEAR(a_dot, -2.512f, 1e-6);
    CHECK_NEAR(xd, -1.82f, 1e-6);
    CHECK_NEAR(yd, 1.64f, 1e-6);
    CHECK_NEAR(zd, -0.5f, 1e-6);

    CHECK_NEAR(l->degree, 2.0f, 0.0);
    CHECK_NEAR(l->mu_dot, mu_dot, 1e-6);
    CHECK_NEAR(l->a_dot, a_dot, 1e-6);
    CHECK_NEAR(l->lx[0], lx, 1e-6);
    CHECK_NEAR(l->lx[1], ly, 1e-6);
    CHECK_NEAR(l->lx[2], lz, 1e-6);
    CHECK_NEAR(l->la[0], la, 1e-6);
    CHECK_NEAR(l->la[1], lb, 1e-6);
    CHECK_NEAR(l->la[2], lg, 1e-6);
    CHECK_NEAR(l->d_shared[0], xd, 1e-6);
    CHECK_NEAR(l->d_shared[1], yd, 1e-6);
    CHECK_NEAR(l->d_shared[2], zd, 1e-6);
    CHECK_NEAR(l->d_shared[3], lx, 1e-6); /* (8.9f) */
    CHECK_NEAR(l->d_shared[4], ly, 1e-6); /* (8.9g) */
    CHECK_NEAR(l->d_shared[5], lz, 1e-6); /* (8.9h) */
    /* forward Euler (8.10), all from step-n values */
    CHECK_NEAR(l->s.x_hat, 1.5f + 0.01f * -1.82f, 1e-6);  /* 1.4818 */
    CHECK_NEAR(l->s.y_hat, 1.0f + 0.01f * 1.64f, 1e-6);   /* 1.0164 */
    CHECK_NEAR(l->s.z_hat, -1.0f + 0.01f * -0.5f, 1e-6);  /* -1.005 */
    CHECK_NEAR(l->s.alpha, 0.3f + 0.01f * 0.2f, 1e-6);    /* 0.302 */
    CHECK_NEAR(l->s.beta, -0.2f + 0.01f * 0.2f, 1e-6);    /* -0.198 */
    CHECK_NEAR(l->s.gamma, 0.1f + 0.01f * 0.2f, 1e-6);    /* 0.102 */
    CHECK_NEAR(l->a, 0.2f + 0.01f * -2.512f, 1e-6);       /* 0.17488 */
    CHECK_NEAR(l->mu, 0.1f + 0.01f * 0.61f, 1e-6);        /* 0.1061 */
}

static void test_loc_eq_8_9_term_by_term(void)
{
    rfw_localization l;
    rfw_loc_params p;
    rfw_vec3 own = {1.0f, 2.0f, -1.0f};
    rfw_vec3 zero = {0.0f, 0.0f, 0.0f};
    rfw_loc_shared nb[2];
    rfw_loc_default_params(&p);
    p.k1 = 1.0f;
    p.k2 = 2.0f;
    p.k3 = 0.5f;
    p.step_h = 0.01f;
    rfw_loc_init(&l, &p, zero);
    set_example(&l);
    nb[0] = J1;
    nb[1] = J2;
    rfw_loc_step(&l, own, 1.0f, nb, 2);
    check_example(&l);
}

static void enc_loc(uint8_t b[30], uint8_t src, const rfw_loc_shared *s, float range)
{
    b[0] = 1;
    b[1] = src;
    rfw_put_f32(b + 2, s->x_hat);
    rfw_put_f32(b + 6, s->y_hat);
    rfw_put_f32(b + 10, s->z_hat);
    rfw_put_f32(b + 14, s->alpha);
    rfw_put_f32(b + 18, s->beta);
    rfw_put_f32(b + 22, s->gamma);
    rfw_put_f32(b + 26, range);
}

static int configure(rfw_vehicle *v, float h, float k1, float k2, float k3, uint8_t agent,
                     uint8_t slot)
{
    uint8_t b[20], r[RFW_MAX_PAYLOAD];
    size_t rl;
    b[0] = 1;
    b[1] = 1;
    rfw_put_f32(b + 2, h);
    rfw_put_f32(b + 6, k1);
    rfw_put_f32(b + 10, k2);
    rfw_put_f32(b + 14, k3);
    b[18] = agent;
    b[19] = slot;
    return send(v, 0, 11, 2, b, sizeof b, r, &rl);
}

static void enable(rfw_vehicle *v, uint64_t now_us)
{
    uint8_t b[2] = {0, 1}, r[RFW_MAX_PAYLOAD];
    size_t rl;
    send(v, now_us, 11, 2, b, 2, r, &rl);
}

/* The same example through the vehicle: neighbour table filled from port 11
 * channel 1 packets, configuration over opcode 1, packet out. */
static void test_loc_example_through_vehicle(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    uint8_t b[30], r[RFW_MAX_PAYLOAD], out[RFW_MAX_PAYLOAD];
    size_t rl, ol;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    CHECK(configure(&v, 0.01f, 1.0f, 2.0f, 0.5f, 3, 2) == RFW_OK);
    send_position(&v, 0, 1.0f, 2.0f, -1.0f, 0.0f);
    rfw_set_range(&v, 0, 1.0f);
    enable(&v, 0);
    set_example(&v.loc);
    enc_loc(b, 5, &J1, 2.0f);
    CHECK(send(&v, 0, 11, 1, b, 30, r, &rl) == RFW_OK && rl == 0);
    enc_loc(b, 9, &J2, 2.0f);
    CHECK(send(&v, 0, 11, 1, b, 30, r, &rl) == RFW_OK);
    enc_loc(b, 3, &J2, 2.0f); /* our own echo: ignored */
    CHECK(send(&v, 0, 11, 1, b, 30, r, &rl) == RFW_OK);
    CHECK(rfw_computation_step(&v, 1000, out, &ol) == 1);
    check_example(&v.loc);
    CHECK(ol == 30 && out[0] == 1 && out[1] == 3);
    CHECK_NEAR(rfw_get_f32(out + 2), v.loc.s.x_hat, 0.0);
    CHECK_NEAR(rfw_get_f32(out + 26), 1.0f, 0.0);
    CHECK(v.loc.prm.tdma_slot == 2);
}

/* Section 8.5.1: four agents on the ring of eq. 8.11, exact ranges,
 * h = 0.01, k1 = k2 = k3 = 1, exchanging port 11 channel 1 packets. Agents
 * sit at the vertices of a tetrahedron (+-0.8 m on each axis) around the
 * target, so they are not coplanar; each starts at its own position. */
static rfw_vehicle ring[4];

static void test_loc_ring_converges(void)
{
    const rfw_vec3 target = {0.3f, -0.2f, -1.0f};
    const float d = 0.8f;
    const float off[4][3] = {{d, d, d}, {d, -d, -d}, {-d, d, -d}, {-d, -d, d}};
    uint8_t pkt[4][RFW_MAX_PAYLOAD], r[RFW_MAX_PAYLOAD];
    size_t len[4], rl;
    int i, n, converged_at = -1;
    rfw_config cfg;
    float err_max = 0.0f;

    rfw_config_default(&cfg);
    for (i = 0; i < 4; i++) {
        rfw_vec3 p;
        float range;
        p.x = target.x + off[i][0];
        p.y = target.y + off[i][1];
        p.z = target.z + off[i][2];
        range = sqrtf(3.0f) * d;
        rfw_init(&ring[i], &cfg);
        CHECK(configure(&ring[i], 0.01f, 1.0f, 1.0f, 1.0f, (uint8_t)i, (uint8_t)i) == RFW_OK);
        send_position(&ring[i], 0, p.x, p.y, p.z, 0.0f);
        rfw_set_range(&ring[i], 0, range);
        enable(&ring[i], 0);
    }
    /* 10 s at the default 100 Hz; synchronous rounds, delivery after all
     * agents have stepped (the ground station forwards between cycles). */
    for (n = 0; n < 1000; n++) {
        uint64_t now = (uint64_t)n * 10000u;
        for (i = 0; i < 4; i++) {
            len[i] = 0;
            rfw_computation_step(&ring[i], now, pkt[i], &len[i]);
        }
        for (i = 0; i < 4; i++) {
            if (len[i] == 30) {
                send(&ring[(i + 1) % 4], now, 11, 1, pkt[i], 30, r, &rl);
                send(&ring[(i + 3) % 4], now, 11, 1, pkt[i], 30, r, &rl);
            }
        }
        err_max = 0.0f;
        for (i = 0; i < 4; i++) {
            float ex = ring[i].loc.s.x_hat - target.x;
            float ey = ring[i].loc.s.y_hat - target.y;
            float ez = ring[i].loc.s.z_hat - target.z;
            float e = sqrtf(ex * ex + ey * ey + ez * ez);
            err_max = e > err_max ? e : err_max;
        }
        if (err_max < 0.01f && converged_at < 0) {
            converged_at = n;
        } else if (err_max >= 0.01f) {
            converged_at = -1;
        }
    }
    printf("  ring: within 1 cm from t = %.2f s, final max error %.2e m\n",
           (double)converged_at * 0.01, (double)err_max);
    CHECK(converged_at >= 0 && converged_at < 1000);
    CHECK(err_max < 0.01f);
    CHECK(ring[0].loc.degree == 2.0f);
    for (i = 0; i < 4; i++) {
        CHECK(ring[i].comp_steps == 1000);
    }
}

/* Neighbours silent for more than 1 s leave the table (8.4.2). */
static void test_loc_neighbour_timeout(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    uint8_t b[30], r[RFW_MAX_PAYLOAD], out[RFW_MAX_PAYLOAD];
    size_t rl, ol;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    send_position(&v, 0, 0.0f, 0.0f, -1.0f, 0.0f);
    rfw_set_range(&v, 0, 1.0f);
    enable(&v, 0);
    enc_loc(b, 1, &J1, 1.0f);
    send(&v, 0, 11, 1, b, 30, r, &rl);
    enc_loc(b, 2, &J2, 1.0f);
    send(&v, 500000, 11, 1, b, 30, r, &rl);
    CHECK(rfw_computation_step(&v, 1000000, out, &ol) == 1);
    CHECK(v.loc.degree == 2.0f);
    CHECK(rfw_computation_step(&v, 1000001, out, &ol) == 0); /* not due yet */
    CHECK(rfw_computation_step(&v, 1010000, out, &ol) == 1);
    CHECK(v.loc.degree == 1.0f); /* agent 1 silent for 1.01 s */
    CHECK(v.nb[1].valid == 0 && v.nb[2].valid == 1);
    CHECK(rfw_computation_step(&v, 1600000, out, &ol) == 1);
    CHECK(v.loc.degree == 0.0f);
}

void suite_localization(void)
{
    RUN(test_loc_eq_8_9_term_by_term);
    RUN(test_loc_example_through_vehicle);
    RUN(test_loc_ring_converges);
    RUN(test_loc_neighbour_timeout);
}
