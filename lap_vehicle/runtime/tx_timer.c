/* Timed transmit: sends pre-encoded frames at absolute CLOCK_MONOTONIC deadlines, outside Python.
 *
 * The setpoint stream encodes each 20 ms tick's frames a few milliseconds ahead (counter, CRC and
 * all) and queues them here with the tick's deadline; this thread writes them to the bus socket at
 * that deadline. A frame then leaves when its deadline comes, whatever the interpreter's lock is
 * doing: a CAN controller's scheduled transmit, in software. Nothing is ever sent that Python did
 * not queue, so a stalled planner still freezes the counter and the ECU's timeout still fires.
 *
 * One writer per socket: the stream sends only through here once a timer is open.
 * Built by lap_vehicle/runtime/tx_timer.py (gcc -O2 -shared -fPIC -pthread).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#define TX_SLOTS 64       /* pending frames: three ticks' worth is the most the stream queues */
#define TX_MAX_BYTES 96   /* the longest socketcand "< send ... >" line is about 40 bytes */
#define TX_RESULTS 256    /* send times of recorded frames, until the stream reads them */

typedef struct {
    int64_t deadline_ns;
    uint16_t len;
    uint8_t record;
    uint8_t bytes[TX_MAX_BYTES];
} tx_slot;

typedef struct {
    int fd;
    pthread_t thread;
    pthread_mutex_t lock;
    pthread_cond_t wake;          /* on CLOCK_MONOTONIC, so waits end at absolute deadlines */
    tx_slot queue[TX_SLOTS];
    unsigned head, count;
    int64_t result_deadline[TX_RESULTS], result_sent[TX_RESULTS];
    unsigned result_head, result_count;
    int stop;
    int busy;                     /* a frame taken from the queue is being written */
    uint64_t sent, write_errors, queue_full, results_dropped;
    int priority_error;           /* 0, or the errno of pthread_setschedparam */
} tx_timer;

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static struct timespec to_timespec(int64_t ns) {
    struct timespec ts;
    ts.tv_sec = (time_t)(ns / 1000000000LL);
    ts.tv_nsec = (long)(ns % 1000000000LL);
    return ts;
}

/* The whole frame or an error: a short write would leave half a command on a TCP stream.
 * MSG_NOSIGNAL: a peer that went away is a counted error, never a SIGPIPE. */
static int write_all(int fd, const uint8_t *bytes, size_t len) {
    size_t done = 0;
    while (done < len) {
        ssize_t n = send(fd, bytes + done, len - done, MSG_NOSIGNAL);
        if (n < 0) {
            if (errno == EINTR) continue;
            return -1;
        }
        done += (size_t)n;
    }
    return 0;
}

static void *run(void *arg) {
    tx_timer *t = arg;
    tx_slot slot;
    pthread_mutex_lock(&t->lock);
    while (!t->stop) {
        if (t->count == 0) {
            pthread_cond_wait(&t->wake, &t->lock);
            continue;
        }
        int64_t deadline = t->queue[t->head].deadline_ns;
        if (now_ns() < deadline) {
            struct timespec until = to_timespec(deadline);
            pthread_cond_timedwait(&t->wake, &t->lock, &until);
            continue;  /* re-check: woken early for a stop, or the deadline has come */
        }
        slot = t->queue[t->head];
        t->head = (t->head + 1) % TX_SLOTS;
        t->count--;
        t->busy = 1;
        pthread_mutex_unlock(&t->lock);
        int64_t sent_at = now_ns();  /* as the Python stream records it: just before the write */
        int failed = write_all(t->fd, slot.bytes, slot.len);
        pthread_mutex_lock(&t->lock);
        t->busy = 0;
        if (failed) {
            t->write_errors++;
        } else {
            t->sent++;
        }
        if (slot.record && !failed) {
            if (t->result_count == TX_RESULTS) {
                t->results_dropped++;
            } else {
                unsigned at = (t->result_head + t->result_count) % TX_RESULTS;
                t->result_deadline[at] = slot.deadline_ns;
                t->result_sent[at] = sent_at;
                t->result_count++;
            }
        }
        pthread_cond_broadcast(&t->wake);  /* a flush may be waiting for the queue to empty */
    }
    pthread_mutex_unlock(&t->lock);
    return NULL;
}

/* A timer writing to `fd` (which stays the caller's), its thread under SCHED_FIFO `priority`
 * (0: the creating thread's policy). NULL if out of memory or no thread could be started. */
