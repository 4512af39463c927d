/*
 * fjm firmware on QEMU's netduinoplus2 (STM32F405, Cortex-M4F) with a virtual rig: the same
 * fjm_fw / fjm_proto sources as the F411 build, the encoders and the PWM replaced by the plant in C
 * (board/virtual_rig/rig_plant.c) on the emulated FPU. Started by `fjm-emulator --qemu`.
 *
 * What QEMU 7.2 models and what it does not (measured, see fjm_bridge/README.md):
 *   - SysTick is exact at a fixed 168 MHz, but its interrupts merge when QEMU runs late (measured:
 *     1.2 % of the periods lost on a quiet host, 2/3 under load) and each period restarts from when
 *     QEMU fired it, late: as the 400 Hz tick its periods stretched to 2558 us (median) beside one
 *     busy process. So it only wakes the main loop: before each WFI it is armed for the instant the
 *     next tick is due on TIM2's clock (below), and the tick runs at the first wake-up after that,
 *     2500 us after the last due time (a period QEMU left out entirely is a tick left out, as a late
 *     tick on the chip). A fixed 4 kHz wake-up did the same at 0.27 of a host core for an idle QEMU,
 *     against 0.09 at 400 Hz;
 *   - TIM2's counter is computed from QEMU's clock when read (its timer clock is 1 GHz, not the
 *     chip's, hence "its periodic interrupt runs at the wrong rate"; QEMU 7.2 re-arms an update
 *     interrupt at the instant it fired, so it is used for no interrupt here): with PSC 999 it is
 *     the 1 MHz microsecond clock of t_us; TIM5 at PSC 0 counts QEMU's ns, which under -icount
 *     shift=0 are instructions: the cost accounting of the STATS line;
 *   - RCC, GPIO, IWDG and RTC are stubs that read 0: no clock set-up, no IWDG, the boot counter
 *     comes from the configuration block below;
 *   - USART TX interrupts never fire: TX polls TXE (bounded); RX is interrupt-driven (RXNEIE);
 *   - USART1 (the first -serial) is a text debug port: EVENT / STATS / CMD lines.
 *
 * The virtual rig: H-bridge duty quantised as TIM1 at 20 kHz from 100 MHz (5000 steps of 12 V),
 * the motor counter a 16-bit TIM3 extended with fjm_extend16(), the disturbance d acting only while
 * the drive applies a voltage (at 0 V or disabled: no d, the motor braked, as the sim and fjm-emulator),
 * the plant held at rest until the first nonzero voltage (as fjm-emulator).
 */
#include <stdint.h>

#include "fjm_fw.h"
#include "rig_plant.h"
#include "stm32f4_regs.h"

#define CPU_HZ 168000000u
#define STATE_PERIOD_US 2500u
#define WAKE_MAX_US 50000u /* SysTick's 24 bits hold 99 ms at 168 MHz */
#define QEMU_TIMER_HZ 1000000000u /* QEMU's stm32f2xx timer clock (netduinoplus2) */
#define PWM_STEPS 5000u /* TIM1 ARR + 1 at 20 kHz from 100 MHz, as on the F411 */
#define SUPPLY_MV 12000u
#define STATS_EVERY_TICKS 100u

/* Written by QEMU's loader (-device loader,addr=...) before the first instruction; in QEMU's
 * SRAM above the 128 KiB the linker uses, so neither the start-up code nor the stack touches it.
 * A reset keeps it: the boot counter in it is the RTC backup register of this board. */
#define RIG_CONFIG_ADDR 0x2002F000u
#define RIG_CONFIG_MAGIC 0x464A4D31u /* "FJM1" */
typedef struct {
    uint32_t magic;
    uint32_t disturbance_mnm; /* d in mN*m, two's complement */
    uint32_t boot_counter;
    uint32_t flags;           /* bit 0: no hold at rest; bit 1: log every valid COMMAND */
} rig_config_t;
#define RIG_NO_HOLD 1u
#define RIG_LOG_COMMANDS 2u

static fjm_fw_t fw;
static rig_plant_t plant;
static fjm_extend16_t hall;
static uint32_t next_tick_us; /* when the next tick is due, TIM2's clock */
static uint32_t last_tick_us;
static float u_applied;      /* V at the motor, from the PWM duty */
static int drive_enabled;
static int hold = 1;
static float disturbance;    /* N*m */
static uint32_t plant_us;
static uint32_t rig_flags;

