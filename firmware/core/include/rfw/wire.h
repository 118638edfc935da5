/*
 * rfw/wire.h - little-endian field access for CRTP payloads.
 *
 * Payloads are packed and little-endian (docs/protocol.md). These helpers
 * assemble values byte by byte so they work on any host endianness and
 * never perform unaligned loads.
 */
#ifndef RFW_WIRE_H
#define RFW_WIRE_H

#include "rfw/types.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Reads a little-endian u16 at p. */
uint16_t rfw_get_u16(const uint8_t *p);
/* Reads a little-endian IEEE-754 binary32 at p. */
float rfw_get_f32(const uint8_t *p);
/* Writes v little-endian at p (2 bytes). */
void rfw_put_u16(uint8_t *p, uint16_t v);
/* Writes v little-endian at p (4 bytes). */
void rfw_put_f32(uint8_t *p, float v);
/* Nonzero when v is neither NaN nor infinite. Works under -ffast-math too,
 * because it inspects the exponent bits rather than comparing floats. */
int rfw_is_finite(float v);

#ifdef __cplusplus
}
#endif
#endif
