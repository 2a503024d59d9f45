# The trigger box firmware (ATmega328P, avr-gcc + avr-libc) and its simavr test harness.
#
#   make                      BUILD/trigger_box.elf and .hex
#   make flash PORT=/dev/ttyACM0    write the .hex with avrdude through the Arduino bootloader
#   make sim                  BUILD/trigger_box_sim, the firmware in simavr on a pseudo-terminal
#                             (libsimavr-dev and a host C compiler)
#   make EDGE=falling         count falling edges (behind an inverting stage such as a 6N137)
#
# Debian: apt-get install gcc-avr avr-libc avrdude; for `make sim`: simavr libsimavr-dev and a C compiler.

MCU        ?= atmega328p
F_CPU      ?= 16000000UL
BAUD       ?= 115200
EDGE       ?= rising
HOLDOFF_US ?= 1000
BUILD      ?= build
PORT       ?= /dev/ttyACM0
PROGRAMMER ?= arduino

ifeq ($(EDGE),rising)
  FALLING := 0
else ifeq ($(EDGE),falling)
  FALLING := 1
else
  $(error EDGE must be rising or falling, not '$(EDGE)')
endif

AVR_CC     ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DBAUD=$(BAUD) -DSYNC_FALLING_EDGE=$(FALLING) \
              -DHOLDOFF_US=$(HOLDOFF_US)UL -std=gnu11 -Os -Wall -Wextra -Werror

HOST_CC    ?= cc
SIMAVR_CFLAGS := $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
SIMAVR_LIBS   := $(shell pkg-config --libs simavr 2>/dev/null || echo -lsimavr)

.PHONY: all sim flash clean
all: $(BUILD)/trigger_box.hex

$(BUILD):
	mkdir -p $@

$(BUILD)/trigger_box.elf: trigger_box.c Makefile | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -o $@ $<

$(BUILD)/trigger_box.hex: $(BUILD)/trigger_box.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

sim: $(BUILD)/trigger_box_sim $(BUILD)/trigger_box.elf

$(BUILD)/trigger_box_sim: sim/trigger_box_sim.c Makefile | $(BUILD)
	$(HOST_CC) -std=gnu11 -O2 -Wall -Wextra -Werror $(SIMAVR_CFLAGS) -o $@ $< $(SIMAVR_LIBS)

flash: $(BUILD)/trigger_box.hex
	avrdude -p $(MCU) -c $(PROGRAMMER) -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
