/* Ports 10-12 byte for byte (docs/protocol.md), and every kind of bad input
 * rejected with the documented status while the state stays untouched. */
#include "test.h"
#include "util.h"

#include <string.h>

static rfw_vehicle pv, snap;

static void fresh(void)
{
    rfw_config cfg;
    rfw_config_default(&cfg);
    fly_setup(&pv, &cfg, 40000);
}

/* The state, counters aside, is bytewise what it was. */
static int untouched(void)
{
    rfw_counters c = pv.count;
    int same;
    pv.count = snap.count;
    same = memcmp(&pv, &snap, sizeof pv) == 0;
    pv.count = c;
    return same;
}

/* Sends bad input; checks status, reply and that nothing changed. */
static void reject(uint8_t port, uint8_t ch, const uint8_t *p, size_t len, int status,
                   const uint8_t *want, size_t want_len, int line)
{
    uint8_t r[RFW_MAX_PAYLOAD];
    size_t rl = 99;
    int st;
    uint32_t rejected = pv.count.rejected;
    memcpy(&snap, &pv, sizeof pv);
    st = send(&pv, 123456, port, ch, p, len, r, &rl);
    if (st != status || rl != want_len || (want_len && memcmp(r, want, want_len) != 0) ||
        !untouched() || pv.count.rejected != rejected + 1) {
        printf("  FAIL line %d: port %u ch %u len %u -> status %d (want %d), reply len %u"
               " (want %u)%s\n",
               line, port, ch, (unsigned)len, st, status, (unsigned)rl, (unsigned)want_len,
               untouched() ? "" : ", state changed");
        t_case_failed = 1;
    }
}

#define REJECT(port, ch, pl, st, ...)                                              \
    do {                                                                           \
        static const uint8_t want_[] = {__VA_ARGS__};                              \
        reject(port, ch, pl, sizeof(pl), st, want_, sizeof want_, __LINE__);       \
    } while (0)
#define REJECT_SILENT(port, ch, pl, len, st) reject(port, ch, pl, len, st, NULL, 0, __LINE__)

static void pid_pkt(uint8_t b[18], uint8_t idx, float kp, float ki, float kd, float il)
{
    b[0] = 1;
    b[1] = idx;
    rfw_put_f32(b + 2, kp);
    rfw_put_f32(b + 6, ki);
    rfw_put_f32(b + 10, kd);
    rfw_put_f32(b + 14, il);
}

static void test_port10_replies(void)
{
    uint8_t r[RFW_MAX_PAYLOAD], b[28];
    size_t rl;
    static const uint8_t q[1] = {0x00}, sel[2] = {0x01, 0x02};
    int i;
    fresh();
    CHECK(send(&pv, 0, 10, 0, q, 1, r, &rl) == RFW_OK);
    CHECK(rl == 2 && r[0] == 0x00 && r[1] == 1);
    CHECK(send(&pv, 0, 10, 0, sel, 2, r, &rl) == RFW_OK);
    CHECK(rl == 3 && r[0] == 0x01 && r[1] == 2 && r[2] == 0);
    pid_pkt(b, 5, 6.0f, 2.0f, 0.35f, 360.0f); /* figure 4.1's yaw-angle line */
    CHECK(send(&pv, 0, 10, 1, b, 18, r, &rl) == RFW_OK);
    CHECK(rl == 3 && r[0] == 1 && r[1] == 5 && r[2] == 0);
    CHECK(pv.pid[RFW_PID_YAW].g.ki == 2.0f); /* written while SGSF is active */
    b[0] = 2;
    b[1] = 3;
    b[2] = 18;
    b[3] = 6;
    for (i = 0; i < 6; i++) {
        rfw_put_f32(b + 4 + 4 * i, (float)(i + 1));
    }
    CHECK(send(&pv, 0, 10, 1, b, 28, r, &rl) == RFW_OK);
    CHECK(rl == 4 && r[0] == 2 && r[1] == 3 && r[2] == 18 && r[3] == 0);
    CHECK(pv.sgsf.k[3][18] == 1.0f && pv.sgsf.k[3][23] == 6.0f);
    b[3] = 1; /* n = 1, 8 bytes */
    CHECK(send(&pv, 0, 10, 1, b, 8, r, &rl) == RFW_OK);
}

