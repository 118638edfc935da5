/*
 * rfw/rfw.h - umbrella header of the on-board core ("research firmware").
 * A simulator compiles every file of core/src and includes only this file.
 */
#ifndef RFW_RFW_H
#define RFW_RFW_H

#include "rfw/types.h"
#include "rfw/wire.h"
#include "rfw/pid.h"
#include "rfw/sensing.h"
#include "rfw/mixer.h"
#include "rfw/sgsf.h"
#include "rfw/localization.h"
#include "rfw/vehicle.h"

#endif
