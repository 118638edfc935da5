#ifndef RFW_TEST_UTIL_H
#define RFW_TEST_UTIL_H

#include "rfw/rfw.h"

#define PI_F 3.14159265f
#define DEG(x) ((x) * 0.0174532925f)

/* Physical sensor axes (x left, y back, z up) from a NED body vector. */
void body_to_sensor(rfw_vec3 b, float s[3]);
/* An IMU sample at rest with the given attitude and body rates (deg/s). */
void imu_at(rfw_imu_sample *imu, float roll, float pitch, float p_dps, float q_dps,
            float r_dps);
void enc_position(uint8_t b[16], float x, float y, float z, float yaw);
void enc_setpoint(uint8_t b[19], float x, float y, float z, float yaw, uint16_t thrust,
                  uint8_t flags);
/* Sends a packet, returns the status; reply goes into r / *rl. */
int send(rfw_vehicle *v, uint64_t now_us, uint8_t port, uint8_t ch, const uint8_t *p,
         size_t len, uint8_t *r, size_t *rl);
void send_position(rfw_vehicle *v, uint64_t now_us, float x, float y, float z, float yaw);
void send_setpoint(rfw_vehicle *v, uint64_t now_us, float x, float y, float z, float yaw,
                   uint16_t thrust, uint8_t flags);
/* Default config, position at the origin, hover setpoint there, base thrust. */
void fly_setup(rfw_vehicle *v, const rfw_config *cfg, uint16_t thrust);

#endif
