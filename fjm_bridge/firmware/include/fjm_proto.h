/*
 * fjm serial protocol, MCU side: CRC-16, COBS framing, message codec.
 *
 * Portable C99, no HAL, no dynamic memory, no floating point. The wire format
 * is specified in fjm_bridge/PROTOCOL.md; the Python twin is
 * fjm_bridge/fjm_bridge/protocol.py. Both must agree on vectors/frames.txt.
 *
 * Frame on the wire:  COBS( payload || crc16_le(payload) ) || 0x00
 * payload[0] is the message type; all multi-byte fields are little-endian.
 */
#ifndef FJM_PROTO_H
#define FJM_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FJM_PROTOCOL_VERSION 1u

/* Message types: bit 7 set = host -> MCU. */
#define FJM_MSG_STATE 0x01u         /* MCU -> host, every state period */
#define FJM_MSG_HELLO 0x02u         /* MCU -> host, at boot, on request, every hello period */
#define FJM_MSG_ERROR 0x03u         /* MCU -> host, error report */
#define FJM_MSG_COMMAND 0x81u       /* host -> MCU, motor voltage + enable */
#define FJM_MSG_HELLO_REQUEST 0x82u /* host -> MCU, asks for a HELLO */

/* Payload lengths (type byte included, CRC excluded). */
#define FJM_LEN_STATE 21u
#define FJM_LEN_HELLO 24u
#define FJM_LEN_ERROR 12u
#define FJM_LEN_COMMAND 6u
#define FJM_LEN_HELLO_REQUEST 2u
#define FJM_MAX_PAYLOAD 24u

/* Largest encoded frame: payload + CRC + 1 COBS code byte + 0x00 delimiter. */
#define FJM_MAX_FRAME (FJM_MAX_PAYLOAD + 2u + 1u + 1u)
/* Decoders drop anything longer than this between two delimiters. */
#define FJM_DECODER_CAPACITY 64u

/* STATE flags */
#define FJM_FLAG_ENABLED 0x01u      /* H-bridge enabled, PWM driven with u_mv */
#define FJM_FLAG_WATCHDOG 0x02u     /* no valid command within watchdog_ms: output forced off */
#define FJM_FLAG_DRIVER_FAULT 0x04u /* driver reports a fault: output forced off */
#define FJM_FLAG_CLAMPED 0x08u      /* last command exceeded u_max_mv and was clamped */
#define FJM_FLAG_RX_ERROR 0x10u     /* a corrupt frame was received since the last STATE */

/* COMMAND flags */
#define FJM_CMD_ENABLE 0x01u

/* ERROR codes */
#define FJM_ERR_RX_CRC 1u          /* received frame failed the CRC */
#define FJM_ERR_RX_FRAMING 2u      /* COBS error or frame longer than the decoder capacity */
#define FJM_ERR_RX_LENGTH 3u       /* wrong payload length for its type */
#define FJM_ERR_RX_UNKNOWN 4u      /* unknown or wrong-direction message type */
#define FJM_ERR_CMD_SEQ_GAP 5u     /* command sequence jumped; detail = commands missed */
#define FJM_ERR_WATCHDOG 6u        /* watchdog tripped; detail = us since last valid command */
#define FJM_ERR_DRIVER_FAULT 7u    /* driver fault asserted */
#define FJM_ERR_RX_OVERFLOW 8u     /* receive ring full, bytes lost; detail = bytes lost */
#define FJM_ERR_VERSION 9u         /* HELLO_REQUEST with another protocol version; detail = its version */
#define FJM_ERR_TX_OVERFLOW 10u    /* UART could not take a frame; detail = frames dropped */
#define FJM_ERR_COUNT 11u          /* number of codes + 1 (codes are 1..10) */

typedef struct {
    uint8_t boot;         /* boot_counter mod 256: changes on every MCU reset */
    uint16_t seq;         /* +1 per STATE frame, wraps; 0 after a reset */
    uint32_t t_us;        /* MCU time of the encoder sample, us, wraps after 2^32 us */
    int32_t link_counts;  /* link encoder counter */
    int32_t motor_counts; /* motor encoder counter (at the gear output) */
    uint16_t cmd_seq;     /* seq of the last valid COMMAND applied */
    int16_t u_mv;         /* voltage applied to the motor at t_us, mV (0 when off) */
    uint8_t flags;        /* FJM_FLAG_* */
} fjm_state_t;

