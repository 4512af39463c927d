/* fjm serial protocol codec, portable C99. See fjm_proto.h and PROTOCOL.md. */
#include "fjm_proto.h"

#include <string.h>

uint16_t fjm_crc16_update(uint16_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    int bit;
    for (i = 0; i < len; ++i) {
        crc = (uint16_t)(crc ^ (uint16_t)((uint16_t)data[i] << 8));
        for (bit = 0; bit < 8; ++bit) {
            if (crc & 0x8000u) {
                crc = (uint16_t)((uint16_t)(crc << 1) ^ 0x1021u);
            } else {
                crc = (uint16_t)(crc << 1);
            }
        }
    }
    return crc;
}

uint16_t fjm_crc16(const uint8_t *data, size_t len)
{
    return fjm_crc16_update(0xFFFFu, data, len);
}

size_t fjm_cobs_encode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t read = 0;
    size_t write = 1;
    size_t code_at = 0;
    uint8_t code = 1;
    while (read < len) {
        if (in[read] == 0u) {
            out[code_at] = code;
            code = 1;
            code_at = write++;
            ++read;
        } else {
            out[write++] = in[read++];
            ++code;
            if (code == 0xFFu) {
                out[code_at] = code;
                code = 1;
                code_at = write;
                if (read < len) {
                    ++write;
                } else {
                    /* 254 non-zero bytes at the very end: no trailing code byte */
                    return write;
                }
            }
        }
    }
    out[code_at] = code;
    return write;
}

fjm_status_t fjm_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap, size_t *out_len)
{
    size_t read = 0;
    size_t write = 0;
    while (read < len) {
        uint8_t code = in[read];
        size_t i;
        if (code == 0u) {
            return FJM_E_FRAMING;
        }
        if (read + code > len) {
            return FJM_E_FRAMING; /* block runs past the end of the chunk */
        }
        ++read;
        for (i = 1; i < code; ++i) {
            if (in[read] == 0u || write >= cap) {
                return FJM_E_FRAMING;
            }
            out[write++] = in[read++];
        }
        if (code < 0xFFu && read < len) {
            if (write >= cap) {
                return FJM_E_FRAMING;
            }
            out[write++] = 0u;
        }
    }
    *out_len = write;
    return FJM_OK;
}

void fjm_put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

void fjm_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

