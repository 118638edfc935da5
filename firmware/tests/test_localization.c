#include "test.h"
#include "util.h"

#include <stdio.h>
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

static int set_encoding(rfw_vehicle *v, uint8_t enc, int8_t scale_exp)
{
    uint8_t b[4] = {3, 1, 0, 0}, r[RFW_MAX_PAYLOAD];
    size_t rl = 0;
    int st;
    b[2] = enc;
    b[3] = (uint8_t)scale_exp;
    st = send(v, 0, 11, 2, b, 4, r, &rl);
    CHECK(rl == 2 && r[0] == 3 && r[1] == (uint8_t)st);
    return st;
}

/* Section 8.5.1: four agents on the ring of eq. 8.11, exact ranges,
 * h = 0.01, k1 = k2 = k3 = 1. Agents sit at the vertices of a tetrahedron
 * (+-0.8 m on each axis) around the target, so they are not coplanar; each
 * starts at its own position. With enc F32 they exchange port 11 channel 1
 * packets, one per neighbour; with a 16-bit encoding each agent gets one
 * channel-3 packet per cycle carrying both neighbours' states, built from
 * what they sent on channel 3 as the ground station builds it (the range
 * left out). Returns the final max error (m). */
static rfw_vehicle ring[4];

static float ring_run(uint8_t enc, int8_t scale_exp)
{
    const rfw_vec3 target = {0.3f, -0.2f, -1.0f};
    const float d = 0.8f;
    const float off[4][3] = {{d, d, d}, {d, -d, -d}, {-d, d, -d}, {-d, -d, d}};
    uint8_t pkt[4][RFW_MAX_PAYLOAD], r[RFW_MAX_PAYLOAD];
    size_t len[4], rl;
    int i, n, ch[4], converged_at = -1;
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
        CHECK(set_encoding(&ring[i], enc, scale_exp) == RFW_OK);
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
            ch[i] = rfw_computation_step(&ring[i], now, pkt[i], &len[i]);
            CHECK(ch[i] == (enc == RFW_ENC_F32 ? 1 : 3));
        }
        for (i = 0; i < 4; i++) {
            int prev = (i + 3) % 4, next = (i + 1) % 4;
            if (enc == RFW_ENC_F32) {
                send(&ring[i], now, 11, 1, pkt[prev], 30, r, &rl);
                send(&ring[i], now, 11, 1, pkt[next], 30, r, &rl);
            } else {
                uint8_t both[3 + 2 * RFW_PACKED_STATE_BYTES];
                CHECK(len[prev] == RFW_COMPACT_STATE_BYTES && len[next] == len[prev]);
                memcpy(both, pkt[prev], 3 + RFW_PACKED_STATE_BYTES);
                memcpy(both + 3 + RFW_PACKED_STATE_BYTES, pkt[next] + 3,
                       RFW_PACKED_STATE_BYTES);
                CHECK(send(&ring[i], now, 11, 3, both, sizeof both, r, &rl) == RFW_OK);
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
    printf("  ring, encoding %u (scale 2^%d): within 1 cm from t = %.2f s, final max error "
           "%.2e m\n",
           (unsigned)enc, (int)scale_exp, (double)converged_at * 0.01, (double)err_max);
    CHECK(converged_at >= 0 && converged_at < 1000);
    CHECK(err_max < 0.01f);
    CHECK(ring[0].loc.degree == 2.0f);
    for (i = 0; i < 4; i++) {
        CHECK(ring[i].comp_steps == 1000);
        CHECK(ring[i].count.neighbour_rx == 2000u);
    }
    return err_max;
}

static void test_loc_ring_converges(void)
{
    float f32 = ring_run(RFW_ENC_F32, 0);
    float f16 = ring_run(RFW_ENC_F16, 0);
    float i16 = ring_run(RFW_ENC_I16, -12);
    /* The 16-bit forms land within a few of their steps of the f32 result. */
    CHECK(f16 < f32 + 4e-3f);
    CHECK(i16 < f32 + 1e-3f);
}

/* The 16-bit encodings against bytes from an independent packer (CPython's
 * struct module: '<e' for binary16, '<h' for int16), and their edges. */
static void test_encodings(void)
{
    static const float vals[6] = {1.0f, 2.0f, -0.5f, 0.1f, 0.2f, 0.3f};
    /* struct.pack('<6e', 1.0, 2.0, -0.5, 0.1, 0.2, 0.3) */
    static const uint8_t f16[12] = {0, 60, 0, 64, 0, 184, 102, 46, 102, 50, 205, 52};
    /* struct.pack('<6h', 1024, 2048, -512, 102, 205, 307): steps of 2^-10 */
    static const uint8_t i16[12] = {0, 4, 0, 8, 0, 254, 102, 0, 205, 0, 51, 1};
    uint16_t c = 0;
    float f = 0.0f;
    int k;
    for (k = 0; k < 6; k++) {
        CHECK(rfw_encode16(RFW_ENC_F16, 0, vals[k], &c) && c == rfw_get_u16(f16 + 2 * k));
        CHECK(rfw_encode16(RFW_ENC_I16, -10, vals[k], &c) && c == rfw_get_u16(i16 + 2 * k));
    }
    /* decoding is exact: 0.1 as binary16 is 1638/16384 */
    CHECK(rfw_decode16(RFW_ENC_F16, 0, 0x2E66, &f) && f == 1638.0f / 16384.0f);
    CHECK(rfw_decode16(RFW_ENC_I16, -10, 0x8000, &f) && f == -32.0f);
    /* round to nearest even, overflow, subnormals */
    CHECK(rfw_encode16(RFW_ENC_F16, 0, 1.0f + 1.0f / 2048.0f, &c) && c == 0x3C00);
    CHECK(rfw_encode16(RFW_ENC_F16, 0, 1.0f + 3.0f / 2048.0f, &c) && c == 0x3C02);
    CHECK(rfw_encode16(RFW_ENC_F16, 0, 65504.0f, &c) && c == 0x7BFF);
    CHECK(!rfw_encode16(RFW_ENC_F16, 0, 65520.0f, &c));
    CHECK(rfw_encode16(RFW_ENC_F16, 0, -5.9604645e-8f, &c) && c == 0x8001);
    CHECK(rfw_encode16(RFW_ENC_F16, 0, 2.9802322e-8f, &c) && c == 0x0000);
    CHECK(rfw_encode16(RFW_ENC_F16, 0, 1.5f * 5.9604645e-8f, &c) && c == 0x0002);
    CHECK(rfw_decode16(RFW_ENC_F16, 0, 0x0001, &f) && f == 5.9604645e-8f);
    CHECK(!rfw_decode16(RFW_ENC_F16, 0, 0x7C00, &f) && !rfw_decode16(RFW_ENC_F16, 0, 0xFE00, &f));
    /* int16: halves away from zero, +-32767 steps at most */
    CHECK(rfw_encode16(RFW_ENC_I16, -10, 0.5f / 1024.0f, &c) && c == 1);
    CHECK(rfw_encode16(RFW_ENC_I16, -10, -0.5f / 1024.0f, &c) && c == 0xFFFF);
    CHECK(rfw_encode16(RFW_ENC_I16, -10, 32767.0f / 1024.0f, &c) && c == 0x7FFF);
    CHECK(!rfw_encode16(RFW_ENC_I16, -10, 32767.6f / 1024.0f, &c));
    CHECK(!rfw_encode16(RFW_ENC_F32, 0, 1.0f, &c));
    CHECK(!rfw_encoding_valid(RFW_ENC_F16, 1) && !rfw_encoding_valid(RFW_ENC_I16, 9));
    CHECK(!rfw_encoding_valid(RFW_ENC_I16, -25) && !rfw_encoding_valid(3, 0));
}

/* Channel 3 to the vehicle: the packed layout, our own item skipped, a bad
 * item refusing the whole packet; opcode 3's checks; a state the encoding
 * cannot carry going out as f32. */
static void test_loc_packed_states(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    uint8_t b[30], r[RFW_MAX_PAYLOAD], out[RFW_MAX_PAYLOAD];
    size_t rl, ol;
    const uint8_t f16[12] = {0, 60, 0, 64, 0, 184, 102, 46, 102, 50, 205, 52};
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    CHECK(configure(&v, 0.01f, 1.0f, 1.0f, 1.0f, 3, 0) == RFW_OK);
    /* opcode 3: bad pairs and a wrong type change nothing */
    CHECK(set_encoding(&v, RFW_ENC_F16, 2) == RFW_EINVAL);
    CHECK(set_encoding(&v, RFW_ENC_I16, 9) == RFW_EINVAL);
    CHECK(set_encoding(&v, 7, 0) == RFW_EINVAL);
    {
        uint8_t t[4] = {3, 2, 1, 0};
        CHECK(send(&v, 0, 11, 2, t, 4, r, &rl) == RFW_EINVAL && r[1] == RFW_EINVAL);
        CHECK(send(&v, 0, 11, 2, t, 3, r, &rl) == RFW_EINVAL);
    }
    CHECK(v.comp_encoding == RFW_ENC_F32);
    /* two items: agents 5 and 3 (ourselves) */
    b[0] = 1;
    b[1] = RFW_ENC_F16;
    b[2] = 0;
    b[3] = 5;
    memcpy(b + 4, f16, 12);
    b[16] = 3;
    memcpy(b + 17, f16, 12);
    CHECK(send(&v, 7, 11, 3, b, 29, r, &rl) == RFW_OK && rl == 0);
    CHECK(v.nb[5].valid && v.nb[5].last_rx_us == 7 && v.nb[5].s.y_hat == 2.0f);
    CHECK(v.nb[5].s.alpha == 1638.0f / 16384.0f && v.nb[5].range_m == -1.0f);
    CHECK(!v.nb[3].valid && v.count.neighbour_rx == 1);
    /* one item is a whole packet too */
    b[3] = 6;
    CHECK(send(&v, 8, 11, 3, b, 16, r, &rl) == RFW_OK && v.nb[6].valid);
    /* refused whole: a partial item, three items, agent >= 16, an infinity,
     * f32 or a bad pair on channel 3, another computation type */
    memset(&v.nb, 0, sizeof v.nb);
    b[3] = 5;
    CHECK(send(&v, 9, 11, 3, b, 28, r, &rl) == RFW_EINVAL);
    CHECK(send(&v, 9, 11, 3, b, 15, r, &rl) == RFW_EINVAL);
    b[16] = 16;
    CHECK(send(&v, 9, 11, 3, b, 29, r, &rl) == RFW_EINVAL);
    b[16] = 4;
    b[17] = 0x00;
    b[18] = 0x7C;
    CHECK(send(&v, 9, 11, 3, b, 29, r, &rl) == RFW_EINVAL && v.count.nonfinite == 1);
    CHECK(!v.nb[5].valid && !v.nb[4].valid);
    b[1] = RFW_ENC_F32;
    CHECK(send(&v, 9, 11, 3, b, 16, r, &rl) == RFW_EINVAL);
    b[1] = RFW_ENC_F16;
    b[2] = 1;
    CHECK(send(&v, 9, 11, 3, b, 16, r, &rl) == RFW_EINVAL);
    b[2] = 0;
    b[0] = 2;
    CHECK(send(&v, 9, 11, 3, b, 16, r, &rl) == RFW_EINVAL);
    CHECK(!v.nb[5].valid);
    /* out: compact while the state fits, f32 on channel 1 when it does not */
    CHECK(set_encoding(&v, RFW_ENC_I16, -10) == RFW_OK);
    send_position(&v, 0, 1.0f, 2.0f, -1.0f, 0.0f);
    rfw_set_range(&v, 0, 1.5f);
    enable(&v, 0);
    CHECK(rfw_computation_step(&v, 1000, out, &ol) == 3 && ol == RFW_COMPACT_STATE_BYTES);
    CHECK(out[0] == 1 && out[1] == RFW_ENC_I16 && out[2] == 0xF6 && out[3] == 3);
    CHECK(rfw_get_u16(out + 16) == 1536); /* range 1.5 m in 2^-10 m steps */
    v.loc.s.x_hat = 40.0f; /* beyond +-32 m */
    CHECK(rfw_computation_step(&v, 11000, out, &ol) == 1 && ol == 30 && out[1] == 3);
}

static int set_telemetry(rfw_vehicle *v, uint64_t now_us, uint16_t period_ms)
{
    uint8_t b[3] = {5, 0, 0}, r[RFW_MAX_PAYLOAD];
    size_t rl = 0;
    int st;
    rfw_put_u16(b + 1, period_ms);
    st = send(v, now_us, 11, 2, b, 3, r, &rl);
    CHECK(rl == 2 && r[0] == 5 && r[1] == (uint8_t)st);
    return st;
}

/* Opcode 5: the telemetry record rides on a compact state every period, or
 * goes alone when no compact state is coming; off by default. */
static void test_loc_telemetry_record(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    uint8_t b[4] = {5, 100, 0, 0}, r[RFW_MAX_PAYLOAD], out[RFW_MAX_PAYLOAD];
    size_t rl, ol;
    uint64_t t;
    int ch, with = 0, without = 0, alone = 0;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    CHECK(configure(&v, 0.01f, 1.0f, 1.0f, 1.0f, 3, 0) == RFW_OK);
    CHECK(set_encoding(&v, RFW_ENC_F16, 0) == RFW_OK);
    send_position(&v, 0, 1.0f, 2.0f, -1.0f, 0.0f);
    rfw_set_range(&v, 0, 1.5f);
    enable(&v, 0);
    /* off at boot: a plain 18-byte state */
    CHECK(rfw_computation_step(&v, 1000, out, &ol) == 3 && ol == RFW_COMPACT_STATE_BYTES);
    /* bad lengths and periods change nothing */
    CHECK(send(&v, 2000, 11, 2, b, 2, r, &rl) == RFW_EINVAL && rl == 2);
    CHECK(send(&v, 2000, 11, 2, b, 4, r, &rl) == RFW_EINVAL);
    CHECK(set_telemetry(&v, 2000, 9) == RFW_ERANGE);
    CHECK(set_telemetry(&v, 2000, 10001) == RFW_ERANGE);
    CHECK(v.tel_period_ms == 0);
    CHECK(set_telemetry(&v, 2000, 100) == RFW_OK);
    v.vbat_v = 3.7004f;
    v.sp.base_thrust = 41000;
    v.count.watchdog_fallbacks = 70000; /* saturates */
    v.count.watchdog_cuts = 3;
    /* the next state carries it: 30 bytes, the state unchanged before it */
    CHECK(rfw_computation_step(&v, 11000, out, &ol) == 3 && ol == 30);
    CHECK(out[0] == 1 && out[1] == RFW_ENC_F16 && out[3] == 3);
    CHECK(out[18] == 11 && out[19] == 0 && out[20] == 0); /* 11 ms */
    CHECK(out[21] == (uint8_t)v.mode);
    CHECK(rfw_get_u16(out + 22) == 0xFFFFu && rfw_get_u16(out + 24) == 3);
    CHECK(rfw_get_u16(out + 26) == 41000 && rfw_get_u16(out + 28) == 3700);
    /* 1 s at 500 Hz: 100 states, 10 with the record, none alone */
    for (t = 13000; t < 1013000; t += 2000) {
        ch = rfw_computation_step(&v, t, out, &ol);
        with += ch == 3 && ol == 30;
        without += ch == 3 && ol == RFW_COMPACT_STATE_BYTES;
        alone += ch == 3 && ol == RFW_TELEMETRY_ALONE_BYTES;
    }
    CHECK(with == 10 && without == 90 && alone == 0);
    /* computation off: the record alone, once a period */
    {
        uint8_t off[2] = {0, 0};
        send(&v, t, 11, 2, off, 2, r, &rl);
    }
    with = without = alone = 0;
    for (; t < 2013000; t += 2000) {
        ch = rfw_computation_step(&v, t, out, &ol);
        if (ch == 3 && ol == RFW_TELEMETRY_ALONE_BYTES) {
            alone++;
            CHECK(out[0] == 0 && rfw_get_u16(out + 11) == 3700);
        } else {
            CHECK(ch == 0);
        }
    }
    CHECK(alone == 10);
    /* f32 states fill their packets: the record goes alone beside them */
    CHECK(set_encoding(&v, RFW_ENC_F32, 0) == RFW_OK);
    enable(&v, t);
    with = alone = 0;
    for (; t < 3013000; t += 2000) {
        ch = rfw_computation_step(&v, t, out, &ol);
        with += ch == 1;
        alone += ch == 3 && ol == RFW_TELEMETRY_ALONE_BYTES;
    }
    CHECK(with == 100 && alone == 10);
    /* period 0: off again */
    CHECK(set_telemetry(&v, t, 0) == RFW_OK);
    alone = 0;
    for (; t < 4013000; t += 2000) {
        ch = rfw_computation_step(&v, t, out, &ol);
        alone += ch == 3;
    }
    CHECK(alone == 0);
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

/* Four agents on the complete graph stepping eq. 8.9 with bias estimation,
 * all from rfw_loc_step_bias (no radio). Agent i at agent_pos(i, t); its
 * range reads 0.3 m long plus a deterministic +-noise_m square wave.
 * Returns the worst final distance to the target; *bias_err gets the worst
 * |bias - 0.3| (0.3 when the estimation is off). */
static rfw_localization bl[4];
/* The gate bias_run sets on every agent (0, 0: none). */
static float run_gate_v0, run_gate_e0;

static rfw_vec3 agent_pos(int i, float t, int moving)
{
    /* The corners of a 1 m square on the floor, the target inside it (the
     * static test's layout, docs/localization.md); moving: each agent also
     * flies a 0.4 m circle at its own rate and height, so every agent's
     * bearing to the target sweeps a cone. */
    const float cx[4] = {0.0f, 0.0f, 1.0f, 1.0f}, cy[4] = {0.0f, 1.0f, 0.0f, 1.0f};
    rfw_vec3 p;
    p.x = cx[i];
    p.y = cy[i];
    p.z = 0.0f;
    if (moving) {
        float w = 0.5f + 0.15f * (float)i;
        p.x += 0.4f * cosf(w * t);
        p.y += 0.4f * sinf(w * t);
        p.z = -0.6f - 0.3f * (float)i + 0.3f * sinf(0.3f * t + (float)i);
    }
    return p;
}

static float bias_run(uint8_t mode, float gain, int moving, float noise_m, int steps,
                      float *bias_err)
{
    const rfw_vec3 target = {0.3f, 0.6f, 0.0f};
    rfw_loc_params p;
    rfw_loc_shared nb[4][3];
    float nbb[4][3];
    int i, j, n;
    float err_max = 0.0f, berr = 0.0f;
    for (i = 0; i < 4; i++) {
        rfw_loc_default_params(&p);
        p.agent = (uint8_t)i;
        p.bias_mode = mode;
        p.bias_gain = gain;
        p.bias_gate_speed_m_s = run_gate_v0;
        p.bias_gate_residual_m = run_gate_e0;
        CHECK(rfw_loc_params_valid(&p));
        rfw_loc_init(&bl[i], &p, agent_pos(i, 0.0f, moving));
    }
    for (n = 0; n < steps; n++) {
        float t = (float)n * 0.01f;
        for (i = 0; i < 4; i++) {
            int k = 0;
            for (j = 0; j < 4; j++) {
                if (j != i) {
                    nbb[i][k] = bl[j].bias;
                    nb[i][k++] = bl[j].s;
                }
            }
        }
        for (i = 0; i < 4; i++) {
            rfw_vec3 q = agent_pos(i, t, moving);
            float dx = target.x - q.x, dy = target.y - q.y, dz = target.z - q.z;
            float r = sqrtf(dx * dx + dy * dy + dz * dz) + 0.3f;
            r += ((n / 3 + i) % 2) ? noise_m : -noise_m;
            rfw_loc_step_bias(&bl[i], q, r, nb[i], 3, nbb[i]);
        }
        err_max = 0.0f;
        berr = 0.0f;
        for (i = 0; i < 4; i++) {
            float ex = bl[i].s.x_hat - target.x;
            float ey = bl[i].s.y_hat - target.y;
            float ez = bl[i].s.z_hat - target.z;
            float e = sqrtf(ex * ex + ey * ey + ez * ez);
            float eb = fabsf(bl[i].bias - 0.3f);
            CHECK(e == e && fabsf(bl[i].bias) <= RFW_LOC_BIAS_MAX_M);
            err_max = e > err_max ? e : err_max;
            berr = eb > berr ? eb : berr;
        }
    }
    *bias_err = berr;
    return err_max;
}

/* Moving agents: the bias is observable (docs/localization.md, "Bias
 * estimation"). Without estimation the bias stays in the estimate; with it,
 * the estimates find the target and the biases 0.3 m. */
static void test_loc_bias_moving_converges(void)
{
    float berr, off, own, shared;
    off = bias_run(RFW_LOC_BIAS_OFF, 0.0f, 1, 0.0f, 6000, &berr);
    /* One bias per agent is learnt slowly: 300 s here. */
    own = bias_run(RFW_LOC_BIAS_OWN, 0.1f, 1, 0.0f, 30000, &berr);
    printf("  moving, +0.3 m bias: final max error %.4f m off (60 s), %.4f m own bias "
           "(300 s, bias off by %.4f m)\n",
           (double)off, (double)own, (double)berr);
    CHECK(off > 0.2f);
    CHECK(own < 0.03f && berr < 0.03f);
    shared = bias_run(RFW_LOC_BIAS_SHARED, 0.1f, 1, 0.0f, 6000, &berr);
    printf("  the same, shared bias, 60 s: %.4f m (bias off by %.4f m)\n", (double)shared,
           (double)berr);
    CHECK(shared < 0.01f && berr < 0.01f);
}

/* Static agents on the floor with the target among them: one bias per agent
 * is not observable (each agent has one constant range), so the own mode must
 * merely stay bounded; one shared bias is (4 ranges, x, y and the bias), and
 * the shared mode finds the target. */
static void test_loc_bias_static(void)
{
    float berr, off, own, shared;
    int i;
    off = bias_run(RFW_LOC_BIAS_OFF, 0.0f, 0, 0.0f, 6000, &berr);
    own = bias_run(RFW_LOC_BIAS_OWN, 1.0f, 0, 0.1f, 6000, &berr);
    printf("  static, +0.3 m bias, 60 s: final max error %.4f m off, %.4f m own bias "
           "with +-0.1 m noise (bias off by %.4f m)\n",
           (double)off, (double)own, (double)berr);
    CHECK(own < 1.5f);
    for (i = 0; i < 4; i++) {
        CHECK(fabsf(bl[i].bias) <= RFW_LOC_BIAS_MAX_M);
        CHECK(fabsf(bl[i].s.alpha) < 100.0f && fabsf(bl[i].mu) < 100.0f);
    }
    shared = bias_run(RFW_LOC_BIAS_SHARED, 0.1f, 0, 0.0f, 6000, &berr);
    printf("  static, shared bias: %.4f m (bias off by %.4f m)\n", (double)shared,
           (double)berr);
    CHECK(off > 0.2f);
    CHECK(shared < 0.01f && berr < 0.01f);
}

/* Opcode 4 through the vehicle: the mode and gain land in the params, an
 * update (opcode 1) keeps them, off clears the bias, and in the shared mode
 * the f32 state's last field is the bias. */
static void test_loc_bias_opcode(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    uint8_t b[7] = {4, 1, RFW_LOC_BIAS_SHARED, 0, 0, 0, 0}, r[RFW_MAX_PAYLOAD],
            out[RFW_MAX_PAYLOAD];
    size_t rl, ol;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    CHECK(v.loc.prm.bias_mode == RFW_LOC_BIAS_OFF && v.loc.prm.bias_gain == 0.0f);
    rfw_put_f32(b + 3, 0.25f);
    CHECK(send(&v, 0, 11, 2, b, 7, r, &rl) == RFW_OK && rl == 2 && r[0] == 4 && r[1] == 0);
    CHECK(v.loc.prm.bias_mode == RFW_LOC_BIAS_SHARED && v.loc.prm.bias_gain == 0.25f);
    CHECK(configure(&v, 0.01f, 1.0f, 1.0f, 1.0f, 2, 2) == RFW_OK);
    CHECK(v.loc.prm.bias_mode == RFW_LOC_BIAS_SHARED && v.loc.prm.bias_gain == 0.25f);
    send_position(&v, 0, 0.0f, 0.0f, -1.0f, 0.0f);
    rfw_set_range(&v, 0, 1.5f);
    enable(&v, 0);
    CHECK(rfw_computation_step(&v, 1000, out, &ol) == 1 && ol == 30);
    CHECK(v.loc.bias != 0.0f);
    CHECK(rfw_get_f32(out + 26) == v.loc.bias);
    b[2] = RFW_LOC_BIAS_OFF;
    CHECK(send(&v, 0, 11, 2, b, 7, r, &rl) == RFW_OK);
    CHECK(v.loc.bias == 0.0f);
    CHECK(rfw_computation_step(&v, 11000, out, &ol) == 1 && rfw_get_f32(out + 26) == 1.5f);
}

/* The 11-byte opcode 4 sets the hold: the bias stays 0 for the first
 * bias_hold_s of algorithm time after the enable, then moves; the log
 * accessor reports it; an update keeps the hold, a bad hold is EINVAL. */
static void test_loc_bias_hold(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    rfw_log log;
    uint8_t b[11] = {4, 1, RFW_LOC_BIAS_SHARED, 0, 0, 0, 0, 0, 0, 0, 0},
            r[RFW_MAX_PAYLOAD], out[RFW_MAX_PAYLOAD];
    size_t rl, ol;
    int k;
    uint64_t t = 1000;
    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    rfw_put_f32(b + 3, 0.5f);
    rfw_put_f32(b + 7, -1.0f);
    CHECK(send(&v, 0, 11, 2, b, 11, r, &rl) == RFW_EINVAL);
    rfw_put_f32(b + 7, RFW_LOC_BIAS_HOLD_MAX_S + 1.0f);
    CHECK(send(&v, 0, 11, 2, b, 11, r, &rl) == RFW_EINVAL);
    CHECK(v.loc.prm.bias_mode == RFW_LOC_BIAS_OFF && v.loc.prm.bias_hold_s == 0.0f);
    rfw_put_f32(b + 7, 0.045f); /* five steps of h = 0.01 */
    CHECK(send(&v, 0, 11, 2, b, 11, r, &rl) == RFW_OK && r[1] == 0);
    CHECK(configure(&v, 0.01f, 1.0f, 1.0f, 1.0f, 2, 2) == RFW_OK);
    CHECK(v.loc.prm.bias_hold_s == 0.045f && v.loc.prm.bias_gain == 0.5f);
    send_position(&v, 0, 0.0f, 0.0f, -1.0f, 0.0f);
    rfw_set_range(&v, 0, 1.5f);
    enable(&v, 0);
    for (k = 0; k < 5; k++, t += 10000) {
        CHECK(rfw_computation_step(&v, t, out, &ol) == 1);
        CHECK(v.loc.bias == 0.0f && v.loc.bias_dot == 0.0f);
    }
    CHECK(rfw_computation_step(&v, t, out, &ol) == 1);
    CHECK(v.loc.bias != 0.0f);
    rfw_get_log(&v, &log);
    CHECK(log.loc_bias_m == v.loc.bias);
    /* The 7-byte form sets no hold. */
    CHECK(send(&v, 0, 11, 2, b, 7, r, &rl) == RFW_OK && r[1] == 0);
    CHECK(v.loc.prm.bias_hold_s == 0.0f);
}

/* The gate: its factor is f_v * f_e of the step's own estimate speed and
 * range residual, it scales the bias's rate and nothing else, 19-byte opcode
 * 4 sets it (an update keeps it, 11 bytes clear it, bad values and a 15-byte
 * packet are EINVAL), and the gated shared mode still finds the target on
 * both layouts of the tests above. */
static void test_loc_bias_gate(void)
{
    static rfw_vehicle v;
    rfw_config cfg;
    rfw_loc_params p;
    rfw_localization off, on;
    rfw_loc_shared nb[1];
    float nbb[1] = {0.2f}, fv, fe, e, v2, berr, shared;
    const rfw_vec3 own = {0.0f, 0.0f, -1.0f}, guess = {0.5f, 0.2f, -0.4f};
    uint8_t b[19] = {4, 1, RFW_LOC_BIAS_SHARED, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0},
            r[RFW_MAX_PAYLOAD];
    size_t rl;
    int k;

    rfw_loc_default_params(&p);
    p.bias_mode = RFW_LOC_BIAS_SHARED;
    p.bias_gain = 0.5f;
    rfw_loc_init(&off, &p, guess);
    p.bias_gate_speed_m_s = 0.1f;
    p.bias_gate_residual_m = 0.4f;
    CHECK(rfw_loc_params_valid(&p));
    rfw_loc_init(&on, &p, guess);
    CHECK(on.bias_gate == 1.0f);
    nb[0] = off.s;
    nb[0].x_hat += 0.1f;
    for (k = 0; k < 3; k++) {
        rfw_loc_step_bias(&off, own, 1.3f, nb, 1, nbb);
        rfw_loc_step_bias(&on, own, 1.3f, nb, 1, nbb);
        on.bias = off.bias; /* the same state again, so the next step compares too */
    }
    /* The last step from equal states: everything but the bias's rate agrees. */
    CHECK(on.s.x_hat == off.s.x_hat && on.s.z_hat == off.s.z_hat && on.mu == off.mu);
    v2 = off.d_shared[0] * off.d_shared[0] + off.d_shared[1] * off.d_shared[1] +
         off.d_shared[2] * off.d_shared[2];
    fv = 0.01f / (0.01f + v2);
    /* The residual is the step's, before its update: recompute it from the
     * state the step started from (x_hat - h * x_hat_dot). */
    {
        float x = off.s.x_hat - 0.01f * off.d_shared[0] - own.x;
        float y = off.s.y_hat - 0.01f * off.d_shared[1] - own.y;
        float z = off.s.z_hat - 0.01f * off.d_shared[2] - own.z;
        e = (sqrtf(x * x + y * y + z * z) - (1.3f - (off.bias - 0.01f * off.bias_dot))) / 0.4f;
    }
    fe = 1.0f / (1.0f + e * e * e * e);
    printf("  gate: f_v %.4f, f_e %.4f, factor %.4f\n", (double)fv, (double)fe,
           (double)on.bias_gate);
    CHECK(on.bias_gate > 0.0f && on.bias_gate < 1.0f);
    CHECK(fabsf(on.bias_gate - fv * fe) <= 1e-4f * (fv * fe) + 1e-6f);
    CHECK(fabsf(on.bias_dot - on.bias_gate * off.bias_dot) <= 1e-5f * fabsf(off.bias_dot));
    CHECK(off.bias_gate == 1.0f);

    rfw_config_default(&cfg);
    rfw_init(&v, &cfg);
    rfw_put_f32(b + 3, 0.3f);
    rfw_put_f32(b + 11, 0.1f);
    rfw_put_f32(b + 15, 0.4f);
    CHECK(send(&v, 0, 11, 2, b, 15, r, &rl) == RFW_EINVAL);
    CHECK(send(&v, 0, 11, 2, b, 19, r, &rl) == RFW_OK && r[1] == 0);
    CHECK(v.loc.prm.bias_gate_speed_m_s == 0.1f && v.loc.prm.bias_gate_residual_m == 0.4f);
    CHECK(configure(&v, 0.01f, 1.0f, 1.0f, 1.0f, 2, 2) == RFW_OK);
    CHECK(v.loc.prm.bias_gate_speed_m_s == 0.1f && v.loc.prm.bias_gate_residual_m == 0.4f);
    rfw_put_f32(b + 15, -0.4f);
    CHECK(send(&v, 0, 11, 2, b, 19, r, &rl) == RFW_EINVAL);
    rfw_put_f32(b + 15, RFW_LOC_BIAS_GATE_RESIDUAL_MAX_M + 1.0f);
    CHECK(send(&v, 0, 11, 2, b, 19, r, &rl) == RFW_EINVAL);
    rfw_put_f32(b + 15, 0.4f);
    rfw_put_f32(b + 11, (float)NAN);
    CHECK(send(&v, 0, 11, 2, b, 19, r, &rl) == RFW_EINVAL);
    CHECK(v.loc.prm.bias_gate_speed_m_s == 0.1f && v.loc.prm.bias_gate_residual_m == 0.4f);
    CHECK(send(&v, 0, 11, 2, b, 11, r, &rl) == RFW_OK && r[1] == 0);
    CHECK(v.loc.prm.bias_gate_speed_m_s == 0.0f && v.loc.prm.bias_gate_residual_m == 0.0f);

    /* Static: both factors. Moving: the residual's alone, since agents that
     * keep moving keep the estimate moving too, and the speed factor then
     * keeps the bias slow (0.09 m off after 300 s at v0 = 0.1, against 1.2 mm
     * in 60 s ungated, test_loc_bias_moving_converges). */
    run_gate_v0 = 0.1f;
    run_gate_e0 = 0.4f;
    shared = bias_run(RFW_LOC_BIAS_SHARED, 0.3f, 0, 0.0f, 6000, &berr);
    printf("  static, shared bias, gated: %.4f m (bias off by %.4f m)\n", (double)shared,
           (double)berr);
    CHECK(shared < 0.01f && berr < 0.01f);
    run_gate_v0 = 0.0f;
    shared = bias_run(RFW_LOC_BIAS_SHARED, 0.3f, 1, 0.0f, 12000, &berr);
    printf("  moving, shared bias, residual gate, 120 s: %.4f m (bias off by %.4f m)\n",
           (double)shared, (double)berr);
    run_gate_e0 = 0.0f;
    CHECK(shared < 0.02f && berr < 0.02f); /* 1.3 cm, the bias 1.0 cm off */
}

void suite_localization(void)
{
    RUN(test_loc_eq_8_9_term_by_term);
    RUN(test_loc_example_through_vehicle);
    RUN(test_loc_ring_converges);
    RUN(test_encodings);
    RUN(test_loc_packed_states);
    RUN(test_loc_telemetry_record);
    RUN(test_loc_neighbour_timeout);
    RUN(test_loc_bias_moving_converges);
    RUN(test_loc_bias_static);
    RUN(test_loc_bias_opcode);
    RUN(test_loc_bias_hold);
    RUN(test_loc_bias_gate);
}
