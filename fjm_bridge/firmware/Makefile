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

.PHONY: all bins test clean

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