/* cost accounting, in counts of TIM5 at QEMU's 1 GHz timer clock (PSC 0): ns of QEMU's clock,
 * under -icount shift=0 instructions; 32 bits, so only windows under 4.29 s, as differences */
static uint64_t plant_counts;
static uint64_t isr_counts;
static uint32_t isr_bytes;

static uint32_t counts_now(void)
{
    return TIM_CNT(TIM5_BASE);
}

static uint32_t now_us(void)
{
    return TIM_CNT(TIM2_BASE);
}

/* ---- debug port: USART1, polled */
static void dbg_putc(char c)
{
    uint32_t n;
    for (n = 0u; n < 100000u && !(USART_SR(USART1_BASE) & FJM_BIT(USART_SR_TXE)); ++n) {
    }
    USART_DR(USART1_BASE) = (uint32_t)(uint8_t)c;
}

static void dbg_str(const char *s)
{
    while (*s) dbg_putc(*s++);
}

static void dbg_u64(uint64_t v)
{
    char buf[21];
    int i = 0;
    do {
        buf[i++] = (char)('0' + (int)(v % 10u));
        v /= 10u;
    } while (v && i < 20);
    while (i) dbg_putc(buf[--i]);
}

static void dbg_i32(int32_t v)
{
    if (v < 0) {
        dbg_putc('-');
        dbg_u64((uint64_t)(-(int64_t)v));
    } else {
        dbg_u64((uint64_t)v);
    }
}

static void dbg_kv(const char *key, uint64_t v)
{
    dbg_putc(' ');
    dbg_str(key);
    dbg_putc('=');
    dbg_u64(v);
}

/* How much later than one period after the previous tick this one runs (QEMU held up), us. */
static uint32_t tick_late(uint32_t now)
{
    uint32_t since = now - last_tick_us;
    return since > STATE_PERIOD_US ? since - STATE_PERIOD_US : 0u;
}

/* ---- the virtual rig */
static void advance_plant(uint32_t now)
{
    uint32_t c0 = counts_now();
    uint32_t dt = now - plant_us;
    plant_us = now;
    if (hold) {
        return;
    }
    if (dt > 100000u) {
        dt = 100000u; /* as fjm-emulator: a stall of the host is not integrated */
    }
    /* a disabled drive applies 0 V, at which the plant passes no d on (rig_plant.h) */
    rig_plant_advance(&plant, drive_enabled ? u_applied : 0.0f, disturbance, dt);
    plant_counts += (uint32_t)(counts_now() - c0);
}

static int32_t read_link(void *ctx)
{
    (void)ctx;
    return rig_link_counts(&plant);
}

static int32_t read_motor(void *ctx)
{
    (void)ctx;
    /* the 16-bit counter of TIM3, extended as on the F411 */
    return fjm_extend16(&hall, (uint16_t)(uint32_t)rig_motor_counts(&plant));
}

static void set_output(void *ctx, int16_t mv, int enable)
{
    uint32_t mag = (uint32_t)(mv < 0 ? -(int32_t)mv : (int32_t)mv);
    uint32_t duty = enable ? (mag >= SUPPLY_MV ? PWM_STEPS : mag * PWM_STEPS / SUPPLY_MV) : 0u;
    float v = (float)duty * ((float)SUPPLY_MV * 1e-3f / (float)PWM_STEPS);
    int was_enabled = drive_enabled;
    (void)ctx;
    advance_plant(now_us()); /* the old voltage up to now */
    u_applied = mv < 0 ? -v : v;
    drive_enabled = enable != 0;
    if (drive_enabled && duty != 0u) {
        hold = 0;
    }
    if (was_enabled && !drive_enabled) {
        uint32_t t = now_us();
        dbg_str("EVENT off");
        dbg_kv("t_us", t);
        dbg_kv("last_cmd_us", fw.last_cmd_us);
        dbg_kv("off_after_us", (uint32_t)(t - fw.last_cmd_us));
        /* how late the main loop got to the tick on this host (QEMU shares its CPUs) */
        dbg_kv("tick_late_us", tick_late(t));
        dbg_kv("watchdog", (fw.flags & FJM_FLAG_WATCHDOG) != 0u);
        dbg_str("\n");
    }
}