static void test_port10_rejects(void)
{
    uint8_t pid[18], sg[8], sg28[28];
    static const uint8_t empty[1] = {0};
    static const uint8_t q_long[2] = {0x00, 0x00}, sel_short[1] = {0x01};
    static const uint8_t sel_bad[2] = {0x01, 0x03}, op_bad[1] = {0x07};
    static const uint8_t sel_long[3] = {0x01, 0x01, 0x00};
    static const uint8_t bypass_upd[2] = {0x00, 0x01}, ctrl_bad[2] = {0x09, 0x00};
    static const uint8_t thr_bad[1] = {2}, thr_long[2] = {1, 0};
    uint8_t pid_short[17], pid_long[19];
    fresh();
    /* channel 0 */
    {
        uint8_t r[RFW_MAX_PAYLOAD];
        size_t rl;
        memcpy(&snap, &pv, sizeof pv);
        CHECK(send(&pv, 0, 10, 0, empty, 0, r, &rl) == RFW_EINVAL);
        CHECK(rl == 3 && r[0] == 0xFF && r[1] == 1 && r[2] == RFW_EINVAL && untouched());
    }
    REJECT(10, 0, q_long, RFW_EINVAL, 0x00, 1, RFW_EINVAL);
    REJECT(10, 0, sel_short, RFW_EINVAL, 0x01, 1, RFW_EINVAL);
    REJECT(10, 0, sel_long, RFW_EINVAL, 0x01, 1, RFW_EINVAL);
    REJECT(10, 0, sel_bad, RFW_EINVAL, 0x01, 1, RFW_EINVAL);
    REJECT(10, 0, op_bad, RFW_EINVAL, 0x07, 1, RFW_EINVAL);
    /* channel 1, PID */
    pid_pkt(pid, 9, 1.0f, 1.0f, 1.0f, 1.0f);
    REJECT(10, 1, pid, RFW_ERANGE, 1, 9, RFW_ERANGE);
    pid_pkt(pid, 2, 0.0f / 0.0f, 1.0f, 1.0f, 1.0f);
    REJECT(10, 1, pid, RFW_EINVAL, 1, 2, RFW_EINVAL);
    pid_pkt(pid, 2, 1.0f, 1.0f / 0.0f, 1.0f, 1.0f);
    REJECT(10, 1, pid, RFW_EINVAL, 1, 2, RFW_EINVAL);
    pid_pkt(pid, 2, 1.0f, 1.0f, -1.0f / 0.0f, 1.0f);
    REJECT(10, 1, pid, RFW_EINVAL, 1, 2, RFW_EINVAL);
    pid_pkt(pid, 2, 1.0f, 1.0f, 1.0f, -1.0f);
    REJECT(10, 1, pid, RFW_EINVAL, 1, 2, RFW_EINVAL);
    pid_pkt(pid, 2, 1.0f, 1.0f, 1.0f, 1.0f);
    memcpy(pid_short, pid, 17);
    REJECT(10, 1, pid_short, RFW_EINVAL, 1, 2, RFW_EINVAL);
    memcpy(pid_long, pid, 18);
    pid_long[18] = 0;
    REJECT(10, 1, pid_long, RFW_EINVAL, 1, 2, RFW_EINVAL);
    /* channel 1, SGSF */
    sg[0] = 2;
    sg[1] = 4;
    sg[2] = 0;
    sg[3] = 1;
    rfw_put_f32(sg + 4, 1.0f);
    REJECT(10, 1, sg, RFW_ERANGE, 2, 4, 0, RFW_ERANGE);
    sg[1] = 0;
    sg[2] = 24;
    REJECT(10, 1, sg, RFW_ERANGE, 2, 0, 24, RFW_ERANGE);
    sg[2] = 1;
    rfw_put_f32(sg + 4, 0.0f / 0.0f);
    REJECT(10, 1, sg, RFW_EINVAL, 2, 0, 1, RFW_EINVAL);
    rfw_put_f32(sg + 4, 1.0f);
    sg[3] = 0; /* n = 0 */
    REJECT(10, 1, sg, RFW_EINVAL, 2, 0, 1, RFW_EINVAL);
    sg[3] = 2; /* n = 2 but only one value */
    REJECT(10, 1, sg, RFW_EINVAL, 2, 0, 1, RFW_EINVAL);
    memset(sg28, 0, sizeof sg28);
    sg28[0] = 2;
    sg28[2] = 19;
    sg28[3] = 6; /* col + n = 25 */
    REJECT(10, 1, sg28, RFW_ERANGE, 2, 0, 19, RFW_ERANGE);
    sg28[2] = 0;
    sg28[3] = 7; /* n > 6 */
    REJECT(10, 1, sg28, RFW_EINVAL, 2, 0, 0, RFW_EINVAL);
    /* channel 1, no such controller parameters */
    REJECT(10, 1, bypass_upd, RFW_EINVAL, 0, 1, RFW_EINVAL);
    REJECT(10, 1, ctrl_bad, RFW_EINVAL, 9, 0, RFW_EINVAL);
    /* channel 2 */
    REJECT(10, 2, thr_bad, RFW_EINVAL, 1, RFW_EINVAL);
    REJECT(10, 2, thr_long, RFW_EINVAL, 1, RFW_EINVAL);
}

