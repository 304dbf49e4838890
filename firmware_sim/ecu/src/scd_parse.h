/* socketcand raw-mode protocol, the part the ECU needs: split a TCP byte stream into
 * `< ... >` elements (they may be split across reads or packed several to a read), decode
 * `< frame ID SECONDS.MICROS HEXDATA >`, and format `< send ID DLC B0 B1 ... >`.
 * Pure functions over caller-owned buffers, so the fuzzer and the tests reach them directly. */
#ifndef ECU_SCD_PARSE_H
#define ECU_SCD_PARSE_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "hal.h"

#define SCD_ELEMENT_MAX (256u) /* longest element kept; a frame element is under 60 bytes */
#define SCD_SEND_MAX (64u)     /* longest `< send ... >` the formatter writes, with NUL */

typedef enum {
    SCD_NONE = 0,  /* need more bytes */
    SCD_HI,        /* `< hi >` greeting */
    SCD_OK,        /* `< ok >` */
    SCD_ERROR,     /* `< error ... >` */
    SCD_FRAME,     /* a valid frame element, *frame filled */
    SCD_OTHER,     /* a well-formed element the ECU does not use (echo, status) */
    SCD_MALFORMED  /* a frame element that does not parse, or an over-long element */
} scd_kind_t;

typedef struct {
    char element[SCD_ELEMENT_MAX];
    uint32_t len;
    bool inside;      /* between '<' and '>' */
    bool overflow;    /* current element exceeded SCD_ELEMENT_MAX */
} scd_parser_t;

void scd_init(scd_parser_t *p);
/* Consume bytes until one element completes or the input ends. *consumed says how many bytes
 * were used; call again with the rest. Returns the element kind (SCD_NONE: all consumed, none
 * complete). */
scd_kind_t scd_feed(scd_parser_t *p, const uint8_t *data, size_t len, size_t *consumed, hal_frame_t *frame);
/* Write `< send ... >` for frame into out (cap >= SCD_SEND_MAX); returns the length, 0 if the
 * frame cannot be expressed (dlc > 8 or id out of range). */
size_t scd_format_send(char *out, size_t cap, const hal_frame_t *frame);

#endif
