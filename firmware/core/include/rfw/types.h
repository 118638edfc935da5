/*
 * rfw/types.h - status codes, enumerations and small value types shared by
 * every module of the on-board core.
 *
 * Invariants of the whole core (see docs/firmware.md):
 *  - C99, float only, no heap, no RTOS/HAL calls, no global mutable state.
 *  - Every function takes its state by pointer; time is always an argument.
 *  - Frames are the thesis's NED: x forward/north, y right/east, z down.
 */
#ifndef RFW_TYPES_H
#define RFW_TYPES_H

#include <stdint.h>
#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Status codes are C errno numbers, as on the wire (docs/protocol.md).
 * They are spelled out here so the core does not depend on <errno.h>,
 * whose values differ between newlib and glibc for some codes. */
#define RFW_OK 0
#define RFW_ENOENT 2
#define RFW_E2BIG 7
#define RFW_ENOEXEC 8
#define RFW_EINVAL 22
#define RFW_ERANGE 34

/* CRTP ports owned by the thesis extensions. */
#define RFW_PORT_CONTROLLER 10
#define RFW_PORT_COMPUTATION 11
#define RFW_PORT_COMMANDER 12

/* Largest CRTP payload. */
#define RFW_MAX_PAYLOAD 30

/* Controller type, as on the wire (port 10 channel 0). */
typedef enum {
    RFW_CTRL_BYPASS = 0,
    RFW_CTRL_PID = 1,
    RFW_CTRL_SGSF = 2
} rfw_controller_type;

/* Installed computation, as on the wire (port 11 channel 0). */
typedef enum {
    RFW_COMP_NONE = 0,
    RFW_COMP_LOCALIZATION = 1
} rfw_computation_type;

/* Thrust compensation for battery sag (thesis 5.3.1). */
typedef enum {
    RFW_THRUST_COMP_NONE = 0,
    RFW_THRUST_COMP_SCALE = 1, /* thesis eq. 5.2, applied to u_T */
    RFW_THRUST_COMP_STOCK = 2  /* stock firmware remapping, per motor */
} rfw_thrust_comp;

typedef struct {
    float x, y, z;
} rfw_vec3;

/* Unit quaternion, scalar first, rotating body vectors into the NED frame. */
typedef struct {
    float w, x, y, z;
} rfw_quat;

#ifdef __cplusplus
}
#endif
#endif
