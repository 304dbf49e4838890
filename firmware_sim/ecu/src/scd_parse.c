#include "scd_parse.h"

#define STD_ID_MAX (0x7FFu)
#define EXT_ID_MAX (0x1FFFFFFFu)

void scd_init(scd_parser_t *p)
{
    p->len = 0u;
    p->inside = false;
    p->overflow = false;
    p->element[0] = '\0';
}

static bool is_space(char c)
{
    return (c == ' ') || (c == '\t') || (c == '\r') || (c == '\n');
}

static int hex_value(char c)
{
    int v = -1;
    if ((c >= '0') && (c <= '9')) {
        v = c - '0';
    } else if ((c >= 'a') && (c <= 'f')) {
        v = c - 'a' + 10;
    } else if ((c >= 'A') && (c <= 'F')) {
        v = c - 'A' + 10;
    } else {
        v = -1;
    }
    return v;
}

/* Next whitespace-separated token of s[*pos..len): start and length. */
static bool next_token(const char *s, uint32_t len, uint32_t *pos, uint32_t *start, uint32_t *tok_len)
{
    uint32_t i = *pos;
    while ((i < len) && is_space(s[i])) {
        i++;
    }
    *start = i;
    while ((i < len) && !is_space(s[i])) {
        i++;
    }
    *tok_len = i - *start;
    *pos = i;
    return *tok_len > 0u;
}

static bool token_is(const char *s, uint32_t start, uint32_t len, const char *word)
{
    uint32_t i = 0u;
    bool same = true;
    while (same && (word[i] != '\0')) {
        same = (i < len) && (s[start + i] == word[i]);
        i++;
    }
    return same && (i == len);
}

static bool parse_timestamp(const char *s, uint32_t start, uint32_t len)
{
    bool ok = len > 0u;
    uint32_t dots = 0u;
    for (uint32_t i = 0u; ok && (i < len); i++) {
        const char c = s[start + i];
        if (c == '.') {
            dots++;
        } else {
            ok = (c >= '0') && (c <= '9');
        }
    }
    return ok && (dots <= 1u);
}

/* `frame ID TS [DATA]`, with the word `frame` already matched. */
static scd_kind_t parse_frame(const char *s, uint32_t len, uint32_t pos, hal_frame_t *frame)
{
    scd_kind_t kind = SCD_MALFORMED;
    uint32_t id_start = 0u, id_len = 0u, ts_start = 0u, ts_len = 0u, d_start = 0u, d_len = 0u, x_start = 0u,
             x_len = 0u;
    const bool have_id = next_token(s, len, &pos, &id_start, &id_len);
    const bool have_ts = have_id && next_token(s, len, &pos, &ts_start, &ts_len);
    const bool have_data = have_ts && next_token(s, len, &pos, &d_start, &d_len);
    const bool extra = have_data && next_token(s, len, &pos, &x_start, &x_len);
    if (have_ts && !extra && ((id_len == 3u) || (id_len == 8u)) && parse_timestamp(s, ts_start, ts_len) &&
        ((d_len % 2u) == 0u) && (d_len <= (2u * HAL_FRAME_MAX_DLC))) {
        uint32_t id = 0u;
        bool ok = true;
        for (uint32_t i = 0u; ok && (i < id_len); i++) {
            const int v = hex_value(s[id_start + i]);
            ok = v >= 0;
            id = (id << 4) | (uint32_t)((v >= 0) ? v : 0);
        }
        ok = ok && (id <= ((id_len == 3u) ? STD_ID_MAX : EXT_ID_MAX));
        for (uint32_t i = 0u; ok && (i < (d_len / 2u)); i++) {
            const int hi = hex_value(s[d_start + 2u * i]);
            const int lo = hex_value(s[d_start + 2u * i + 1u]);
            ok = (hi >= 0) && (lo >= 0);
            frame->data[i] = (uint8_t)(ok ? ((hi << 4) | lo) : 0);
        }
        if (ok) {
            frame->id = id;
            frame->dlc = (uint8_t)(d_len / 2u);
            frame->flags = (id_len == 8u) ? HAL_FRAME_FLAG_EXTENDED : 0u;
            for (uint32_t i = frame->dlc; i < HAL_FRAME_MAX_DLC; i++) {
                frame->data[i] = 0u;
            }
            kind = SCD_FRAME;
        }
    }
    return kind;
}

static scd_kind_t parse_element(const scd_parser_t *p, hal_frame_t *frame)
{
    scd_kind_t kind = SCD_OTHER;
    uint32_t pos = 0u, start = 0u, len = 0u;
    if (!next_token(p->element, p->len, &pos, &start, &len)) {
        kind = SCD_OTHER; /* `< >` */
    } else if (token_is(p->element, start, len, "frame")) {
        kind = parse_frame(p->element, p->len, pos, frame);
    } else if (token_is(p->element, start, len, "ok")) {
        kind = SCD_OK;
    } else if (token_is(p->element, start, len, "hi")) {
        kind = SCD_HI;
    } else if (token_is(p->element, start, len, "error")) {
        kind = SCD_ERROR;
    } else {
        kind = SCD_OTHER;
    }
    return kind;
}

scd_kind_t scd_feed(scd_parser_t *p, const uint8_t *data, size_t len, size_t *consumed, hal_frame_t *frame)
{
    scd_kind_t kind = SCD_NONE;
    size_t i = 0u;
    while ((kind == SCD_NONE) && (i < len)) {
        const char c = (char)data[i];
        i++;
        if (c == '<') {
            /* A '<' always starts a new element; a previous unterminated one is garbage. */
            p->inside = true;
            p->overflow = false;
            p->len = 0u;
        } else if (!p->inside) {
            /* bytes between elements carry nothing */
        } else if (c == '>') {
            p->inside = false;
            kind = p->overflow ? SCD_MALFORMED : parse_element(p, frame);
            p->len = 0u;
        } else if (p->len < (SCD_ELEMENT_MAX - 1u)) {
            p->element[p->len] = c;
            p->len++;
        } else {
            p->overflow = true;
        }
    }
    *consumed = i;
    return kind;
}

static size_t put_hex(char *out, size_t at, uint32_t value, uint32_t digits)
{
    static const char HEX[] = "0123456789ABCDEF";
    for (uint32_t i = 0u; i < digits; i++) {
        const uint32_t shift = 4u * (digits - 1u - i);
        out[at + i] = HEX[(value >> shift) & 0xFu];
    }
    return at + digits;
}

static size_t put_str(char *out, size_t at, const char *s)
{
    size_t i = at;
    for (size_t k = 0u; s[k] != '\0'; k++) {
        out[i] = s[k];
        i++;
    }
    return i;
}

size_t scd_format_send(char *out, size_t cap, const hal_frame_t *frame)
{
    size_t n = 0u;
    const bool ext = (frame->flags & HAL_FRAME_FLAG_EXTENDED) != 0u;
    const bool valid = (cap >= SCD_SEND_MAX) && (frame->dlc <= HAL_FRAME_MAX_DLC) &&
                       (frame->id <= (ext ? EXT_ID_MAX : STD_ID_MAX));
    if (valid) {
        n = put_str(out, n, "< send ");
        n = put_hex(out, n, frame->id, ext ? 8u : 3u);
        out[n] = ' ';
        n++;
        n = put_hex(out, n, frame->dlc, 1u);
        for (uint32_t i = 0u; i < frame->dlc; i++) {
            out[n] = ' ';
            n++;
            n = put_hex(out, n, frame->data[i], 2u);
        }
        n = put_str(out, n, " >");
        out[n] = '\0';
    }
    return n;
}
