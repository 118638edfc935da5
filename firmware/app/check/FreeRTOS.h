/* stand-in, see README */
#pragma once
#include <stdint.h>
typedef uint32_t TickType_t;
typedef long BaseType_t;
#define configTICK_RATE_HZ 1000u
#define portMAX_DELAY ((TickType_t)0xffffffffu)
