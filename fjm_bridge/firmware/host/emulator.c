/*
 * fjm device emulator: the MCU firmware (src/fjm_fw.c, src/fjm_proto.c) on a
 * POSIX host, speaking the protocol over a pseudo-terminal.
 *
 * The plant is not simulated here: at every state tick and before every
 * change of the output voltage the emulator asks a plant process for the
 * encoder counts over a pipe (fjm_bridge.emulator serves fjm_sim.plant.Plant,
 * the one plant implementation of the project):
 *     request  (emulator -> plant): double u [V], double dt [s]      (16 bytes, native)
 *     reply    (plant -> emulator): int32 link_counts, int32 motor_counts (8 bytes, native)
 * With --plant pattern no plant process is used: link = tick index,
 * motor = -tick index (benchmarks).
 *
 * Control commands on stdin, one per line (see usage()); events on stdout:
 *     PTY <path>            the serial port (also after a replug)
 *     LINK <path>           stable symlink to it (--link)
 *     EVENT <name> k=v ...  reset, watchdog, stall, disconnect, reconnect, ...
 *     STATS k=v ...         answer to "stats"
 */
#define _DEFAULT_SOURCE 1
#define _GNU_SOURCE 1

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>
#ifdef __linux__
#include <sys/prctl.h>
#endif

#include "fjm_fw.h"
#include "fjm_proto.h"

/* ------------------------------------------------------------- options */

typedef struct {
    double rate_hz;
    unsigned baud;
    int pace;
    double delay_ms;
    double drop_tx, corrupt_tx, drop_rx, corrupt_rx;
    const char *link_path;
    const char *tx_log_path;
    const char *rx_log_path;
    int plant_rd, plant_wr; /* -1: pattern */
    unsigned boot_ms;
    unsigned long long seed;
    uint32_t t0_us;
    int rt_priority;
    fjm_fw_config_t cfg;
} opts_t;

/* ---------------------------------------------------------------- state */

#define TXQ 2048
typedef struct {
    uint8_t data[FJM_MAX_FRAME];
    uint8_t len;
    int64_t release_ns;
    int is_state;
    fjm_state_t state; /* the values sent, before fault injection */
    int corrupted;
} txframe_t;

static opts_t O;
static fjm_fw_t FW;
static fjm_hal_t HAL;
static volatile sig_atomic_t g_quit;

static int g_master = -1, g_slave = -1;
static char g_pty[256];
static int g_connected;
static int64_t g_reconnect_ns;

static txframe_t g_txq[TXQ];
static unsigned g_txq_head, g_txq_len;
static int64_t g_line_free_ns;
static FILE *g_txlog;
static FILE *g_rxlog;
static fjm_decoder_t g_rxlog_dec;

static int64_t g_epoch_ns;   /* MCU time origin: restarts at every reset */
static int64_t g_stall_until_ns;
static int64_t g_boot_until_ns; /* > 0 while "rebooting" */
static uint32_t g_boot_counter;

/* plant */
static int32_t g_link_raw, g_motor_raw;   /* counts as the plant reports them */
static int32_t g_link_zero, g_motor_zero; /* raw counts when the MCU counters were reset */
static int64_t g_plant_ns;                /* plant time (wall clock, ns) */
static int16_t g_out_mv;
static int g_out_enable;
static int g_driver_fault;
static uint32_t g_ticks;

/* counters */
static unsigned long g_tx_lost, g_tx_bytes, g_rx_bytes, g_tx_corrupted, g_tx_dropped_bytes;
static uint32_t g_wd_trips_seen;
static int64_t g_tick_late_ns; /* how late the current tick runs behind its schedule (host freezes) */

static unsigned long long g_rng;

static int64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t real_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static double urand(void)
{
    /* xorshift64* */
    g_rng ^= g_rng >> 12;
    g_rng ^= g_rng << 25;
    g_rng ^= g_rng >> 27;
    return (double)((g_rng * 2685821657736338717ULL) >> 11) / 9007199254740992.0;
}

static uint32_t mcu_us(int64_t now)
{
    return (uint32_t)((uint64_t)((now - g_epoch_ns) / 1000) + O.t0_us);
}

