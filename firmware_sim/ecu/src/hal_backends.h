/* The bus backends of the lap-ecu executable, chosen by --can SPEC from a const table
 * (main.c). Each backend holds one connection in static storage: no heap. */
#ifndef ECU_HAL_BACKENDS_H
#define ECU_HAL_BACKENDS_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "hal.h"

typedef struct {
    const char *name;
    /* true when this backend handles spec */
    bool (*matches)(const char *spec);
    /* connect; on failure 0 is returned and err holds one line saying why */
    int (*open)(hal_t *hal, const char *spec, char *err, size_t err_len);
    void (*close)(void);
} hal_backend_t;

extern const hal_backend_t HAL_BACKEND_SOCKETCAN;
extern const hal_backend_t HAL_BACKEND_SOCKETCAND;

/* CLOCK_MONOTONIC [us], shared by the real backends. */
uint64_t hal_monotonic_us(void *ctx);

#endif
