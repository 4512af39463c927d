/* fjm MCU application, portable C99. See fjm_fw.h and PROTOCOL.md. */
#include "fjm_fw.h"

#include <string.h>

#define RX_MASK (FJM_RX_RING_SIZE - 1u)

void fjm_fw_default_config(fjm_fw_config_t *cfg)
{
    cfg->state_period_us = 2500u;
    cfg->watchdog_ms = 50u;
    cfg->u_max_mv = 12000u;
    cfg->link_cpr = 4000u;
    cfg->motor_cpr = 16896u;
    cfg->boot_counter = 0u;
    cfg->hello_period_ms = 1000u;
    cfg->error_min_interval_ms = 100u;
}

static void raise_error(fjm_fw_t *fw, uint8_t code, uint32_t detail, uint32_t now_us)
{
    if (code == 0u || code >= FJM_ERR_COUNT) {
        return;
    }
    if (fw->err_count[code] < 0xFFFFu) {
        ++fw->err_count[code];
    }
    fw->err_t_us[code] = now_us;
    fw->err_detail[code] = detail;
    fw->err_pending = (uint16_t)(fw->err_pending | (1u << code));
}

static void send(fjm_fw_t *fw, const fjm_msg_t *msg, uint32_t now_us)
{
    uint8_t frame[FJM_MAX_FRAME];
    size_t n = fjm_encode(msg, frame, sizeof frame);
    if (n == 0u) {
        return;
    }
    if (fw->hal.uart_write(fw->hal.ctx, frame, (uint16_t)n)) {
        ++fw->stats.tx_frames;
    } else {
        ++fw->stats.tx_dropped;
        raise_error(fw, FJM_ERR_TX_OVERFLOW, fw->stats.tx_dropped, now_us);
    }
}

static void send_hello(fjm_fw_t *fw, uint32_t now_us)
{
    fjm_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = FJM_MSG_HELLO;
    m.u.hello.version = FJM_PROTOCOL_VERSION;
    m.u.hello.fw_version = FJM_FW_VERSION;
    m.u.hello.boot_counter = fw->cfg.boot_counter;
    m.u.hello.link_cpr = fw->cfg.link_cpr;
    m.u.hello.motor_cpr = fw->cfg.motor_cpr;
    m.u.hello.state_period_us = fw->cfg.state_period_us;
    m.u.hello.watchdog_ms = fw->cfg.watchdog_ms;
    m.u.hello.u_max_mv = fw->cfg.u_max_mv;
    fw->last_hello_us = now_us;
    send(fw, &m, now_us);
}

/* Drive the output from the command, the watchdog and the fault state. */
static void apply_output(fjm_fw_t *fw)
{
    int enable = fw->cmd_enable && !(fw->flags & (FJM_FLAG_WATCHDOG | FJM_FLAG_DRIVER_FAULT));
    int16_t mv = enable ? fw->cmd_u_mv : 0;
    if (mv != fw->out_mv || enable != fw->out_enable) {
        fw->hal.set_output(fw->hal.ctx, mv, enable);
        fw->out_mv = mv;
        fw->out_enable = enable;
    }
    if (enable) {
        fw->flags = (uint8_t)(fw->flags | FJM_FLAG_ENABLED);
    } else {
        fw->flags = (uint8_t)(fw->flags & ~FJM_FLAG_ENABLED);
    }
}

void fjm_fw_init(fjm_fw_t *fw, const fjm_fw_config_t *cfg, const fjm_hal_t *hal, uint32_t now_us)
{
    memset(fw, 0, sizeof *fw);
    fw->cfg = *cfg;
    fw->hal = *hal;
    fjm_decoder_init(&fw->dec);
    fw->flags = FJM_FLAG_WATCHDOG; /* no host yet */
    fw->hal.set_output(fw->hal.ctx, 0, 0);
    fw->out_mv = 0;
    fw->out_enable = 0;
    fw->last_cmd_us = now_us;
    fw->last_tick_us = now_us;
    /* A lone delimiter first: ends a frame the reset may have cut, so that it
     * cannot swallow the boot HELLO. */
    {
        static const uint8_t delimiter = 0u;
        (void)fw->hal.uart_write(fw->hal.ctx, &delimiter, 1u);
    }
    send_hello(fw, now_us);
}

