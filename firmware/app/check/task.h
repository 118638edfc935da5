/* stand-in, see README */
#pragma once
#include "FreeRTOS.h"
TickType_t xTaskGetTickCount(void);
void vTaskDelayUntil(TickType_t *prev_wake, TickType_t increment);
