/*
 * STM32F411 (and, where the boards share them, STM32F405) register definitions used by fjm's
 * boards: only what board/ touches. Written from RM0383 (F411) and RM0090 (F405), not copied from
 * ST's CMSIS headers (no Debian package ships those). Every *_BASE, *_OFFSET, *_Pos and *_Width
 * below is checked against ST's SVD of the STM32F411 (and the F40x for the peripherals the QEMU
 * board uses) by tests/test_firmware_target.py; keep to that naming so the check sees a new one:
 *
 *   PERIPH_BASE            peripheral base address          (SVD peripheral baseAddress)
 *   GROUP_REG_OFFSET       register offset in a peripheral  (SVD register addressOffset)
 *   GROUP_REG_FIELD_Pos    first bit of a field             (SVD field bitOffset)
 *   GROUP_REG_FIELD_Width  bits of a field, 1 when absent   (SVD field bitWidth)
 *   NAME_IRQn              NVIC interrupt number            (SVD interrupt value)
 *
 * GROUP is the peripheral name, or TIM / GPIO / USART for registers that several instances share.
 * The Cortex-M4 core registers (SCB, NVIC, SysTick: ARMv7-M Architecture Reference Manual) are
 * not in ST's SVD and are listed at the end.
 */
#ifndef FJM_STM32F4_REGS_H
#define FJM_STM32F4_REGS_H

#include <stdint.h>

#define FJM_REG32(addr) (*(volatile uint32_t *)(uintptr_t)(addr))
#define FJM_MASK(field) ((((uint32_t)1u << field##_Width) - 1u) << field##_Pos)
#define FJM_BIT(field) ((uint32_t)1u << field##_Pos)
#define FJM_VAL(field, v) (((uint32_t)(v) << field##_Pos) & FJM_MASK(field))

/* ---- RCC (RM0383 section 6.3) */
#define RCC_BASE 0x40023800u
#define RCC_CR_OFFSET 0x00u
#define RCC_CR_HSION_Pos 0u
#define RCC_CR_HSION_Width 1u
#define RCC_CR_HSIRDY_Pos 1u
#define RCC_CR_HSIRDY_Width 1u
#define RCC_CR_PLLON_Pos 24u
#define RCC_CR_PLLON_Width 1u
#define RCC_CR_PLLRDY_Pos 25u
#define RCC_CR_PLLRDY_Width 1u
#define RCC_PLLCFGR_OFFSET 0x04u
#define RCC_PLLCFGR_PLLM_Pos 0u
#define RCC_PLLCFGR_PLLM_Width 6u
#define RCC_PLLCFGR_PLLN_Pos 6u
#define RCC_PLLCFGR_PLLN_Width 9u
#define RCC_PLLCFGR_PLLP_Pos 16u
#define RCC_PLLCFGR_PLLP_Width 2u
#define RCC_PLLCFGR_PLLSRC_Pos 22u
#define RCC_PLLCFGR_PLLSRC_Width 1u
#define RCC_PLLCFGR_PLLQ_Pos 24u
#define RCC_PLLCFGR_PLLQ_Width 4u
#define RCC_CFGR_OFFSET 0x08u
#define RCC_CFGR_SW_Pos 0u
#define RCC_CFGR_SW_Width 2u
#define RCC_CFGR_SWS_Pos 2u
#define RCC_CFGR_SWS_Width 2u
#define RCC_CFGR_HPRE_Pos 4u
#define RCC_CFGR_HPRE_Width 4u
#define RCC_CFGR_PPRE1_Pos 10u
#define RCC_CFGR_PPRE1_Width 3u
#define RCC_CFGR_PPRE2_Pos 13u
#define RCC_CFGR_PPRE2_Width 3u
#define RCC_AHB1ENR_OFFSET 0x30u
#define RCC_AHB1ENR_GPIOAEN_Pos 0u
#define RCC_AHB1ENR_GPIOAEN_Width 1u
#define RCC_AHB1ENR_GPIOBEN_Pos 1u
#define RCC_AHB1ENR_GPIOBEN_Width 1u
#define RCC_AHB1ENR_GPIOCEN_Pos 2u
#define RCC_AHB1ENR_GPIOCEN_Width 1u
#define RCC_APB1ENR_OFFSET 0x40u
#define RCC_APB1ENR_TIM2EN_Pos 0u
#define RCC_APB1ENR_TIM2EN_Width 1u
#define RCC_APB1ENR_TIM3EN_Pos 1u
#define RCC_APB1ENR_TIM3EN_Width 1u
#define RCC_APB1ENR_TIM4EN_Pos 2u
#define RCC_APB1ENR_TIM4EN_Width 1u
#define RCC_APB1ENR_TIM5EN_Pos 3u
#define RCC_APB1ENR_TIM5EN_Width 1u
#define RCC_APB1ENR_USART2EN_Pos 17u
#define RCC_APB1ENR_USART2EN_Width 1u
#define RCC_APB1ENR_PWREN_Pos 28u
#define RCC_APB1ENR_PWREN_Width 1u
#define RCC_APB2ENR_OFFSET 0x44u
#define RCC_APB2ENR_TIM1EN_Pos 0u
#define RCC_APB2ENR_TIM1EN_Width 1u
#define RCC_CR FJM_REG32(RCC_BASE + RCC_CR_OFFSET)
#define RCC_PLLCFGR FJM_REG32(RCC_BASE + RCC_PLLCFGR_OFFSET)
#define RCC_CFGR FJM_REG32(RCC_BASE + RCC_CFGR_OFFSET)
#define RCC_AHB1ENR FJM_REG32(RCC_BASE + RCC_AHB1ENR_OFFSET)
#define RCC_APB1ENR FJM_REG32(RCC_BASE + RCC_APB1ENR_OFFSET)
#define RCC_APB2ENR FJM_REG32(RCC_BASE + RCC_APB2ENR_OFFSET)

