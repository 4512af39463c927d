/*
 * Reset handler and vector table of the STM32F4 boards (Cortex-M4F), in C.
 *
 * The table holds the initial stack pointer, the 15 system exceptions and FJM_NUM_IRQ device
 * interrupts (86 on the F411, RM0383 table 37; 82 on the F405, RM0090 table 61; set by the
 * Makefile). Every handler is a weak alias of Default_Handler: a board defines the ones it uses
 * (SysTick_Handler, TIM4_IRQHandler, USART2_IRQHandler) with these names.
 */
#include <stdint.h>

#include "stm32f4_regs.h"

#ifndef FJM_NUM_IRQ
#error "FJM_NUM_IRQ: the number of device interrupts of the chip"
#endif

/* from the linker script */
extern uint32_t _estack, _sidata, _sdata, _edata, _sbss, _ebss;

int main(void);
void Reset_Handler(void);
void Default_Handler(void);

#define FJM_WEAK __attribute__((weak, alias("Default_Handler")))
void NMI_Handler(void) FJM_WEAK;
void HardFault_Handler(void) FJM_WEAK;
void MemManage_Handler(void) FJM_WEAK;
void BusFault_Handler(void) FJM_WEAK;
void UsageFault_Handler(void) FJM_WEAK;
void SVC_Handler(void) FJM_WEAK;
void DebugMon_Handler(void) FJM_WEAK;
void PendSV_Handler(void) FJM_WEAK;
void SysTick_Handler(void) FJM_WEAK;
void TIM4_IRQHandler(void) FJM_WEAK;
void USART2_IRQHandler(void) FJM_WEAK;

typedef union {
    void (*handler)(void);
    uint32_t *stack;
} fjm_vector_t;

/* An unused device interrupt goes to Default_Handler (an endless loop: the IWDG resets the chip). */
__attribute__((section(".isr_vector"), used))
const fjm_vector_t fjm_vectors[16 + FJM_NUM_IRQ] = {
    [0] = {.stack = &_estack},
    [1] = {.handler = Reset_Handler},
    [2] = {.handler = NMI_Handler},
    [3] = {.handler = HardFault_Handler},
    [4] = {.handler = MemManage_Handler},
    [5] = {.handler = BusFault_Handler},
    [6] = {.handler = UsageFault_Handler},
    [11] = {.handler = SVC_Handler},
    [12] = {.handler = DebugMon_Handler},
    [14] = {.handler = PendSV_Handler},
    [15] = {.handler = SysTick_Handler},
    [16 + TIM4_IRQn] = {.handler = TIM4_IRQHandler},
    [16 + USART2_IRQn] = {.handler = USART2_IRQHandler},
};

void Default_Handler(void)
{
    for (;;) {
    }
}

void Reset_Handler(void)
{
    const uint32_t *src = &_sidata;
    uint32_t *dst;
    for (dst = &_sdata; dst < &_edata; ++dst) {
        *dst = *src++;
    }
    for (dst = &_sbss; dst < &_ebss; ++dst) {
        *dst = 0u;
    }
    SCB_CPACR |= SCB_CPACR_CP10_CP11_FULL; /* the FPU, before any float instruction */
    fjm_dsb_isb();
    (void)main();
    for (;;) {
    }
}
