/* Entry points of the lossless point coding core (_lossless.c), called through ctypes. */
#ifndef RECCODEC_LOSSLESS_H
#define RECCODEC_LOSSLESS_H
#include <stdint.h>

int64_t rll_xyz_encode(int64_t n, uint32_t *bits, int64_t K, int64_t C, int64_t S, uint8_t *out, int64_t cap);
int64_t rll_xyz_decode(int64_t n, uint32_t *bits, int64_t K, int64_t C, int64_t S, const uint8_t *in, int64_t len);
int64_t rll_ints_encode(int64_t n, int64_t *s, int64_t w, int64_t pred, uint8_t *out, int64_t cap);
int64_t rll_ints_decode(int64_t n, int64_t *s, int64_t w, int64_t pred, const uint8_t *in, int64_t len);

#endif