static void event(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void event(const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    vprintf(fmt, ap);
    va_end(ap);
    putchar('\n');
    fflush(stdout);
}

/* ---------------------------------------------------------------- plant */

static void plant_io(double u, double dt)
{
    if (O.plant_rd < 0) {
        return;
    }
    {
        double req[2];
        int32_t rep[2];
        size_t got = 0;
        req[0] = u;
        req[1] = dt;
        if (write(O.plant_wr, req, sizeof req) != (ssize_t)sizeof req) {
            fprintf(stderr, "fjm_emulator: plant pipe closed, exiting\n");
            exit(0);
        }
        while (got < sizeof rep) {
            ssize_t r = read(O.plant_rd, (char *)rep + got, sizeof rep - got);
            if (r <= 0) {
                if (r < 0 && errno == EINTR) continue;
                fprintf(stderr, "fjm_emulator: plant pipe closed, exiting\n");
                exit(0);
            }
            got += (size_t)r;
        }
        g_link_raw = rep[0];
        g_motor_raw = rep[1];
    }
}

/* Integrate the plant up to now with the voltage currently applied. */
static void plant_advance(int64_t now)
{
    double dt = (double)(now - g_plant_ns) * 1e-9;
    if (dt < 1e-6) {
        return;
    }
    g_plant_ns = now;
    plant_io(g_out_enable ? g_out_mv / 1000.0 : 0.0, dt);
}

/* ------------------------------------------------------------------ HAL */

static int32_t hal_link(void *ctx)
{
    (void)ctx;
    if (O.plant_rd < 0) return (int32_t)g_ticks;
    return g_link_raw - g_link_zero;
}

static int32_t hal_motor(void *ctx)
{
    (void)ctx;
    if (O.plant_rd < 0) return -(int32_t)g_ticks;
    return g_motor_raw - g_motor_zero;
}

static void hal_output(void *ctx, int16_t mv, int enable)
{
    (void)ctx;
    plant_advance(mono_ns()); /* the old voltage held up to now */
    g_out_mv = mv;
    g_out_enable = enable;
}

static int hal_fault(void *ctx)
{
    (void)ctx;
    return g_driver_fault;
}

static int hal_uart_write(void *ctx, const uint8_t *data, uint16_t len)
{
    txframe_t *f;
    int64_t now = mono_ns(), start;
    uint16_t i;
    fjm_msg_t m;
    (void)ctx;
    if (g_txq_len >= TXQ) {
        return 0;
    }
    f = &g_txq[(g_txq_head + g_txq_len) % TXQ];
    memset(f, 0, sizeof *f);
    f->is_state = fjm_decode(data, (size_t)len - 1u, &m) == FJM_OK && m.type == FJM_MSG_STATE;
    if (f->is_state) f->state = m.u.state;
    for (i = 0; i < len; ++i) {
        uint8_t b = data[i];
        if (O.drop_tx > 0 && urand() < O.drop_tx) {
            f->corrupted = 1;
            ++g_tx_dropped_bytes;
            continue;
        }
        if (O.corrupt_tx > 0 && urand() < O.corrupt_tx) {
            b ^= (uint8_t)(1u + (unsigned)(urand() * 255.0));
            f->corrupted = 1;
            ++g_tx_corrupted;
        }
        f->data[f->len++] = b;
    }
    start = now + (int64_t)(O.delay_ms * 1e6);
    if (O.pace) {
        int64_t byte_ns = (int64_t)(10.0e9 / O.baud);
        if (start < g_line_free_ns) start = g_line_free_ns;
        f->release_ns = start + byte_ns * len; /* last byte leaves the UART */
        g_line_free_ns = f->release_ns;
    } else {
        f->release_ns = start;
    }
    ++g_txq_len;
    return 1;
}

/* --------------------------------------------------------------- serial */

static void log_state(const txframe_t *f, int64_t written_real_ns, int lost)
{
    if (!g_txlog || !f->is_state) return;
    fprintf(g_txlog, "%u %u %u %ld %ld %d %u %lld %d %d\n", f->state.boot, f->state.seq, f->state.t_us,
            (long)f->state.link_counts, (long)f->state.motor_counts, f->state.u_mv, f->state.flags,
            (long long)written_real_ns, f->corrupted, lost);
}

static void flush_tx(int64_t now)
{
    while (g_txq_len > 0) {
        txframe_t *f = &g_txq[g_txq_head];
        int lost = 0;
        if (f->release_ns > now) break;
        if (!g_connected) {
            lost = 1;
        } else if (f->len > 0) {
            ssize_t w = write(g_master, f->data, f->len);
            if (w != (ssize_t)f->len) {
                lost = 1; /* nobody reads the port: the kernel buffer is full, like a UART with no listener */
                if (w > 0) g_tx_bytes += (unsigned long)w;
            } else {
                g_tx_bytes += f->len;
            }
        }
        if (lost) ++g_tx_lost;
        log_state(f, real_ns(), lost);
        g_txq_head = (g_txq_head + 1u) % TXQ;
        --g_txq_len;
    }
}

static int pty_open(void)
{
    struct termios tio;
    const char *name;
    g_master = posix_openpt(O_RDWR | O_NOCTTY);
    if (g_master < 0 || grantpt(g_master) != 0 || unlockpt(g_master) != 0 || !(name = ptsname(g_master))) {
        perror("fjm_emulator: posix_openpt");
        return -1;
    }
    snprintf(g_pty, sizeof g_pty, "%s", name);
    fcntl(g_master, F_SETFL, fcntl(g_master, F_GETFL) | O_NONBLOCK);
    /* Hold the slave open ourselves: no hang-up when the bridge closes it, and
     * the raw settings survive between two opens. */
    g_slave = open(g_pty, O_RDWR | O_NOCTTY | O_NONBLOCK);
    if (g_slave < 0 || tcgetattr(g_slave, &tio) != 0) {
        perror("fjm_emulator: open slave");
        return -1;
    }
    cfmakeraw(&tio);
    cfsetispeed(&tio, B921600);
    cfsetospeed(&tio, B921600);
    tcsetattr(g_slave, TCSANOW, &tio);
    if (O.link_path) {
        char tmp[512];
        snprintf(tmp, sizeof tmp, "%s.tmp%ld", O.link_path, (long)getpid());
        unlink(tmp);
        if (symlink(g_pty, tmp) != 0 || rename(tmp, O.link_path) != 0) {
            perror("fjm_emulator: symlink");
            return -1;
        }
    }
    g_connected = 1;
    g_line_free_ns = 0;
    event("PTY %s", g_pty);
    if (O.link_path) event("LINK %s", O.link_path);
    return 0;
}

static void pty_close(void)
{
    if (g_master >= 0) close(g_master);
    if (g_slave >= 0) close(g_slave);
    g_master = g_slave = -1;
    g_connected = 0;
    if (O.link_path) unlink(O.link_path);
}

/* ---------------------------------------------------------------- MCU */

static void mcu_boot(int64_t now)
{
    fjm_fw_config_t cfg = O.cfg;
    g_epoch_ns = now;
    cfg.boot_counter = g_boot_counter;
    /* the encoder counters restart at 0 where the joints are now */
    plant_advance(now);
    g_link_zero = g_link_raw;
    g_motor_zero = g_motor_raw;
    g_ticks = 0;
    fjm_fw_init(&FW, &cfg, &HAL, mcu_us(now));
    g_wd_trips_seen = 0;
    g_boot_until_ns = 0;
}

static int mcu_running(int64_t now)
{
    return g_boot_until_ns == 0 && now >= g_stall_until_ns;
}

static void check_watchdog_event(void)
{
    if (FW.stats.watchdog_trips != g_wd_trips_seen) {
        /* the firmware's own record of the trip: the MCU time at which the output went off and
         * how long after the last valid command (reading the clock here would add the time
         * the tick took and any preemption since) */
        g_wd_trips_seen = FW.stats.watchdog_trips;
        event("EVENT watchdog t_us=%u last_cmd_us=%u off_after_ms=%.3f tick_late_ms=%.3f trips=%u",
              FW.err_t_us[FJM_ERR_WATCHDOG], FW.last_cmd_us, (double)FW.err_detail[FJM_ERR_WATCHDOG] / 1000.0,
              (double)g_tick_late_ns / 1e6, FW.stats.watchdog_trips);
    }
}

static void do_tick(int64_t now)
{
    plant_advance(now);
    if (!mcu_running(now)) {
        return;
    }
    ++g_ticks;
    fjm_fw_tick(&FW, mcu_us(now));
    check_watchdog_event();
}

static void do_reset(int64_t now, unsigned boot_ms)
{
    /* output off at once (reset pins float, the driver's enables are pulled low) */
    hal_output(NULL, 0, 0);
    /* the frame being shifted out is cut in half, the rest of the queue is lost */
    if (g_txq_len > 0 && g_connected && g_txq[g_txq_head].len > 1) {
        ssize_t w = write(g_master, g_txq[g_txq_head].data, g_txq[g_txq_head].len / 2u);
        (void)w;
    }
    g_txq_len = 0;
    ++g_boot_counter;
    g_boot_until_ns = now + (int64_t)boot_ms * 1000000LL;
    if (boot_ms == 0) {
        mcu_boot(now);
    }
    event("EVENT reset boot_counter=%u boot_ms=%u", g_boot_counter, boot_ms);
}

static void rx_bytes(int64_t now)
{
    uint8_t buf[512];
    ssize_t n;
    while ((n = read(g_master, buf, sizeof buf)) > 0) {
        ssize_t i;
        g_rx_bytes += (unsigned long)n;
        if (!mcu_running(now)) {
            continue; /* stalled or booting: the UART overruns, bytes are lost */
        }
        for (i = 0; i < n; ++i) {
            uint8_t b = buf[i];
            if (O.drop_rx > 0 && urand() < O.drop_rx) continue;
            if (O.corrupt_rx > 0 && urand() < O.corrupt_rx) b ^= (uint8_t)(1u + (unsigned)(urand() * 255.0));
            fjm_fw_rx_byte(&FW, b);
            if (g_rxlog) { /* what the firmware is about to see, decoded on the side */
                fjm_msg_t m;
                if (fjm_decoder_push(&g_rxlog_dec, b, &m) == 1 && m.type == FJM_MSG_COMMAND) {
                    fprintf(g_rxlog, "%u %u %d %u %lld\n", mcu_us(now), m.u.command.seq, m.u.command.u_mv,
                            m.u.command.flags, (long long)real_ns());
                }
            }
        }
    }
    if (mcu_running(now)) {
        fjm_fw_poll(&FW, mcu_us(now));
        check_watchdog_event();
    }
}

/* -------------------------------------------------------------- control */

static void print_stats(void)
{
    if (g_txlog) fflush(g_txlog);
    if (g_rxlog) fflush(g_rxlog);
    event("STATS boot_counter=%u rx_frames=%u rx_errors=%u cmd_seq_gaps=%u cmd_missed=%u watchdog_trips=%u "
          "tx_frames=%u tx_dropped=%u tx_lost=%lu tx_bytes=%lu rx_bytes=%lu tx_corrupted=%lu tx_dropped_bytes=%lu "
          "ticks=%u out_mv=%d out_enable=%d connected=%d",
          g_boot_counter, FW.stats.rx_frames, FW.stats.rx_errors, FW.stats.cmd_seq_gaps, FW.stats.cmd_missed,
          FW.stats.watchdog_trips, FW.stats.tx_frames, FW.stats.tx_dropped, g_tx_lost, g_tx_bytes, g_rx_bytes,
          g_tx_corrupted, g_tx_dropped_bytes, g_ticks, g_out_enable ? g_out_mv : 0, g_out_enable, g_connected);
}

static void control(char *line, int64_t now)
{
    char cmd[32];
    double v = 0.0;
    int n = sscanf(line, "%31s %lf", cmd, &v);
    if (n < 1) return;
    if (strcmp(cmd, "reset") == 0) {
        do_reset(now, n == 2 ? (unsigned)(v * 1000.0) : O.boot_ms);
    } else if (strcmp(cmd, "stall") == 0) {
        g_stall_until_ns = now + (int64_t)(v * 1e9);
        event("EVENT stall s=%.3f", v);
    } else if (strcmp(cmd, "disconnect") == 0) {
        pty_close();
        g_reconnect_ns = now + (int64_t)(v * 1e9);
        if (g_reconnect_ns == now) g_reconnect_ns = now + 1;
        event("EVENT disconnect s=%.3f", v);
    } else if (strcmp(cmd, "corrupt") == 0) {
        O.corrupt_tx = O.corrupt_rx = v;
    } else if (strcmp(cmd, "corrupt_tx") == 0) {
        O.corrupt_tx = v;
    } else if (strcmp(cmd, "corrupt_rx") == 0) {
        O.corrupt_rx = v;
    } else if (strcmp(cmd, "drop") == 0) {
        O.drop_tx = O.drop_rx = v;
    } else if (strcmp(cmd, "drop_tx") == 0) {
        O.drop_tx = v;
    } else if (strcmp(cmd, "drop_rx") == 0) {
        O.drop_rx = v;
    } else if (strcmp(cmd, "delay") == 0) {
        O.delay_ms = v;
    } else if (strcmp(cmd, "fault") == 0) {
        g_driver_fault = v != 0.0;
    } else if (strcmp(cmd, "stats") == 0) {
        print_stats();
        return;
    } else if (strcmp(cmd, "quit") == 0) {
        g_quit = 1;
    } else {
        event("ERROR unknown command %s", cmd);
        return;
    }
    event("OK %s", cmd);
}

/* ---------------------------------------------------------------- main */

static void usage(void)
{
    fprintf(stderr,
            "usage: fjm_emulator [options]\n"
            "  --rate HZ          state frames per second (default 400)\n"
            "  --baud N           UART speed for pacing (default 921600)\n"
            "  --no-pace          write frames at once instead of at the UART byte rate\n"
            "  --link PATH        keep a symlink PATH -> current pty (survives replugs)\n"
            "  --plant-fd R,W     plant pipe fds (default: --plant pattern)\n"
            "  --pattern          no plant: link = tick index, motor = -tick index\n"
            "  --watchdog-ms N    firmware watchdog (default 50)\n"
            "  --u-max-mv N       firmware output clamp (default 12000)\n"
            "  --link-cpr N --motor-cpr N   reported counts/rev (default 4000, 16896)\n"
            "  --hello-ms N       periodic HELLO (default 1000, 0 = off)\n"
            "  --boot-counter N   first boot counter (default 1)\n"
            "  --boot-ms N        silence after a reset (default 20)\n"
            "  --t0-us N          MCU clock at boot (test the 32-bit wrap)\n"
            "  --corrupt P --drop P   byte corruption / loss probability, both directions\n"
            "  --corrupt-tx P --corrupt-rx P --drop-tx P --drop-rx P\n"
            "  --delay-ms D       extra latency of every frame to the host\n"
            "  --tx-log FILE      log every STATE sent: boot seq t_us link motor u_mv flags write_realtime_ns corrupted lost\n"
            "  --rx-log FILE      log every valid COMMAND the firmware receives: t_us seq u_mv flags realtime_ns\n"
            "  --seed N           fault injection seed\n"
            "  --realtime-priority N   SCHED_FIFO priority (0 = normal; quietly normal without the privilege)\n"
            "stdin commands: reset [boot_s] | stall S | disconnect S | corrupt P | corrupt_tx P | corrupt_rx P |\n"
            "                drop P | drop_tx P | drop_rx P | delay MS | fault 0|1 | stats | quit\n");
}

static void on_signal(int sig)
{
    (void)sig;
    g_quit = 1;
}

int main(int argc, char **argv)
{
    int i;
    char line[512];
    size_t line_len = 0;
    int stdin_open = 1;
    int64_t period_ns, next_tick;

    memset(&O, 0, sizeof O);
    O.rate_hz = 400.0;
    O.baud = 921600u;
    O.pace = 1;
    O.plant_rd = O.plant_wr = -1;
    O.boot_ms = 20u;
    O.seed = 12345u;
    fjm_fw_default_config(&O.cfg);
    g_boot_counter = 1u;
    for (i = 1; i < argc; ++i) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
#define OPT(name) (strcmp(a, name) == 0 && v && ++i)
        if (OPT("--rate")) O.rate_hz = atof(v);
        else if (OPT("--baud")) O.baud = (unsigned)strtoul(v, NULL, 10);
        else if (strcmp(a, "--no-pace") == 0) O.pace = 0;
        else if (OPT("--link")) O.link_path = v;
        else if (OPT("--plant-fd")) {
            if (sscanf(v, "%d,%d", &O.plant_rd, &O.plant_wr) != 2) { usage(); return 2; }
        } else if (strcmp(a, "--pattern") == 0) O.plant_rd = O.plant_wr = -1;
        else if (OPT("--watchdog-ms")) O.cfg.watchdog_ms = (uint16_t)atoi(v);
        else if (OPT("--u-max-mv")) O.cfg.u_max_mv = (uint16_t)atoi(v);
        else if (OPT("--link-cpr")) O.cfg.link_cpr = (uint32_t)strtoul(v, NULL, 10);
        else if (OPT("--motor-cpr")) O.cfg.motor_cpr = (uint32_t)strtoul(v, NULL, 10);
        else if (OPT("--hello-ms")) O.cfg.hello_period_ms = (uint32_t)strtoul(v, NULL, 10);
        else if (OPT("--boot-counter")) g_boot_counter = (uint32_t)strtoul(v, NULL, 10);
        else if (OPT("--boot-ms")) O.boot_ms = (unsigned)strtoul(v, NULL, 10);
        else if (OPT("--t0-us")) O.t0_us = (uint32_t)strtoul(v, NULL, 10);
        else if (OPT("--corrupt")) O.corrupt_tx = O.corrupt_rx = atof(v);
        else if (OPT("--corrupt-tx")) O.corrupt_tx = atof(v);
        else if (OPT("--corrupt-rx")) O.corrupt_rx = atof(v);
        else if (OPT("--drop")) O.drop_tx = O.drop_rx = atof(v);
        else if (OPT("--drop-tx")) O.drop_tx = atof(v);
        else if (OPT("--drop-rx")) O.drop_rx = atof(v);
        else if (OPT("--delay-ms")) O.delay_ms = atof(v);
        else if (OPT("--tx-log")) O.tx_log_path = v;
        else if (OPT("--rx-log")) O.rx_log_path = v;
        else if (OPT("--seed")) O.seed = strtoull(v, NULL, 10);
        else if (OPT("--realtime-priority")) O.rt_priority = atoi(v);
        else { usage(); return strcmp(a, "--help") == 0 ? 0 : 2; }
#undef OPT
    }
    if (!(O.rate_hz >= 1.0 && O.rate_hz <= 20000.0) || O.baud < 1200u) {
        fprintf(stderr, "fjm_emulator: --rate must be in [1, 20000] Hz, --baud >= 1200\n");
        return 2;
    }
    g_rng = O.seed * 2654435761ULL + 88172645463325252ULL;
    period_ns = (int64_t)(1e9 / O.rate_hz + 0.5);
    O.cfg.state_period_us = (uint32_t)(period_ns / 1000);
#ifdef __linux__
    prctl(PR_SET_PDEATHSIG, SIGTERM);
#endif
    if (O.rt_priority > 0) {
        /* an MCU is hard real-time: do not wait behind the nodes (they run at SCHED_FIFO 50 too) */
        struct sched_param sp;
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = O.rt_priority;
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0) {
            fprintf(stderr, "fjm_emulator: SCHED_FIFO %d not available, normal scheduling\n", O.rt_priority);
        }
    }
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGPIPE, SIG_IGN);
    if (O.tx_log_path) {
        g_txlog = fopen(O.tx_log_path, "w");
        if (!g_txlog) { perror("fjm_emulator: --tx-log"); return 1; }
    }
    if (O.rx_log_path) {
        g_rxlog = fopen(O.rx_log_path, "w");
        if (!g_rxlog) { perror("fjm_emulator: --rx-log"); return 1; }
        fjm_decoder_init(&g_rxlog_dec);
    }
    HAL.read_link_counts = hal_link;
    HAL.read_motor_counts = hal_motor;
    HAL.set_output = hal_output;
    HAL.uart_write = hal_uart_write;
    HAL.driver_fault = hal_fault;
    HAL.ctx = NULL;

    if (pty_open() != 0) return 1;
    g_plant_ns = mono_ns();
    plant_io(0.0, 0.0); /* initial counts */
    mcu_boot(mono_ns());
    event("EVENT boot boot_counter=%u rate_hz=%g watchdog_ms=%u plant=%s", g_boot_counter, O.rate_hz,
          O.cfg.watchdog_ms, O.plant_rd < 0 ? "pattern" : "pipe");
    next_tick = mono_ns() + period_ns;

    while (!g_quit) {
        int64_t now = mono_ns(), wake;
        struct pollfd fds[2];
        nfds_t nfds = 0;
        int idx_master = -1, idx_stdin = -1;
        struct timespec to;

        if (g_boot_until_ns != 0 && now >= g_boot_until_ns) {
            mcu_boot(now);
        }
        if (!g_connected && g_reconnect_ns != 0 && now >= g_reconnect_ns) {
            g_reconnect_ns = 0;
            if (pty_open() != 0) return 1;
            event("EVENT reconnect pty=%s", g_pty);
        }
        if (now >= next_tick) {
            /* Before each tick, the bytes that reached the pty while this process was not
             * scheduled: on the chip the UART's interrupt takes each byte as it arrives, so a
             * late tick must not trip the watchdog on commands that came in time and wait in
             * the pty (a trip, then
             * the queued command would switch the output on again: one way the frozen-host test
             * can see a voltage after the watchdog event, beside busy processes). */
            /* (late already while those bytes are read: their poll may trip the watchdog, and
             * its EVENT line reports this lateness; set after them, it read 0) */
            g_tick_late_ns = now - next_tick;
            if (g_connected) {
                rx_bytes(now);
            }
            do_tick(now);
            g_tick_late_ns = 0;
            next_tick += period_ns;
            /* A late tick is caught up (the MCU's timer does not drift): this host
             * (a VM) freezes for up to ~0.1 s at times. More than 250 ms behind (the
             * host was suspended), the missed ticks are skipped. */
            if (now - next_tick > 250000000LL) {
                next_tick = now + period_ns;
            }
        }
        flush_tx(now);

        wake = next_tick;
        if (g_txq_len > 0 && g_txq[g_txq_head].release_ns < wake) wake = g_txq[g_txq_head].release_ns;
        if (g_boot_until_ns != 0 && g_boot_until_ns < wake) wake = g_boot_until_ns;
        if (g_reconnect_ns != 0 && g_reconnect_ns < wake) wake = g_reconnect_ns;
        now = mono_ns();
        if (wake < now) wake = now;
        to.tv_sec = (time_t)((wake - now) / 1000000000LL);
        to.tv_nsec = (long)((wake - now) % 1000000000LL);
        if (g_connected) {
            fds[nfds].fd = g_master;
            fds[nfds].events = POLLIN;
            idx_master = (int)nfds++;
        }
        if (stdin_open) {
            fds[nfds].fd = 0;
            fds[nfds].events = POLLIN;
            idx_stdin = (int)nfds++;
        }
        if (ppoll(fds, nfds, &to, NULL) < 0) {
            if (errno == EINTR) continue;
            perror("fjm_emulator: ppoll");
            break;
        }
        now = mono_ns();
        if (idx_master >= 0 && (fds[idx_master].revents & POLLIN)) {
            rx_bytes(now);
        }
        if (idx_stdin >= 0 && fds[idx_stdin].revents) {
            char buf[256];
            ssize_t r = read(0, buf, sizeof buf);
            ssize_t k;
            if (r <= 0) {
                stdin_open = 0;
            }
            for (k = 0; k < r; ++k) {
                if (buf[k] == '\n' || line_len + 1 >= sizeof line) {
                    line[line_len] = '\0';
                    control(line, now);
                    line_len = 0;
                } else {
                    line[line_len++] = buf[k];
                }
            }
        }
    }
    print_stats();
    g_out_mv = 0; /* output off; the plant process may be gone already, do not ask it */
    g_out_enable = 0;
    if (g_txlog) fclose(g_txlog);
    if (g_rxlog) fclose(g_rxlog);
    pty_close();
    return 0;
}