void fjm_fw_rx_byte(fjm_fw_t *fw, uint8_t byte)
{
    uint16_t head = fw->rx_head;
    uint16_t next = (uint16_t)((head + 1u) & RX_MASK);
    if (next == fw->rx_tail) {
        fw->rx_lost = fw->rx_lost + 1u;
        return;
    }
    fw->rx_ring[head] = byte;
    fw->rx_head = next;
}

static void trip_watchdog(fjm_fw_t *fw, uint32_t now_us)
{
    if (fw->flags & FJM_FLAG_WATCHDOG) {
        return;
    }
    fw->flags = (uint8_t)(fw->flags | FJM_FLAG_WATCHDOG);
    ++fw->stats.watchdog_trips;
    apply_output(fw);
    raise_error(fw, FJM_ERR_WATCHDOG, (uint32_t)(now_us - fw->last_cmd_us), now_us);
}

static void handle_command(fjm_fw_t *fw, const fjm_command_t *c, uint32_t now_us)
{
    int16_t u = c->u_mv;
    int16_t lim = (int16_t)(fw->cfg.u_max_mv > 32767u ? 32767u : fw->cfg.u_max_mv);
    if (fw->have_cmd && c->seq != fw->last_cmd_seq) {
        uint16_t missed = (uint16_t)(c->seq - (uint16_t)(fw->last_cmd_seq + 1u));
        if (missed != 0u) {
            ++fw->stats.cmd_seq_gaps;
            fw->stats.cmd_missed += missed;
            raise_error(fw, FJM_ERR_CMD_SEQ_GAP, missed, now_us);
        }
    }
    fw->have_cmd = 1;
    fw->last_cmd_seq = c->seq;
    fw->last_cmd_us = now_us;
    fw->flags = (uint8_t)(fw->flags & ~(FJM_FLAG_WATCHDOG | FJM_FLAG_CLAMPED));
    if (u > lim) {
        u = lim;
        fw->flags = (uint8_t)(fw->flags | FJM_FLAG_CLAMPED);
    } else if (u < -lim) {
        u = (int16_t)-lim;
        fw->flags = (uint8_t)(fw->flags | FJM_FLAG_CLAMPED);
    }
    fw->cmd_u_mv = u;
    fw->cmd_enable = (c->flags & FJM_CMD_ENABLE) != 0u;
    apply_output(fw);
}

static uint8_t error_code_of(int status)
{
    switch (status) {
    case FJM_E_CRC: return FJM_ERR_RX_CRC;
    case FJM_E_LENGTH: return FJM_ERR_RX_LENGTH;
    case FJM_E_UNKNOWN: return FJM_ERR_RX_UNKNOWN;
    default: return FJM_ERR_RX_FRAMING;
    }
}

/* Trip when the deadline (last valid command + watchdog_ms) is reached, or,
 * with lookahead_us = the tick period, when the next tick would come after it. */
static void check_watchdog(fjm_fw_t *fw, uint32_t now_us, uint32_t lookahead_us)
{
    uint32_t since = (uint32_t)(now_us - fw->last_cmd_us);
    uint32_t limit = (uint32_t)fw->cfg.watchdog_ms * 1000u;
    if (!fw->have_cmd) {
        return; /* at boot the output is off and WATCHDOG is already set */
    }
    if (since >= limit || (lookahead_us != 0u && since + lookahead_us > limit)) {
        trip_watchdog(fw, now_us);
    }
}

void fjm_fw_poll(fjm_fw_t *fw, uint32_t now_us)
{
    uint32_t lost = fw->rx_lost;
    while (fw->rx_tail != fw->rx_head) {
        uint16_t tail = fw->rx_tail;
        fjm_msg_t msg;
        int r = fjm_decoder_push(&fw->dec, fw->rx_ring[tail], &msg);
        fw->rx_tail = (uint16_t)((tail + 1u) & RX_MASK);
        if (r < 0) {
            ++fw->stats.rx_errors;
            raise_error(fw, error_code_of(r), 0u, now_us);
            fw->flags = (uint8_t)(fw->flags | FJM_FLAG_RX_ERROR);
        } else if (r == 1) {
            if (msg.type == FJM_MSG_COMMAND) {
                ++fw->stats.rx_frames;
                handle_command(fw, &msg.u.command, now_us);
            } else if (msg.type == FJM_MSG_HELLO_REQUEST) {
                ++fw->stats.rx_frames;
                if (msg.u.hello_request.version != FJM_PROTOCOL_VERSION) {
                    raise_error(fw, FJM_ERR_VERSION, msg.u.hello_request.version, now_us);
                }
                send_hello(fw, now_us);
            } else {
                /* an MCU -> host type echoed back at us */
                ++fw->stats.rx_errors;
                raise_error(fw, FJM_ERR_RX_UNKNOWN, msg.type, now_us);
                fw->flags = (uint8_t)(fw->flags | FJM_FLAG_RX_ERROR);
            }
        }
    }
    if (lost != fw->rx_lost_reported) {
        fw->rx_lost_reported = lost;
        raise_error(fw, FJM_ERR_RX_OVERFLOW, lost, now_us);
        fw->flags = (uint8_t)(fw->flags | FJM_FLAG_RX_ERROR);
    }
    check_watchdog(fw, now_us, 0u);
}

