#include "hal_fake.h"

typedef struct {
    hal_frame_t frame;
    uint64_t t_us;
} fake_slot_t;

typedef struct {
    uint64_t now_us;
    uint32_t rx_head, rx_count;
    uint32_t tx_head, tx_count, tx_lost;
    uint32_t send_fails;
    hal_frame_t rx[HAL_FAKE_RX_SLOTS];
    fake_slot_t tx[HAL_FAKE_TX_SLOTS];
} fake_bus_t;

static fake_bus_t g_bus;

static int fake_send(void *ctx, const hal_frame_t *frame)
{
    fake_bus_t *b = (fake_bus_t *)ctx;
    int rc = HAL_ERROR;
    if (b->send_fails == 0u) {
        if (b->tx_count == HAL_FAKE_TX_SLOTS) {
            /* Keep the newest frames: overwrite the oldest, and say so. */
            b->tx_head = (b->tx_head + 1u) % HAL_FAKE_TX_SLOTS;
            b->tx_count--;
            b->tx_lost++;
        }
        fake_slot_t *slot = &b->tx[(b->tx_head + b->tx_count) % HAL_FAKE_TX_SLOTS];
        slot->frame = *frame;
        slot->t_us = b->now_us;
        b->tx_count++;
        rc = HAL_OK;
    }
    return rc;
}

static int fake_recv(void *ctx, hal_frame_t *frame, uint32_t timeout_us)
{
    fake_bus_t *b = (fake_bus_t *)ctx;
    int rc = HAL_TIMEOUT;
    if (b->rx_count > 0u) {
        *frame = b->rx[b->rx_head];
        b->rx_head = (b->rx_head + 1u) % HAL_FAKE_RX_SLOTS;
        b->rx_count--;
        rc = HAL_OK;
    } else {
        b->now_us += timeout_us; /* nothing arrives: the wait passes in simulated time */
    }
    return rc;
}

static uint64_t fake_now(void *ctx)
{
    return ((const fake_bus_t *)ctx)->now_us;
}

static const hal_t FAKE_HAL = {&g_bus, fake_send, fake_recv, fake_now};

const hal_t *hal_fake_reset(uint64_t start_us)
{
    g_bus.now_us = start_us;
    g_bus.rx_head = 0u;
    g_bus.rx_count = 0u;
    g_bus.tx_head = 0u;
    g_bus.tx_count = 0u;
    g_bus.tx_lost = 0u;
    g_bus.send_fails = 0u;
    return &FAKE_HAL;
}

uint64_t hal_fake_now(void)
{
    return g_bus.now_us;
}

void hal_fake_set_now(uint64_t now_us)
{
    g_bus.now_us = now_us;
}

int hal_fake_push_rx(uint32_t id, uint32_t flags, uint32_t dlc, const uint8_t *data)
{
    int rc = -1;
    if ((g_bus.rx_count < HAL_FAKE_RX_SLOTS) && (dlc <= HAL_FRAME_MAX_DLC)) {
        hal_frame_t *f = &g_bus.rx[(g_bus.rx_head + g_bus.rx_count) % HAL_FAKE_RX_SLOTS];
        f->id = id;
        f->flags = (uint8_t)flags;
        f->dlc = (uint8_t)dlc;
        for (uint32_t i = 0u; i < HAL_FRAME_MAX_DLC; i++) {
            f->data[i] = (i < dlc) ? data[i] : 0u;
        }
        g_bus.rx_count++;
        rc = 0;
    }
    return rc;
}

int hal_fake_pop_tx(uint32_t *id, uint32_t *dlc, uint8_t *data, uint64_t *t_us)
{
    int rc = -1;
    if (g_bus.tx_count > 0u) {
        const fake_slot_t *slot = &g_bus.tx[g_bus.tx_head];
        *id = slot->frame.id;
        *dlc = slot->frame.dlc;
        for (uint32_t i = 0u; i < HAL_FRAME_MAX_DLC; i++) {
            data[i] = slot->frame.data[i];
        }
        *t_us = slot->t_us;
        g_bus.tx_head = (g_bus.tx_head + 1u) % HAL_FAKE_TX_SLOTS;
        g_bus.tx_count--;
        rc = 0;
    }
    return rc;
}

uint32_t hal_fake_tx_pending(void)
{
    return g_bus.tx_count;
}

uint32_t hal_fake_tx_lost(void)
{
    return g_bus.tx_lost;
}

void hal_fake_set_send_fails(uint32_t fail)
{
    g_bus.send_fails = fail;
}
