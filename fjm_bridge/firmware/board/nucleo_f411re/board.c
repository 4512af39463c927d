/*
 * fjm firmware for the paper's rig: STM32F411 on a Nucleo-F411RE (ST-LINK virtual COM port = USART2).
 *
 *   clocks     HSI 16 MHz -> PLL (M 16, N 400, P 4) -> 100 MHz SYSCLK; APB1 50 MHz (timers 100 MHz), APB2 100 MHz
 *   PA0/PA1    TIM2 CH1/CH2, AF1: link encoder A/B, 32-bit encoder mode x4
 *   PA6/PA7    TIM3 CH1/CH2, AF2: motor Hall A/B, 16-bit encoder mode x4, extended by fjm_extend16()
 *   PA8/PA9    TIM1 CH1/CH2, AF1: BTS7960 RPWM/LPWM, 20 kHz
 *   PB4/PB5    GPIO outputs: BTS7960 R_EN/L_EN (low = both half-bridges off)
 *   PB0        GPIO input, pull-down: driver fault (high = fault; e.g. a comparator on R_IS/L_IS)
 *   PA2/PA3    USART2 TX/RX, AF7: 921 600 8N1 (925 926 real, +0.47 %), RX interrupt, TX interrupt from a ring
 *   TIM5       1 MHz free-running 32-bit microsecond clock
 *   TIM4       400 Hz update interrupt: the state tick (a flag for the main loop)
 *   IWDG       about 100 ms (LSI 32 kHz / 4, reload 800), refreshed by the main loop
 *   RTC BKP0R  boot counter, + 1 at every reset
 *
 * Everything but the two ISRs runs in the main loop, as fjm_fw.h requires.
 */
#include <stdint.h>

#include "fjm_fw.h"
#include "stm32f4_regs.h"

#define SYSCLK_HZ 100000000u
#define APB1_HZ 50000000u
#define TIMER_HZ 100000000u /* APB1 and APB2 timer clocks (x2 when the APB prescaler is not 1) */
#define PWM_HZ 20000u
#define PWM_ARR (TIMER_HZ / PWM_HZ - 1u)
#define SUPPLY_MV 12000u
#define BAUD 921600u
#define STATE_PERIOD_US 2500u
#define TX_RING_SIZE 512u /* power of two; the worst tick (STATE + HELLO + ERROR) is 69 bytes */

static fjm_fw_t fw;
static fjm_extend16_t hall;
static volatile uint8_t tick_due;
static uint8_t tx_ring[TX_RING_SIZE];
static volatile uint16_t tx_head; /* written by the main loop */
static volatile uint16_t tx_tail; /* written by the USART2 ISR */

static void clocks_100mhz(void)
{
    uint32_t n;
    RCC_CR |= FJM_BIT(RCC_CR_HSION);
    for (n = 0u; n < 100000u && !(RCC_CR & FJM_BIT(RCC_CR_HSIRDY)); ++n) {
    }
    RCC_APB1ENR |= FJM_BIT(RCC_APB1ENR_PWREN);
    PWR_CR = (PWR_CR & ~FJM_MASK(PWR_CR_VOS)) | FJM_VAL(PWR_CR_VOS, 3u); /* scale 1: up to 100 MHz */
    /* 3 wait states at 90-100 MHz and 2.7-3.6 V (RM0383 table 6), caches and prefetch on */
    FLASH_ACR = FJM_VAL(FLASH_ACR_LATENCY, 3u) | FJM_BIT(FLASH_ACR_PRFTEN) | FJM_BIT(FLASH_ACR_ICEN) |
                FJM_BIT(FLASH_ACR_DCEN);
    /* HSI / 16 = 1 MHz into the VCO, x 400 = 400 MHz, / 4 = 100 MHz; Q = 8 (USB unused) */
    RCC_PLLCFGR = FJM_VAL(RCC_PLLCFGR_PLLM, 16u) | FJM_VAL(RCC_PLLCFGR_PLLN, 400u) |
                  FJM_VAL(RCC_PLLCFGR_PLLP, 1u) | FJM_VAL(RCC_PLLCFGR_PLLSRC, 0u) | FJM_VAL(RCC_PLLCFGR_PLLQ, 8u);
    RCC_CR |= FJM_BIT(RCC_CR_PLLON);
    for (n = 0u; n < 100000u && !(RCC_CR & FJM_BIT(RCC_CR_PLLRDY)); ++n) {
    }
    /* AHB / 1, APB1 / 2 (PPRE1 = 100b), APB2 / 1, then switch to the PLL */
    RCC_CFGR = FJM_VAL(RCC_CFGR_HPRE, 0u) | FJM_VAL(RCC_CFGR_PPRE1, 4u) | FJM_VAL(RCC_CFGR_PPRE2, 0u) |
               FJM_VAL(RCC_CFGR_SW, 2u);
    for (n = 0u; n < 100000u && (RCC_CFGR & FJM_MASK(RCC_CFGR_SWS)) != FJM_VAL(RCC_CFGR_SWS, 2u); ++n) {
    }
}

