/* The points payload v2 core, see docs/FORMAT.md. Called through ctypes (core.py).
 *
 * rpt_encode / rpt_decode: adaptive context coding of ring-ordered points and intensity (level 5).
 * rpt_encode_level / rpt_decode_level: the same at a level 1..9; levels 1-4 are in _rans.h
 * (static tables, interleaved rANS), levels 6-9 add _rans_cm.h's intensity (mixed models). The
 * same algorithms live in core.py, levels_rans.py and levels_cm.py (pure Python, the reference);
 * both produce the same bytes, and only integer arithmetic decides anything.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#define NEXP 41          /* integers coded below 2^41 - 1 */
#include "_rangecoder.h"

typedef struct { Bit zero, sign, exp[NEXP + 1], mant[NEXP + 1][3]; } Model;

/* context counts (core.py mirrors these) */
#define N_DC 5
#define N_R (8 * 3 * 3 * 6 + 6)
#define N_O (8 * 4 * 3)
#define N_IB (6 * 8 * 4)
#define N_I (N_IB + 8 * 4)
#define N_IR 8

static void init_models(Model *m, int n) {
    uint16_t *p = (uint16_t *)m;
    size_t k = (size_t)n * sizeof(Model) / sizeof(uint16_t);
    for (size_t i = 0; i < k; i++) p[i] = HALF;
}

static inline int lg(int64_t v) { /* floor(log2(1 + |v|)) */
    uint64_t u = (uint64_t)(v < 0 ? -v : v) + 1;
    return 63 - __builtin_clzll(u);
}
static inline int imin(int a, int b) { return a < b ? a : b; }
static inline int64_t i64abs(int64_t v) { return v < 0 ? -v : v; }
#define CORE_INLINE static inline __attribute__((always_inline))


/* ------------------------------------------------------------------ encoder */
CORE_INLINE void ebit(Enc *e, Bit *b, int bit) {
    uint32_t bound = (e->range >> 16) * prob(b);
    if (!bit) e->range = bound;
    else { e->low += bound; e->range -= bound; }
    adapt(b, bit);
    while (e->range < TOP) { e->range <<= 8; shift_low(e); }
}
CORE_INLINE void edirect(Enc *e, uint64_t v, int n) {
    for (int k = n - 1; k >= 0; k--) {
        e->range >>= 1;
        if ((v >> k) & 1) e->low += e->range;
        while (e->range < TOP) { e->range <<= 8; shift_low(e); }
    }
}
static void euint(Enc *e, Model *m, uint64_t v) { /* v < 2^41 - 1 */
    uint64_t w = v + 1;
    int n = 63 - __builtin_clzll(w);
    for (int k = 0; k < n; k++) ebit(e, &m->exp[k], 1);
    ebit(e, &m->exp[n], 0);
    if (n >= 1) {
        int b1 = (int)((w >> (n - 1)) & 1);
        ebit(e, &m->mant[n][0], b1);
        if (n >= 2) {
            ebit(e, &m->mant[n][1 + b1], (int)((w >> (n - 2)) & 1));
            edirect(e, w, n - 2);
        }
    }
}
static void esint(Enc *e, Model *m, int64_t v) {
    ebit(e, &m->zero, v != 0);
    if (!v) return;
    ebit(e, &m->sign, v < 0);
    euint(e, m, (uint64_t)i64abs(v) - 1);
}

/* ------------------------------------------------------------------ decoder */
CORE_INLINE int dbit(Dec *d, Bit *b) {
    uint32_t bound = (d->range >> 16) * prob(b);
    int bit;
    if (d->code < bound) { d->range = bound; bit = 0; }
    else { d->code -= bound; d->range -= bound; bit = 1; }
    adapt(b, bit);
    while (d->range < TOP) { d->range <<= 8; d->code = (d->code << 8) | get_byte(d); }
    return bit;
}
CORE_INLINE uint64_t ddirect(Dec *d, int n) {
    uint64_t v = 0;
    for (int k = 0; k < n; k++) {
        d->range >>= 1;
        int bit = d->code >= d->range;
        if (bit) d->code -= d->range;
        v = (v << 1) | (uint64_t)bit;
        while (d->range < TOP) { d->range <<= 8; d->code = (d->code << 8) | get_byte(d); }
    }
    return v;
}
CORE_INLINE int duint(Dec *d, Model *m, uint64_t *out) {
    int n = 0;
    while (dbit(d, &m->exp[n])) { if (++n >= NEXP) return -1; }
    uint64_t w = 1;
    if (n >= 1) {
        int b1 = dbit(d, &m->mant[n][0]);
        w = (w << 1) | (uint64_t)b1;
        if (n >= 2) {
            w = (w << 1) | (uint64_t)dbit(d, &m->mant[n][1 + b1]);
            w = (w << (n - 2)) | ddirect(d, n - 2);
        }
    }
    *out = w - 1;
    return 0;
}
CORE_INLINE int dsint(Dec *d, Model *m, int64_t *out) {
    if (!dbit(d, &m->zero)) { *out = 0; return 0; }
    int neg = dbit(d, &m->sign);
    uint64_t u;
    if (duint(d, m, &u)) return -1;
    *out = neg ? -(int64_t)(u + 1) : (int64_t)(u + 1);
    return 0;
}

