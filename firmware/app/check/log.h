/* stand-in, see README */
#pragma once
#include <stdbool.h>
#include <stdint.h>
typedef struct { uint16_t id; uint8_t type; } logVarId_t;
logVarId_t logGetVarId(const char *group, const char *name);
bool logVarIdIsValid(logVarId_t id);
float logGetFloat(logVarId_t id);
