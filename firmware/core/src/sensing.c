#include "rfw/sensing.h"

#include <math.h>

#define RFW_PI 3.14159265358979f

rfw_vec3 rfw_sensor_to_body(const float s[3])
{
    rfw_vec3 b;
    b.x = -s[1];
    b.y = -s[0];
    b.z = -s[2];
    return b;
}

rfw_vec3 rfw_sensor_to_body_stock(const float s[3])
{
    rfw_vec3 b;
    b.x = -s[1];
    b.y = s[0];
    b.z = s[2];
    return b;
}

void rfw_mahony_init(rfw_mahony *m, float kp, float ki)
{
    m->kp = kp;
    m->ki = ki;
    m->q.w = 1.0f;
    m->q.x = 0.0f;
    m->q.y = 0.0f;
    m->q.z = 0.0f;
    m->integ.x = 0.0f;
    m->integ.y = 0.0f;
    m->integ.z = 0.0f;
    m->corr_lp.x = 0.0f;
    m->corr_lp.y = 0.0f;
    m->corr_lp.z = 0.0f;
}

rfw_vec3 rfw_quat_gravity(rfw_quat q)
{
    rfw_vec3 g;
    g.x = 2.0f * (q.x * q.z - q.w * q.y);
    g.y = 2.0f * (q.w * q.x + q.y * q.z);
    g.z = q.w * q.w - q.x * q.x - q.y * q.y + q.z * q.z;
    return g;
}

void rfw_mahony_update(rfw_mahony *m, rfw_vec3 w, rfw_vec3 g, float dt_s)
{
    float n = g.x * g.x + g.y * g.y + g.z * g.z;
    rfw_quat q = m->q;
    rfw_quat d;
    float inv;

    if (n > 1e-12f) {
        rfw_vec3 gh = rfw_quat_gravity(q);
        rfw_vec3 e;
        inv = 1.0f / sqrtf(n);
        g.x *= inv;
        g.y *= inv;
        g.z *= inv;
        /* e = g_measured x g_estimated (eq. 5.1a) */
        e.x = g.y * gh.z - g.z * gh.y;
        e.y = g.z * gh.x - g.x * gh.z;
        e.z = g.x * gh.y - g.y * gh.x;
        if (m->ki > 0.0f) {
            m->integ.x += m->ki * e.x * dt_s;
            m->integ.y += m->ki * e.y * dt_s;
            m->integ.z += m->ki * e.z * dt_s;
        }
        w.x += m->kp * e.x;
        w.y += m->kp * e.y;
        w.z += m->kp * e.z;
        {
            const float a = dt_s / RFW_MAHONY_CORR_TAU_S;
            m->corr_lp.x += a * (m->kp * e.x - m->corr_lp.x);
            m->corr_lp.y += a * (m->kp * e.y - m->corr_lp.y);
            m->corr_lp.z += a * (m->kp * e.z - m->corr_lp.z);
        }
    } else {
        /* No correction: what the proportional term cancelled on average
         * (the gyro bias the integral has not learnt yet) is still there. */
        w.x += m->corr_lp.x;
        w.y += m->corr_lp.y;
        w.z += m->corr_lp.z;
    }
    /* The integral is the gyro bias learnt so far: it applies with or
     * without a correction on this step. */
    w.x += m->integ.x;
    w.y += m->integ.y;
    w.z += m->integ.z;

    /* q_dot = 1/2 q (x) p(omega + delta), eq. 5.1c, forward Euler */
    d.w = 0.5f * (-q.x * w.x - q.y * w.y - q.z * w.z);
    d.x = 0.5f * (q.w * w.x + q.y * w.z - q.z * w.y);
    d.y = 0.5f * (q.w * w.y - q.x * w.z + q.z * w.x);
    d.z = 0.5f * (q.w * w.z + q.x * w.y - q.y * w.x);
    q.w += d.w * dt_s;
    q.x += d.x * dt_s;
    q.y += d.y * dt_s;
    q.z += d.z * dt_s;
    n = q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z;
    if (n > 1e-12f) {
        inv = 1.0f / sqrtf(n);
        q.w *= inv;
        q.x *= inv;
        q.y *= inv;
        q.z *= inv;
        m->q = q;
    } else {
        rfw_mahony_init(m, m->kp, m->ki);
    }
}

static float clamp1(float v)
{
    return v > 1.0f ? 1.0f : (v < -1.0f ? -1.0f : v);
}

rfw_euler rfw_quat_to_euler(rfw_quat q)
{
    rfw_euler e;
    e.roll = atan2f(2.0f * (q.w * q.x + q.y * q.z),
                    q.w * q.w - q.x * q.x - q.y * q.y + q.z * q.z);
    e.pitch = asinf(clamp1(-2.0f * (q.x * q.z - q.w * q.y)));
    e.yaw = atan2f(2.0f * (q.w * q.z + q.x * q.y),
                   q.w * q.w + q.x * q.x - q.y * q.y - q.z * q.z);
    return e;
}

float rfw_quat_pitch_stock(rfw_quat q)
{
    return asinf(clamp1(2.0f * (q.x * q.z - q.w * q.y)));
}

rfw_quat rfw_euler_to_quat(float roll, float pitch, float yaw)
{
    float cr = cosf(0.5f * roll), sr = sinf(0.5f * roll);
    float cp = cosf(0.5f * pitch), sp = sinf(0.5f * pitch);
    float cy = cosf(0.5f * yaw), sy = sinf(0.5f * yaw);
    rfw_quat q;
    q.w = cr * cp * cy + sr * sp * sy;
    q.x = sr * cp * cy - cr * sp * sy;
    q.y = cr * sp * cy + sr * cp * sy;
    q.z = cr * cp * sy - sr * sp * cy;
    return q;
}

float rfw_wrap_pi(float a)
{
    if (!(a == a)) {
        return 0.0f;
    }
    if (a > 64.0f || a < -64.0f) {
        /* keeps the loops below bounded for large finite inputs */
        a = fmodf(a, 2.0f * RFW_PI);
        if (!(a == a)) {
            return 0.0f;
        }
    }
    while (a >= RFW_PI) {
        a -= 2.0f * RFW_PI;
    }
    while (a < -RFW_PI) {
        a += 2.0f * RFW_PI;
    }
    return a;
}