/* ---- FLASH interface (RM0383 section 3.8) */
#define FLASH_BASE 0x40023C00u
#define FLASH_ACR_OFFSET 0x00u
#define FLASH_ACR_LATENCY_Pos 0u
#define FLASH_ACR_LATENCY_Width 3u
#define FLASH_ACR_PRFTEN_Pos 8u
#define FLASH_ACR_PRFTEN_Width 1u
#define FLASH_ACR_ICEN_Pos 9u
#define FLASH_ACR_ICEN_Width 1u
#define FLASH_ACR_DCEN_Pos 10u
#define FLASH_ACR_DCEN_Width 1u
#define FLASH_ACR FJM_REG32(FLASH_BASE + FLASH_ACR_OFFSET)

/* ---- PWR (RM0383 section 5.4) */
#define PWR_BASE 0x40007000u
#define PWR_CR_OFFSET 0x00u
#define PWR_CR_DBP_Pos 8u
#define PWR_CR_DBP_Width 1u
#define PWR_CR_VOS_Pos 14u
#define PWR_CR_VOS_Width 2u
#define PWR_CR FJM_REG32(PWR_BASE + PWR_CR_OFFSET)

/* ---- GPIO (RM0383 section 8.4): per pin n, MODER/PUPDR 2 bits at 2n, AFR 4 bits at 4(n mod 8) */
#define GPIOA_BASE 0x40020000u
#define GPIOB_BASE 0x40020400u
#define GPIOC_BASE 0x40020800u
#define GPIO_MODER_OFFSET 0x00u
#define GPIO_MODER_MODER0_Pos 0u
#define GPIO_MODER_MODER0_Width 2u
#define GPIO_PUPDR_OFFSET 0x0Cu
#define GPIO_PUPDR_PUPDR0_Pos 0u
#define GPIO_PUPDR_PUPDR0_Width 2u
#define GPIO_IDR_OFFSET 0x10u
#define GPIO_BSRR_OFFSET 0x18u
#define GPIO_BSRR_BS0_Pos 0u
#define GPIO_BSRR_BS0_Width 1u
#define GPIO_BSRR_BR0_Pos 16u
#define GPIO_BSRR_BR0_Width 1u
#define GPIO_AFRL_OFFSET 0x20u
#define GPIO_AFRL_AFRL0_Pos 0u
#define GPIO_AFRL_AFRL0_Width 4u
#define GPIO_AFRH_OFFSET 0x24u
#define GPIO_AFRH_AFRH8_Pos 0u
#define GPIO_AFRH_AFRH8_Width 4u
#define GPIO_MODER(base) FJM_REG32((base) + GPIO_MODER_OFFSET)
#define GPIO_PUPDR(base) FJM_REG32((base) + GPIO_PUPDR_OFFSET)
#define GPIO_IDR(base) FJM_REG32((base) + GPIO_IDR_OFFSET)
#define GPIO_BSRR(base) FJM_REG32((base) + GPIO_BSRR_OFFSET)
#define GPIO_AFRL(base) FJM_REG32((base) + GPIO_AFRL_OFFSET)
#define GPIO_AFRH(base) FJM_REG32((base) + GPIO_AFRH_OFFSET)
#define GPIO_MODE_INPUT 0u
#define GPIO_MODE_OUTPUT 1u
#define GPIO_MODE_AF 2u
#define GPIO_PULL_DOWN 2u