static void pin_mode(uint32_t port, uint32_t pin, uint32_t mode, uint32_t af)
{
    uint32_t shift = 2u * pin;
    GPIO_MODER(port) = (GPIO_MODER(port) & ~(3u << shift)) | (mode << shift);
    if (mode == GPIO_MODE_AF) {
        if (pin < 8u) {
            GPIO_AFRL(port) = (GPIO_AFRL(port) & ~(0xFu << (4u * pin))) | (af << (4u * pin));
        } else {
            GPIO_AFRH(port) = (GPIO_AFRH(port) & ~(0xFu << (4u * (pin - 8u)))) | (af << (4u * (pin - 8u)));
        }
    }
}

static void encoder_mode(uint32_t tim, uint32_t arr)
{
    TIM_CR1(tim) = 0u;
    TIM_SMCR(tim) = FJM_VAL(TIM_SMCR_SMS, TIM_SMS_ENCODER_TI12);
    /* TI1/TI2 on their own inputs, a digital filter of 8 samples against ringing on the cables */
    TIM_CCMR1(tim) = FJM_VAL(TIM_CCMR1_CC1S, TIM_CCS_TI_SAME) | FJM_VAL(TIM_CCMR1_IC1F, 3u) |
                     FJM_VAL(TIM_CCMR1_CC2S, TIM_CCS_TI_SAME) | FJM_VAL(TIM_CCMR1_IC2F, 3u);
    TIM_CCER(tim) = 0u; /* both polarities non-inverted */
    TIM_ARR(tim) = arr;
    TIM_CNT(tim) = 0u;
    TIM_CR1(tim) = FJM_BIT(TIM_CR1_CEN);
}

