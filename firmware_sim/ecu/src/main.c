/* lap-ecu: the simulated vehicle ECU as a process. Wires a bus backend, the clock and the core
 * together; all behaviour lives in ecu.c.
 *
 *   lap-ecu --can SPEC [--x M --y M --heading RAD --speed M/S] [fault flags] [--lockstep]
 *
 * Real-time mode runs on CLOCK_MONOTONIC deadlines. Lock-step mode reads `step N` lines on stdin,
 * runs exactly N control periods of simulated time and answers one status line per command, so a
 * simulation master decides when time passes. */
#define _POSIX_C_SOURCE 200809L

#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "ecu.h"
#include "hal_backends.h"

#define ERR_LEN (256u)
#define RT_SLICE_US (100000u) /* [us] the real-time loop looks at its stop flag this often */

static const hal_backend_t *const BACKENDS[] = {&HAL_BACKEND_SOCKETCAND, &HAL_BACKEND_SOCKETCAN};

static volatile sig_atomic_t g_stop = 0;
static ecu_t g_ecu; /* static storage: the whole ECU state, no heap */

static void on_signal(int sig)
{
    (void)sig;
    g_stop = 1;
}

/* ---------------------------------------------------------------- lock-step clock */

typedef struct {
    const hal_t *bus;
    uint64_t now_us;
} lockstep_t;

static lockstep_t g_lockstep;

static int ls_send(void *ctx, const hal_frame_t *f)
{
    const lockstep_t *ls = (const lockstep_t *)ctx;
    return ls->bus->send(ls->bus->ctx, f);
}

/* Whatever has arrived is received at the current simulated time; waiting costs no wall time. */
static int ls_recv(void *ctx, hal_frame_t *f, uint32_t timeout_us)
{
    lockstep_t *ls = (lockstep_t *)ctx;
    const int rc = ls->bus->recv(ls->bus->ctx, f, 0u);
    if (rc == HAL_TIMEOUT) {
        ls->now_us += timeout_us;
    }
    return rc;
}

static uint64_t ls_now(void *ctx)
{
    return ((const lockstep_t *)ctx)->now_us;
}

/* ---------------------------------------------------------------- arguments */

typedef struct {
    const char *can;
    ecu_config_t cfg;
    int lockstep;
    double duration_s; /* 0: run until a signal */
} args_t;

static void usage(FILE *out)
{
    fputs("usage: lap-ecu --can SPEC [--x M] [--y M] [--heading RAD] [--speed M/S] [--curvature 1/M]\n"
          "               [--fault-drop SHARE] [--fault-corrupt-crc SHARE] [--fault-freeze-counter]\n"
          "               [--fault-delay-ms MS] [--fault-silent] [--fault-start S] [--seed N]\n"
          "               [--lockstep] [--duration S]\n"
          "SPEC: vcan0 | can0 | socketcan:IFACE | socketcand://HOST:PORT/CHANNEL\n",
          out);
}

static int parse_double(const char *flag, const char *text, double *out)
{
    char *end = NULL;
    errno = 0;
    const double v = strtod(text, &end);
    const int ok = (errno == 0) && (end != text) && (*end == '\0');
    if (ok) {
        *out = v;
    } else {
        fprintf(stderr, "lap-ecu: error: %s needs a number, got '%s'\n", flag, text);
    }
    return ok;
}

static int parse_args(int argc, char **argv, args_t *a)
{
    int ok = 1;
    double seed = 1.0;
    for (int i = 1; ok && (i < argc); i++) {
        const char *f = argv[i];
        const char *v = (i + 1 < argc) ? argv[i + 1] : NULL;
        double ms = 0.0;
        if (strcmp(f, "--help") == 0 || strcmp(f, "-h") == 0) {
            usage(stdout);
            exit(0);
        } else if (strcmp(f, "--fault-freeze-counter") == 0) {
            a->cfg.tx_freeze_counter = 1u;
        } else if (strcmp(f, "--fault-silent") == 0) {
            a->cfg.tx_silent = 1u;
        } else if (strcmp(f, "--lockstep") == 0) {
            a->lockstep = 1;
        } else if (v == NULL) {
            fprintf(stderr, "lap-ecu: error: %s needs a value (or is unknown)\n", f);
            ok = 0;
        } else {
            i++;
            if (strcmp(f, "--can") == 0) {
                a->can = v;
            } else if (strcmp(f, "--x") == 0) {
                ok = parse_double(f, v, &a->cfg.x);
            } else if (strcmp(f, "--y") == 0) {
                ok = parse_double(f, v, &a->cfg.y);
            } else if (strcmp(f, "--heading") == 0) {
                ok = parse_double(f, v, &a->cfg.heading);
            } else if (strcmp(f, "--speed") == 0) {
                ok = parse_double(f, v, &a->cfg.speed);
            } else if (strcmp(f, "--curvature") == 0) {
                ok = parse_double(f, v, &a->cfg.curvature);
            } else if (strcmp(f, "--fault-drop") == 0) {
                ok = parse_double(f, v, &a->cfg.tx_drop_share);
            } else if (strcmp(f, "--fault-corrupt-crc") == 0) {
                ok = parse_double(f, v, &a->cfg.tx_corrupt_share);
            } else if (strcmp(f, "--fault-delay-ms") == 0) {
                ok = parse_double(f, v, &ms);
                a->cfg.tx_delay_s = ms / 1000.0;
            } else if (strcmp(f, "--fault-start") == 0) {
                ok = parse_double(f, v, &a->cfg.fault_start_s);
            } else if (strcmp(f, "--seed") == 0) {
                ok = parse_double(f, v, &seed) && (seed >= 0.0) && (seed <= 4294967295.0);
                a->cfg.seed = (uint32_t)seed;
            } else if (strcmp(f, "--duration") == 0) {
                ok = parse_double(f, v, &a->duration_s);
            } else {
                fprintf(stderr, "lap-ecu: error: unknown option %s\n", f);
                ok = 0;
            }
        }
    }
    if (ok && (a->can == NULL)) {
        fprintf(stderr, "lap-ecu: error: --can SPEC is required\n");
        ok = 0;
    }
    return ok;
}

