# magrehab firmware: the AVR build (ATmega2560), the host library the simulator loads, the C tests and the
# simavr harness. docs/firmware.md says what each target is for.
#   make -C firmware            build/magrehab.hex (+ .elf)
#   make -C firmware host       build/host/libmagrehab_fw.so
#   make -C firmware test       host unit tests against test_vectors.txt
#   make -C firmware sim        build/fw_sim (needs libsimavr-dev)
#   make -C firmware size       flash / RAM use

MCU ?= atmega2560
F_CPU ?= 16000000UL
BUILD ?= build
AVR_CC ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
AVR_SIZE ?= avr-size
CC ?= cc
AVR_OPT ?= -O2
DEFS ?=

CORE_SRC := core/fw_core.c core/fw_proto.c
AVR_SRC := $(CORE_SRC) avr/main.c avr/uart.c avr/io.c avr/laser.c
HDRS := config.h core/fw_core.h core/fw_proto.h avr/board.h
WARN := -Wall -Wextra -Werror
AVR_CFLAGS := -std=gnu99 -mmcu=$(MCU) -DF_CPU=$(F_CPU) $(AVR_OPT) $(WARN) -ffunction-sections -fdata-sections $(DEFS)
HOST_CFLAGS := -std=c99 -O2 $(WARN) -Wpedantic $(DEFS)

.PHONY: all host test sim size clean

all: $(BUILD)/magrehab.hex

$(BUILD)/magrehab.elf: $(AVR_SRC) $(HDRS)
	@mkdir -p $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -Wl,--gc-sections -o $@ $(AVR_SRC)

$(BUILD)/magrehab.hex: $(BUILD)/magrehab.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@
	@$(AVR_SIZE) --format=avr --mcu=$(MCU) $< | grep -E 'Program|Data'

size: $(BUILD)/magrehab.elf
	$(AVR_SIZE) --format=avr --mcu=$(MCU) $<

host: $(BUILD)/host/libmagrehab_fw.so

$(BUILD)/host/libmagrehab_fw.so: $(CORE_SRC) host/fw_host.c host/sim_world.c $(HDRS)
	@mkdir -p $(BUILD)/host
	$(CC) $(HOST_CFLAGS) -ffp-contract=off -fno-builtin-pow -fPIC -shared -o $@ $(CORE_SRC) host/fw_host.c host/sim_world.c -lm

$(BUILD)/host/test_core: $(CORE_SRC) tests/test_core.c $(HDRS)
	@mkdir -p $(BUILD)/host
	$(CC) -std=c99 -O1 $(WARN) $(DEFS) -o $@ $(CORE_SRC) tests/test_core.c -lm

test: $(BUILD)/host/test_core
	$(BUILD)/host/test_core test_vectors.txt

sim: $(BUILD)/fw_sim

$(BUILD)/fw_sim: sim/fw_sim.c
	@mkdir -p $(BUILD)
	$(CC) -std=gnu99 -O2 -Wall -Wextra -I/usr/include/simavr -o $@ sim/fw_sim.c -lsimavr -lutil -lm

clean:
	rm -rf $(BUILD)
