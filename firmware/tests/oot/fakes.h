/* The fakes' state that the oot tests drive and read (fakes.c). */
#ifndef RFW_OOT_FAKES_H
#define RFW_OOT_FAKES_H

#include <stdint.h>

#include "crtp.h"
#include "stabilizer_types.h"

extern uint32_t fake_tick;              /* xTaskGetTickCount, 1 ms per tick */
extern int fake_app_main_started;       /* set by the test just before appMain */
/* commanderSetSetpoint: the commander's latest setpoint as the supervisor
 * reads it, and what the keep-alive looked like. */
extern setpoint_t fake_commander_setpoint;
extern int fake_drop_keepalive;         /* 1: commanderSetSetpoint ignores its calls */
extern uint32_t fake_keepalive_count;
extern uint32_t fake_keepalive_last_tick;
extern uint32_t fake_keepalive_max_gap_ticks;
extern int fake_keepalive_priority;

int fake_port_registered(uint8_t port);
/* Runs the callback the app registered for p's port (the CRTP rx task). */
void fake_deliver(CRTPPacket *p);
extern int fake_tx_free;                /* crtpGetFreeTxQueuePackets; 200 = empty */
extern uint32_t fake_computation_sent;  /* port 11 ch 1 and 3 packets sent */
extern int fake_range_deck;             /* 1: a ranging log variable, 1.5 m */

#endif
