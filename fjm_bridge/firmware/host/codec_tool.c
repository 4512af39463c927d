/* fjm_codec: the C codec as a line filter, for cross-checks against Python.
 *   D <hex chunk without delimiter>   -> "OK <TYPE> v1 v2 ..." | "ERR <status>"
 *   E <TYPE> v1 v2 ...                -> "<hex frame incl. 00>" | "ERR"
 *   S <hex byte stream>               -> one "M <TYPE> v..." or "X <status>" per chunk, then "END"
 * Field order as in PROTOCOL.md. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fjm_proto.h"

static const char *type_name(uint8_t t)
{
    switch (t) {
    case FJM_MSG_STATE: return "STATE";
    case FJM_MSG_HELLO: return "HELLO";
    case FJM_MSG_ERROR: return "ERROR";
    case FJM_MSG_COMMAND: return "COMMAND";
    case FJM_MSG_HELLO_REQUEST: return "HELLO_REQUEST";
    default: return "?";
    }
}

static void print_msg(const char *tag, const fjm_msg_t *m)
{
    printf("%s %s", tag, type_name(m->type));
    switch (m->type) {
    case FJM_MSG_STATE: {
        const fjm_state_t *s = &m->u.state;
        printf(" %u %u %lu %ld %ld %u %d %u", s->boot, s->seq, (unsigned long)s->t_us, (long)s->link_counts,
               (long)s->motor_counts, s->cmd_seq, s->u_mv, s->flags);
        break;
    }
    case FJM_MSG_HELLO: {
        const fjm_hello_t *h = &m->u.hello;
        printf(" %u %u %lu %lu %lu %lu %u %u", h->version, h->fw_version, (unsigned long)h->boot_counter,
               (unsigned long)h->link_cpr, (unsigned long)h->motor_cpr, (unsigned long)h->state_period_us,
               h->watchdog_ms, h->u_max_mv);
        break;
    }
    case FJM_MSG_ERROR:
        printf(" %u %u %lu %lu", m->u.error.code, m->u.error.count, (unsigned long)m->u.error.t_us,
               (unsigned long)m->u.error.detail);
        break;
    case FJM_MSG_COMMAND:
        printf(" %u %u %d", m->u.command.flags, m->u.command.seq, m->u.command.u_mv);
        break;
    default:
        printf(" %u", m->u.hello_request.version);
        break;
    }
    printf("\n");
}

static size_t unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    unsigned v;
    while (s[0] && s[1] && n < cap && sscanf(s, "%2x", &v) == 1) {
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

int main(void)
{
    static char line[65536];
    static uint8_t buf[32768];
    while (fgets(line, sizeof line, stdin)) {
        char *arg = line + 1;
        while (*arg == ' ') ++arg;
        if (line[0] == 'D') {
            fjm_msg_t m;
            size_t n = unhex(arg, buf, sizeof buf);
            int st = fjm_decode(buf, n, &m);
            if (st == FJM_OK) print_msg("OK", &m);
            else printf("ERR %d\n", st);
        } else if (line[0] == 'E') {
            char name[32];
            long long v[8];
            int k, used = 0;
            fjm_msg_t m;
            uint8_t frame[FJM_MAX_FRAME];
            size_t n;
            memset(&m, 0, sizeof m);
            memset(v, 0, sizeof v);
            if (sscanf(arg, "%31s%n", name, &used) != 1) { printf("ERR\n"); continue; }
            arg += used;
            for (k = 0; k < 8 && sscanf(arg, " %lld%n", &v[k], &used) == 1; ++k) arg += used;
            if (strcmp(name, "STATE") == 0) {
                m.type = FJM_MSG_STATE;
                m.u.state.boot = (uint8_t)v[0]; m.u.state.seq = (uint16_t)v[1]; m.u.state.t_us = (uint32_t)v[2];
                m.u.state.link_counts = (int32_t)v[3]; m.u.state.motor_counts = (int32_t)v[4];
                m.u.state.cmd_seq = (uint16_t)v[5]; m.u.state.u_mv = (int16_t)v[6]; m.u.state.flags = (uint8_t)v[7];
            } else if (strcmp(name, "HELLO") == 0) {
                m.type = FJM_MSG_HELLO;
                m.u.hello.version = (uint8_t)v[0]; m.u.hello.fw_version = (uint16_t)v[1];
                m.u.hello.boot_counter = (uint32_t)v[2]; m.u.hello.link_cpr = (uint32_t)v[3];
                m.u.hello.motor_cpr = (uint32_t)v[4]; m.u.hello.state_period_us = (uint32_t)v[5];
                m.u.hello.watchdog_ms = (uint16_t)v[6]; m.u.hello.u_max_mv = (uint16_t)v[7];
            } else if (strcmp(name, "ERROR") == 0) {
                m.type = FJM_MSG_ERROR;
                m.u.error.code = (uint8_t)v[0]; m.u.error.count = (uint16_t)v[1];
                m.u.error.t_us = (uint32_t)v[2]; m.u.error.detail = (uint32_t)v[3];
            } else if (strcmp(name, "COMMAND") == 0) {
                m.type = FJM_MSG_COMMAND;
                m.u.command.flags = (uint8_t)v[0]; m.u.command.seq = (uint16_t)v[1]; m.u.command.u_mv = (int16_t)v[2];
            } else if (strcmp(name, "HELLO_REQUEST") == 0) {
                m.type = FJM_MSG_HELLO_REQUEST;
                m.u.hello_request.version = (uint8_t)v[0];
            }
            n = fjm_encode(&m, frame, sizeof frame);
            if (n == 0) { printf("ERR\n"); continue; }
            for (k = 0; k < (int)n; ++k) printf("%02x", frame[k]);
            printf("\n");
        } else if (line[0] == 'S') {
            fjm_decoder_t dec;
            size_t n = unhex(arg, buf, sizeof buf), k;
            fjm_decoder_init(&dec);
            for (k = 0; k < n; ++k) {
                fjm_msg_t m;
                int r = fjm_decoder_push(&dec, buf[k], &m);
                if (r == 1) print_msg("M", &m);
                else if (r < 0) printf("X %d\n", r);
            }
            printf("END\n");
        }
        fflush(stdout);
    }
    return 0;
}
