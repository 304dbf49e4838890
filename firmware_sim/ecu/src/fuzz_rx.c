/* libFuzzer target over the ECU's receive path: binary frame records through the fake HAL and
 * the scheduler, or a socketcand byte stream through the TCP backend's parser. After every
 * control period the core's safety invariants must hold; a violation aborts (a finding).
 *
 * Input: first byte selects the mode (even: records, odd: socketcand text).
 *   records: { u16 id (LE), u8 flags, u8 dlc, u8 data[8], u8 milliseconds to advance } ...
 *   text:    any bytes, fed to the parser in chunks of 1..16 bytes. */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

#include "../generated/lap_vehicle.h"
#include "ecu.h"
#include "hal_fake.h"
#include "limits.h"
#include "scd_parse.h"

#define RECORD_LEN (13u)

static ecu_t g_ecu;

static void check_invariants(const ecu_t *e)
{
    ecu_snapshot_t s;
    ecu_get_snapshot(e, &s);
    const double k_max = ECU_LIMITS.curvature_max.value[0];
    /* The highest values of the DBC's STATE and REASON tables (FAULT, RESUMED). */
    int ok = (s.state <= (uint32_t)LAP_VEHICLE_ECU_STATUS_STATE_FAULT_CHOICE) &&
             (s.reason <= (uint32_t)LAP_VEHICLE_ECU_STATUS_REASON_RESUMED_CHOICE);
    ok = ok && isfinite(s.accel_request) && (s.accel_request >= ECU_LIMITS.accel_min - 1e-9) &&
         (s.accel_request <= ECU_LIMITS.accel_max + 1e-9);
    ok = ok && isfinite(s.curvature_request) && (fabs(s.curvature_request) <= k_max + 1e-12);
    ok = ok && isfinite(s.speed) && (s.speed >= 0.0) && isfinite(s.x) && isfinite(s.y);
    /* Without authority nothing may be actuated: STANDBY holds zero acceleration. */
    ok = ok && ((s.state != 1u) || (s.accel_request == 0.0));
    if (!ok) {
        abort();
    }
}

static void run_ms(uint32_t ms)
{
    ecu_run_until(&g_ecu, hal_fake_now() + (uint64_t)ms * 1000u);
    check_invariants(&g_ecu);
}

static void fuzz_records(const uint8_t *data, size_t size)
{
    for (size_t off = 0u; off + RECORD_LEN <= size; off += RECORD_LEN) {
        const uint8_t *r = &data[off];
        const uint32_t id = (uint32_t)r[0] | ((uint32_t)r[1] << 8);
        const uint8_t flags = r[2];
        const uint8_t dlc = r[3];
        if (dlc <= HAL_FRAME_MAX_DLC) {
            (void)hal_fake_push_rx(id, flags, dlc, &r[4]);
        } else {
            /* A backend that reports more than 8 bytes must still be handled. */
            hal_frame_t f;
            f.id = id;
            f.flags = flags;
            f.dlc = dlc;
            for (uint32_t i = 0u; i < HAL_FRAME_MAX_DLC; i++) {
                f.data[i] = r[4u + i];
            }
            ecu_rx(&g_ecu, &f, hal_fake_now());
        }
        run_ms(r[12] % 64u);
    }
    run_ms(500u); /* let the consequences play out: timeouts, safe stop */
}

static void fuzz_text(const uint8_t *data, size_t size)
{
    scd_parser_t p;
    scd_init(&p);
    size_t off = 0u;
    size_t chunk = 1u;
    while (off < size) {
        const size_t n = (size - off < chunk) ? (size - off) : chunk;
        size_t pos = 0u;
        while (pos < n) {
            size_t used = 0u;
            hal_frame_t f;
            const scd_kind_t kind = scd_feed(&p, &data[off + pos], n - pos, &used, &f);
            if ((used == 0u) || (used > n - pos)) {
                abort(); /* the parser must always make progress and stay inside its input */
            }
            pos += used;
            if (kind == SCD_FRAME) {
                if (f.dlc > HAL_FRAME_MAX_DLC) {
                    abort();
                }
                char line[SCD_SEND_MAX];
                (void)scd_format_send(line, sizeof(line), &f);
                ecu_rx(&g_ecu, &f, hal_fake_now());
                run_ms(5u);
            }
        }
        off += n;
        chunk = (chunk % 16u) + 1u;
    }
    run_ms(200u);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    const ecu_config_t cfg = {.x = 0.0, .y = 0.0, .heading = 0.0, .speed = 10.0, .seed = 1u};
    const hal_t *hal = hal_fake_reset(0u);
    ecu_init(&g_ecu, &cfg, hal);
    run_ms(10u);
    if (size > 0u) {
        if ((data[0] & 1u) == 0u) {
            fuzz_records(&data[1], size - 1u);
        } else {
            fuzz_text(&data[1], size - 1u);
        }
    }
    return 0;
}