static void test_port11_replies(void)
{
    uint8_t r[RFW_MAX_PAYLOAD];
    size_t rl;
    static const uint8_t q[1] = {0}, en[2] = {0, 1}, rate[3] = {2, 0xE8, 0x03};
    fresh();
    CHECK(send(&pv, 0, 11, 0, q, 1, r, &rl) == RFW_OK);
    CHECK(rl == 5 && r[0] == 0 && r[1] == 1 && r[2] == 0 && r[3] == 100 && r[4] == 0);
    CHECK(send(&pv, 0, 11, 2, en, 2, r, &rl) == RFW_OK && rl == 2 && r[0] == 0 && r[1] == 0);
    CHECK(send(&pv, 0, 11, 2, rate, 3, r, &rl) == RFW_OK && rl == 2 && r[0] == 2 && r[1] == 0);
    CHECK(send(&pv, 0, 11, 0, q, 1, r, &rl) == RFW_OK);
    CHECK(r[2] == 1 && r[3] == 0xE8 && r[4] == 0x03); /* 1000 Hz, little-endian */
    CHECK(rfw_computation_period_us(&pv) == 1000);
}

static void loc_upd(uint8_t b[20], float h, float k1, float k2, float k3, uint8_t agent,
                    uint8_t slot)
{
    b[0] = 1;
    b[1] = 1;
    rfw_put_f32(b + 2, h);
    rfw_put_f32(b + 6, k1);
    rfw_put_f32(b + 10, k2);
    rfw_put_f32(b + 14, k3);
    b[18] = agent;
    b[19] = slot;
}

