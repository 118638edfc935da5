#include "rfw/wire.h"

#include <string.h>

uint16_t rfw_get_u16(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

float rfw_get_f32(const uint8_t *p)
{
    uint32_t u = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
                 ((uint32_t)p[3] << 24);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

void rfw_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

void rfw_put_f32(uint8_t *p, float v)
{
    uint32_t u;
    memcpy(&u, &v, sizeof u);
    p[0] = (uint8_t)(u & 0xFFu);
    p[1] = (uint8_t)((u >> 8) & 0xFFu);
    p[2] = (uint8_t)((u >> 16) & 0xFFu);
    p[3] = (uint8_t)(u >> 24);
}

int rfw_is_finite(float v)
{
    uint32_t u;
    memcpy(&u, &v, sizeof u);
    return (u & 0x7F800000u) != 0x7F800000u;
}

/* 2^e for RFW_SCALE_EXP_MIN <= e <= 24, built from its bits (exact). */
static float pow2f(int e)
{
    uint32_t u = (uint32_t)(127 + e) << 23;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

int rfw_encoding_valid(uint8_t enc, int8_t scale_exp)
{
    if (enc == RFW_ENC_F32 || enc == RFW_ENC_F16) {
        return scale_exp == 0;
    }
    return enc == RFW_ENC_I16 && scale_exp >= RFW_SCALE_EXP_MIN &&
           scale_exp <= RFW_SCALE_EXP_MAX;
}

/* binary32 -> binary16, round to nearest even; 0 when it overflows. */
static int f32_to_f16(float v, uint16_t *code)
{
    uint32_t u, a, sign, h, rem, half, m;
    int shift;
    memcpy(&u, &v, sizeof u);
    sign = (u >> 16) & 0x8000u;
    a = u & 0x7FFFFFFFu;
    if (a >= 0x477FF000u) {
        /* 65520 and up round to infinity (NaN and inf land here too) */
        return 0;
    }
    if (a >= 0x38800000u) {
        /* normal in binary16: rebias the exponent, round off 13 bits */
        h = (a >> 13) - (112u << 10);
        rem = a & 0x1FFFu;
        if (rem > 0x1000u || (rem == 0x1000u && (h & 1u))) {
            h++;
        }
    } else if (a <= 0x33000000u) {
        /* at most 2^-25: rounds to zero (2^-25 itself is a tie, to even 0) */
        h = 0;
    } else {
        /* subnormal in binary16: value / 2^-24, rounded */
        m = (a & 0x7FFFFFu) | 0x800000u;
        shift = 126 - (int)(a >> 23);
        h = m >> shift;
        rem = m & ((1u << shift) - 1u);
        half = 1u << (shift - 1);
        if (rem > half || (rem == half && (h & 1u))) {
            h++;
        }
    }
    *code = (uint16_t)(sign | h);
    return 1;
}

static float f16_to_f32(uint16_t h)
{
    uint32_t sign = ((uint32_t)h & 0x8000u) << 16;
    uint32_t e = ((uint32_t)h >> 10) & 0x1Fu;
    uint32_t m = (uint32_t)h & 0x3FFu;
    uint32_t u;
    float f;
    if (e == 0x1Fu) {
        u = sign | 0x7F800000u | (m << 13);
    } else if (e == 0) {
        f = (float)m * pow2f(-24);
        return sign ? -f : f;
    } else {
        u = sign | ((e + 112u) << 23) | (m << 13);
    }
    memcpy(&f, &u, sizeof f);
    return f;
}

int rfw_encode16(uint8_t enc, int8_t scale_exp, float v, uint16_t *code)
{
    float s, frac;
    int32_t i;
    if (!rfw_is_finite(v) || !rfw_encoding_valid(enc, scale_exp)) {
        return 0;
    }
    if (enc == RFW_ENC_F16) {
        return f32_to_f16(v, code);
    }
    if (enc != RFW_ENC_I16) {
        return 0;
    }
    s = v * pow2f(-(int)scale_exp);
    if (!(s > -32767.5f && s < 32767.5f)) {
        return 0;
    }
    /* truncate, then round the exact remainder half away from zero */
    i = (int32_t)s;
    frac = s - (float)i;
    if (frac >= 0.5f) {
        i++;
    } else if (frac <= -0.5f) {
        i--;
    }
    *code = (uint16_t)(int16_t)i;
    return 1;
}

int rfw_decode16(uint8_t enc, int8_t scale_exp, uint16_t code, float *v)
{
    float f;
    if (!rfw_encoding_valid(enc, scale_exp)) {
        return 0;
    }
    if (enc == RFW_ENC_F16) {
        f = f16_to_f32(code);
        if (!rfw_is_finite(f)) {
            return 0;
        }
        *v = f;
        return 1;
    }
    if (enc != RFW_ENC_I16) {
        return 0;
    }
    *v = (float)(int16_t)code * pow2f(scale_exp);
    return 1;
}