/* ---- Timers (RM0383 sections 12-14): TIM1 advanced, TIM2/TIM5 32-bit, TIM3/TIM4 16-bit */
#define TIM1_BASE 0x40010000u
#define TIM2_BASE 0x40000000u
#define TIM3_BASE 0x40000400u
#define TIM4_BASE 0x40000800u
#define TIM5_BASE 0x40000C00u
#define TIM_CR1_OFFSET 0x00u
#define TIM_CR1_CEN_Pos 0u
#define TIM_CR1_CEN_Width 1u
#define TIM_CR1_ARPE_Pos 7u
#define TIM_CR1_ARPE_Width 1u
#define TIM_SMCR_OFFSET 0x08u
#define TIM_SMCR_SMS_Pos 0u
#define TIM_SMCR_SMS_Width 3u
#define TIM_DIER_OFFSET 0x0Cu
#define TIM_DIER_UIE_Pos 0u
#define TIM_DIER_UIE_Width 1u
#define TIM_SR_OFFSET 0x10u
#define TIM_SR_UIF_Pos 0u
#define TIM_SR_UIF_Width 1u
#define TIM_EGR_OFFSET 0x14u
#define TIM_EGR_UG_Pos 0u
#define TIM_EGR_UG_Width 1u
#define TIM_CCMR1_OFFSET 0x18u
#define TIM_CCMR1_CC1S_Pos 0u
#define TIM_CCMR1_CC1S_Width 2u
#define TIM_CCMR1_OC1PE_Pos 3u
#define TIM_CCMR1_OC1PE_Width 1u
#define TIM_CCMR1_OC1M_Pos 4u
#define TIM_CCMR1_OC1M_Width 3u
#define TIM_CCMR1_IC1F_Pos 4u
#define TIM_CCMR1_IC1F_Width 4u
#define TIM_CCMR1_CC2S_Pos 8u
#define TIM_CCMR1_CC2S_Width 2u
#define TIM_CCMR1_OC2PE_Pos 11u
#define TIM_CCMR1_OC2PE_Width 1u
#define TIM_CCMR1_OC2M_Pos 12u
#define TIM_CCMR1_OC2M_Width 3u
#define TIM_CCMR1_IC2F_Pos 12u
#define TIM_CCMR1_IC2F_Width 4u
#define TIM_CCER_OFFSET 0x20u
#define TIM_CCER_CC1E_Pos 0u
#define TIM_CCER_CC1E_Width 1u
#define TIM_CCER_CC1P_Pos 1u
#define TIM_CCER_CC1P_Width 1u
#define TIM_CCER_CC2E_Pos 4u
#define TIM_CCER_CC2E_Width 1u
#define TIM_CCER_CC2P_Pos 5u
#define TIM_CCER_CC2P_Width 1u
#define TIM_CNT_OFFSET 0x24u
#define TIM_PSC_OFFSET 0x28u
#define TIM_ARR_OFFSET 0x2Cu
#define TIM_CCR1_OFFSET 0x34u
#define TIM_CCR2_OFFSET 0x38u
#define TIM_BDTR_OFFSET 0x44u /* TIM1 only */
#define TIM_BDTR_MOE_Pos 15u
#define TIM_BDTR_MOE_Width 1u
#define TIM_CR1(base) FJM_REG32((base) + TIM_CR1_OFFSET)
#define TIM_SMCR(base) FJM_REG32((base) + TIM_SMCR_OFFSET)
#define TIM_DIER(base) FJM_REG32((base) + TIM_DIER_OFFSET)
#define TIM_SR(base) FJM_REG32((base) + TIM_SR_OFFSET)
#define TIM_EGR(base) FJM_REG32((base) + TIM_EGR_OFFSET)
#define TIM_CCMR1(base) FJM_REG32((base) + TIM_CCMR1_OFFSET)
#define TIM_CCER(base) FJM_REG32((base) + TIM_CCER_OFFSET)
#define TIM_CNT(base) FJM_REG32((base) + TIM_CNT_OFFSET)
#define TIM_PSC(base) FJM_REG32((base) + TIM_PSC_OFFSET)
#define TIM_ARR(base) FJM_REG32((base) + TIM_ARR_OFFSET)
#define TIM_CCR1(base) FJM_REG32((base) + TIM_CCR1_OFFSET)
#define TIM_CCR2(base) FJM_REG32((base) + TIM_CCR2_OFFSET)
#define TIM_BDTR(base) FJM_REG32((base) + TIM_BDTR_OFFSET)
#define TIM_SMS_ENCODER_TI12 3u /* encoder mode 3: count on both edges of TI1 and TI2 (x4) */
#define TIM_CCS_TI_SAME 1u      /* CCxS = 01: ICx mapped on TIx */
#define TIM_OCM_PWM1 6u

