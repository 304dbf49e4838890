#include "e2e.h"

#define CRC8_POLY (0x1Du)   /* SAE J1850 */
#define CRC8_INIT (0xFFu)
#define CRC8_XOROUT (0xFFu)

static uint8_t crc8_update(uint8_t crc, uint8_t byte)
{
    uint8_t c = (uint8_t)(crc ^ byte);
    for (uint8_t bit = 0u; bit < 8u; bit++) {
        c = ((c & 0x80u) != 0u) ? (uint8_t)((uint8_t)(c << 1) ^ CRC8_POLY) : (uint8_t)(c << 1);
    }
    return c;
}

uint8_t e2e_crc8(uint16_t data_id, const uint8_t *payload, size_t len)
{
    uint8_t crc = CRC8_INIT;
    crc = crc8_update(crc, (uint8_t)(data_id & 0xFFu));
    crc = crc8_update(crc, (uint8_t)(data_id >> 8));
    for (size_t i = 0u; i < len; i++) {
        crc = crc8_update(crc, payload[i]);
    }
    return (uint8_t)(crc ^ CRC8_XOROUT);
}

void e2e_rx_init(e2e_rx_t *rx, uint16_t data_id, uint8_t max_delta)
{
    rx->data_id = data_id;
    rx->max_delta = max_delta;
    rx->have_last = false;
    rx->have_prev = false;
    rx->last_counter = 0u;
    rx->prev_counter = 0u;
    for (uint8_t i = 0u; i < E2E_FRAME_LEN; i++) {
        rx->last_payload[i] = 0u;
    }
}

static uint8_t counter_delta(uint8_t newer, uint8_t older)
{
    return (uint8_t)((uint8_t)(newer - older) % E2E_COUNTER_MOD);
}

static bool delta_in_sequence(uint8_t delta, uint8_t max_delta)
{
    return (delta >= 1u) && (delta <= max_delta);
}

e2e_status_t e2e_rx_check(e2e_rx_t *rx, const uint8_t *data, uint8_t dlc, bool *conflict)
{
    e2e_status_t status = E2E_STATUS_OK;
    *conflict = false;
    if (dlc != E2E_FRAME_LEN) {
        status = E2E_STATUS_BAD_LENGTH;
    } else if (e2e_crc8(rx->data_id, &data[1], E2E_FRAME_LEN - 1u) != data[0]) {
        /* A corrupted frame says nothing about the sender's counter: keep the reference. */
        status = E2E_STATUS_BAD_CRC;
    } else {
        const uint8_t counter = (uint8_t)(data[1] & 0x0Fu);
        if (rx->have_last) {
            const uint8_t delta = counter_delta(counter, rx->last_counter);
            if (delta == 0u) {
                bool same = true;
                for (uint8_t i = 1u; i < E2E_FRAME_LEN; i++) {
                    same = same && (data[i] == rx->last_payload[i]);
                }
                *conflict = !same;
                status = E2E_STATUS_REPEATED;
            } else if (delta_in_sequence(delta, rx->max_delta)) {
                status = (delta == 1u) ? E2E_STATUS_OK : E2E_STATUS_OK_SOME_LOST;
            } else {
                status = E2E_STATUS_WRONG_SEQUENCE;
                *conflict = rx->have_prev &&
                            delta_in_sequence(counter_delta(counter, rx->prev_counter), rx->max_delta);
            }
        }
        /* Resynchronise on every CRC-valid frame (a sender that skipped ahead is followed);
         * the frame that broke the sequence itself is never applied. */
        rx->prev_counter = rx->last_counter;
        rx->have_prev = rx->have_last;
        rx->last_counter = counter;
        rx->have_last = true;
        for (uint8_t i = 0u; i < E2E_FRAME_LEN; i++) {
            rx->last_payload[i] = data[i];
        }
    }
    return status;
}

void e2e_protect(uint8_t *data, uint16_t data_id, uint8_t counter)
{
    data[1] = (uint8_t)((data[1] & 0xF0u) | (counter & 0x0Fu));
    data[0] = e2e_crc8(data_id, &data[1], E2E_FRAME_LEN - 1u);
}
