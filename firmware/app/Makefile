# Build: make -C firmware/app CRAZYFLIE_BASE=/path/to/crazyflie-firmware
# (see firmware/README.md). Not part of the host build.
CRAZYFLIE_BASE ?= ../../../crazyflie-firmware
OOT_CONFIG := $(CURDIR)/app-config
EXTRA_CFLAGS += -I$(CURDIR)/rfw_core/include
include $(CRAZYFLIE_BASE)/tools/make/oot.mk
