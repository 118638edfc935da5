/*
 * rfw/sensing.h - sensing subsystem (thesis 5.2, appendix A fixes 1-3).
 *
 * The MPU-9250 on the Crazyflie 2.0 has x to the left and z up (so y points
 * backwards). The body frame is aerospace NED: x forward, y right, z down.
 * The correct conversion (appendix A, inconsistency 1) is
 *     x_b = -y_s,  y_b = -x_s,  z_b = -z_s
 * for both the gyroscope and the accelerometer. The Mahony filter is fed
 * the gravity vector g = -a (inconsistency 2), and pitch is extracted as
 * asin(-2(q1 q3 - q0 q2)) (inconsistency 3).
 */
#ifndef RFW_SENSING_H
#define RFW_SENSING_H

#include "rfw/types.h"

#ifdef __cplusplus
extern "C" {
#endif

/* One IMU sample as the chip reports it (sensor frame), plus the battery. */
typedef struct {
    float gyro_dps[3]; /* sensor-frame angular rate, deg/s */
    float acc_g[3];    /* sensor-frame specific force, g (reads +1 on z_s when level) */
    float vbat_v;      /* battery voltage, V (<= 0: unknown, no compensation) */
} rfw_imu_sample;

/* Mahony complementary filter (thesis eq. 5.1). */
typedef struct {
    float kp;           /* proportional gain on the gravity error, 1/s */
    float ki;           /* integral gain, 1/s^2 */
    rfw_quat q;         /* body -> NED */
    rfw_vec3 integ;     /* integral of the error, rad/s after ki */
    rfw_vec3 corr_lp;   /* the proportional correction, low-passed (RFW_MAHONY_CORR_TAU_S):
                         * at rest it is what cancels the gyro bias */
} rfw_mahony;

#define RFW_MAHONY_CORR_TAU_S 2.0f

/* Euler angles (rad), aerospace ZYX sequence. */
typedef struct {
    float roll, pitch, yaw;
} rfw_euler;

/* Sensor frame -> NED body frame (appendix A, correct conversion). */
rfw_vec3 rfw_sensor_to_body(const float s[3]);
/* The stock 2016.09 conversion (x_b=-y_s, y_b=x_s, z_b=z_s), kept only so
 * the tests can show what inconsistency 1 was. Not used by the core. */
rfw_vec3 rfw_sensor_to_body_stock(const float s[3]);

/* Resets the filter to level attitude with the given gains. */
void rfw_mahony_init(rfw_mahony *m, float kp, float ki);
/* One update. gyro_rad_s: body rates p,q,r (rad/s). gravity: measured
 * gravity direction in the body frame (any length), i.e. the negated
 * accelerometer. Zero skips the correction: the gyro alone propagates,
 * less the gyro bias the filter holds (the integral, and the proportional
 * correction's low-passed part as it was when the correction stopped).
 * dt_s > 0. */
void rfw_mahony_update(rfw_mahony *m, rfw_vec3 gyro_rad_s, rfw_vec3 gravity, float dt_s);
/* Gravity direction predicted by q, in the body frame: R(q)^T [0 0 1]. */
rfw_vec3 rfw_quat_gravity(rfw_quat q);

/* Quaternion (body -> NED) to ZYX Euler angles with the correct pitch sign. */
rfw_euler rfw_quat_to_euler(rfw_quat q);
/* ZYX Euler angles to quaternion (used by tests and the simulator). */
rfw_quat rfw_euler_to_quat(float roll, float pitch, float yaw);
/* Stock 2016.09 pitch, asin(2(q1 q3 - q0 q2)): tests only. */
float rfw_quat_pitch_stock(rfw_quat q);

/* Wraps an angle in radians to [-pi, pi). */
float rfw_wrap_pi(float a);

#ifdef __cplusplus
}
#endif
#endif
