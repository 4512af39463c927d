"""Serial bridge to the STM32 (COBS + CRC-16 protocol), MCU firmware sources and device emulator."""
