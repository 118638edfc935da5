#include "rfw/pid.h"

static float clampf(float v, float lim)
{
    if (v > lim) {
        return lim;
    }
    if (v < -lim) {
        return -lim;
    }
    return v;
}

void rfw_pid_init(rfw_pid *pid, const rfw_pid_gains *gains)
{
    pid->g = *gains;
    rfw_pid_reset(pid);
}

void rfw_pid_set_gains(rfw_pid *pid, const rfw_pid_gains *gains)
{
    pid->g = *gains;
    pid->integ = clampf(pid->integ, pid->g.i_limit);
}

void rfw_pid_reset(rfw_pid *pid)
{
    pid->integ = 0.0f;
    pid->prev_error = 0.0f;
    pid->has_prev = 0;
    pid->error = 0.0f;
    pid->p_term = 0.0f;
    pid->i_term = 0.0f;
    pid->d_term = 0.0f;
    pid->output = 0.0f;
}

float rfw_pid_update(rfw_pid *pid, float error, float dt_s)
{
    pid->integ = clampf(pid->integ + dt_s * error, pid->g.i_limit);
    pid->p_term = pid->g.kp * error;
    pid->i_term = pid->g.ki * pid->integ;
    pid->d_term = 0.0f;
    if (pid->has_prev && dt_s > 0.0f) {
        pid->d_term = pid->g.kd * (error - pid->prev_error) / dt_s;
    }
    pid->prev_error = error;
    pid->has_prev = 1;
    pid->error = error;
    pid->output = pid->p_term + pid->i_term + pid->d_term;
    return pid->output;
}

float rfw_pid_absorb(rfw_pid *pid, float delta)
{
    float before, after, applied;
    if (pid->g.ki == 0.0f) {
        return 0.0f;
    }
    before = pid->integ;
    after = clampf(before + delta / pid->g.ki, pid->g.i_limit);
    pid->integ = after;
    applied = pid->g.ki * (after - before);
    pid->i_term += applied;
    pid->output += applied;
    return applied;
}
