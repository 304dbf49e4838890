/* AUTOSAR-style end-to-end protection as the DBC defines it: byte 0 is CRC-8/SAE-J1850 over the
 * 16-bit data ID (low byte first) and payload bytes 1..7; the low nibble of byte 1 is a 4-bit alive
 * counter. */
#ifndef ECU_E2E_H
#define ECU_E2E_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define E2E_FRAME_LEN (8u)
#define E2E_COUNTER_MOD (16u)

typedef enum {
    E2E_STATUS_OK = 0,          /* counter advanced by exactly 1 (or first frame) */
    E2E_STATUS_OK_SOME_LOST,    /* counter advanced by 2..max_delta: usable, some frames lost */
    E2E_STATUS_REPEATED,        /* same counter as the previous frame: stale, not applied */
    E2E_STATUS_WRONG_SEQUENCE,  /* counter jumped by more than max_delta: not applied */
    E2E_STATUS_BAD_CRC,         /* checksum mismatch: contents untrusted, not applied */
    E2E_STATUS_BAD_LENGTH       /* DLC differs from the contract: not applied */
} e2e_status_t;

/* Receiver state for one message. */
typedef struct {
    uint16_t data_id;
    uint8_t max_delta;
    bool have_last;                      /* a CRC-valid frame has been seen */
    bool have_prev;                      /* ... and one before it */
    uint8_t last_counter;                /* counter of the latest CRC-valid frame */
    uint8_t prev_counter;                /* counter of the CRC-valid frame before that */
    uint8_t last_payload[E2E_FRAME_LEN]; /* latest CRC-valid frame, to tell a true repeat from a clash */
} e2e_rx_t;

uint8_t e2e_crc8(uint16_t data_id, const uint8_t *payload, size_t len);
void e2e_rx_init(e2e_rx_t *rx, uint16_t data_id, uint8_t max_delta);

/* Classify one received frame. *conflict is set when the frame is evidence of two senders on the
 * same ID: a repeated counter with different contents, or a counter that continues the sequence
 * of the frame before last while breaking the latest one (two interleaved sequences). */
e2e_status_t e2e_rx_check(e2e_rx_t *rx, const uint8_t *data, uint8_t dlc, bool *conflict);

/* Write counter (low nibble of byte 1) and CRC (byte 0) into an 8-byte frame. */
void e2e_protect(uint8_t *data, uint16_t data_id, uint8_t counter);

#endif