static void send_one_error(fjm_fw_t *fw, uint32_t now_us)
{
    uint8_t code;
    uint32_t min_us = (uint32_t)fw->cfg.error_min_interval_ms * 1000u;
    for (code = 1u; code < FJM_ERR_COUNT; ++code) {
        uint16_t bit = (uint16_t)(1u << code);
        if ((fw->err_pending & bit) &&
            (!(fw->err_ever_sent & bit) || (uint32_t)(now_us - fw->err_sent_us[code]) >= min_us)) {
            fjm_msg_t m;
            memset(&m, 0, sizeof m);
            m.type = FJM_MSG_ERROR;
            m.u.error.code = code;
            m.u.error.count = fw->err_count[code];
            m.u.error.t_us = fw->err_t_us[code];
            m.u.error.detail = fw->err_detail[code];
            fw->err_pending = (uint16_t)(fw->err_pending & ~bit);
            fw->err_ever_sent = (uint16_t)(fw->err_ever_sent | bit);
            fw->err_sent_us[code] = now_us;
            send(fw, &m, now_us);
            return;
        }
    }
}

void fjm_fw_tick(fjm_fw_t *fw, uint32_t now_us)
{
    fjm_msg_t m;
    int fault = fw->hal.driver_fault ? fw->hal.driver_fault(fw->hal.ctx) != 0 : 0;
    if (fault && !(fw->flags & FJM_FLAG_DRIVER_FAULT)) {
        fw->flags = (uint8_t)(fw->flags | FJM_FLAG_DRIVER_FAULT);
        raise_error(fw, FJM_ERR_DRIVER_FAULT, 0u, now_us);
    } else if (!fault) {
        fw->flags = (uint8_t)(fw->flags & ~FJM_FLAG_DRIVER_FAULT);
    }
    /* Trip at the last tick before the deadline: the output is off no later than
     * watchdog_ms after the last valid command (effective timeout in
     * (watchdog_ms - period, watchdog_ms]). */
    check_watchdog(fw, now_us, fw->cfg.state_period_us);
    apply_output(fw);

    memset(&m, 0, sizeof m);
    m.type = FJM_MSG_STATE;
    m.u.state.boot = (uint8_t)(fw->cfg.boot_counter & 0xFFu);
    m.u.state.seq = fw->seq;
    m.u.state.t_us = now_us;
    m.u.state.link_counts = fw->hal.read_link_counts(fw->hal.ctx);
    m.u.state.motor_counts = fw->hal.read_motor_counts(fw->hal.ctx);
    m.u.state.cmd_seq = fw->last_cmd_seq;
    m.u.state.u_mv = fw->out_enable ? fw->out_mv : 0;
    m.u.state.flags = fw->flags;
    fw->seq = (uint16_t)(fw->seq + 1u);
    fw->flags = (uint8_t)(fw->flags & ~FJM_FLAG_RX_ERROR);
    send(fw, &m, now_us);

    if (fw->cfg.hello_period_ms != 0u &&
        (uint32_t)(now_us - fw->last_hello_us) >= (uint32_t)fw->cfg.hello_period_ms * 1000u) {
        send_hello(fw, now_us);
    } else if (fw->err_pending) {
        send_one_error(fw, now_us);
    }
    fw->last_tick_us = now_us;
    fw->ticked = 1;
}

uint8_t fjm_fw_flags(const fjm_fw_t *fw)
{
    return fw->flags;
}