static void peripherals(void)
{
    RCC_AHB1ENR |= FJM_BIT(RCC_AHB1ENR_GPIOAEN) | FJM_BIT(RCC_AHB1ENR_GPIOBEN) | FJM_BIT(RCC_AHB1ENR_GPIOCEN);
    RCC_APB1ENR |= FJM_BIT(RCC_APB1ENR_TIM2EN) | FJM_BIT(RCC_APB1ENR_TIM3EN) | FJM_BIT(RCC_APB1ENR_TIM4EN) |
                   FJM_BIT(RCC_APB1ENR_TIM5EN) | FJM_BIT(RCC_APB1ENR_USART2EN);
    RCC_APB2ENR |= FJM_BIT(RCC_APB2ENR_TIM1EN);
    fjm_dsb_isb();

    /* H-bridge disabled first: EN low before the PWM pins are driven */
    GPIO_BSRR(GPIOB_BASE) = (1u << (16u + 4u)) | (1u << (16u + 5u));
    pin_mode(GPIOB_BASE, 4u, GPIO_MODE_OUTPUT, 0u);
    pin_mode(GPIOB_BASE, 5u, GPIO_MODE_OUTPUT, 0u);
    pin_mode(GPIOB_BASE, 0u, GPIO_MODE_INPUT, 0u);
    GPIO_PUPDR(GPIOB_BASE) = (GPIO_PUPDR(GPIOB_BASE) & ~3u) | GPIO_PULL_DOWN; /* PB0: no fault when open */

    pin_mode(GPIOA_BASE, 0u, GPIO_MODE_AF, 1u);
    pin_mode(GPIOA_BASE, 1u, GPIO_MODE_AF, 1u);
    encoder_mode(TIM2_BASE, 0xFFFFFFFFu);
    pin_mode(GPIOA_BASE, 6u, GPIO_MODE_AF, 2u);
    pin_mode(GPIOA_BASE, 7u, GPIO_MODE_AF, 2u);
    encoder_mode(TIM3_BASE, 0xFFFFu);

    /* TIM1: PWM mode 1 on CH1/CH2, 20 kHz, duty 0; MOE: the advanced timer's outputs on */
    TIM_PSC(TIM1_BASE) = 0u;
    TIM_ARR(TIM1_BASE) = PWM_ARR;
    TIM_CCR1(TIM1_BASE) = 0u;
    TIM_CCR2(TIM1_BASE) = 0u;
    TIM_CCMR1(TIM1_BASE) = FJM_VAL(TIM_CCMR1_OC1M, TIM_OCM_PWM1) | FJM_BIT(TIM_CCMR1_OC1PE) |
                           FJM_VAL(TIM_CCMR1_OC2M, TIM_OCM_PWM1) | FJM_BIT(TIM_CCMR1_OC2PE);
    TIM_CCER(TIM1_BASE) = FJM_BIT(TIM_CCER_CC1E) | FJM_BIT(TIM_CCER_CC2E);
    TIM_BDTR(TIM1_BASE) = FJM_BIT(TIM_BDTR_MOE);
    TIM_EGR(TIM1_BASE) = FJM_BIT(TIM_EGR_UG);
    TIM_CR1(TIM1_BASE) = FJM_BIT(TIM_CR1_ARPE) | FJM_BIT(TIM_CR1_CEN);
    pin_mode(GPIOA_BASE, 8u, GPIO_MODE_AF, 1u);
    pin_mode(GPIOA_BASE, 9u, GPIO_MODE_AF, 1u);

    /* TIM5: the microsecond clock */
    TIM_PSC(TIM5_BASE) = TIMER_HZ / 1000000u - 1u;
    TIM_ARR(TIM5_BASE) = 0xFFFFFFFFu;
    TIM_EGR(TIM5_BASE) = FJM_BIT(TIM_EGR_UG);
    TIM_CR1(TIM5_BASE) = FJM_BIT(TIM_CR1_CEN);

    /* TIM4: the state tick, 1 MHz / 2500 = 400 Hz */
    TIM_PSC(TIM4_BASE) = TIMER_HZ / 1000000u - 1u;
    TIM_ARR(TIM4_BASE) = STATE_PERIOD_US - 1u;
    TIM_EGR(TIM4_BASE) = FJM_BIT(TIM_EGR_UG);
    TIM_SR(TIM4_BASE) = 0u;
    TIM_DIER(TIM4_BASE) = FJM_BIT(TIM_DIER_UIE);
    TIM_CR1(TIM4_BASE) = FJM_BIT(TIM_CR1_CEN);

    /* USART2: 50 MHz / (16 x 3.375) = 925 926 baud: mantissa 3, fraction 6/16 */
    pin_mode(GPIOA_BASE, 2u, GPIO_MODE_AF, 7u);
    pin_mode(GPIOA_BASE, 3u, GPIO_MODE_AF, 7u);
    USART_BRR(USART2_BASE) = FJM_VAL(USART_BRR_DIV_Mantissa, 3u) | FJM_VAL(USART_BRR_DIV_Fraction, 6u);
    USART_CR1(USART2_BASE) = FJM_BIT(USART_CR1_UE) | FJM_BIT(USART_CR1_TE) | FJM_BIT(USART_CR1_RE) |
                             FJM_BIT(USART_CR1_RXNEIE);

    /* the UART above the tick: a byte every 10.9 us must not wait for the tick's flag */
    NVIC_IPR_BYTE(USART2_IRQn) = 0x40u;
    NVIC_IPR_BYTE(TIM4_IRQn) = 0x80u;
    fjm_nvic_enable(USART2_IRQn);
    fjm_nvic_enable(TIM4_IRQn);
}

static void iwdg_100ms(void)
{
    uint32_t n;
    IWDG_KR = IWDG_KEY_START;
    IWDG_KR = IWDG_KEY_UNLOCK;
    IWDG_PR = FJM_VAL(IWDG_PR_PR, 0u);   /* LSI (about 32 kHz) / 4 */
    IWDG_RLR = FJM_VAL(IWDG_RLR_RL, 800u); /* 800 / 8 kHz = 100 ms (LSI 17-47 kHz: 68-188 ms) */
    for (n = 0u; n < 100000u && (IWDG_SR & (FJM_BIT(IWDG_SR_PVU) | FJM_BIT(IWDG_SR_RVU))); ++n) {
    }
    IWDG_KR = IWDG_KEY_REFRESH;
}

static uint32_t boot_counter_next(void)
{
    PWR_CR |= FJM_BIT(PWR_CR_DBP); /* write access to the backup domain */
    RTC_BKP0R = RTC_BKP0R + 1u;
    return RTC_BKP0R;
}

static uint32_t now_us(void)
{
    return TIM_CNT(TIM5_BASE);
}

/* ---- the HAL of fjm_fw */
static int32_t read_link(void *ctx)
{
    (void)ctx;
    return (int32_t)TIM_CNT(TIM2_BASE);
}