uint16_t fjm_get_u16(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

uint32_t fjm_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Two's complement conversions without implementation-defined casts. */
static uint32_t from_i32(int32_t v)
{
    return v < 0 ? (uint32_t)(-(v + 1)) ^ 0xFFFFFFFFu : (uint32_t)v;
}

static int32_t to_i32(uint32_t v)
{
    return v & 0x80000000u ? -(int32_t)(v ^ 0xFFFFFFFFu) - 1 : (int32_t)v;
}

static uint16_t from_i16(int16_t v)
{
    return v < 0 ? (uint16_t)((uint16_t)(-(v + 1)) ^ 0xFFFFu) : (uint16_t)v;
}

static int16_t to_i16(uint16_t v)
{
    return v & 0x8000u ? (int16_t)(-(int16_t)(v ^ 0xFFFFu) - 1) : (int16_t)v;
}

static size_t payload_length(uint8_t type)
{
    switch (type) {
    case FJM_MSG_STATE: return FJM_LEN_STATE;
    case FJM_MSG_HELLO: return FJM_LEN_HELLO;
    case FJM_MSG_ERROR: return FJM_LEN_ERROR;
    case FJM_MSG_COMMAND: return FJM_LEN_COMMAND;
    case FJM_MSG_HELLO_REQUEST: return FJM_LEN_HELLO_REQUEST;
    default: return 0;
    }
}

size_t fjm_pack(const fjm_msg_t *msg, uint8_t *p, size_t cap)
{
    size_t n = payload_length(msg->type);
    if (n == 0u || cap < n) {
        return 0;
    }
    p[0] = msg->type;
    switch (msg->type) {
    case FJM_MSG_STATE: {
        const fjm_state_t *s = &msg->u.state;
        p[1] = s->boot;
        fjm_put_u16(p + 2, s->seq);
        fjm_put_u32(p + 4, s->t_us);
        fjm_put_u32(p + 8, from_i32(s->link_counts));
        fjm_put_u32(p + 12, from_i32(s->motor_counts));
        fjm_put_u16(p + 16, s->cmd_seq);
        fjm_put_u16(p + 18, from_i16(s->u_mv));
        p[20] = s->flags;
        break;
    }
    case FJM_MSG_HELLO: {
        const fjm_hello_t *h = &msg->u.hello;
        p[1] = h->version;
        fjm_put_u16(p + 2, h->fw_version);
        fjm_put_u32(p + 4, h->boot_counter);
        fjm_put_u32(p + 8, h->link_cpr);
        fjm_put_u32(p + 12, h->motor_cpr);
        fjm_put_u32(p + 16, h->state_period_us);
        fjm_put_u16(p + 20, h->watchdog_ms);
        fjm_put_u16(p + 22, h->u_max_mv);
        break;
    }
    case FJM_MSG_ERROR: {
        const fjm_error_t *e = &msg->u.error;
        p[1] = e->code;
        fjm_put_u16(p + 2, e->count);
        fjm_put_u32(p + 4, e->t_us);
        fjm_put_u32(p + 8, e->detail);
        break;
    }
    case FJM_MSG_COMMAND: {
        const fjm_command_t *c = &msg->u.command;
        p[1] = c->flags;
        fjm_put_u16(p + 2, c->seq);
        fjm_put_u16(p + 4, from_i16(c->u_mv));
        break;
    }
    default: /* FJM_MSG_HELLO_REQUEST */
        p[1] = msg->u.hello_request.version;
        break;
    }
    return n;
}

fjm_status_t fjm_unpack(const uint8_t *p, size_t len, fjm_msg_t *msg)
{
    size_t n;
    if (len == 0u) {
        return FJM_E_LENGTH;
    }
    n = payload_length(p[0]);
    if (n == 0u) {
        return FJM_E_UNKNOWN;
    }
    if (len != n) {
        return FJM_E_LENGTH;
    }
    memset(msg, 0, sizeof *msg);
    msg->type = p[0];
    switch (p[0]) {
    case FJM_MSG_STATE: {
        fjm_state_t *s = &msg->u.state;
        s->boot = p[1];
        s->seq = fjm_get_u16(p + 2);
        s->t_us = fjm_get_u32(p + 4);
        s->link_counts = to_i32(fjm_get_u32(p + 8));
        s->motor_counts = to_i32(fjm_get_u32(p + 12));
        s->cmd_seq = fjm_get_u16(p + 16);
        s->u_mv = to_i16(fjm_get_u16(p + 18));
        s->flags = p[20];
        break;
    }
    case FJM_MSG_HELLO: {
        fjm_hello_t *h = &msg->u.hello;
        h->version = p[1];
        h->fw_version = fjm_get_u16(p + 2);
        h->boot_counter = fjm_get_u32(p + 4);
        h->link_cpr = fjm_get_u32(p + 8);
        h->motor_cpr = fjm_get_u32(p + 12);
        h->state_period_us = fjm_get_u32(p + 16);
        h->watchdog_ms = fjm_get_u16(p + 20);
        h->u_max_mv = fjm_get_u16(p + 22);
        break;
    }
    case FJM_MSG_ERROR: {
        fjm_error_t *e = &msg->u.error;
        e->code = p[1];
        e->count = fjm_get_u16(p + 2);
        e->t_us = fjm_get_u32(p + 4);
        e->detail = fjm_get_u32(p + 8);
        break;
    }
    case FJM_MSG_COMMAND: {
        fjm_command_t *c = &msg->u.command;
        c->flags = p[1];
        c->seq = fjm_get_u16(p + 2);
        c->u_mv = to_i16(fjm_get_u16(p + 4));
        break;
    }
    default:
        msg->u.hello_request.version = p[1];
        break;
    }
    return FJM_OK;
}

size_t fjm_encode(const fjm_msg_t *msg, uint8_t *out, size_t cap)
{
    uint8_t raw[FJM_MAX_PAYLOAD + 2u];
    size_t n = fjm_pack(msg, raw, FJM_MAX_PAYLOAD);
    size_t m;
    uint16_t crc;
    if (n == 0u || cap < n + 4u) {
        return 0;
    }
    crc = fjm_crc16(raw, n);
    fjm_put_u16(raw + n, crc);
    m = fjm_cobs_encode(raw, n + 2u, out);
    out[m] = 0u;
    return m + 1u;
}

fjm_status_t fjm_decode(const uint8_t *chunk, size_t len, fjm_msg_t *msg)
{
    uint8_t raw[FJM_DECODER_CAPACITY];
    size_t n = 0;
    if (len == 0u) {
        return FJM_E_EMPTY;
    }
    if (len > FJM_DECODER_CAPACITY) {
        return FJM_E_FRAMING;
    }
    if (fjm_cobs_decode(chunk, len, raw, sizeof raw, &n) != FJM_OK) {
        return FJM_E_FRAMING;
    }
    if (n < 3u) {
        return FJM_E_LENGTH; /* not even a type byte and a CRC */
    }
    if (fjm_crc16(raw, n - 2u) != fjm_get_u16(raw + n - 2u)) {
        return FJM_E_CRC;
    }
    return fjm_unpack(raw, n - 2u, msg);
}

void fjm_decoder_init(fjm_decoder_t *dec)
{
    dec->len = 0;
    dec->overflow = 0;
}

int fjm_decoder_push(fjm_decoder_t *dec, uint8_t byte, fjm_msg_t *msg)
{
    fjm_status_t st;
    if (byte != 0u) {
        if (dec->overflow) {
            return 0;
        }
        if (dec->len >= FJM_DECODER_CAPACITY) {
            dec->overflow = 1;
            dec->len = 0;
            return 0;
        }
        dec->buf[dec->len++] = byte;
        return 0;
    }
    /* delimiter */
    if (dec->overflow) {
        dec->overflow = 0;
        dec->len = 0;
        return FJM_E_FRAMING;
    }
    st = fjm_decode(dec->buf, dec->len, msg);
    dec->len = 0;
    if (st == FJM_OK) {
        return 1;
    }
    return st == FJM_E_EMPTY ? 0 : (int)st;
}

void fjm_extend16_init(fjm_extend16_t *ext, uint16_t raw)
{
    ext->last = raw;
    ext->value = 0;
}

int32_t fjm_extend16(fjm_extend16_t *ext, uint16_t raw)
{
    uint16_t diff = (uint16_t)(raw - ext->last);
    int32_t delta = diff & 0x8000u ? -(int32_t)(uint16_t)(0u - diff) : (int32_t)diff;
    ext->last = raw;
    ext->value = (int32_t)((uint32_t)ext->value + (uint32_t)delta); /* wraps like the hardware */
    return ext->value;
}
