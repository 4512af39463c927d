/* STM32F411RE (Nucleo-F411RE): 512 KiB flash, 128 KiB SRAM (RM0383 section 2.3, table 3 of the datasheet). */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 512K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
}
INCLUDE sections.ld