/* ------------------------------------------------------------------ shared context logic */
typedef struct { Model *dc, *r, *x, *y, *i, *ir; } Models;

static int alloc_models(Models *M) {
    size_t n = N_DC + N_R + 2 * N_O + N_I + N_IR;
    Model *all = (Model *)malloc(n * sizeof(Model));
    if (!all) return -1;
    init_models(all, (int)n);
    M->dc = all; M->r = M->dc + N_DC; M->x = M->r + N_R; M->y = M->x + N_O;
    M->i = M->y + N_O; M->ir = M->i + N_I;
    return 0;
}

static inline int dc_ctx(int t, int64_t pdc, int64_t dtyp, int64_t treset) {
    if (t == 0) return 4;
    if (pdc == dtyp) return 0;
    if (pdc < dtyp) return 1;
    return pdc <= treset ? 2 : 3;
}
static inline int r_ctx(int hasB, int64_t B, int64_t Bp, int reset, int64_t dc, int64_t dtyp, int64_t peR) {
    int q = imin(lg(peR), 5);
    if (!hasB) return 8 * 3 * 3 * 6 + q;
    int act = imin(lg(B - Bp), 7);
    int dcb = reset ? 2 : (dc > dtyp);
    int rb = (B >= 512) + (B >= 2048);
    return ((act * 3 + dcb) * 3 + rb) * 6 + q;
}
static inline int o_ctx(int64_t eR, int reset, int64_t R, int64_t prev) {
    int rb = lg(R) - 8;
    rb = rb < 0 ? 0 : (rb > 3 ? 3 : rb);
    return ((imin(lg(eR), 3) + 4 * reset) * 4 + rb) * 3 + imin(lg(prev), 2);
}
#define LIM31 ((int64_t)1 << 31) /* columns, ranges and offsets */
#define LIM33 ((int64_t)1 << 33) /* intensity integers */

/* *v = pred + e with e signed under model m: encoding reads *v, decoding writes it and requires
 * lo <= *v < hi. Returns 0, or -1 for a malformed stream. */
CORE_INLINE int code_value(Enc *enc, Dec *dec, Model *m, int64_t *v, int64_t pred, int64_t lo, int64_t hi, int64_t *e) {
    if (enc) { *e = *v - pred; esint(enc, m, *e); return 0; }
    if (dsint(dec, m, e)) return -1;
    *v = pred + *e;
    return *v >= lo && *v < hi ? 0 : -1;
}

/* *v = pred + e as code_value, for the int32 arrays (c, R, X, Y: lo and hi within 32 bits). */
CORE_INLINE int code_value32(Enc *enc, Dec *dec, Model *m, int32_t *v, int64_t pred, int64_t lo, int64_t hi, int64_t *e) {
    if (enc) { *e = *v - pred; esint(enc, m, *e); return 0; }
    if (dsint(dec, m, e)) return -1;
    int64_t w = pred + *e;
    if (w < lo || w >= hi) return -1;
    *v = (int32_t)w;
    return 0;
}
/* Reference point of ring b nearest to column cc (ties: the left one); *j walks forward. */
static inline int64_t nearest(const int64_t *c, int64_t hi, int64_t *j, int64_t cc) {
    while (*j + 1 < hi && c[*j + 1] <= cc) (*j)++;
    if (*j + 1 < hi && i64abs(c[*j + 1] - cc) < i64abs(c[*j] - cc)) return *j + 1;
    return *j;
}
static inline int64_t nearest32(const int32_t *c, int64_t hi, int64_t *j, int64_t cc) {
    while (*j + 1 < hi && c[*j + 1] <= cc) (*j)++;
    if (*j + 1 < hi && i64abs(c[*j + 1] - cc) < i64abs(c[*j] - cc)) return *j + 1;
    return *j;
}

