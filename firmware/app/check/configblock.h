/* Stand-in for crazyflie-firmware's configblock.h (see README): the one function the shim uses. */
#ifndef RFW_CHECK_CONFIGBLOCK_H
#define RFW_CHECK_CONFIGBLOCK_H
#include <stdint.h>
uint64_t configblockGetRadioAddress(void);
#endif