static void test_port11_rejects(void)
{
    static const uint8_t empty[1] = {0}, q_bad[1] = {1}, q_long[2] = {0, 0};
    static const uint8_t en_bad[2] = {0, 2}, en_short[1] = {0};
    static const uint8_t op_bad[1] = {6}, op_bad2[3] = {0x7F, 1, 2};
    static const uint8_t tel_short[1] = {5}, tel_fast[3] = {5, 9, 0};
    static const uint8_t rate0[3] = {2, 0, 0}, rate1001[3] = {2, 0xE9, 0x03};
    static const uint8_t rate_short[2] = {2, 5};
    uint8_t u[20], u19[19], data[30];
    fresh();
    {
        uint8_t r[RFW_MAX_PAYLOAD];
        size_t rl;
        memcpy(&snap, &pv, sizeof pv);
        CHECK(send(&pv, 0, 11, 2, empty, 0, r, &rl) == RFW_EINVAL);
        CHECK(rl == 2 && r[0] == 0xFF && r[1] == RFW_EINVAL && untouched());
        CHECK(send(&pv, 0, 11, 0, empty, 0, r, &rl) == RFW_EINVAL);
        CHECK(rl == 2 && r[0] == 0xFF && r[1] == RFW_EINVAL && untouched());
    }
    REJECT(11, 0, q_bad, RFW_EINVAL, 1, RFW_EINVAL);
    REJECT(11, 0, q_long, RFW_EINVAL, 0, RFW_EINVAL);
    REJECT(11, 2, en_bad, RFW_EINVAL, 0, RFW_EINVAL);
    REJECT(11, 2, en_short, RFW_EINVAL, 0, RFW_EINVAL);
    REJECT(11, 2, op_bad, RFW_ENOEXEC, 6, RFW_ENOEXEC);
    REJECT(11, 2, tel_short, RFW_EINVAL, 5, RFW_EINVAL);
    REJECT(11, 2, tel_fast, RFW_ERANGE, 5, RFW_ERANGE);
    REJECT(11, 2, op_bad2, RFW_ENOEXEC, 0x7F, RFW_ENOEXEC);
    REJECT(11, 2, rate0, RFW_ERANGE, 2, RFW_ERANGE);
    REJECT(11, 2, rate1001, RFW_ERANGE, 2, RFW_ERANGE);
    REJECT(11, 2, rate_short, RFW_EINVAL, 2, RFW_EINVAL);
    {
        /* opcode 4, bias estimation: [4, type, mode, gain f32 (, hold_s f32
         * (, gate speed f32, gate residual f32))] */
        uint8_t b[7] = {4, 1, 3, 0, 0, 0, 0}, b6[6] = {4, 1, 1, 0, 0, 0};
        uint8_t b9[9] = {4, 1, 1, 0, 0, 0, 0, 0, 0}, b11[11] = {4, 1, 1, 0, 0, 0, 0};
        REJECT(11, 2, b, RFW_EINVAL, 4, RFW_EINVAL); /* mode 3 */
        REJECT(11, 2, b6, RFW_EINVAL, 4, RFW_EINVAL);
        REJECT(11, 2, b9, RFW_EINVAL, 4, RFW_EINVAL); /* neither 7, 11 nor 19 bytes */
        rfw_put_f32(b11 + 3, 0.1f);
        rfw_put_f32(b11 + 7, NAN);
        REJECT(11, 2, b11, RFW_EINVAL, 4, RFW_EINVAL);
        {
            uint8_t b19[19] = {4, 1, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};
            uint8_t b15[15] = {4, 1, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};
            rfw_put_f32(b19 + 3, 0.1f);
            rfw_put_f32(b19 + 15, NAN);
            REJECT(11, 2, b19, RFW_EINVAL, 4, RFW_EINVAL);
            rfw_put_f32(b19 + 15, 0.4f);
            rfw_put_f32(b19 + 11, -1.0f);
            REJECT(11, 2, b19, RFW_EINVAL, 4, RFW_EINVAL);
            rfw_put_f32(b15 + 3, 0.1f);
            REJECT(11, 2, b15, RFW_EINVAL, 4, RFW_EINVAL); /* a gate needs both values */
        }
        b[2] = 1;
        rfw_put_f32(b + 3, -0.1f);
        REJECT(11, 2, b, RFW_EINVAL, 4, RFW_EINVAL);
        rfw_put_f32(b + 3, 10.5f);
        REJECT(11, 2, b, RFW_EINVAL, 4, RFW_EINVAL);
        rfw_put_f32(b + 3, NAN);
        REJECT(11, 2, b, RFW_EINVAL, 4, RFW_EINVAL);
        b[1] = 2;
        rfw_put_f32(b + 3, 0.1f);
        REJECT(11, 2, b, RFW_EINVAL, 4, RFW_EINVAL); /* not the installed type */
    }
    loc_upd(u, 0.0f, 1.0f, 1.0f, 1.0f, 0, 0); /* h = 0 */
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.0f / 0.0f, 1.0f, 1.0f, 1.0f, 0, 0);
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.01f, -1.0f, 1.0f, 1.0f, 0, 0);
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.01f, 1.0f, 1.0f / 0.0f, 1.0f, 0, 0);
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.01f, 1.0f, 1.0f, 0.0f / 0.0f, 0, 0);
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.01f, 1.0f, 1.0f, 1.0f, 16, 0);
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.01f, 1.0f, 1.0f, 1.0f, 0, 16); /* slots 0-15 */
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.01f, 1.0f, 1.0f, 1.0f, 0, 0);
    u[1] = 2; /* not the installed computation */
    REJECT(11, 2, u, RFW_EINVAL, 1, RFW_EINVAL);
    loc_upd(u, 0.01f, 1.0f, 1.0f, 1.0f, 0, 0);
    memcpy(u19, u, 19);
    REJECT(11, 2, u19, RFW_EINVAL, 1, RFW_EINVAL);
    /* channel 1: no reply, dropped */
    memset(data, 0, sizeof data);
    data[0] = 1;
    data[1] = 2;
    REJECT_SILENT(11, 1, data, 29, RFW_EINVAL);
    data[1] = 16;
    REJECT_SILENT(11, 1, data, 30, RFW_EINVAL);
    data[1] = 2;
    rfw_put_f32(data + 10, 1.0f / 0.0f);
    REJECT_SILENT(11, 1, data, 30, RFW_EINVAL);
    CHECK(pv.count.nonfinite == 1);
    rfw_put_f32(data + 10, 0.0f);
    rfw_put_f32(data + 26, 0.0f / 0.0f); /* range too */
    REJECT_SILENT(11, 1, data, 30, RFW_EINVAL);
    data[0] = 5; /* other computation type */
    rfw_put_f32(data + 26, 0.0f);
    REJECT_SILENT(11, 1, data, 30, RFW_EINVAL);
    REJECT_SILENT(11, 1, data, 0, RFW_EINVAL);
}

