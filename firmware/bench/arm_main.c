/* Link probe for `make arm`: calls every entry point so that --gc-sections
 * keeps the whole core and the libm functions it needs. Never run. */
#include "rfw/rfw.h"

static rfw_vehicle v;

int main(void)
{
    rfw_config c;
    rfw_imu_sample s = {{0.0f, 0.0f, 0.0f}, {0.0f, 0.0f, 1.0f}, 3.7f};
    rfw_motor_out m;
    rfw_mixer_in u;
    rfw_log log;
    uint8_t r[RFW_MAX_PAYLOAD] = {0};
    size_t n;
    rfw_config_default(&c);
    rfw_init(&v, &c);
    rfw_handle_packet(&v, 0, 12, 0, r, 16, r, &n);
    rfw_step_500hz(&v, 0, &s, &m);
    rfw_computation_step(&v, 0, r, &n);
    rfw_get_mixer_input(&v, &u);
    rfw_get_log(&v, &log);
    return (int)m.m[0] + (int)log.motors[1];
}