/* Intensity of ring points, after the geometry: per ring, the points at ring-local index
 * t = 0 mod 8 as steps along the ring, then levels h = 4, 2, 1: t = h mod 2h from the mean of the
 * neighbours at t - h and t + h (t - h alone past the ring's end). */
CORE_INLINE int64_t intensity(Enc *enc, Dec *dec, Models *M, int64_t L, const int64_t *counts, int64_t *K, const uint8_t *g) {
    int64_t start = 0;
    for (int64_t a = 0; a < L; a++) {
        int64_t n = counts[a], prev = 0, pd = 0;
        for (int64_t t = 0; t < n; t += 8) {
            int64_t i = start + t, e;
            if (code_value(enc, dec, &M->i[N_IB + g[i] * 4 + imin(lg(pd), 3)], &K[i], prev, 0, LIM33, &e)) return -1;
            prev = K[i]; pd = e;
        }
        for (int h = 4; h >= 1; h >>= 1) {
            for (int64_t t = h; t < n; t += 2 * h) {
                int64_t i = start + t, ka = K[i - h], kb = t + h < n ? K[i + h] : ka, pk = (ka + kb) >> 1, e;
                Model *m = &M->i[(imin(lg(ka - kb), 5) * 8 + imin(lg(pk), 7)) * 4 + (g[i] >> 2) * 2 + ((g[i] & 3) != 0)];
                if (code_value(enc, dec, m, &K[i], pk, 0, LIM33, &e)) return -1;
            }
        }
        start += n;
    }
    return 0;
}

#include "_rans_cm.h"

/* One routine for both directions: is_enc encodes the given arrays with e, else decodes into them
 * with d (each coder copied to a local and back: the decoder's stays in registers). lv 5, or 6-9 for
 * intensity_cm. */
CORE_INLINE int64_t run_of(int lv, int is_enc, Enc *e, Dec *d, int64_t L, const int64_t *counts, int64_t dtyp,
                           int64_t treset, int32_t *c, int32_t *R, int32_t *X, int32_t *Y, int64_t *K, int64_t nrest,
                           int64_t *Krest) {
    Enc el; Dec dl;
    if (is_enc) el = *e; else dl = *d;
    Enc *enc = is_enc ? &el : NULL;
    Dec *dec = is_enc ? NULL : &dl;
    Models M;
    if (alloc_models(&M)) return -2;
    int64_t nr = 0;
    for (int64_t a = 0; a < L; a++) nr += counts[a];
    uint8_t *gcls = K ? (uint8_t *)malloc((size_t)(nr ? nr : 1)) : NULL;
    if (K && !gcls) { free(M.dc); return -2; }
    int64_t rc = 0, start = 0, pstart = -1, pend = -1;
    for (int64_t a = 0; a < L && !rc; a++) {
        int64_t n = counts[a], end = start + n, j = pstart;
        int hasref = pstart >= 0;
        int64_t pdc = dtyp, Bp = 0, peR = 0, peX = 0;
        for (int64_t i = start; i < end; i++) {
            int t = (int)(i - start);
            int64_t dc, eR, eX, eY;
            Model *md = &M.dc[dc_ctx(t, pdc, dtyp, treset)];
            if (is_enc) { dc = t ? (int64_t)c[i] - c[i - 1] : c[i]; euint(enc, md, (uint64_t)dc); }
            else {
                uint64_t u;
                if (duint(dec, md, &u)) { rc = -1; break; }
                dc = (int64_t)u;
                int64_t cv = t ? c[i - 1] + dc : dc;
                if (u >= (uint64_t)LIM31 || cv >= LIM31) { rc = -1; break; }
                c[i] = (int32_t)cv;
            }
            int reset = t == 0 || dc > treset;
            int64_t jr = hasref ? nearest32(c, pend, &j, c[i]) : -1;
            int64_t B = hasref ? R[jr] : 0;
            if (t == 0) Bp = B;
            int64_t pred = reset ? B : R[i - 1];
            if (code_value32(enc, dec, &M.r[r_ctx(hasref, B, Bp, reset, dc, dtyp, peR)], &R[i], pred, 0, LIM31, &eR)) { rc = -1; break; }
            int64_t px = reset ? 0 : X[i - 1], py = reset ? 0 : Y[i - 1];
            if (code_value32(enc, dec, &M.x[o_ctx(eR, reset, R[i], peX)], &X[i], px, 1 - LIM31, LIM31, &eX)) { rc = -1; break; }
            if (code_value32(enc, dec, &M.y[o_ctx(eR, reset, R[i], eX)], &Y[i], py, 1 - LIM31, LIM31, &eY)) { rc = -1; break; }
            if (gcls) gcls[i] = (uint8_t)(imin(lg(eR), 3) + 4 * reset);
            pdc = t ? dc : dtyp; Bp = B; peR = eR; peX = eX;
        }
        if (n) { pstart = start; pend = end; }
        start = end;
    }
    if (!rc && K && lv >= 6) {
        /* _rans_cm.h reads int64 ranges and columns */
        int64_t *R64 = (int64_t *)malloc((size_t)(nr ? nr : 1) * 2 * sizeof(int64_t)), *c64 = R64 + nr;
        if (!R64) rc = -2;
        else {
            for (int64_t i = 0; i < nr; i++) { R64[i] = R[i]; c64[i] = c[i]; }
            if (is_enc) *e = el; else *d = dl;
            rc = intensity_cm(is_enc ? e : NULL, is_enc ? NULL : d, lv, L, counts, K, gcls, R64, c64);
            if (is_enc) el = *e; else dl = *d;
            free(R64);
        }
    } else if (!rc && K) rc = intensity(enc, dec, &M, L, counts, K, gcls);
    free(gcls);
    if (!rc && Krest) {
        int64_t prev = 0, pd = 0;
        for (int64_t i = 0; i < nrest; i++) {
            int64_t d;
            if (code_value(enc, dec, &M.ir[imin(lg(pd), N_IR - 1)], &Krest[i], prev, 0, LIM33, &d)) { rc = -1; break; }
            prev = Krest[i]; pd = d;
        }
    }
    free(M.dc);
    if (is_enc) *e = el; else *d = dl;
    return rc;
}
static int64_t run(int lv, Enc *enc, Dec *dec, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset,
                   int32_t *c, int32_t *R, int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest) {
    if (enc) return run_of(lv, 1, enc, NULL, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest);
    return run_of(lv, 0, NULL, dec, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest);
}

