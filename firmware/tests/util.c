#include "util.h"

#include <math.h>

void body_to_sensor(rfw_vec3 b, float s[3])
{
    s[0] = -b.y; /* sensor x points left */
    s[1] = -b.x; /* sensor y points back */
    s[2] = -b.z; /* sensor z points up */
}

void imu_at(rfw_imu_sample *imu, float roll, float pitch, float p_dps, float q_dps,
            float r_dps)
{
    /* At rest the accelerometer measures -g: in the body frame
     * -R^T [0 0 1] = (sin th, -sin ph cos th, -cos ph cos th). */
    rfw_vec3 a, w;
    a.x = sinf(pitch);
    a.y = -sinf(roll) * cosf(pitch);
    a.z = -cosf(roll) * cosf(pitch);
    w.x = p_dps;
    w.y = q_dps;
    w.z = r_dps;
    body_to_sensor(a, imu->acc_g);
    body_to_sensor(w, imu->gyro_dps);
    imu->vbat_v = 3.7f;
}

void enc_position(uint8_t b[16], float x, float y, float z, float yaw)
{
    rfw_put_f32(b, x);
    rfw_put_f32(b + 4, y);
    rfw_put_f32(b + 8, z);
    rfw_put_f32(b + 12, yaw);
}

void enc_setpoint(uint8_t b[19], float x, float y, float z, float yaw, uint16_t thrust,
                  uint8_t flags)
{
    enc_position(b, x, y, z, yaw);
    rfw_put_u16(b + 16, thrust);
    b[18] = flags;
}

int send(rfw_vehicle *v, uint64_t now_us, uint8_t port, uint8_t ch, const uint8_t *p,
         size_t len, uint8_t *r, size_t *rl)
{
    return rfw_handle_packet(v, now_us, port, ch, p, len, r, rl);
}

void send_position(rfw_vehicle *v, uint64_t now_us, float x, float y, float z, float yaw)
{
    uint8_t b[16], r[RFW_MAX_PAYLOAD];
    size_t rl;
    enc_position(b, x, y, z, yaw);
    send(v, now_us, 12, 0, b, sizeof b, r, &rl);
}

void send_setpoint(rfw_vehicle *v, uint64_t now_us, float x, float y, float z, float yaw,
                   uint16_t thrust, uint8_t flags)
{
    uint8_t b[19], r[RFW_MAX_PAYLOAD];
    size_t rl;
    enc_setpoint(b, x, y, z, yaw, thrust, flags);
    send(v, now_us, 12, 1, b, sizeof b, r, &rl);
}

void fly_setup(rfw_vehicle *v, const rfw_config *cfg, uint16_t thrust)
{
    rfw_init(v, cfg);
    send_position(v, 0, 0.0f, 0.0f, -1.0f, 0.0f);
    send_setpoint(v, 0, 0.0f, 0.0f, -1.0f, 0.0f, thrust, RFW_SP_FLAG_RESET | RFW_SP_FLAG_ARM);
}
