/* STM32F405RG (QEMU's netduinoplus2): 1 MiB flash, 112 + 16 KiB contiguous SRAM1/SRAM2 (RM0090 section 2.3). */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}
INCLUDE sections.ld
