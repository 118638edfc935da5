/* stand-in, see README */
#pragma once
#include <stdint.h>
#define CRTP_MAX_DATA_SIZE 30
typedef struct {
    uint8_t size;
    union {
        struct {
            union {
                uint8_t header;
                struct {
                    uint8_t channel : 2;
                    uint8_t link : 2;
                    uint8_t port : 4;
                };
            };
            uint8_t data[CRTP_MAX_DATA_SIZE];
        };
        uint8_t raw[CRTP_MAX_DATA_SIZE + 1];
    };
} CRTPPacket;
typedef void (*CrtpCallback)(CRTPPacket *);
void crtpRegisterPortCB(int port, CrtpCallback cb);
int crtpSendPacket(CRTPPacket *p);