static void test_port12_rejects(void)
{
    uint8_t b[20];
    fresh();
    enc_position(b, 1.0f, 2.0f, 3.0f, 0.0f);
    REJECT_SILENT(12, 0, b, 15, RFW_EINVAL);
    REJECT_SILENT(12, 0, b, 17, RFW_EINVAL);
    rfw_put_f32(b + 4, 0.0f / 0.0f);
    REJECT_SILENT(12, 0, b, 16, RFW_EINVAL);
    enc_setpoint(b, 1.0f, 2.0f, 3.0f, 0.0f, 100, 1);
    REJECT_SILENT(12, 1, b, 18, RFW_EINVAL);
    REJECT_SILENT(12, 1, b, 20, RFW_EINVAL);
    rfw_put_f32(b + 12, 1.0f / 0.0f);
    REJECT_SILENT(12, 1, b, 19, RFW_EINVAL);
    enc_position(b, 1.0f, 2.0f, 3.0f, 0.0f);
    REJECT_SILENT(12, 2, b, 16, RFW_EINVAL);
    REJECT_SILENT(12, 0, b, 0, RFW_EINVAL);
    /* packed: whole 9-byte items only, 1 to 3 of them */
    REJECT_SILENT(12, 2, b, 0, RFW_EINVAL);
    REJECT_SILENT(12, 2, b, 10, RFW_EINVAL);
    REJECT_SILENT(12, 3, b, 9, RFW_ENOENT);
}

static void put_packed(uint8_t *it, uint8_t id, int16_t x, int16_t y, int16_t z, int16_t yaw)
{
    it[0] = id;
    rfw_put_u16(it + 1, (uint16_t)x);
    rfw_put_u16(it + 3, (uint16_t)y);
    rfw_put_u16(it + 5, (uint16_t)z);
    rfw_put_u16(it + 7, (uint16_t)yaw);
}