static int uart_write(void *ctx, const uint8_t *data, uint16_t len)
{
    uint16_t i;
    uint32_t n;
    (void)ctx;
    for (i = 0u; i < len; ++i) {
        for (n = 0u; n < 100000u && !(USART_SR(USART2_BASE) & FJM_BIT(USART_SR_TXE)); ++n) {
        }
        USART_DR(USART2_BASE) = data[i];
    }
    return 1;
}

/* ---- interrupts */
void SysTick_Handler(void);
void USART2_IRQHandler(void);

void SysTick_Handler(void)
{
    /* only wakes the main loop (arm_wake); from the next reload on a long period, so that a short
     * one does not fire again and again while the loop runs the tick */
    SYSTICK_RVR = WAKE_MAX_US * (CPU_HZ / 1000000u) - 1u;
}

/* Wake the main loop from WFI in ``us`` microseconds (SysTick, re-armed before each WFI: one
 * wake-up per tick instead of a fixed 4 kHz, which cost QEMU 0.18 of a host core). */
static void arm_wake(uint32_t us)
{
    if (us > WAKE_MAX_US) {
        us = WAKE_MAX_US;
    }
    SYSTICK_RVR = (us + 1u) * (CPU_HZ / 1000000u) - 1u; /* 1 us late rather than early */
    SYSTICK_CVR = 0u; /* restarts the count from the new reload */
}

/* Whether the tick is due at ``now`` (us); moves the schedule on by a period, skipping the periods
 * QEMU left out entirely, so the ticks keep the 2500 us grid however late each wake-up is. */
static int tick_is_due(uint32_t now)
{
    int32_t late = (int32_t)(now - next_tick_us);
    if (late < 0) {
        return 0;
    }
    next_tick_us += STATE_PERIOD_US * ((uint32_t)late / STATE_PERIOD_US + 1u);
    return 1;
}

void USART2_IRQHandler(void)
{
    uint32_t c0 = counts_now();
    if (USART_SR(USART2_BASE) & FJM_BIT(USART_SR_RXNE)) {
        fjm_fw_rx_byte(&fw, (uint8_t)USART_DR(USART2_BASE));
        ++isr_bytes;
    }
    isr_counts += (uint32_t)(counts_now() - c0);
}

static void print_stats(uint32_t ticks, uint64_t tick_counts, uint64_t tick_max, uint64_t poll_counts,
                        uint32_t commands)
{
    /* TIM5 counts are ns of QEMU's clock; under -icount shift=0 one instruction is one ns */
    dbg_str("STATS");
    dbg_kv("boot_counter", fw.cfg.boot_counter);
    dbg_kv("rx_frames", fw.stats.rx_frames);
    dbg_kv("rx_errors", fw.stats.rx_errors);
    dbg_kv("cmd_seq_gaps", fw.stats.cmd_seq_gaps);
    dbg_kv("cmd_missed", fw.stats.cmd_missed);
    dbg_kv("watchdog_trips", fw.stats.watchdog_trips);
    dbg_kv("tx_frames", fw.stats.tx_frames);
    dbg_kv("ticks", ticks);
    dbg_kv("tick_ns_sum", tick_counts);
    dbg_kv("tick_ns_max", tick_max);
    dbg_kv("poll_ns_sum", poll_counts);
    dbg_kv("isr_ns_sum", isr_counts);
    dbg_kv("isr_bytes", isr_bytes);
    dbg_kv("commands", commands);
    dbg_kv("plant_ns_sum", plant_counts);
    dbg_kv("out_enable", fw.out_enable != 0);
    dbg_str(" out_mv=");
    dbg_i32(fw.out_enable ? fw.out_mv : 0);
    dbg_str("\n");
}

