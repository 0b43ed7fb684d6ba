/* The adaptive binary range coder the points cores share (_core.c, _octree.c, _lossless.c; the
 * pure-Python twin is rangecoder.py): LZMA-style carry handling, two-rate probabilities of a 0 in
 * 1/65536, a 32-bit range renormalised bytewise below 2^24. docs/FORMAT.md ("Core stream")
 * specifies it bit for bit. Static functions: each core gets its own copy. */
#ifndef RECCODEC_RANGECODER_H
#define RECCODEC_RANGECODER_H
#include <stdint.h>

#define HALF 32768
#define TOP (1u << 24)

typedef struct { uint16_t a, b; } Bit; /* two adaptation rates, probability of a 0 in 1/65536 */

static inline uint32_t prob(const Bit *b) { return ((uint32_t)b->a + b->b) >> 1; }
static inline void adapt(Bit *b, int bit) {
    if (bit) { b->a -= b->a >> 4; b->b -= b->b >> 7; }
    else { b->a += (65536 - b->a) >> 4; b->b += (65536 - b->b) >> 7; }
}

/* encoder: bytes past cap are counted (pos) but not written, and set over */
typedef struct { uint64_t low; uint32_t range; uint8_t cache; int64_t csize; uint8_t *out; int64_t pos, cap; int over; } Enc;
/* decoder: reads past the end give 0 bytes (pos keeps counting, so an overrun shows) */
typedef struct { uint32_t code, range; const uint8_t *in; int64_t pos, len; } Dec;

static inline void put_byte(Enc *e, uint8_t v) {
    if (e->pos < e->cap) e->out[e->pos] = v; else e->over = 1;
    e->pos++;
}
static void shift_low(Enc *e) {
    if ((uint32_t)e->low < 0xFF000000u || (e->low >> 32) != 0) {
        uint8_t carry = (uint8_t)(e->low >> 32), t = e->cache;
        do { put_byte(e, (uint8_t)(t + carry)); t = 0xFF; } while (--e->csize != 0);
        e->cache = (uint8_t)(e->low >> 24);
    }
    e->csize++;
    e->low = (e->low & 0x00FFFFFFu) << 8;
}
static inline uint8_t get_byte(Dec *d) { return d->pos < d->len ? d->in[d->pos++] : (d->pos++, 0); }

/* One binary decision under b: encodes bit when e is set, else decodes and returns it. */
static inline int code_bit(Enc *e, Dec *d, Bit *b, int bit) {
    if (e) {
        uint32_t bound = (e->range >> 16) * prob(b);
        if (!bit) e->range = bound;
        else { e->low += bound; e->range -= bound; }
        while (e->range < TOP) { e->range <<= 8; shift_low(e); }
    } else {
        uint32_t bound = (d->range >> 16) * prob(b);
        if (d->code < bound) { d->range = bound; bit = 0; }
        else { d->code -= bound; d->range -= bound; bit = 1; }
        while (d->range < TOP) { d->range <<= 8; d->code = (d->code << 8) | get_byte(d); }
    }
    adapt(b, bit);
    return bit;
}
#endif
