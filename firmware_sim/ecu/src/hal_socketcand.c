/* socketcand TCP client backend (raw mode), for the lap-vcan loopback hub or a real socketcand. */
#define _POSIX_C_SOURCE 200809L

#include <errno.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdio.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "hal_backends.h"
#include "scd_parse.h"

#define SCD_PREFIX "socketcand://"
#define SCD_RBUF (8192u)
#define SCD_HANDSHAKE_US (5000000u) /* [us] a hub that does not answer within 5 s is not there */

typedef struct {
    int fd;
    scd_parser_t parser;
    uint8_t rbuf[SCD_RBUF];
    size_t rlen;
    size_t roff;
} scd_conn_t;

static scd_conn_t g_scd = {.fd = -1};

uint64_t hal_monotonic_us(void *ctx)
{
    struct timespec ts;
    (void)ctx;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
}

static bool scd_matches(const char *spec)
{
    return strncmp(spec, SCD_PREFIX, strlen(SCD_PREFIX)) == 0;
}

/* socketcand://HOST:PORT/CHANNEL, HOST may be [v6]. */
static bool parse_spec(const char *spec, char *host, size_t host_len, char *port, size_t port_len, char *channel,
                       size_t channel_len)
{
    const char *p = spec + strlen(SCD_PREFIX);
    const char *host_end = NULL;
    const char *colon = NULL;
    bool ok = true;
    if (*p == '[') {
        p++;
        host_end = strchr(p, ']');
        ok = (host_end != NULL) && (host_end[1] == ':');
        colon = ok ? host_end + 1 : NULL;
    } else {
        colon = strchr(p, ':');
        host_end = colon;
        ok = colon != NULL;
    }
    const char *slash = ok ? strchr(colon, '/') : NULL;
    ok = ok && (slash != NULL) && (host_end > p) && (slash > colon + 1) && (slash[1] != '\0');
    ok = ok && ((size_t)(host_end - p) < host_len) && ((size_t)(slash - colon - 1) < port_len) &&
         (strlen(slash + 1) < channel_len);
    if (ok) {
        memcpy(host, p, (size_t)(host_end - p));
        host[host_end - p] = '\0';
        memcpy(port, colon + 1, (size_t)(slash - colon - 1));
        port[slash - colon - 1] = '\0';
        strcpy(channel, slash + 1);
        for (const char *c = port; *c != '\0'; c++) {
            ok = ok && (*c >= '0') && (*c <= '9');
        }
        for (const char *c = channel; *c != '\0'; c++) {
            ok = ok && (*c > ' ') && (*c != '<') && (*c != '>');
        }
    }
    return ok;
}

static int write_all(int fd, const char *buf, size_t len)
{
    size_t done = 0u;
    int rc = HAL_OK;
    while ((rc == HAL_OK) && (done < len)) {
        const ssize_t n = send(fd, buf + done, len - done, MSG_NOSIGNAL);
        if (n > 0) {
            done += (size_t)n;
        } else if ((n < 0) && (errno == EINTR)) {
            continue;
        } else {
            rc = HAL_ERROR;
        }
    }
    return rc;
}

/* Next protocol element within timeout_us: SCD_NONE on timeout; *lost on connection loss. */
static scd_kind_t next_element(scd_conn_t *c, uint32_t timeout_us, hal_frame_t *frame, bool *lost)
{
    const uint64_t deadline = hal_monotonic_us(NULL) + timeout_us;
    scd_kind_t kind = SCD_NONE;
    *lost = false;
    while ((kind == SCD_NONE) && !*lost) {
        if (c->roff < c->rlen) {
            size_t used = 0u;
            kind = scd_feed(&c->parser, &c->rbuf[c->roff], c->rlen - c->roff, &used, frame);
            c->roff += used;
        } else {
            const uint64_t now = hal_monotonic_us(NULL);
            const uint64_t wait_us = (deadline > now) ? (deadline - now) : 0u;
            struct pollfd pfd = {.fd = c->fd, .events = POLLIN, .revents = 0};
            /* Poll at least once, also for a zero timeout (lock-step mode drains this way);
             * poll has millisecond resolution: round up so a short wait still waits. */
            const int rc = poll(&pfd, 1, (int)((wait_us + 999u) / 1000u));
            if (rc > 0) {
                const ssize_t n = recv(c->fd, c->rbuf, sizeof(c->rbuf), 0);
                if (n > 0) {
                    c->rlen = (size_t)n;
                    c->roff = 0u;
                } else if ((n < 0) && ((errno == EINTR) || (errno == EAGAIN))) {
                    break;
                } else {
                    *lost = true;
                }
            } else if ((rc < 0) && (errno != EINTR)) {
                *lost = true;
            } else {
                break; /* timeout, or a signal: let the caller look at its stop flag */
            }
        }
    }
    return kind;
}