static int32_t read_motor(void *ctx)
{
    (void)ctx;
    return fjm_extend16(&hall, (uint16_t)TIM_CNT(TIM3_BASE));
}

static void set_output(void *ctx, int16_t mv, int enable)
{
    uint32_t mag = (uint32_t)(mv < 0 ? -(int32_t)mv : (int32_t)mv);
    uint32_t duty = enable ? (mag >= SUPPLY_MV ? PWM_ARR + 1u : mag * (PWM_ARR + 1u) / SUPPLY_MV) : 0u;
    (void)ctx;
    if (!enable) {
        GPIO_BSRR(GPIOB_BASE) = (1u << (16u + 4u)) | (1u << (16u + 5u)); /* EN low first */
    }
    TIM_CCR1(TIM1_BASE) = (enable && mv > 0) ? duty : 0u; /* RPWM: forward */
    TIM_CCR2(TIM1_BASE) = (enable && mv < 0) ? duty : 0u; /* LPWM: reverse */
    if (enable) {
        GPIO_BSRR(GPIOB_BASE) = (1u << 4u) | (1u << 5u);
    }
}

static int uart_write(void *ctx, const uint8_t *data, uint16_t len)
{
    uint16_t head = tx_head;
    uint16_t used = (uint16_t)((head - tx_tail) & (TX_RING_SIZE - 1u));
    uint16_t i;
    (void)ctx;
    if ((uint32_t)used + len >= TX_RING_SIZE) {
        return 0; /* a whole frame or nothing */
    }
    for (i = 0u; i < len; ++i) {
        tx_ring[(head + i) & (TX_RING_SIZE - 1u)] = data[i];
    }
    tx_head = (uint16_t)((head + len) & (TX_RING_SIZE - 1u));
    USART_CR1(USART2_BASE) |= FJM_BIT(USART_CR1_TXEIE);
    return 1;
}

static int driver_fault(void *ctx)
{
    (void)ctx;
    return (GPIO_IDR(GPIOB_BASE) & 1u) != 0u;
}

/* ---- interrupts */
void USART2_IRQHandler(void);
void TIM4_IRQHandler(void);

void USART2_IRQHandler(void)
{
    uint32_t sr = USART_SR(USART2_BASE);
    if (sr & (FJM_BIT(USART_SR_RXNE) | FJM_BIT(USART_SR_ORE))) {
        /* reading DR clears RXNE and, after the SR read, ORE; a lost byte is a framing error upstream */
        fjm_fw_rx_byte(&fw, (uint8_t)USART_DR(USART2_BASE));
    }
    if ((sr & FJM_BIT(USART_SR_TXE)) && (USART_CR1(USART2_BASE) & FJM_BIT(USART_CR1_TXEIE))) {
        uint16_t tail = tx_tail;
        if (tail == tx_head) {
            USART_CR1(USART2_BASE) &= ~FJM_BIT(USART_CR1_TXEIE);
        } else {
            USART_DR(USART2_BASE) = tx_ring[tail];
            tx_tail = (uint16_t)((tail + 1u) & (TX_RING_SIZE - 1u));
        }
    }
}

void TIM4_IRQHandler(void)
{
    TIM_SR(TIM4_BASE) = ~FJM_BIT(TIM_SR_UIF); /* rc_w0: write 0 to clear */
    tick_due = 1u;
}

int main(void)
{
    fjm_fw_config_t cfg;
    fjm_hal_t hal;
    clocks_100mhz();
    peripherals();
    iwdg_100ms();
    fjm_fw_default_config(&cfg); /* 400 Hz, 50 ms watchdog, 12 V, 4000 / 16896 counts/rev */
    cfg.state_period_us = STATE_PERIOD_US;
    cfg.boot_counter = boot_counter_next();
    hal.read_link_counts = read_link;
    hal.read_motor_counts = read_motor;
    hal.set_output = set_output;
    hal.uart_write = uart_write;
    hal.driver_fault = driver_fault;
    hal.ctx = 0;
    fjm_extend16_init(&hall, (uint16_t)TIM_CNT(TIM3_BASE));
    fjm_fw_init(&fw, &cfg, &hal, now_us());
    for (;;) {
        fjm_fw_poll(&fw, now_us()); /* decode received bytes, apply commands at once */
        if (tick_due) {
            tick_due = 0u;
            fjm_fw_tick(&fw, now_us()); /* sample, watchdog, STATE */
        }
        IWDG_KR = IWDG_KEY_REFRESH;
    }
}