#include "_rans.h"

static int64_t encode_ac(int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c, int32_t *R,
                         int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *out, int64_t cap) {
    Enc e = {0, 0xFFFFFFFFu, 0, 1, out, 0, cap, 0};
    int64_t rc = run(lv, &e, NULL, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest);
    if (rc) return rc;
    for (int k = 0; k < 5; k++) shift_low(&e);
    return e.over ? -3 : e.pos;
}
static int64_t decode_ac(int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c, int32_t *R,
                         int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, const uint8_t *in, int64_t len) {
    Dec d = {0, 0xFFFFFFFFu, in, 0, len};
    for (int k = 0; k < 5; k++) d.code = (d.code << 8) | get_byte(&d);
    int64_t rc = run(lv, NULL, &d, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest);
    if (rc) return rc;
    return d.pos;
}

/* Returns the number of bytes written, -3 when cap is too small, -2 out of memory. */
int64_t rpt_encode(int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c, int32_t *R,
                   int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *out, int64_t cap) {
    return encode_ac(5, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, out, cap);
}

/* Returns the number of bytes consumed, -1 for a malformed stream, -2 out of memory. */
int64_t rpt_decode(int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c, int32_t *R,
                   int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, const uint8_t *in, int64_t len) {
    return decode_ac(5, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, in, len);
}

/* rpt_encode / rpt_decode at a level 1..9 (5: the two above); -4 for a level out of range. */
int64_t rpt_encode_level(int64_t level, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c,
                         int32_t *R, int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *out,
                         int64_t cap) {
    if (level >= 1 && level <= 4) return rs_encode((int)level, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, out, cap);
    if (level >= 5 && level <= 9) return encode_ac((int)level, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, out, cap);
    return -4;
}
int64_t rpt_decode_level(int64_t level, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c,
                         int32_t *R, int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest,
                         const uint8_t *in, int64_t len) {
    if (level >= 1 && level <= 4) return rs_decode((int)level, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, in, len);
    if (level >= 5 && level <= 9) return decode_ac((int)level, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, in, len);
    return -4;
}

/* A Python extension module only so that setuptools builds and installs it; ctypes calls the functions above. */
static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_core", "points payload v2 coding core (ctypes)", -1, NULL};
PyMODINIT_FUNC PyInit__core(void) { return PyModule_Create(&moddef); }