/* ---- USART (RM0383 section 19.6); USART1 is the QEMU board's debug port */
#define USART1_BASE 0x40011000u
#define USART2_BASE 0x40004400u
#define USART_SR_OFFSET 0x00u
#define USART_SR_ORE_Pos 3u
#define USART_SR_ORE_Width 1u
#define USART_SR_RXNE_Pos 5u
#define USART_SR_RXNE_Width 1u
#define USART_SR_TXE_Pos 7u
#define USART_SR_TXE_Width 1u
#define USART_DR_OFFSET 0x04u
#define USART_BRR_OFFSET 0x08u
#define USART_BRR_DIV_Fraction_Pos 0u
#define USART_BRR_DIV_Fraction_Width 4u
#define USART_BRR_DIV_Mantissa_Pos 4u
#define USART_BRR_DIV_Mantissa_Width 12u
#define USART_CR1_OFFSET 0x0Cu
#define USART_CR1_RE_Pos 2u
#define USART_CR1_RE_Width 1u
#define USART_CR1_TE_Pos 3u
#define USART_CR1_TE_Width 1u
#define USART_CR1_RXNEIE_Pos 5u
#define USART_CR1_RXNEIE_Width 1u
#define USART_CR1_TXEIE_Pos 7u
#define USART_CR1_TXEIE_Width 1u
#define USART_CR1_UE_Pos 13u
#define USART_CR1_UE_Width 1u
#define USART_SR(base) FJM_REG32((base) + USART_SR_OFFSET)
#define USART_DR(base) FJM_REG32((base) + USART_DR_OFFSET)
#define USART_BRR(base) FJM_REG32((base) + USART_BRR_OFFSET)
#define USART_CR1(base) FJM_REG32((base) + USART_CR1_OFFSET)