/* Channel 2: a vehicle takes only the item carrying its address byte. */
static void test_port12_packed(void)
{
    uint8_t b[27];
    uint8_t r[RFW_MAX_PAYLOAD];
    size_t rl;
    fresh();
    put_packed(b, 0x01, 100, 200, -300, 0);
    put_packed(b + 9, 0xE7, 1500, -250, -1000, 15708);
    put_packed(b + 18, 0x03, 0, 0, 0, 0);
    CHECK(send(&pv, 11, 12, 2, b, 27, r, &rl) == RFW_OK && rl == 0);
    CHECK(pv.pos_m.x == 1.5f && pv.pos_m.y == -0.25f && pv.pos_m.z == -1.0f);
    CHECK(pv.yaw_mocap > 1.5707f && pv.yaw_mocap < 1.5709f && pv.pos_rx_us == 11);
    /* another vehicle's items only: valid, and nothing changes */
    put_packed(b, 0x02, 1, 2, 3, 4);
    memcpy(&snap, &pv, sizeof pv);
    CHECK(send(&pv, 12, 12, 2, b, 9, r, &rl) == RFW_OK && untouched());
}

static void test_other_ports_and_oversize(void)
{
    uint8_t b[31] = {0};
    fresh();
    REJECT_SILENT(13, 0, b, 1, RFW_ENOENT);
    REJECT_SILENT(10, 3, b, 1, RFW_ENOENT);
    REJECT_SILENT(11, 3, b, 1, RFW_EINVAL); /* too short for packed states */
    REJECT_SILENT(10, 0, b, 31, RFW_E2BIG);
    {
        /* a NULL payload of length 0 is an empty packet, not a crash */
        uint8_t r[RFW_MAX_PAYLOAD];
        size_t rl;
        memcpy(&snap, &pv, sizeof pv);
        CHECK(rfw_handle_packet(&pv, 0, 11, 2, NULL, 0, r, &rl) == RFW_EINVAL && rl == 2);
        CHECK(rfw_handle_packet(&pv, 0, 12, 0, NULL, 0, r, &rl) == RFW_EINVAL && rl == 0);
        CHECK(rfw_handle_packet(&pv, 0, 12, 0, NULL, 16, r, &rl) == RFW_EINVAL && rl == 0);
        CHECK(untouched());
    }
    CHECK(rfw_vehicle_size() == sizeof(rfw_vehicle));
}

/* A valid setpoint and position packet land exactly where documented. */
static void test_port12_layout(void)
{
    uint8_t b[19];
    fresh();
    enc_setpoint(b, 1.5f, -2.0f, -0.75f, 0.25f, 0xBEEF, 0x01);
    CHECK(send(&pv, 5, 12, 1, b, 19, b, &(size_t){0}) == RFW_OK);
    CHECK(pv.sp.x == 1.5f && pv.sp.y == -2.0f && pv.sp.z == -0.75f && pv.sp.yaw == 0.25f);
    CHECK(pv.sp.base_thrust == 0xBEEF && pv.sp.flags == 1);
    enc_position(b, 0.5f, 0.25f, -1.25f, -3.0f);
    CHECK(send(&pv, 7, 12, 0, b, 16, b, &(size_t){0}) == RFW_OK);
    CHECK(pv.pos_m.x == 0.5f && pv.pos_m.z == -1.25f && pv.yaw_mocap == -3.0f);
    CHECK(pv.pos_rx_us == 7);
}

void suite_protocol(void)
{
    RUN(test_port10_replies);
    RUN(test_port10_rejects);
    RUN(test_port11_replies);
    RUN(test_port11_rejects);
    RUN(test_port12_rejects);
    RUN(test_other_ports_and_oversize);
    RUN(test_port12_layout);
    RUN(test_port12_packed);
}
