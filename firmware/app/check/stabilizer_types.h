/* stand-in, see README */
#pragma once
#include <stdint.h>
typedef uint32_t stabilizerStep_t;
#define RATE_MAIN_LOOP 1000
#define RATE_500_HZ 500
#define RATE_DO_EXECUTE(RATE_HZ, TICK) ((TICK % (RATE_MAIN_LOOP / RATE_HZ)) == 0)
typedef struct { float x, y, z; } Axis3f;
typedef struct { Axis3f acc; Axis3f gyro; Axis3f mag; float baro_pressure; uint64_t interruptTimestamp; } sensorData_t;
typedef struct { int opaque; } state_t;
typedef struct { int opaque; } setpoint_t;
typedef enum { controlModeLegacy = 0, controlModeForceTorque, controlModeForce } control_mode_t;
typedef struct {
    union {
        struct { int16_t roll; int16_t pitch; int16_t yaw; float thrust; };
        float normalizedForces[4];
    };
    control_mode_t controlMode;
} control_t;
