/* Hardware abstraction seen by the ECU core: a CAN bus (send, receive with timeout) and a
 * monotonic clock. The core includes nothing else from the outside world, so the same core runs
 * on SocketCAN, on the socketcand TCP client, and on the fake backend the tests drive. */
#ifndef ECU_HAL_H
#define ECU_HAL_H

#include <stdint.h>

#define HAL_FRAME_MAX_DLC (8u)

/* Frame flags (bit set). An extended-ID frame is never a contract frame (the DBC is 11-bit). */
#define HAL_FRAME_FLAG_EXTENDED (0x01u)
#define HAL_FRAME_FLAG_RTR (0x02u)
#define HAL_FRAME_FLAG_ERROR (0x04u)

typedef struct {
    uint32_t id;      /* 11- or 29-bit identifier, no flag bits */
    uint8_t dlc;      /* data length [bytes]; the backends may deliver up to 8 */
    uint8_t flags;    /* HAL_FRAME_FLAG_* */
    uint8_t data[HAL_FRAME_MAX_DLC];
} hal_frame_t;

/* Result codes of the bus operations. */
#define HAL_OK (0)
#define HAL_TIMEOUT (1)
#define HAL_ERROR (-1)

typedef struct {
    void *ctx;
    /* Queue one frame for transmission. HAL_OK or HAL_ERROR; never blocks for long. */
    int (*send)(void *ctx, const hal_frame_t *frame);
    /* Wait up to timeout_us [us] for one frame. HAL_OK (frame filled), HAL_TIMEOUT, HAL_ERROR. */
    int (*recv)(void *ctx, hal_frame_t *frame, uint32_t timeout_us);
    /* Monotonic time [us]; never goes backwards. */
    uint64_t (*now_us)(void *ctx);
} hal_t;

#endif
