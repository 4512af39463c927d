/*
 * fjm MCU application: command handling, watchdog, STATE/HELLO/ERROR frames.
 *
 * Portable C99, no HAL: the board code supplies an fjm_hal_t with four
 * callbacks and calls three functions (see fjm_bridge/README.md, "Wiring the
 * MCU side"):
 *
 *   UART RX interrupt (or DMA idle-line handler) -> fjm_fw_rx_byte()   ISR-safe
 *   main loop, as often as possible              -> fjm_fw_poll(now)   decodes, applies commands
 *   main loop, when the state-period timer fired -> fjm_fw_tick(now)   samples, watchdog, STATE
 *
 * fjm_fw_poll() and fjm_fw_tick() must not preempt each other (call both from
 * the main loop, or from interrupts of the same priority). now_us is a
 * free-running 32-bit microsecond counter (e.g. a 32-bit timer at 1 MHz);
 * wrap-around is handled.
 */
#ifndef FJM_FW_H
#define FJM_FW_H

#include <stdint.h>

#include "fjm_proto.h"

#ifdef __cplusplus
extern "C" {
#endif

#define FJM_FW_VERSION 0x0100u /* 1.0 */
#define FJM_RX_RING_SIZE 256u  /* power of two */

typedef struct {
    /* Encoder counters (32-bit; extend 16-bit timers with fjm_extend16()). */
    int32_t (*read_link_counts)(void *ctx);
    int32_t (*read_motor_counts)(void *ctx);
    /* Drive the H-bridge: enable = 0 -> both half-bridges off (EN pins low, PWM 0);
     * enable = 1 -> duty = |millivolts| / supply, direction = sign. */
    void (*set_output)(void *ctx, int16_t millivolts, int enable);
    /* Queue a whole frame for transmission without blocking; return 1 if the
     * frame was taken, 0 if there is no room (the frame is then dropped). */
    int (*uart_write)(void *ctx, const uint8_t *data, uint16_t len);
    /* Optional (may be NULL): nonzero while the driver signals a fault. */
    int (*driver_fault)(void *ctx);
    void *ctx;
} fjm_hal_t;

typedef struct {
    uint32_t state_period_us; /* STATE period, default 2500 (400 Hz) */
    uint16_t watchdog_ms;     /* output off after this long without a valid COMMAND, default 50 */
    uint16_t u_max_mv;        /* output clamp, default 12000 */
    uint32_t link_cpr;        /* reported in HELLO, default 4000 */
    uint32_t motor_cpr;       /* reported in HELLO, default 16896 (64 x 264 gear) */
    uint32_t boot_counter;    /* persistent counter or random id, new on each reset */
    uint32_t hello_period_ms; /* unsolicited HELLO period, 0 = only at boot/on request; default 1000 */
    uint16_t error_min_interval_ms; /* per-code ERROR report rate limit, default 100 */
} fjm_fw_config_t;

typedef struct {
    uint32_t rx_frames;     /* valid frames received */
    uint32_t rx_errors;     /* corrupt frames received (CRC, framing, length, type) */
    uint32_t cmd_seq_gaps;  /* number of gaps in the command sequence */
    uint32_t cmd_missed;    /* commands missed in those gaps */
    uint32_t watchdog_trips;
    uint32_t tx_frames;
    uint32_t tx_dropped;
} fjm_fw_stats_t;

typedef struct {
    fjm_fw_config_t cfg;
    fjm_hal_t hal;
    fjm_decoder_t dec;
    /* receive ring: written by fjm_fw_rx_byte (ISR), read by fjm_fw_poll */
    uint8_t rx_ring[FJM_RX_RING_SIZE];
    volatile uint16_t rx_head;
    volatile uint16_t rx_tail;
    volatile uint32_t rx_lost;
    uint32_t rx_lost_reported;
    /* command state */
    int have_cmd;           /* a valid COMMAND arrived since boot */
    uint16_t last_cmd_seq;
    uint32_t last_cmd_us;
    int16_t cmd_u_mv;       /* clamped commanded voltage */
    int cmd_enable;
    /* output state */
    int16_t out_mv;         /* what set_output was last told */
    int out_enable;
    uint8_t flags;
    /* frames */
    uint16_t seq;
    uint32_t last_hello_us;
    uint32_t last_tick_us;
    int ticked;
    int hello_pending;
    /* error reports */
    uint16_t err_count[FJM_ERR_COUNT]; /* occurrences per FJM_ERR_* code, saturating */
    uint32_t err_t_us[FJM_ERR_COUNT];
    uint32_t err_detail[FJM_ERR_COUNT];
    uint32_t err_sent_us[FJM_ERR_COUNT];
    uint16_t err_pending; /* bit i = code i waiting to be reported */
    uint16_t err_ever_sent;
    fjm_fw_stats_t stats;
} fjm_fw_t;

/* Defaults: 400 Hz, 50 ms watchdog, 12 V, 4000/16896 counts/rev, HELLO every 1 s. */
void fjm_fw_default_config(fjm_fw_config_t *cfg);
/* Start (or restart after a reset): output off, sequence 0, sends 0x00 then HELLO. */
void fjm_fw_init(fjm_fw_t *fw, const fjm_fw_config_t *cfg, const fjm_hal_t *hal, uint32_t now_us);
/* ISR-safe: queue one received byte. */
void fjm_fw_rx_byte(fjm_fw_t *fw, uint8_t byte);
/* Decode the queued bytes and act on complete frames (commands are applied at once). */
void fjm_fw_poll(fjm_fw_t *fw, uint32_t now_us);
/* Once per state period: driver fault and watchdog checks, STATE frame, HELLO/ERROR when due. */
void fjm_fw_tick(fjm_fw_t *fw, uint32_t now_us);
/* Current STATE flags (FJM_FLAG_*). */
uint8_t fjm_fw_flags(const fjm_fw_t *fw);

#ifdef __cplusplus
}
#endif

#endif /* FJM_FW_H */
