# Build the gimbal sketch with avr-gcc directly (Debian: gcc-avr avr-libc
# arduino-core-avr) and the simavr harness (simavr libsimavr-dev libelf-dev
# pkg-config).  Everything goes to $(BUILD), which git ignores.
#
#   make              firmware (.elf, .hex) and harness
#   make sim          run the sketch under simavr; the port is $(LINK)
#   make flash        upload to a real Uno on $(PORT) with avrdude
#   make size         flash and RAM use

BUILD ?= build
ARDUINO_AVR ?= /usr/share/arduino/hardware/arduino/avr
PORT ?= /dev/ttyACM0
LINK ?= $(BUILD)/ttyGIMBAL
SPEED ?= 1

CORE_DIR := $(ARDUINO_AVR)/cores/arduino
VARIANT_DIR := $(ARDUINO_AVR)/variants/standard

MCU_FLAGS := -mmcu=atmega328p -DF_CPU=16000000L -DARDUINO=10819 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR
# gcc-avr 5.4's float.h lacks DECIMAL_DIG for C++, which the core's WString.cpp needs.
COMMON_FLAGS := $(MCU_FLAGS) -Os -ffunction-sections -fdata-sections -Wall \
	-DDECIMAL_DIG=__DECIMAL_DIG__ -I$(CORE_DIR) -I$(VARIANT_DIR)
CFLAGS_AVR := $(COMMON_FLAGS) -std=gnu11
CXXFLAGS_AVR := $(COMMON_FLAGS) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -fpermissive
LDFLAGS_AVR := -mmcu=atmega328p -Os -Wl,--gc-sections

CORE_C := $(wildcard $(CORE_DIR)/*.c)
CORE_CXX := $(wildcard $(CORE_DIR)/*.cpp)
CORE_S := $(wildcard $(CORE_DIR)/*.S)
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(BUILD)/core/%.o,$(CORE_C) $(CORE_CXX) $(CORE_S))

SKETCH := gimbal/gimbal.ino
HARNESS_SRC := harness/simavr_pty.c

.PHONY: all firmware harness sim flash size clean

all: firmware harness

firmware: $(BUILD)/gimbal.elf $(BUILD)/gimbal.hex

harness: $(BUILD)/simavr_pty

$(BUILD)/core/%.c.o: $(CORE_DIR)/%.c
	@mkdir -p $(@D)
	avr-gcc $(CFLAGS_AVR) -c $< -o $@

$(BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp
	@mkdir -p $(@D)
	avr-g++ $(CXXFLAGS_AVR) -c $< -o $@

$(BUILD)/core/%.S.o: $(CORE_DIR)/%.S
	@mkdir -p $(@D)
	avr-gcc $(MCU_FLAGS) -x assembler-with-cpp -I$(CORE_DIR) -I$(VARIANT_DIR) -c $< -o $@

$(BUILD)/core.a: $(CORE_OBJ)
	rm -f $@
	avr-gcc-ar rcs $@ $^

# The sketch is plain C++ once Arduino.h is included (what the IDE prepends).
$(BUILD)/gimbal.o: $(SKETCH)
	@mkdir -p $(@D)
	avr-g++ $(CXXFLAGS_AVR) -Wextra -x c++ -include Arduino.h -c $< -o $@

$(BUILD)/gimbal.elf: $(BUILD)/gimbal.o $(BUILD)/core.a
	avr-gcc $(LDFLAGS_AVR) -o $@ $^ -lm

$(BUILD)/gimbal.hex: $(BUILD)/gimbal.elf
	avr-objcopy -O ihex -R .eeprom $< $@

$(BUILD)/simavr_pty: $(HARNESS_SRC)
	@mkdir -p $(@D)
	cc -O2 -Wall -Wextra -o $@ $< $$(pkg-config --cflags simavr simavrparts) \
		$$(pkg-config --libs simavr) -lelf -lutil

size: $(BUILD)/gimbal.elf
	avr-size -C --mcu=atmega328p $<

sim: $(BUILD)/gimbal.elf $(BUILD)/simavr_pty
	$(BUILD)/simavr_pty --link $(LINK) --speed $(SPEED) $(BUILD)/gimbal.elf

flash: $(BUILD)/gimbal.hex
	avrdude -p atmega328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