int main(void)
{
    volatile rig_config_t *rc = (volatile rig_config_t *)(uintptr_t)RIG_CONFIG_ADDR;
    fjm_fw_config_t cfg;
    fjm_hal_t hal;
    uint32_t ticks = 0u, commands = 0u, last_rx = 0u;
    uint64_t tick_counts = 0u, tick_max = 0u, poll_counts = 0u;
    uint16_t last_seq = 0u; /* the host's first COMMAND has seq 1 on a fresh connection */

    fjm_fw_default_config(&cfg);
    cfg.state_period_us = STATE_PERIOD_US;
    if (rc->magic == RIG_CONFIG_MAGIC) {
        disturbance = (float)(int32_t)rc->disturbance_mnm * 1e-3f;
        rig_flags = rc->flags;
        rc->boot_counter = rc->boot_counter + 1u; /* survives a system reset, as RTC BKP0R */
        cfg.boot_counter = rc->boot_counter;
    } else {
        cfg.boot_counter = 1u;
    }
    hold = !(rig_flags & RIG_NO_HOLD);
    rig_plant_init(&plant);
    fjm_extend16_init(&hall, 0u);

    USART_CR1(USART1_BASE) = FJM_BIT(USART_CR1_UE) | FJM_BIT(USART_CR1_TE);
    USART_CR1(USART2_BASE) = FJM_BIT(USART_CR1_UE) | FJM_BIT(USART_CR1_TE) | FJM_BIT(USART_CR1_RE) |
                             FJM_BIT(USART_CR1_RXNEIE);
    fjm_nvic_enable(USART2_IRQn);
    TIM_PSC(TIM2_BASE) = QEMU_TIMER_HZ / 1000000u - 1u;
    TIM_ARR(TIM2_BASE) = 0xFFFFFFFFu;
    TIM_EGR(TIM2_BASE) = FJM_BIT(TIM_EGR_UG);
    TIM_CR1(TIM2_BASE) = FJM_BIT(TIM_CR1_CEN);
    TIM_PSC(TIM5_BASE) = 0u;
    TIM_ARR(TIM5_BASE) = 0xFFFFFFFFu;
    TIM_EGR(TIM5_BASE) = FJM_BIT(TIM_EGR_UG);
    TIM_CR1(TIM5_BASE) = FJM_BIT(TIM_CR1_CEN);
    arm_wake(STATE_PERIOD_US);
    SYSTICK_CSR = SYSTICK_CSR_ENABLE | SYSTICK_CSR_TICKINT | SYSTICK_CSR_CLKSOURCE;

    hal.read_link_counts = read_link;
    hal.read_motor_counts = read_motor;
    hal.set_output = set_output;
    hal.uart_write = uart_write;
    hal.driver_fault = 0;
    hal.ctx = 0;
    plant_us = now_us();
    last_tick_us = plant_us;
    next_tick_us = plant_us + STATE_PERIOD_US;
    fjm_fw_init(&fw, &cfg, &hal, now_us());
    dbg_str("EVENT boot");
    dbg_kv("boot_counter", cfg.boot_counter);
    dbg_kv("disturbance_mnm", (uint32_t)(int32_t)(disturbance * 1000.0f));
    dbg_kv("hold", (uint32_t)hold);
    dbg_str("\n");

    for (;;) {
        uint32_t c0 = counts_now();
        uint64_t p0 = plant_counts;
        fjm_fw_poll(&fw, now_us());
        poll_counts += (uint32_t)(counts_now() - c0) - (plant_counts - p0);
        if (fw.stats.rx_frames != last_rx) {
            /* several may land in one poll: count by the host's seq (+1 each), not by polls */
            commands += (uint16_t)(fw.last_cmd_seq - last_seq);
            last_rx = fw.stats.rx_frames;
            if (fw.last_cmd_seq != last_seq && (rig_flags & RIG_LOG_COMMANDS)) {
                dbg_str("CMD");
                dbg_kv("t_us", fw.last_cmd_us);
                dbg_kv("seq", fw.last_cmd_seq);
                dbg_str(" u_mv=");
                dbg_i32(fw.cmd_u_mv);
                dbg_kv("enable", (uint32_t)fw.cmd_enable);
                dbg_str("\n");
            }
            last_seq = fw.last_cmd_seq;
        }
        if (tick_is_due(now_us())) {
            uint32_t now = now_us();
            uint64_t dt;
            advance_plant(now);
            c0 = counts_now();
            p0 = plant_counts;
            fjm_fw_tick(&fw, now);
            dt = (uint32_t)(counts_now() - c0);
            dt = dt > plant_counts - p0 ? dt - (plant_counts - p0) : 0u;
            tick_counts += dt;
            if (dt > tick_max) tick_max = dt;
            last_tick_us = now;
            if (++ticks % STATS_EVERY_TICKS == 0u) {
                print_stats(ticks, tick_counts, tick_max, poll_counts, commands);
            }
        }
        fjm_irq_disable();
        {
            int32_t until_tick = (int32_t)(next_tick_us - now_us());
            if (until_tick > 0 && fw.rx_head == fw.rx_tail) {
                arm_wake((uint32_t)until_tick);
                fjm_wfi(); /* wakes on a pending interrupt even while masked */
            }
        }
        fjm_irq_enable();
    }
}