static int scd_send(void *ctx, const hal_frame_t *frame)
{
    scd_conn_t *c = (scd_conn_t *)ctx;
    char line[SCD_SEND_MAX];
    const size_t n = scd_format_send(line, sizeof(line), frame);
    return (n > 0u) ? write_all(c->fd, line, n) : HAL_ERROR;
}

static int scd_recv(void *ctx, hal_frame_t *frame, uint32_t timeout_us)
{
    scd_conn_t *c = (scd_conn_t *)ctx;
    int rc = HAL_TIMEOUT;
    const uint64_t deadline = hal_monotonic_us(NULL) + timeout_us;
    bool done = false;
    while (!done) {
        const uint64_t now = hal_monotonic_us(NULL);
        const uint32_t left = (now < deadline) ? (uint32_t)(deadline - now) : 0u;
        bool lost = false;
        const scd_kind_t kind = next_element(c, left, frame, &lost);
        if (lost) {
            rc = HAL_ERROR;
            done = true;
        } else if (kind == SCD_FRAME) {
            rc = HAL_OK;
            done = true;
        } else if (kind == SCD_NONE) {
            done = true; /* timed out */
        } else {
            /* `< ok >`, `< error ... >`, malformed: not a frame, keep waiting */
        }
    }
    return rc;
}

static bool expect(scd_conn_t *c, scd_kind_t want, const char *what, char *err, size_t err_len)
{
    hal_frame_t ignored;
    bool lost = false;
    scd_kind_t kind = SCD_NONE;
    const uint64_t deadline = hal_monotonic_us(NULL) + SCD_HANDSHAKE_US;
    do {
        const uint64_t now = hal_monotonic_us(NULL);
        kind = next_element(c, (now < deadline) ? (uint32_t)(deadline - now) : 0u, &ignored, &lost);
    } while (!lost && (kind != want) && (kind != SCD_ERROR) && (kind != SCD_NONE));
    if (kind != want) {
        snprintf(err, err_len, "socketcand handshake failed waiting for %s (%s)", what,
                 lost ? "connection closed" : ((kind == SCD_ERROR) ? "server replied error" : "timeout"));
    }
    return kind == want;
}

static int scd_open(hal_t *hal, const char *spec, char *err, size_t err_len)
{
    char host[256], port[16], channel[64], line[96];
    int ok = 0;
    if (!parse_spec(spec, host, sizeof(host), port, sizeof(port), channel, sizeof(channel))) {
        snprintf(err, err_len, "bad socketcand spec '%s' (want socketcand://HOST:PORT/CHANNEL)", spec);
    } else {
        struct addrinfo hints;
        struct addrinfo *res = NULL;
        memset(&hints, 0, sizeof(hints));
        hints.ai_family = AF_UNSPEC;
        hints.ai_socktype = SOCK_STREAM;
        const int gai = getaddrinfo(host, port, &hints, &res);
        if (gai != 0) {
            snprintf(err, err_len, "cannot resolve %s: %s", host, gai_strerror(gai));
        } else {
            int fd = -1;
            for (struct addrinfo *ai = res; (ai != NULL) && (fd < 0); ai = ai->ai_next) {
                fd = socket(ai->ai_family, ai->ai_socktype, ai->ai_protocol);
                if ((fd >= 0) && (connect(fd, ai->ai_addr, ai->ai_addrlen) != 0)) {
                    close(fd);
                    fd = -1;
                }
            }
            freeaddrinfo(res);
            if (fd < 0) {
                snprintf(err, err_len, "cannot connect to %s:%s: %s (is lap-vcan running?)", host, port,
                         strerror(errno));
            } else {
                const int one = 1;
                (void)setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one)); /* frames, not bulk */
                g_scd.fd = fd;
                g_scd.rlen = 0u;
                g_scd.roff = 0u;
                scd_init(&g_scd.parser);
                snprintf(line, sizeof(line), "< open %s >", channel);
                ok = expect(&g_scd, SCD_HI, "< hi >", err, err_len) &&
                     (write_all(fd, line, strlen(line)) == HAL_OK) &&
                     expect(&g_scd, SCD_OK, "< ok > to open", err, err_len) &&
                     (write_all(fd, "< rawmode >", 11u) == HAL_OK) &&
                     expect(&g_scd, SCD_OK, "< ok > to rawmode", err, err_len);
                if (!ok) {
                    close(fd);
                    g_scd.fd = -1;
                }
            }
        }
    }
    if (ok) {
        hal->ctx = &g_scd;
        hal->send = scd_send;
        hal->recv = scd_recv;
        hal->now_us = hal_monotonic_us;
    }
    return ok;
}

static void scd_close(void)
{
    if (g_scd.fd >= 0) {
        close(g_scd.fd);
        g_scd.fd = -1;
    }
}

const hal_backend_t HAL_BACKEND_SOCKETCAND = {"socketcand", scd_matches, scd_open, scd_close};
