/* C unit tests of the fjm codec and MCU application (host build).
 * Usage: test_fw <path to vectors/frames.txt> */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fjm_fw.h"
#include "fjm_proto.h"

static int g_failed;
static int g_checks;

#define CHECK(cond)                                                             \
    do {                                                                        \
        ++g_checks;                                                             \
        if (!(cond)) {                                                          \
            ++g_failed;                                                         \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
        }                                                                       \
    } while (0)

#define CHECK_EQ(a, b)                                                          \
    do {                                                                        \
        long long va_ = (long long)(a), vb_ = (long long)(b);                   \
        ++g_checks;                                                             \
        if (va_ != vb_) {                                                       \
            ++g_failed;                                                         \
            fprintf(stderr, "%s:%d: %s == %lld, expected %s == %lld\n", __FILE__, __LINE__, #a, va_, #b, vb_); \
        }                                                                       \
    } while (0)

/* ---------------------------------------------------------------- vectors */

static size_t unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    if (strcmp(s, "-") == 0) {
        return 0;
    }
    while (s[0] && s[1] && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1) {
            break;
        }
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static int type_of(const char *name)
{
    if (strcmp(name, "STATE") == 0) return FJM_MSG_STATE;
    if (strcmp(name, "HELLO") == 0) return FJM_MSG_HELLO;
    if (strcmp(name, "ERROR") == 0) return FJM_MSG_ERROR;
    if (strcmp(name, "COMMAND") == 0) return FJM_MSG_COMMAND;
    if (strcmp(name, "HELLO_REQUEST") == 0) return FJM_MSG_HELLO_REQUEST;
    return -1;
}

/* Field values in the order of PROTOCOL.md (and of the Python dataclasses). */
static int msg_from_values(int type, const long long *v, int n, fjm_msg_t *m)
{
    memset(m, 0, sizeof *m);
    m->type = (uint8_t)type;
    switch (type) {
    case FJM_MSG_STATE:
        if (n != 8) return 0;
        m->u.state.boot = (uint8_t)v[0];
        m->u.state.seq = (uint16_t)v[1];
        m->u.state.t_us = (uint32_t)v[2];
        m->u.state.link_counts = (int32_t)v[3];
        m->u.state.motor_counts = (int32_t)v[4];
        m->u.state.cmd_seq = (uint16_t)v[5];
        m->u.state.u_mv = (int16_t)v[6];
        m->u.state.flags = (uint8_t)v[7];
        return 1;
    case FJM_MSG_HELLO:
        if (n != 8) return 0;
        m->u.hello.version = (uint8_t)v[0];
        m->u.hello.fw_version = (uint16_t)v[1];
        m->u.hello.boot_counter = (uint32_t)v[2];
        m->u.hello.link_cpr = (uint32_t)v[3];
        m->u.hello.motor_cpr = (uint32_t)v[4];
        m->u.hello.state_period_us = (uint32_t)v[5];
        m->u.hello.watchdog_ms = (uint16_t)v[6];
        m->u.hello.u_max_mv = (uint16_t)v[7];
        return 1;
    case FJM_MSG_ERROR:
        if (n != 4) return 0;
        m->u.error.code = (uint8_t)v[0];
        m->u.error.count = (uint16_t)v[1];
        m->u.error.t_us = (uint32_t)v[2];
        m->u.error.detail = (uint32_t)v[3];
        return 1;
    case FJM_MSG_COMMAND:
        if (n != 3) return 0;
        m->u.command.flags = (uint8_t)v[0];
        m->u.command.seq = (uint16_t)v[1];
        m->u.command.u_mv = (int16_t)v[2];
        return 1;
    case FJM_MSG_HELLO_REQUEST:
        if (n != 1) return 0;
        m->u.hello_request.version = (uint8_t)v[0];
        return 1;
    default:
        return 0;
    }
}

static int same_msg(const fjm_msg_t *a, const fjm_msg_t *b)
{
    uint8_t pa[FJM_MAX_PAYLOAD], pb[FJM_MAX_PAYLOAD];
    size_t na = fjm_pack(a, pa, sizeof pa), nb = fjm_pack(b, pb, sizeof pb);
    return na == nb && na > 0 && memcmp(pa, pb, na) == 0;
}

static int status_of(const char *kind)
{
    if (strcmp(kind, "framing") == 0) return FJM_E_FRAMING;
    if (strcmp(kind, "crc") == 0) return FJM_E_CRC;
    if (strcmp(kind, "length") == 0) return FJM_E_LENGTH;
    if (strcmp(kind, "unknown") == 0) return FJM_E_UNKNOWN;
    return 99;
}

static void test_vectors(const char *path)
{
    static char line[8192];
    static uint8_t a[2048], b[2048], c[2048];
    int counts[4] = {0, 0, 0, 0};
    FILE *f = fopen(path, "r");
    CHECK(f != NULL);
    if (!f) {
        return;
    }
    while (fgets(line, sizeof line, f)) {
        char kind[16], name[64], x[4096], y[4096];
        if (line[0] == '#' || line[0] == '\n') {
            continue;
        }
        if (sscanf(line, "%15s %63s %4095s %4095s", kind, name, x, y) != 4) {
            fprintf(stderr, "bad vector line: %s", line);
            ++g_failed;
            continue;
        }
        if (strcmp(kind, "CRC") == 0) {
            size_t n = unhex(x, a, sizeof a);
            unsigned expect = (unsigned)strtoul(y, NULL, 16);
            if (fjm_crc16(a, n) != expect) {
                fprintf(stderr, "CRC vector %s: got %04x expected %04x\n", name, fjm_crc16(a, n), expect);
            }
            CHECK_EQ(fjm_crc16(a, n), expect);
            ++counts[0];
        } else if (strcmp(kind, "COBS") == 0) {
            size_t n = unhex(x, a, sizeof a), m = unhex(y, b, sizeof b), k, dn = 0;
            k = fjm_cobs_encode(a, n, c);
            CHECK_EQ(k, m);
            CHECK(memcmp(c, b, m) == 0);
            CHECK_EQ(fjm_cobs_decode(b, m, c, sizeof c, &dn), FJM_OK);
            CHECK_EQ(dn, n);
            CHECK(memcmp(c, a, n) == 0);
            if (k != m || dn != n) {
                fprintf(stderr, "  in COBS vector %s\n", name);
            }
            ++counts[1];
        } else if (strcmp(kind, "FRAME") == 0) {
            long long v[16];
            int nv = 0, type = type_of(y);
            char *p = strstr(line, y) + strlen(y);
            fjm_msg_t want, got;
            size_t n = unhex(x, a, sizeof a), k;
            while (nv < 16) {
                char key[32];
                long long val;
                int used = 0;
                if (sscanf(p, " %31[^=]=%lld%n", key, &val, &used) != 2) {
                    break;
                }
                v[nv++] = val;
                p += used;
            }
            CHECK(type > 0);
            CHECK(msg_from_values(type, v, nv, &want));
            CHECK(n > 1 && a[n - 1] == 0u);
            CHECK_EQ(fjm_decode(a, n - 1u, &got), FJM_OK);
            CHECK(same_msg(&got, &want));
            k = fjm_encode(&want, b, sizeof b);
            CHECK_EQ(k, n);
            CHECK(memcmp(a, b, n) == 0);
            if (!same_msg(&got, &want) || k != n || memcmp(a, b, n) != 0) {
                fprintf(stderr, "  in FRAME vector %s\n", name);
            }
            ++counts[2];
        } else if (strcmp(kind, "BAD") == 0) {
            fjm_msg_t got;
            size_t n = unhex(x, a, sizeof a);
            int st = fjm_decode(a, n, &got);
            if (st != status_of(y)) {
                fprintf(stderr, "BAD vector %s: got %d expected %s\n", name, st, y);
            }
            CHECK_EQ(st, status_of(y));
            ++counts[3];
        } else {
            fprintf(stderr, "unknown vector kind %s\n", kind);
            ++g_failed;
        }
    }
    fclose(f);
    CHECK(counts[0] >= 1 && counts[1] >= 1 && counts[2] >= 5 && counts[3] >= 5);
    printf("vectors: %d CRC, %d COBS, %d FRAME, %d BAD\n", counts[0], counts[1], counts[2], counts[3]);
}

/* ------------------------------------------------------------ codec unit */

static void test_crc_check_value(void)
{
    const uint8_t check[] = {'1', '2', '3', '4', '5', '6', '7', '8', '9'};
    CHECK_EQ(fjm_crc16(check, sizeof check), 0x29B1);
    /* incremental == one shot */
    CHECK_EQ(fjm_crc16_update(fjm_crc16(check, 4), check + 4, 5), 0x29B1);
}

static void test_stream_resync(void)
{
    fjm_decoder_t dec;
    fjm_msg_t m, got;
    uint8_t frame[FJM_MAX_FRAME], garbage[100];
    size_t n, i;
    int r, ok = 0, errs = 0;
    memset(&m, 0, sizeof m);
    m.type = FJM_MSG_COMMAND;
    m.u.command.seq = 7;
    m.u.command.u_mv = -1234;
    m.u.command.flags = FJM_CMD_ENABLE;
    n = fjm_encode(&m, frame, sizeof frame);
    CHECK_EQ(n, 10);
    fjm_decoder_init(&dec);
    /* 100 bytes of garbage without a delimiter overflow the decoder */
    for (i = 0; i < sizeof garbage; ++i) {
        garbage[i] = (uint8_t)(i * 37u + 1u) | 1u;
        r = fjm_decoder_push(&dec, garbage[i], &got);
        CHECK_EQ(r, 0);
    }
    /* the first frame is glued to the garbage and lost, the second one decodes */
    for (i = 0; i < n; ++i) {
        r = fjm_decoder_push(&dec, frame[i], &got);
        if (r == 1) ++ok;
        if (r < 0) ++errs;
    }
    CHECK_EQ(ok, 0);
    CHECK_EQ(errs, 1);
    for (i = 0; i < n; ++i) {
        r = fjm_decoder_push(&dec, frame[i], &got);
        if (r == 1) ++ok;
    }
    CHECK_EQ(ok, 1);
    CHECK(same_msg(&got, &m));
    /* idle delimiters are not errors */
    CHECK_EQ(fjm_decoder_push(&dec, 0, &got), 0);
    CHECK_EQ(fjm_decoder_push(&dec, 0, &got), 0);
    /* every single-bit flip of the frame is rejected */
    for (i = 0; i < (n - 1u) * 8u; ++i) {
        uint8_t bad[FJM_MAX_FRAME];
        size_t j;
        int accepted = 0;
        memcpy(bad, frame, n);
        bad[i / 8u] ^= (uint8_t)(1u << (i % 8u));
        fjm_decoder_push(&dec, 0, &got);
        for (j = 0; j < n; ++j) {
            if (fjm_decoder_push(&dec, bad[j], &got) == 1) accepted = 1;
        }
        CHECK(!accepted);
    }
}

static void test_extend16(void)
{
    fjm_extend16_t e;
    fjm_extend16_init(&e, 65530u);
    CHECK_EQ(fjm_extend16(&e, 65535u), 5);
    CHECK_EQ(fjm_extend16(&e, 4u), 10);     /* wrapped forward */
    CHECK_EQ(fjm_extend16(&e, 65526u), -4); /* wrapped backward */
    CHECK_EQ(fjm_extend16(&e, 30000u), 30006);
}

/* --------------------------------------------------------------- fw unit */

typedef struct {
    int32_t link, motor;
    int16_t out_mv;
    int out_enable;
    int out_calls;
    int fault;
    int uart_full;
    uint8_t tx[8192];
    size_t tx_len;
} fake_t;

static int32_t f_link(void *c) { return ((fake_t *)c)->link; }
static int32_t f_motor(void *c) { return ((fake_t *)c)->motor; }
static void f_out(void *c, int16_t mv, int en)
{
    fake_t *f = (fake_t *)c;
    f->out_mv = mv;
    f->out_enable = en;
    ++f->out_calls;
}
static int f_write(void *c, const uint8_t *d, uint16_t n)
{
    fake_t *f = (fake_t *)c;
    if (f->uart_full || f->tx_len + n > sizeof f->tx) {
        return 0;
    }
    memcpy(f->tx + f->tx_len, d, n);
    f->tx_len += n;
    return 1;
}
static int f_fault(void *c) { return ((fake_t *)c)->fault; }

/* Decode everything the firmware sent since the last call. */
static int drain(fake_t *f, fjm_msg_t *msgs, int cap)
{
    fjm_decoder_t dec;
    size_t i;
    int n = 0;
    fjm_decoder_init(&dec);
    for (i = 0; i < f->tx_len; ++i) {
        fjm_msg_t m;
        if (fjm_decoder_push(&dec, f->tx[i], &m) == 1 && n < cap) {
            msgs[n++] = m;
        }
    }
    f->tx_len = 0;
    return n;
}

static const fjm_msg_t *find(const fjm_msg_t *msgs, int n, uint8_t type)
{
    int i;
    for (i = n - 1; i >= 0; --i) {
        if (msgs[i].type == type) return &msgs[i];
    }
    return NULL;
}

static void send_cmd(fjm_fw_t *fw, uint16_t seq, int16_t mv, int enable, uint32_t now, int corrupt)
{
    fjm_msg_t m;
    uint8_t frame[FJM_MAX_FRAME];
    size_t n, i;
    memset(&m, 0, sizeof m);
    m.type = FJM_MSG_COMMAND;
    m.u.command.seq = seq;
    m.u.command.u_mv = mv;
    m.u.command.flags = enable ? FJM_CMD_ENABLE : 0u;
    n = fjm_encode(&m, frame, sizeof frame);
    if (corrupt) {
        frame[3] ^= 0x10u;
    }
    for (i = 0; i < n; ++i) {
        fjm_fw_rx_byte(fw, frame[i]);
    }
    fjm_fw_poll(fw, now);
}

static void setup(fjm_fw_t *fw, fake_t *f, fjm_hal_t *hal, fjm_fw_config_t *cfg, uint32_t t0)
{
    memset(f, 0, sizeof *f);
    hal->read_link_counts = f_link;
    hal->read_motor_counts = f_motor;
    hal->set_output = f_out;
    hal->uart_write = f_write;
    hal->driver_fault = f_fault;
    hal->ctx = f;
    fjm_fw_default_config(cfg);
    cfg->boot_counter = 0x1234u;
    fjm_fw_init(fw, cfg, hal, t0);
}

static void test_fw_boot_and_state(void)
{
    static fjm_fw_t fw;
    fake_t f;
    fjm_hal_t hal;
    fjm_fw_config_t cfg;
    fjm_msg_t msgs[64];
    const fjm_msg_t *h, *s;
    int n;
    setup(&fw, &f, &hal, &cfg, 1000u);
    CHECK_EQ(f.out_enable, 0);
    CHECK_EQ(f.out_mv, 0);
    n = drain(&f, msgs, 64);
    CHECK_EQ(n, 1);
    h = find(msgs, n, FJM_MSG_HELLO);
    CHECK(h != NULL);
    if (h) {
        CHECK_EQ(h->u.hello.version, FJM_PROTOCOL_VERSION);
        CHECK_EQ(h->u.hello.boot_counter, 0x1234u);
        CHECK_EQ(h->u.hello.link_cpr, 4000);
        CHECK_EQ(h->u.hello.motor_cpr, 16896);
        CHECK_EQ(h->u.hello.state_period_us, 2500);
        CHECK_EQ(h->u.hello.watchdog_ms, 50);
    }
    f.link = -77;
    f.motor = 123456;
    fjm_fw_tick(&fw, 3500u);
    fjm_fw_tick(&fw, 6000u);
    n = drain(&f, msgs, 64);
    CHECK_EQ(n, 2);
    s = find(msgs, n, FJM_MSG_STATE);
    CHECK(s != NULL);
    if (s) {
        CHECK_EQ(msgs[0].u.state.seq, 0);
        CHECK_EQ(s->u.state.seq, 1);
        CHECK_EQ(s->u.state.boot, 0x34);
        CHECK_EQ(s->u.state.t_us, 6000u);
        CHECK_EQ(s->u.state.link_counts, -77);
        CHECK_EQ(s->u.state.motor_counts, 123456);
        CHECK_EQ(s->u.state.u_mv, 0);
        CHECK(s->u.state.flags & FJM_FLAG_WATCHDOG); /* no host yet */
        CHECK(!(s->u.state.flags & FJM_FLAG_ENABLED));
    }
}

static void test_fw_command_clamp_enable(void)
{
    static fjm_fw_t fw;
    fake_t f;
    fjm_hal_t hal;
    fjm_fw_config_t cfg;
    fjm_msg_t msgs[64];
    const fjm_msg_t *s;
    int n;
    setup(&fw, &f, &hal, &cfg, 0u);
    send_cmd(&fw, 1, 5000, 1, 100u, 0);
    CHECK_EQ(f.out_enable, 1);
    CHECK_EQ(f.out_mv, 5000);
    send_cmd(&fw, 2, 20000, 1, 200u, 0); /* above u_max = 12 V */
    CHECK_EQ(f.out_mv, 12000);
    fjm_fw_tick(&fw, 2500u);
    n = drain(&f, msgs, 64);
    s = find(msgs, n, FJM_MSG_STATE);
    CHECK(s != NULL);
    if (s) {
        CHECK_EQ(s->u.state.u_mv, 12000);
        CHECK_EQ(s->u.state.cmd_seq, 2);
        CHECK(s->u.state.flags & FJM_FLAG_CLAMPED);
        CHECK(s->u.state.flags & FJM_FLAG_ENABLED);
        CHECK(!(s->u.state.flags & FJM_FLAG_WATCHDOG));
    }
    send_cmd(&fw, 3, -32768, 1, 300u, 0);
    CHECK_EQ(f.out_mv, -12000);
    send_cmd(&fw, 4, 3000, 0, 400u, 0); /* disable: output off whatever the voltage */
    CHECK_EQ(f.out_enable, 0);
    CHECK_EQ(f.out_mv, 0);
    fjm_fw_tick(&fw, 5000u);
    n = drain(&f, msgs, 64);
    s = find(msgs, n, FJM_MSG_STATE);
    CHECK(s && s->u.state.u_mv == 0 && !(s->u.state.flags & FJM_FLAG_ENABLED));
}

static void test_fw_watchdog(void)
{
    static fjm_fw_t fw;
    fake_t f;
    fjm_hal_t hal;
    fjm_fw_config_t cfg;
    fjm_msg_t msgs[256];
    const fjm_msg_t *e;
    uint32_t t, t_off = 0;
    int n;
    /* start near the 32-bit wrap so the deadline arithmetic wraps too */
    uint32_t t0 = 0xFFFFFFFFu - 20000u;
    setup(&fw, &f, &hal, &cfg, t0);
    send_cmd(&fw, 1, 6000, 1, t0 + 1000u, 0);
    CHECK_EQ(f.out_enable, 1);
    /* ticks every 2.5 ms, no more commands */
    for (t = t0 + 2500u; (uint32_t)(t - t0) < 200000u; t += 2500u) {
        fjm_fw_tick(&fw, t);
        if (!f.out_enable && t_off == 0) {
            t_off = t;
        }
    }
    CHECK(t_off != 0);
    /* off no later than 50 ms after the last command, and not more than a period early */
    CHECK((uint32_t)(t_off - (t0 + 1000u)) <= 50000u);
    CHECK((uint32_t)(t_off - (t0 + 1000u)) > 47500u);
    CHECK_EQ(fw.stats.watchdog_trips, 1);
    n = drain(&f, msgs, 256);
    e = find(msgs, n, FJM_MSG_ERROR);
    CHECK(e && e->u.error.code == FJM_ERR_WATCHDOG && e->u.error.count == 1);
    CHECK(find(msgs, n, FJM_MSG_STATE)->u.state.flags & FJM_FLAG_WATCHDOG);
    /* a new valid command re-enables */
    send_cmd(&fw, 2, 1000, 1, t, 0);
    CHECK_EQ(f.out_enable, 1);
    CHECK(!(fjm_fw_flags(&fw) & FJM_FLAG_WATCHDOG));
    /* the poll path trips exactly at the deadline, without waiting for a tick */
    fjm_fw_poll(&fw, t + 49999u);
    CHECK_EQ(f.out_enable, 1);
    fjm_fw_poll(&fw, t + 50000u);
    CHECK_EQ(f.out_enable, 0);
    /* a corrupt command does not feed the watchdog */
    setup(&fw, &f, &hal, &cfg, 0u);
    send_cmd(&fw, 1, 1000, 1, 0u, 0);
    send_cmd(&fw, 2, 1000, 1, 40000u, 1);
    fjm_fw_poll(&fw, 50000u);
    CHECK_EQ(f.out_enable, 0);
}

static void test_fw_errors(void)
{
    static fjm_fw_t fw;
    fake_t f;
    fjm_hal_t hal;
    fjm_fw_config_t cfg;
    fjm_msg_t msgs[256];
    const fjm_msg_t *e, *s;
    int n, i, crc_reports = 0;
    setup(&fw, &f, &hal, &cfg, 0u);
    drain(&f, msgs, 256);
    send_cmd(&fw, 1, 2000, 1, 100u, 0);
    send_cmd(&fw, 2, 9000, 1, 200u, 1); /* corrupt: ignored, output keeps 2 V */
    CHECK_EQ(f.out_mv, 2000);
    CHECK_EQ(fw.stats.rx_errors, 1);
    fjm_fw_tick(&fw, 2500u);
    n = drain(&f, msgs, 256);
    s = find(msgs, n, FJM_MSG_STATE);
    e = find(msgs, n, FJM_MSG_ERROR);
    CHECK(s && (s->u.state.flags & FJM_FLAG_RX_ERROR));
    CHECK(e && e->u.error.code == FJM_ERR_RX_CRC && e->u.error.count == 1);
    /* the next STATE has the RX_ERROR flag cleared */
    fjm_fw_tick(&fw, 5000u);
    n = drain(&f, msgs, 256);
    s = find(msgs, n, FJM_MSG_STATE);
    CHECK(s && !(s->u.state.flags & FJM_FLAG_RX_ERROR));
    /* sequence gap: 3 -> 7 misses 3 commands (seq 2 was corrupt, so 2 -> 3 is fine... 1 -> 3 misses 1) */
    send_cmd(&fw, 3, 2000, 1, 6000u, 0);
    send_cmd(&fw, 7, 2000, 1, 7000u, 0);
    CHECK_EQ(fw.stats.cmd_seq_gaps, 2);
    CHECK_EQ(fw.stats.cmd_missed, 1 + 3);
    /* rate limit: many CRC errors within 100 ms give one report, with the latest count */
    for (i = 0; i < 20; ++i) {
        send_cmd(&fw, (uint16_t)(8 + i), 2000, 1, 10000u + (uint32_t)i * 2500u, 1);
        fjm_fw_tick(&fw, 10000u + (uint32_t)i * 2500u);
    }
    n = drain(&f, msgs, 256);
    for (i = 0; i < n; ++i) {
        if (msgs[i].type == FJM_MSG_ERROR && msgs[i].u.error.code == FJM_ERR_RX_CRC) ++crc_reports;
    }
    CHECK(crc_reports <= 1);
    fjm_fw_tick(&fw, 200000u);
    n = drain(&f, msgs, 256);
    e = NULL;
    for (i = 0; i < n; ++i) {
        if (msgs[i].type == FJM_MSG_ERROR && msgs[i].u.error.code == FJM_ERR_RX_CRC) e = &msgs[i];
    }
    CHECK(e && e->u.error.count == 21);
    /* driver fault: output off while asserted */
    setup(&fw, &f, &hal, &cfg, 0u);
    send_cmd(&fw, 1, 4000, 1, 100u, 0);
    f.fault = 1;
    fjm_fw_tick(&fw, 2500u);
    CHECK_EQ(f.out_enable, 0);
    n = drain(&f, msgs, 256);
    s = find(msgs, n, FJM_MSG_STATE);
    CHECK(s && (s->u.state.flags & FJM_FLAG_DRIVER_FAULT) && s->u.state.u_mv == 0);
    send_cmd(&fw, 2, 4000, 1, 3000u, 0);
    CHECK_EQ(f.out_enable, 0);
    f.fault = 0;
    fjm_fw_tick(&fw, 5000u);
    CHECK_EQ(f.out_enable, 1);
    /* HELLO_REQUEST with another version: HELLO anyway, plus a VERSION error */
    {
        fjm_msg_t m;
        uint8_t frame[FJM_MAX_FRAME];
        size_t k, j;
        memset(&m, 0, sizeof m);
        m.type = FJM_MSG_HELLO_REQUEST;
        m.u.hello_request.version = 9;
        k = fjm_encode(&m, frame, sizeof frame);
        drain(&f, msgs, 256);
        for (j = 0; j < k; ++j) fjm_fw_rx_byte(&fw, frame[j]);
        fjm_fw_poll(&fw, 6000u);
        n = drain(&f, msgs, 256);
        CHECK(find(msgs, n, FJM_MSG_HELLO) != NULL);
        fjm_fw_tick(&fw, 7500u);
        n = drain(&f, msgs, 256);
        e = find(msgs, n, FJM_MSG_ERROR);
        CHECK(e && e->u.error.code == FJM_ERR_VERSION && e->u.error.detail == 9);
    }
    /* receive ring overflow is counted, then reported */
    for (i = 0; i < 300; ++i) fjm_fw_rx_byte(&fw, 0x55u);
    CHECK(fw.rx_lost > 0u);
    fjm_fw_poll(&fw, 8000u);
    CHECK(fw.err_count[FJM_ERR_RX_OVERFLOW] == 1);
    /* UART full: frame dropped and counted */
    f.uart_full = 1;
    fjm_fw_tick(&fw, 10000u);
    CHECK(fw.stats.tx_dropped >= 1u);
    f.uart_full = 0;
}

static void test_fw_periodic_hello(void)
{
    static fjm_fw_t fw;
    fake_t f;
    fjm_hal_t hal;
    fjm_fw_config_t cfg;
    fjm_msg_t msgs[1024];
    int n, i, hellos = 0, states = 0;
    uint32_t t;
    setup(&fw, &f, &hal, &cfg, 0u);
    for (t = 2500u; t <= 2000000u; t += 2500u) {
        fjm_fw_tick(&fw, t);
        if (f.tx_len > 7000u) {
            n = drain(&f, msgs, 1024);
            for (i = 0; i < n; ++i) {
                hellos += msgs[i].type == FJM_MSG_HELLO;
                states += msgs[i].type == FJM_MSG_STATE;
            }
        }
    }
    n = drain(&f, msgs, 1024);
    for (i = 0; i < n; ++i) {
        hellos += msgs[i].type == FJM_MSG_HELLO;
        states += msgs[i].type == FJM_MSG_STATE;
    }
    CHECK_EQ(states, 800);
    CHECK_EQ(hellos, 3); /* boot, 1 s, 2 s */
}

/* PROTOCOL.md 5, answers 2, 3 and 7: the first COMMAND after a boot is no gap whatever its seq;
 * WATCHDOG is set at boot without an ERROR 6; a code's first ERROR goes out at the next tick. */
static void test_fw_boot_answers(void)
{
    static fjm_fw_t fw;
    fake_t f;
    fjm_hal_t hal;
    fjm_fw_config_t cfg;
    fjm_msg_t msgs[256];
    const fjm_msg_t *e, *s;
    int n, i, watchdog_errors = 0;
    uint32_t t;
    setup(&fw, &f, &hal, &cfg, 0u);
    /* 2 s at boot without a host: WATCHDOG set all along, and never an ERROR 6 */
    for (t = 2500u; t <= 2000000u; t += 2500u) {
        fjm_fw_tick(&fw, t);
        fjm_fw_poll(&fw, t + 1000u);
        n = drain(&f, msgs, 256);
        for (i = 0; i < n; ++i) {
            watchdog_errors += msgs[i].type == FJM_MSG_ERROR && msgs[i].u.error.code == FJM_ERR_WATCHDOG;
            if (msgs[i].type == FJM_MSG_STATE) CHECK(msgs[i].u.state.flags & FJM_FLAG_WATCHDOG);
        }
    }
    CHECK_EQ(watchdog_errors, 0);
    CHECK_EQ(fw.stats.watchdog_trips, 0);
    /* the host's seq keeps counting across the MCU's boot: seq 5000 first is not a gap */
    send_cmd(&fw, 5000u, 1000, 1, 2001000u, 0);
    CHECK_EQ(fw.stats.cmd_seq_gaps, 0);
    CHECK_EQ(fw.err_count[FJM_ERR_CMD_SEQ_GAP], 0);
    CHECK_EQ(f.out_enable, 1);
    send_cmd(&fw, 5001u, 1000, 1, 2001500u, 0);
    CHECK_EQ(fw.stats.cmd_seq_gaps, 0);
    send_cmd(&fw, 5003u, 1000, 1, 2002000u, 0);   /* from here on gaps count */
    CHECK_EQ(fw.stats.cmd_seq_gaps, 1);
    /* that gap's ERROR 5 is its first: it goes out with the very next STATE (no HELLO due) */
    fjm_fw_tick(&fw, 2002500u);
    n = drain(&f, msgs, 256);
    e = find(msgs, n, FJM_MSG_ERROR);
    s = find(msgs, n, FJM_MSG_STATE);
    CHECK(s != NULL);
    CHECK(e && e->u.error.code == FJM_ERR_CMD_SEQ_GAP && e->u.error.count == 1 && e->u.error.detail == 1);
    /* the watchdog's first trip after commands is reported at once too */
    for (t = 2005000u; t <= 2060000u; t += 2500u) {
        fjm_fw_tick(&fw, t);
        n = drain(&f, msgs, 256);
        e = find(msgs, n, FJM_MSG_ERROR);
        if (fw.stats.watchdog_trips) break;
    }
    CHECK_EQ(fw.stats.watchdog_trips, 1);
    CHECK(e && e->u.error.code == FJM_ERR_WATCHDOG && e->u.error.count == 1);
}

int main(int argc, char **argv)
{
    test_crc_check_value();
    test_stream_resync();
    test_extend16();
    test_fw_boot_and_state();
    test_fw_command_clamp_enable();
    test_fw_watchdog();
    test_fw_errors();
    test_fw_periodic_hello();
    test_fw_boot_answers();
    if (argc > 1) {
        test_vectors(argv[1]);
    } else {
        fprintf(stderr, "usage: %s vectors/frames.txt\n", argv[0]);
        ++g_failed;
    }
    printf("%d checks, %d failed\n", g_checks, g_failed);
    return g_failed ? 1 : 0;
}
