/* Wait-and-read for the bus receive thread, outside Python (runtime/inputs.py, BatchReceiver).
 *
 * python-can's Notifier returns to Python for every select() and every recv(): each return takes
 * the interpreter's lock back, and while the planning thread runs Python each take is a forced
 * hand-off, in which the planning thread waits until the receive thread has been scheduled on its
 * CPU and let go again. One call here waits for the socket to become readable, sleeps `settle_us`
 * so the rest of a burst (a sensor cycle: a header and two frames per object) arrives, and reads
 * everything the socket holds: a whole batch for one return to Python.
 *
 * Called through ctypes.CDLL, which releases the GIL for the call.
 * Built by lap_vehicle/runtime/tx_timer.py's build() (gcc -O2 -shared -fPIC).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <time.h>

#define RX_CLOSED (-1000000L) /* the peer closed the stream and nothing was left to read */

/* Bytes read into buf (at most cap), 0 when nothing arrived within timeout_ms, RX_CLOSED, or
 * -errno of a failed poll or recv. Data read before a close or an error is returned first; the
 * next call reports the close or the error. */
long rx_wait_read(int fd, int timeout_ms, int settle_us, char *buf, long cap) {
    struct pollfd readable = {.fd = fd, .events = POLLIN};
    int ready;
    do {
        ready = poll(&readable, 1, timeout_ms);
    } while (ready < 0 && errno == EINTR);
    if (ready < 0) return -errno;
    if (ready == 0) return 0;
    if (settle_us > 0) {
        struct timespec settle = {settle_us / 1000000, (long)(settle_us % 1000000) * 1000L};
        while (nanosleep(&settle, &settle) < 0 && errno == EINTR) {
        }
    }
    long n = 0;
    while (n < cap) {
        ssize_t got = recv(fd, buf + n, (size_t)(cap - n), MSG_DONTWAIT);
        if (got > 0) {
            n += got;
        } else if (got == 0) {
            return n > 0 ? n : RX_CLOSED;
        } else if (errno == EINTR) {
            continue;
        } else if (errno == EAGAIN || errno == EWOULDBLOCK) {
            break;
        } else {
            return n > 0 ? n : -errno;
        }
    }
    return n;
}
