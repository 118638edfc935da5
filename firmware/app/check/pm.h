/* stand-in, see README */
#pragma once
float pmGetBatteryVoltage(void);
