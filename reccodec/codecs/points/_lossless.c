/* Bit-exact (lossless) coding of point clouds, see lossless.py. Called through ctypes.
 *
 * rll_xyz: float32 x, y, z (N x 3 bits, as monotone ordinals), each point predicted from the one
 * K before it (1 for files ring by ring, the laser count for files column by column) rotated by
 * the azimuth step, in Q32 fixed point: the coordinate dominant in that point first, the other
 * from the ratio it implies, z from the change of the horizontal L1 norm (after a point with a
 * NaN or an infinity: that point's ordinals). Residuals are taken between the actual ordinal and
 * the ordinal of the predicted value.
 * rll_ints: one column of w-bit integers, each predicted from the previous one or two (mod 2^w).
 *
 * Residuals go to an LZMA-style adaptive binary range coder: zero flag, sign, a 6-level bit tree
 * for the bit length, two modelled mantissa bits, the rest raw. Only integer arithmetic decides
 * anything; lossless.py holds the pure-Python reference giving the same bytes.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "_lossless.h"

#include "_rangecoder.h"

typedef struct { Bit zero, sign, tree[64], mant[64][3]; } Model;

static void init_models(Model *m, size_t n) {
    uint16_t *p = (uint16_t *)m;
    size_t k = n * sizeof(Model) / sizeof(uint16_t);
    for (size_t i = 0; i < k; i++) p[i] = HALF;
}
static inline int bitlen(uint64_t u) { return u ? 64 - __builtin_clzll(u) : 0; }

/* ------------------------------------------------------------------ range coder */

/* n raw bits of v, most significant first, in chunks of up to 16 bits. */
static inline uint64_t code_direct(Enc *e, Dec *d, uint64_t v, int n) {
    uint64_t out = 0;
    while (n > 0) {
        int k = n > 16 ? 16 : n;
        n -= k;
        uint32_t c = (uint32_t)(v >> n) & ((1u << k) - 1);
        if (e) {
            e->range >>= k;
            e->low += (uint64_t)c * e->range;
            while (e->range < TOP) { e->range <<= 8; shift_low(e); }
        } else {
            d->range >>= k;
            c = d->code / d->range;
            if (c >> k) c = (1u << k) - 1; /* only in a hostile stream */
            d->code -= c * d->range;
            while (d->range < TOP) { d->range <<= 8; d->code = (d->code << 8) | get_byte(d); }
        }
        out = (out << k) | c;
    }
    return out;
}

/* A signed residual under model m: encodes *r, or decodes into it. Returns its bit length. */
static inline int code_res(Enc *e, Dec *d, Model *m, int64_t *r) {
    int64_t v = e ? *r : 0;
    if (!code_bit(e, d, &m->zero, v != 0)) { *r = 0; return 0; }
    int neg = code_bit(e, d, &m->sign, v < 0);
    uint64_t mag = v < 0 ? 0 - (uint64_t)v : (uint64_t)v;
    int n = e ? bitlen(mag) - 1 : 0, node = 1;
    for (int k = 5; k >= 0; k--) node = 2 * node + code_bit(e, d, &m->tree[node], (n >> k) & 1);
    n = node - 64;
    uint64_t w = 1;
    if (n >= 1) {
        int b1 = code_bit(e, d, &m->mant[n][0], (int)((mag >> (n - 1)) & 1));
        w = (w << 1) | (uint64_t)b1;
        if (n >= 2) {
            w = (w << 1) | (uint64_t)code_bit(e, d, &m->mant[n][1 + b1], (int)((mag >> (n - 2)) & 1));
            w = (w << (n - 2)) | code_direct(e, d, mag, n - 2);
        }
    }
    *r = neg ? (int64_t)(0 - w) : (int64_t)w;
    return n + 1;
}

/* ------------------------------------------------------------------ fixed point */
#define LIM62 ((int64_t)1 << 62)
static inline int64_t clamp62(__int128 v) { return v > LIM62 ? LIM62 : (v < -LIM62 ? -LIM62 : (int64_t)v); }
static inline int64_t abs64(int64_t v) { return v < 0 ? -v : v; }

