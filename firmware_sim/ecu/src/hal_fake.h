/* Fake HAL for tests: frames are queued by the test, sent frames are collected, and time only
 * moves when the core waits (recv with an empty queue jumps the clock by the timeout). That makes
 * every test deterministic: simulated time, no wall clock. */
#ifndef ECU_HAL_FAKE_H
#define ECU_HAL_FAKE_H

#include <stdint.h>

#include "hal.h"

#define HAL_FAKE_RX_SLOTS (1024u)
#define HAL_FAKE_TX_SLOTS (4096u)

/* Reset the fake bus and clock (time 0) and return the HAL bound to it. */
const hal_t *hal_fake_reset(uint64_t start_us);
uint64_t hal_fake_now(void);
void hal_fake_set_now(uint64_t now_us);
/* Queue a frame for the core; returns 0, or -1 when the queue is full or dlc > 8. */
int hal_fake_push_rx(uint32_t id, uint32_t flags, uint32_t dlc, const uint8_t *data);
/* Pop the oldest sent frame into id/dlc/data (8 bytes) and its send time; 0, or -1 when empty. */
int hal_fake_pop_tx(uint32_t *id, uint32_t *dlc, uint8_t *data, uint64_t *t_us);
uint32_t hal_fake_tx_pending(void);
uint32_t hal_fake_tx_lost(void); /* frames overwritten because the test did not pop them */
void hal_fake_set_send_fails(uint32_t fail); /* 1: every send returns HAL_ERROR */

#endif
