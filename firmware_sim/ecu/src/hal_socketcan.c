/* Linux SocketCAN raw backend (AF_CAN), for vcan0/can0 wherever the kernel supports it. */
#define _DEFAULT_SOURCE

#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <poll.h>
#include <stdio.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include "hal_backends.h"

#define SOCKETCAN_PREFIX "socketcan:"

static int g_can_fd = -1;

static const char *ifname_of(const char *spec)
{
    return (strncmp(spec, SOCKETCAN_PREFIX, strlen(SOCKETCAN_PREFIX)) == 0) ? spec + strlen(SOCKETCAN_PREFIX) : spec;
}

/* A bare interface name: letters, digits, and the usual separators, no URL. */
static bool can_matches(const char *spec)
{
    const char *name = ifname_of(spec);
    bool ok = (name[0] != '\0') && (strlen(name) < IFNAMSIZ);
    for (const char *c = name; ok && (*c != '\0'); c++) {
        ok = ((*c >= 'a') && (*c <= 'z')) || ((*c >= 'A') && (*c <= 'Z')) || ((*c >= '0') && (*c <= '9')) ||
             (*c == '_') || (*c == '-') || (*c == '.');
    }
    return ok;
}

static int can_send(void *ctx, const hal_frame_t *frame)
{
    struct can_frame cf;
    int rc = HAL_ERROR;
    (void)ctx;
    memset(&cf, 0, sizeof(cf));
    cf.can_id = frame->id | (((frame->flags & HAL_FRAME_FLAG_EXTENDED) != 0u) ? CAN_EFF_FLAG : 0u);
    cf.can_dlc = (frame->dlc <= CAN_MAX_DLEN) ? frame->dlc : CAN_MAX_DLEN;
    memcpy(cf.data, frame->data, cf.can_dlc);
    if (write(g_can_fd, &cf, sizeof(cf)) == (ssize_t)sizeof(cf)) {
        rc = HAL_OK;
    }
    return rc;
}

static int can_recv(void *ctx, hal_frame_t *frame, uint32_t timeout_us)
{
    struct pollfd pfd = {.fd = g_can_fd, .events = POLLIN, .revents = 0};
    int rc = HAL_TIMEOUT;
    (void)ctx;
    const int n = poll(&pfd, 1, (int)((timeout_us + 999u) / 1000u));
    if (n > 0) {
        struct can_frame cf;
        const ssize_t got = read(g_can_fd, &cf, sizeof(cf));
        if (got == (ssize_t)sizeof(cf)) {
            frame->flags = (uint8_t)((((cf.can_id & CAN_EFF_FLAG) != 0u) ? HAL_FRAME_FLAG_EXTENDED : 0u) |
                                     (((cf.can_id & CAN_RTR_FLAG) != 0u) ? HAL_FRAME_FLAG_RTR : 0u) |
                                     (((cf.can_id & CAN_ERR_FLAG) != 0u) ? HAL_FRAME_FLAG_ERROR : 0u));
            frame->id = cf.can_id & (((cf.can_id & CAN_EFF_FLAG) != 0u) ? CAN_EFF_MASK : CAN_SFF_MASK);
            frame->dlc = (cf.can_dlc <= CAN_MAX_DLEN) ? cf.can_dlc : CAN_MAX_DLEN;
            memset(frame->data, 0, sizeof(frame->data));
            memcpy(frame->data, cf.data, frame->dlc);
            rc = HAL_OK;
        } else if ((got < 0) && (errno == EINTR)) {
            rc = HAL_TIMEOUT;
        } else {
            rc = HAL_ERROR;
        }
    } else if ((n < 0) && (errno != EINTR)) {
        rc = HAL_ERROR;
    }
    return rc;
}

static int can_open(hal_t *hal, const char *spec, char *err, size_t err_len)
{
    const char *name = ifname_of(spec);
    int ok = 0;
    const int fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (fd < 0) {
        snprintf(err, err_len,
                 "SocketCAN is not available here (socket(AF_CAN): %s); use the loopback hub: "
                 "lap-vcan and --can socketcand://127.0.0.1:29536/vcan0",
                 strerror(errno));
    } else {
        struct ifreq ifr;
        memset(&ifr, 0, sizeof(ifr));
        strncpy(ifr.ifr_name, name, IFNAMSIZ - 1);
        if (ioctl(fd, SIOCGIFINDEX, &ifr) != 0) {
            snprintf(err, err_len, "no CAN interface '%s': %s", name, strerror(errno));
            close(fd);
        } else {
            struct sockaddr_can addr;
            memset(&addr, 0, sizeof(addr));
            addr.can_family = AF_CAN;
            addr.can_ifindex = ifr.ifr_ifindex;
            if (bind(fd, (struct sockaddr *)&addr, sizeof(addr)) != 0) {
                snprintf(err, err_len, "cannot bind to '%s': %s", name, strerror(errno));
                close(fd);
            } else {
                g_can_fd = fd;
                ok = 1;
            }
        }
    }
    if (ok) {
        hal->ctx = NULL;
        hal->send = can_send;
        hal->recv = can_recv;
        hal->now_us = hal_monotonic_us;
    }
    return ok;
}

static void can_close(void)
{
    if (g_can_fd >= 0) {
        close(g_can_fd);
        g_can_fd = -1;
    }
}

const hal_backend_t HAL_BACKEND_SOCKETCAN = {"socketcan", can_matches, can_open, can_close};