/* ---- IWDG (RM0383 section 17.4) */
#define IWDG_BASE 0x40003000u
#define IWDG_KR_OFFSET 0x00u
#define IWDG_PR_OFFSET 0x04u
#define IWDG_PR_PR_Pos 0u
#define IWDG_PR_PR_Width 3u
#define IWDG_RLR_OFFSET 0x08u
#define IWDG_RLR_RL_Pos 0u
#define IWDG_RLR_RL_Width 12u
#define IWDG_SR_OFFSET 0x0Cu
#define IWDG_SR_PVU_Pos 0u
#define IWDG_SR_PVU_Width 1u
#define IWDG_SR_RVU_Pos 1u
#define IWDG_SR_RVU_Width 1u
#define IWDG_KR FJM_REG32(IWDG_BASE + IWDG_KR_OFFSET)
#define IWDG_PR FJM_REG32(IWDG_BASE + IWDG_PR_OFFSET)
#define IWDG_RLR FJM_REG32(IWDG_BASE + IWDG_RLR_OFFSET)
#define IWDG_SR FJM_REG32(IWDG_BASE + IWDG_SR_OFFSET)
#define IWDG_KEY_UNLOCK 0x5555u
#define IWDG_KEY_REFRESH 0xAAAAu
#define IWDG_KEY_START 0xCCCCu

/* ---- RTC backup registers (RM0383 section 22.6.20): survive a reset, not a power loss without VBAT */
#define RTC_BASE 0x40002800u
#define RTC_BKP0R_OFFSET 0x50u
#define RTC_BKP0R FJM_REG32(RTC_BASE + RTC_BKP0R_OFFSET)

/* ---- interrupt numbers (RM0383 table 37; RM0090 table 61 for the F405) */
#define TIM4_IRQn 30u
#define USART2_IRQn 38u

/* ---- Cortex-M4 core (ARMv7-M ARM, B3.2 / B3.3 / B3.4; not in ST's SVD) */
#define SCB_ICSR FJM_REG32(0xE000ED04u)
#define SCB_ICSR_PENDSTSET (1u << 26)
#define SCB_CPACR FJM_REG32(0xE000ED88u)
#define SCB_CPACR_CP10_CP11_FULL (0xFu << 20)
#define SCB_AIRCR FJM_REG32(0xE000ED0Cu)
#define SCB_AIRCR_SYSRESETREQ (0x05FAu << 16 | 1u << 2)
#define SYSTICK_CSR FJM_REG32(0xE000E010u)
#define SYSTICK_RVR FJM_REG32(0xE000E014u)
#define SYSTICK_CVR FJM_REG32(0xE000E018u)
#define SYSTICK_CSR_ENABLE (1u << 0)
#define SYSTICK_CSR_TICKINT (1u << 1)
#define SYSTICK_CSR_CLKSOURCE (1u << 2) /* the processor clock */
#define NVIC_ISER(n) FJM_REG32(0xE000E100u + 4u * (n))
#define NVIC_IPR_BYTE(irq) (*(volatile uint8_t *)(uintptr_t)(0xE000E400u + (irq)))

static inline void fjm_nvic_enable(uint32_t irq)
{
    NVIC_ISER(irq >> 5) = 1u << (irq & 31u);
}

static inline void fjm_irq_disable(void) { __asm__ volatile("cpsid i" ::: "memory"); }
static inline void fjm_irq_enable(void) { __asm__ volatile("cpsie i" ::: "memory"); }
static inline void fjm_wfi(void) { __asm__ volatile("wfi" ::: "memory"); }
static inline void fjm_dsb_isb(void) { __asm__ volatile("dsb\n\tisb" ::: "memory"); }

#endif /* FJM_STM32F4_REGS_H */
