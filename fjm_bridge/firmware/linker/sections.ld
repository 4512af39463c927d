/* Sections of the fjm STM32F4 images; included by the chip's script, which defines FLASH and RAM. */
ENTRY(Reset_Handler)
_estack = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 0x1000;   /* 4 KiB reserved for the stack: the link fails if RAM cannot hold it */

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
    .text : {
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH
    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > FLASH
    _sidata = LOADADDR(.data);
    .data : {
        . = ALIGN(4);
        _sdata = .;
        *(.data*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH
    .bss (NOLOAD) : {
        . = ALIGN(4);
        _sbss = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM
    /* left alone by Reset_Handler: what a loader put there before the first instruction survives */
    .noinit (NOLOAD) : { . = ALIGN(4); *(.noinit*) } > RAM
    ._stack_check (NOLOAD) : { . = ALIGN(8); . = . + _min_stack; } > RAM
}