/* The float32 of ordinal s in Q32 fixed point, truncated toward zero; inf and NaN at +-2^62. */
static inline int64_t ord_fix(int32_t s) {
    uint32_t u = s >= 0 ? (uint32_t)s : ((uint32_t)(-(s + 1)) | 0x80000000u);
    int E = (int)((u >> 23) & 255);
    int64_t m = (int64_t)(u & 0x7FFFFF) | ((int64_t)1 << 23), mag;
    if (E == 255) mag = LIM62;
    else if (E == 0) mag = 0;
    else if (E - 118 > 38) mag = LIM62;
    else if (E >= 118) mag = m << (E - 118);
    else mag = 118 - E >= 24 ? 0 : m >> (118 - E);
    return s < 0 ? -mag : mag;
}
/* The ordinal of the float32 nearest below |v| / 2^32 (sign kept); |v| <= 2^62. */
static inline int32_t fix_ord(int64_t v) {
    uint64_t mag = (uint64_t)abs64(v);
    if (!mag) return 0;
    int bl = bitlen(mag);
    uint64_t m = bl >= 24 ? mag >> (bl - 24) : mag << (24 - bl);
    uint32_t u = ((uint32_t)(bl + 94) << 23) | (uint32_t)(m & 0x7FFFFF);
    return v < 0 ? -(int32_t)u - 1 : (int32_t)u;
}
static inline int64_t ratio(int64_t a, __int128 b, __int128 den) { /* a * b / den, truncated */
    return den ? clamp62((a * b) / den) : a;
}

/* ------------------------------------------------------------------ xyz */
#define NCTX 33
static inline int32_t bits_ord(uint32_t u) { return u >> 31 ? -(int32_t)(u & 0x7FFFFFFFu) - 1 : (int32_t)u; }
static inline uint32_t ord_bits(int32_t s) { return s >= 0 ? (uint32_t)s : ((uint32_t)(-(s + 1)) | 0x80000000u); }

/* One coordinate: ordinal *o predicted by the ordinal p under model m; returns the residual's bit
 * length (at most NCTX - 1). */
static inline int code_coord(Enc *e, Dec *d, Model *m, int32_t *o, int32_t p) {
    int64_t r = e ? (int32_t)((uint32_t)*o - (uint32_t)p) : 0;
    int bl = code_res(e, d, m, &r);
    if (!e) *o = (int32_t)((uint32_t)p + (uint32_t)r);
    return bl > NCTX - 1 ? NCTX - 1 : bl; /* only a hostile stream decodes a residual past 32 bits */
}
static inline int finite_bits(uint32_t u) { return ((u >> 23) & 255) != 255; }

/* xyz: N x 3 float32 bits, read when encoding, written when decoding. */
static int64_t xyz(Enc *e, Dec *d, int64_t n, uint32_t *xyz, int64_t K, int64_t C, int64_t S) {
    Model *M = (Model *)malloc(3 * NCTX * sizeof(Model));
    if (!M) return -2;
    init_models(M, 3 * NCTX);
    Model *m1 = M, *m2 = M + NCTX, *mz = M + 2 * NCTX;
    int c1 = 0;
    for (int64_t i = 0; i < n; i++) {
        if (d && d->pos > d->len) { free(M); return -1; } /* past the end: a valid stream ends exactly there */
        uint32_t *q = xyz + 3 * i;
        int64_t j = i >= K ? i - K : i - 1; /* the reference point */
        const uint32_t *ref = j >= 0 ? xyz + 3 * j : NULL;
        int32_t o[3] = {0, 0, 0};
        if (e) for (int k = 0; k < 3; k++) o[k] = bits_ord(q[k]);
        int b1;
        if (ref && !(finite_bits(ref[0]) && finite_bits(ref[1]) && finite_bits(ref[2]))) {
            /* after a point with a NaN or an infinity: its ordinals as they are */
            b1 = code_coord(e, d, &m1[c1], &o[0], bits_ord(ref[0]));
            code_coord(e, d, &m2[b1], &o[1], bits_ord(ref[1]));
            code_coord(e, d, &mz[b1], &o[2], bits_ord(ref[2]));
        } else {
            int64_t A = ref ? ord_fix(bits_ord(ref[0])) : 0, B = ref ? ord_fix(bits_ord(ref[1])) : 0;
            int64_t Z = ref ? ord_fix(bits_ord(ref[2])) : 0;
            int64_t RA = clamp62(((__int128)C * A - (__int128)S * B) >> 30);
            int64_t RB = clamp62(((__int128)S * A + (__int128)C * B) >> 30);
            int dom = abs64(A) >= abs64(B);
            int32_t *f = dom ? &o[0] : &o[1], *g = dom ? &o[1] : &o[0];
            int64_t Rf = dom ? RA : RB, Rg = dom ? RB : RA;
            b1 = code_coord(e, d, &m1[c1], f, fix_ord(Rf));
            int64_t Vf = ord_fix(*f);
            code_coord(e, d, &m2[b1], g, fix_ord(ratio(Rg, Vf, Rf)));
            int64_t Vg = ord_fix(*g);
            __int128 L1 = (__int128)abs64(Vf) + abs64(Vg), L1r = (__int128)abs64(RA) + abs64(RB);
            code_coord(e, d, &mz[b1], &o[2], fix_ord(ratio(Z, L1, L1r)));
        }
        if (!e) for (int k = 0; k < 3; k++) q[k] = ord_bits(o[k]);
        c1 = b1;
    }
    free(M);
    return 0;
}