typedef struct {
    uint8_t version;          /* FJM_PROTOCOL_VERSION */
    uint16_t fw_version;      /* major << 8 | minor */
    uint32_t boot_counter;    /* changes on every reset */
    uint32_t link_cpr;        /* link encoder counts per revolution of the link */
    uint32_t motor_cpr;       /* motor encoder counts per revolution of the gear output */
    uint32_t state_period_us; /* STATE period, us */
    uint16_t watchdog_ms;     /* command watchdog, ms */
    uint16_t u_max_mv;        /* output limit, mV */
} fjm_hello_t;

typedef struct {
    uint8_t code;   /* FJM_ERR_* */
    uint16_t count; /* occurrences of this code since boot, saturating at 65535 */
    uint32_t t_us;  /* MCU time of the latest occurrence */
    uint32_t detail;
} fjm_error_t;

typedef struct {
    uint16_t seq;  /* +1 per COMMAND */
    int16_t u_mv;  /* motor voltage, mV */
    uint8_t flags; /* FJM_CMD_* */
} fjm_command_t;

typedef struct {
    uint8_t version; /* host's FJM_PROTOCOL_VERSION */
} fjm_hello_request_t;

typedef struct {
    uint8_t type; /* FJM_MSG_* */
    union {
        fjm_state_t state;
        fjm_hello_t hello;
        fjm_error_t error;
        fjm_command_t command;
        fjm_hello_request_t hello_request;
    } u;
} fjm_msg_t;

/* Result of decoding one chunk (bytes between two delimiters). */
typedef enum {
    FJM_OK = 0,
    FJM_E_EMPTY = -1,    /* empty chunk (two delimiters in a row): not an error, ignore */
    FJM_E_FRAMING = -2,  /* COBS decoding failed, or chunk too long */
    FJM_E_CRC = -3,      /* CRC mismatch */
    FJM_E_LENGTH = -4,   /* payload length does not match its type */
    FJM_E_UNKNOWN = -5,  /* unknown message type */
    FJM_E_ARG = -6       /* bad argument (encoder side) */
} fjm_status_t;

/* CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740): poly 0x1021, init 0xFFFF,
 * no reflection, xorout 0x0000; check("123456789") = 0x29B1. */
uint16_t fjm_crc16(const uint8_t *data, size_t len);
uint16_t fjm_crc16_update(uint16_t crc, const uint8_t *data, size_t len);

/* COBS encode len bytes into out (capacity >= len + len/254 + 1); returns bytes written.
 * No delimiter is written. */
size_t fjm_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);
/* COBS decode a chunk without delimiter; returns FJM_OK and *out_len, or FJM_E_FRAMING. */
fjm_status_t fjm_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap, size_t *out_len);

/* Serialise a message payload (type byte first, no CRC); returns its length or 0. */
size_t fjm_pack(const fjm_msg_t *msg, uint8_t *payload, size_t cap);
/* Parse a payload (type byte first, CRC already stripped and checked). */
fjm_status_t fjm_unpack(const uint8_t *payload, size_t len, fjm_msg_t *msg);

/* Encode a whole frame: COBS(payload || CRC) || 0x00. Returns its length (<= FJM_MAX_FRAME) or 0. */
size_t fjm_encode(const fjm_msg_t *msg, uint8_t *out, size_t cap);
/* Decode one chunk (without its delimiter) into msg. */
fjm_status_t fjm_decode(const uint8_t *chunk, size_t len, fjm_msg_t *msg);

/* Streaming decoder: push bytes one at a time. */
typedef struct {
    uint8_t buf[FJM_DECODER_CAPACITY];
    uint8_t len;
    uint8_t overflow; /* dropping bytes until the next delimiter */
} fjm_decoder_t;

void fjm_decoder_init(fjm_decoder_t *dec);
/* Returns 1 when msg holds a new message, 0 when more bytes are needed,
 * or a negative fjm_status_t when a chunk ended in error (the decoder is
 * resynchronised at the delimiter; FJM_E_EMPTY is never returned). */
int fjm_decoder_push(fjm_decoder_t *dec, uint8_t byte, fjm_msg_t *msg);

/* Little-endian field helpers (also used by the tests). */
void fjm_put_u16(uint8_t *p, uint16_t v);
void fjm_put_u32(uint8_t *p, uint32_t v);
uint16_t fjm_get_u16(const uint8_t *p);
uint32_t fjm_get_u32(const uint8_t *p);

/* Extend a free-running 16-bit hardware counter to 32 bits. Call at least once
 * per half wrap (32768 counts) of the counter. */
typedef struct {
    uint16_t last;
    int32_t value;
} fjm_extend16_t;
void fjm_extend16_init(fjm_extend16_t *ext, uint16_t raw);
int32_t fjm_extend16(fjm_extend16_t *ext, uint16_t raw);

#ifdef __cplusplus
}
#endif

#endif /* FJM_PROTO_H */