/* ---------------------------------------------------------------- run modes */

static const char *state_name(uint32_t state)
{
    static const char *const NAMES[] = {"INIT", "STANDBY", "ENGAGED", "SAFE_STOP", "FAULT"};
    return (state < (sizeof(NAMES) / sizeof(NAMES[0]))) ? NAMES[state] : "?";
}

static int run_realtime(const hal_t *hal, double duration_s)
{
    int rc = HAL_OK;
    const uint64_t t0 = hal->now_us(hal->ctx);
    const uint64_t t_end = (duration_s > 0.0) ? t0 + (uint64_t)(duration_s * 1e6) : UINT64_MAX;
    uint64_t now = t0;
    while ((g_stop == 0) && (rc == HAL_OK) && (now < t_end)) {
        const uint64_t slice = (t_end - now < RT_SLICE_US) ? t_end : now + RT_SLICE_US;
        rc = ecu_run_until(&g_ecu, slice);
        now = hal->now_us(hal->ctx);
    }
    return rc;
}

static int run_lockstep(void)
{
    int rc = HAL_OK;
    char line[128];
    ecu_snapshot_t s;
    while ((g_stop == 0) && (rc == HAL_OK) && (fgets(line, sizeof(line), stdin) != NULL)) {
        unsigned long n = 0u;
        if (sscanf(line, "step %lu", &n) == 1) {
            rc = ecu_run_until(&g_ecu, g_lockstep.now_us + (uint64_t)n * g_ecu.period_us);
            ecu_get_snapshot(&g_ecu, &s);
            printf("t_us=%llu state=%s reason=%u x=%.3f y=%.3f heading=%.4f speed=%.3f\n",
                   (unsigned long long)g_lockstep.now_us, state_name(s.state), (unsigned)s.reason, s.x, s.y,
                   s.heading, s.speed);
        } else if (strncmp(line, "quit", 4u) == 0) {
            break;
        } else {
            printf("error: expected 'step N' or 'quit'\n");
        }
        fflush(stdout);
    }
    return rc;
}

int main(int argc, char **argv)
{
    args_t a;
    memset(&a, 0, sizeof(a));
    a.cfg.seed = 1u;
    if (!parse_args(argc, argv, &a)) {
        usage(stderr);
        return 2;
    }
    const hal_backend_t *backend = NULL;
    for (size_t i = 0u; (i < sizeof(BACKENDS) / sizeof(BACKENDS[0])) && (backend == NULL); i++) {
        backend = BACKENDS[i]->matches(a.can) ? BACKENDS[i] : NULL;
    }
    if (backend == NULL) {
        fprintf(stderr, "lap-ecu: error: bad --can spec '%s'\n", a.can);
        usage(stderr);
        return 2;
    }
    static hal_t bus;
    static hal_t clocked;
    char err[ERR_LEN] = {0};
    if (!backend->open(&bus, a.can, err, sizeof(err))) {
        fprintf(stderr, "lap-ecu: error: %s\n", err);
        return 2;
    }
    struct sigaction sa;
    memset(&sa, 0, sizeof(sa));
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);

    const hal_t *hal = &bus;
    if (a.lockstep) {
        g_lockstep.bus = &bus;
        g_lockstep.now_us = 0u;
        clocked.ctx = &g_lockstep;
        clocked.send = ls_send;
        clocked.recv = ls_recv;
        clocked.now_us = ls_now;
        hal = &clocked;
    }
    ecu_init(&g_ecu, &a.cfg, hal);
    fprintf(stderr, "lap-ecu: %s on %s (%s), start x=%.2f y=%.2f heading=%.3f speed=%.2f curvature=%.4f\n",
            a.lockstep ? "lock-step" : "real-time", a.can, backend->name, a.cfg.x, a.cfg.y, a.cfg.heading,
            a.cfg.speed, a.cfg.curvature);
    const int rc = a.lockstep ? run_lockstep() : run_realtime(hal, a.duration_s);
    ecu_counters_t n;
    ecu_snapshot_t s;
    ecu_get_counters(&g_ecu, &n);
    ecu_get_snapshot(&g_ecu, &s);
    fprintf(stderr,
            "lap-ecu: %s, state %s reason %u; rx ok %u, bad crc %u, repeated %u, wrong seq %u, bad len %u, "
            "unknown %u, conflicts %u, timeouts %u; tx %u, dropped %u, errors %u; overruns %u, resumes %u, "
            "path stops %u\n",
            (rc == HAL_OK) ? "stopped" : "bus lost", state_name(s.state), (unsigned)s.reason, n.rx_ok, n.bad_crc,
            n.repeated, n.wrong_sequence, n.bad_length, n.unknown_id, n.conflict_events, n.timeouts, n.tx_frames,
            n.tx_dropped, n.tx_errors, n.overruns, n.resumes, n.path_stops);
    backend->close();
    return (rc == HAL_OK) ? 0 : 1;
}