/* ------------------------------------------------------------------ integer columns */
static int64_t ints(Enc *e, Dec *d, int64_t n, int64_t *s, int w, int pred) {
    Model *M = (Model *)malloc(65 * sizeof(Model));
    if (!M) return -2;
    init_models(M, 65);
    uint64_t mask = w >= 64 ? ~(uint64_t)0 : (((uint64_t)1 << w) - 1), p1 = 0, p2 = 0;
    int sh = 64 - w, ctx = 0;
    for (int64_t i = 0; i < n; i++) {
        if (d && d->pos > d->len) { free(M); return -1; }
        uint64_t p = pred == 0 ? 0 : (pred == 1 ? p1 : 2 * p1 - p2);
        int64_t r = 0;
        if (e) r = (int64_t)((((uint64_t)s[i] - p) & mask) << sh) >> sh;
        ctx = code_res(e, d, &M[ctx], &r);
        if (!e) s[i] = (int64_t)((((p + (uint64_t)r) & mask) << sh)) >> sh;
        p2 = p1; p1 = (uint64_t)s[i];
    }
    free(M);
    return 0;
}

/* ------------------------------------------------------------------ entry points */
/* Encoders return the number of bytes written, -3 when cap is too small, -2 out of memory;
 * decoders the number of bytes consumed, -1 when they read past the end, -2 out of memory. */
static int64_t finish(Enc *e, int64_t rc) {
    if (rc) return rc;
    for (int k = 0; k < 5; k++) shift_low(e);
    return e->over ? -3 : e->pos;
}
static void dec_init(Dec *d, const uint8_t *in, int64_t len) {
    d->code = 0; d->range = 0xFFFFFFFFu; d->in = in; d->pos = 0; d->len = len;
    for (int k = 0; k < 5; k++) d->code = (d->code << 8) | get_byte(d);
}

int64_t rll_xyz_encode(int64_t n, uint32_t *bits, int64_t K, int64_t C, int64_t S, uint8_t *out, int64_t cap) {
    Enc e = {0, 0xFFFFFFFFu, 0, 1, out, 0, cap, 0};
    return finish(&e, xyz(&e, NULL, n, bits, K, C, S));
}
int64_t rll_xyz_decode(int64_t n, uint32_t *bits, int64_t K, int64_t C, int64_t S, const uint8_t *in, int64_t len) {
    Dec d;
    dec_init(&d, in, len);
    int64_t rc = xyz(NULL, &d, n, bits, K, C, S);
    return rc ? rc : d.pos;
}
int64_t rll_ints_encode(int64_t n, int64_t *s, int64_t w, int64_t pred, uint8_t *out, int64_t cap) {
    Enc e = {0, 0xFFFFFFFFu, 0, 1, out, 0, cap, 0};
    return finish(&e, ints(&e, NULL, n, s, (int)w, (int)pred));
}
int64_t rll_ints_decode(int64_t n, int64_t *s, int64_t w, int64_t pred, const uint8_t *in, int64_t len) {
    Dec d;
    dec_init(&d, in, len);
    int64_t rc = ints(NULL, &d, n, s, (int)w, (int)pred);
    return rc ? rc : d.pos;
}

/* A Python extension module only so that setuptools builds and installs it; ctypes calls the functions above. */
static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_lossless", "lossless point coding core (ctypes)", -1, NULL};
PyMODINIT_FUNC PyInit__lossless(void) { return PyModule_Create(&moddef); }