tx_timer *tx_open(int fd, int priority) {
    tx_timer *t = calloc(1, sizeof *t);
    if (t == NULL) return NULL;
    t->fd = fd;
    pthread_condattr_t attr;
    pthread_condattr_init(&attr);
    pthread_condattr_setclock(&attr, CLOCK_MONOTONIC);
    pthread_cond_init(&t->wake, &attr);
    pthread_condattr_destroy(&attr);
    pthread_mutex_init(&t->lock, NULL);
    if (pthread_create(&t->thread, NULL, run, t) != 0) {
        pthread_cond_destroy(&t->wake);
        pthread_mutex_destroy(&t->lock);
        free(t);
        return NULL;
    }
    if (priority > 0) {
        struct sched_param param = {.sched_priority = priority};
        t->priority_error = pthread_setschedparam(t->thread, SCHED_FIFO, &param);
    }
    return t;
}

int tx_priority_error(tx_timer *t) { return t->priority_error; }

/* Queue `len` bytes for `deadline_ns` (CLOCK_MONOTONIC, as Python's time.monotonic_ns()); a
 * deadline already past is sent at once. Deadlines must not decrease. `record`: keep its send
 * time for tx_pop_result. 0 queued, -1 queue full, -2 frame too long, -3 deadline decreasing. */
int tx_queue(tx_timer *t, int64_t deadline_ns, const uint8_t *bytes, int len, int record) {
    if (len < 0 || len > TX_MAX_BYTES) return -2;
    pthread_mutex_lock(&t->lock);
    if (t->count == TX_SLOTS) {
        t->queue_full++;
        pthread_mutex_unlock(&t->lock);
        return -1;
    }
    if (t->count > 0) {
        unsigned last = (t->head + t->count - 1) % TX_SLOTS;
        if (deadline_ns < t->queue[last].deadline_ns) {
            pthread_mutex_unlock(&t->lock);
            return -3;
        }
    }
    tx_slot *slot = &t->queue[(t->head + t->count) % TX_SLOTS];
    slot->deadline_ns = deadline_ns;
    slot->len = (uint16_t)len;
    slot->record = (uint8_t)(record != 0);
    memcpy(slot->bytes, bytes, (size_t)len);
    t->count++;
    pthread_cond_broadcast(&t->wake);
    pthread_mutex_unlock(&t->lock);
    return 0;
}

/* The oldest recorded frame's deadline and send time [ns]; 1 if there was one, else 0. */
int tx_pop_result(tx_timer *t, int64_t *deadline_ns, int64_t *sent_ns) {
    int got = 0;
    pthread_mutex_lock(&t->lock);
    if (t->result_count > 0) {
        *deadline_ns = t->result_deadline[t->result_head];
        *sent_ns = t->result_sent[t->result_head];
        t->result_head = (t->result_head + 1) % TX_RESULTS;
        t->result_count--;
        got = 1;
    }
    pthread_mutex_unlock(&t->lock);
    return got;
}

/* sent, write errors, refused for a full queue, results dropped unread, frames pending. */
void tx_stats(tx_timer *t, uint64_t out[5]) {
    pthread_mutex_lock(&t->lock);
    out[0] = t->sent;
    out[1] = t->write_errors;
    out[2] = t->queue_full;
    out[3] = t->results_dropped;
    out[4] = t->count + (unsigned)t->busy;
    pthread_mutex_unlock(&t->lock);
}

/* Wait until every queued frame is written, at most `timeout_ms`; 0 done, -1 timed out. */
int tx_flush(tx_timer *t, int timeout_ms) {
    struct timespec until = to_timespec(now_ns() + (int64_t)timeout_ms * 1000000LL);
    int timed_out = 0;
    pthread_mutex_lock(&t->lock);
    while ((t->count > 0 || t->busy) && !timed_out) {
        timed_out = pthread_cond_timedwait(&t->wake, &t->lock, &until) == ETIMEDOUT;
    }
    int pending = t->count > 0 || t->busy;
    pthread_mutex_unlock(&t->lock);
    return pending ? -1 : 0;
}

/* Stop the thread (frames still queued are not sent) and free the timer; the fd stays open. */
void tx_close(tx_timer *t) {
    pthread_mutex_lock(&t->lock);
    t->stop = 1;
    pthread_cond_broadcast(&t->wake);
    pthread_mutex_unlock(&t->lock);
    pthread_join(t->thread, NULL);
    pthread_cond_destroy(&t->wake);
    pthread_mutex_destroy(&t->lock);
    free(t);
}
