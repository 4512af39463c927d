# fjm firmware host build: C unit tests, device emulator, codec tool.
# `make` (default) builds everything into build/ and runs the C unit tests.
# The MCU sources (src/, include/) are strict portable C99; host/ uses POSIX.
CC      ?= gcc
BUILD   := build
FWFLAGS := -std=c99 -pedantic -Wall -Wextra -Wshadow -Wconversion -Wsign-conversion -Wcast-qual -Werror -O2 -Iinclude
HOSTFLAGS := -std=c99 -Wall -Wextra -Werror -O2 -Iinclude
FW_SRC  := src/fjm_proto.c src/fjm_fw.c
FW_OBJ  := $(FW_SRC:src/%.c=$(BUILD)/%.o)
HEADERS := include/fjm_proto.h include/fjm_fw.h

.PHONY: all bins test clean target

all: test

bins: $(BUILD)/test_fw $(BUILD)/fjm_emulator $(BUILD)/fjm_codec

test: bins
	$(BUILD)/test_fw vectors/frames.txt

$(BUILD)/%.o: src/%.c $(HEADERS) | $(BUILD)
	$(CC) $(FWFLAGS) -c $< -o $@

$(BUILD)/test_fw: tests/test_fw.c $(FW_OBJ) $(HEADERS)
	$(CC) $(HOSTFLAGS) $< $(FW_OBJ) -o $@

$(BUILD)/fjm_emulator: host/emulator.c $(FW_OBJ) $(HEADERS)
	$(CC) $(HOSTFLAGS) $< $(FW_OBJ) -o $@

$(BUILD)/fjm_codec: host/codec_tool.c $(BUILD)/fjm_proto.o $(HEADERS)
	$(CC) $(HOSTFLAGS) $< $(BUILD)/fjm_proto.o -o $@

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)

# ---- target builds (needs gcc-arm-none-eabi and libnewlib-arm-none-eabi; `make` above does not)
# fjm_f411:     the rig's firmware for the STM32F411 (Nucleo-F411RE): .elf/.bin/.hex to flash
# fjm_rig_qemu: the same fw/proto sources for QEMU's netduinoplus2 (STM32F405) with the virtual rig
ARM_PREFIX ?= arm-none-eabi-
ARM_CC  := $(ARM_PREFIX)gcc
TBUILD  := $(BUILD)/target
MCUFLAGS := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16
TFLAGS  := $(FWFLAGS) $(MCUFLAGS) -ffunction-sections -fdata-sections -Iboard -Iboard/virtual_rig
TLDFLAGS := $(MCUFLAGS) -nostartfiles --specs=nano.specs -Wl,--gc-sections -Llinker
F411_SRC := $(FW_SRC) startup/startup_stm32f4.c board/nucleo_f411re/board.c
QEMU_SRC := $(FW_SRC) startup/startup_stm32f4.c board/netduinoplus2_rig/board.c board/virtual_rig/rig_plant.c
THEADERS := $(HEADERS) board/stm32f4_regs.h board/virtual_rig/rig_plant.h

target: $(TBUILD)/fjm_f411.elf $(TBUILD)/fjm_f411.bin $(TBUILD)/fjm_f411.hex $(TBUILD)/fjm_rig_qemu.elf \
        $(BUILD)/rig_plant_tool
	$(ARM_PREFIX)size $(TBUILD)/fjm_f411.elf $(TBUILD)/fjm_rig_qemu.elf

$(TBUILD)/f411/%.o: %.c $(THEADERS)
	@command -v $(ARM_CC) >/dev/null || { echo "$(ARM_CC) not found: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi"; exit 1; }
	@mkdir -p $(dir $@)
	$(ARM_CC) $(TFLAGS) -DFJM_NUM_IRQ=86 -c $< -o $@

$(TBUILD)/qemu/%.o: %.c $(THEADERS)
	@command -v $(ARM_CC) >/dev/null || { echo "$(ARM_CC) not found: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi"; exit 1; }
	@mkdir -p $(dir $@)
	$(ARM_CC) $(TFLAGS) -DFJM_NUM_IRQ=82 -c $< -o $@

$(TBUILD)/fjm_f411.elf: $(F411_SRC:%.c=$(TBUILD)/f411/%.o) linker/stm32f411re.ld linker/sections.ld
	$(ARM_CC) $(TLDFLAGS) -T stm32f411re.ld -Wl,-Map=$(@:.elf=.map) $(filter %.o,$^) -o $@

$(TBUILD)/fjm_rig_qemu.elf: $(QEMU_SRC:%.c=$(TBUILD)/qemu/%.o) linker/stm32f405rg.ld linker/sections.ld
	$(ARM_CC) $(TLDFLAGS) -T stm32f405rg.ld -Wl,-Map=$(@:.elf=.map) $(filter %.o,$^) -lm -o $@

%.bin: %.elf
	$(ARM_PREFIX)objcopy -O binary $< $@

%.hex: %.elf
	$(ARM_PREFIX)objcopy -O ihex $< $@

# the virtual rig's plant on this host, for the test that compares it with fjm_sim's
$(BUILD)/rig_plant_tool: board/virtual_rig/rig_plant_tool.c board/virtual_rig/rig_plant.c board/virtual_rig/rig_plant.h | $(BUILD)
	$(CC) $(FWFLAGS) -Iboard/virtual_rig board/virtual_rig/rig_plant_tool.c board/virtual_rig/rig_plant.c -lm -o $@
