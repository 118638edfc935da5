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
/* Port 11 state encodings (docs/protocol.md, "State encodings"): how a
 * computation's shared values go on the wire. F32 on channel 1; the two
 * 16-bit forms on channel 3. */
#define RFW_ENC_F32 0u
#define RFW_ENC_F16 1u /* IEEE binary16, rounded to nearest even */
#define RFW_ENC_I16 2u /* int16 x 2^scale_exp, rounded half away from zero */
#define RFW_SCALE_EXP_MIN (-24)
#define RFW_SCALE_EXP_MAX 8

/* Nonzero when (enc, scale_exp) is a valid pair: scale_exp is 0 except for
 * I16, where it lies in RFW_SCALE_EXP_MIN..RFW_SCALE_EXP_MAX. */
int rfw_encoding_valid(uint8_t enc, int8_t scale_exp);
/* v in a 16-bit encoding. Returns 0 (and leaves *code alone) when v is not
 * finite, the form cannot carry it (binary16 beyond +-65504 after rounding,
 * I16 beyond +-32767 steps) or enc is F32; else 1. */
int rfw_encode16(uint8_t enc, int8_t scale_exp, float v, uint16_t *code);
/* A 16-bit code as float (exact). Returns 0 for a non-finite binary16 code
 * or enc F32; else 1. */
int rfw_decode16(uint8_t enc, int8_t scale_exp, uint16_t code, float *v);

/* Nonzero when v is neither NaN nor infinite. Works under -ffast-math too,
 * because it inspects the exponent bits rather than comparing floats. */
int rfw_is_finite(float v);

#ifdef __cplusplus
}
#endif
#endif
