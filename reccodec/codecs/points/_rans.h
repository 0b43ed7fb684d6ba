/* Levels 1-4 of the points core: static per-frame tables and four interleaved rANS states.
 * Included by _core.c (it uses lg, imin, nearest, dc_ctx and the limits defined there);
 * levels_rans.py is the pure-Python reference and writes the same bytes.
 *
 * The traversal and predictions of level 5 give, per value, a context and an unsigned integer u
 * (the zigzag of a signed residual, or the column step). u is sent as a token: u itself below 16,
 * else 16 + 2 (n - 4) + the bit under the leading one (n = floor(log2 u)), followed by the n - 1
 * lower bits raw in chunks of at most 12 bits (most significant first). Tokens use the frame's
 * table of their context, raw chunks a uniform distribution; element k of the stream (tokens and
 * chunks in coding order) uses state k mod 4.
 *
 * Stream: per context, a byte nsym (0: unused) and nsym frequencies as 1- or 2-byte varints
 * (sum 4096); the four 32-bit states, little-endian; the rANS bytes. The decoder requires every
 * state to end at 2^23 and every byte to be used. */
#define RS_BITS 12
#define RS_M (1u << RS_BITS)
#define RS_L (1u << 23)
#define RS_NS 4
#define RS_ALPH 78

/* per level: first context of dc, R, X, Y, intensity base, intensity lifting, other intensity; total */
static const int rs_off[5][8] = {{0}, {0, 2, 5, 7, 9, 10, 11, 12}, {0, 5, 17, 23, 29, 31, 40, 42},
                                 {0, 5, 57, 69, 81, 85, 109, 111}, {0, 5, 105, 129, 153, 161, 221, 223}};
#define RS_NCTX_MAX 223

static inline uint64_t rs_zz(int64_t e) { return e >= 0 ? (uint64_t)e << 1 : (((uint64_t)(-(e + 1))) << 1) | 1; }
static inline int64_t rs_unzz(uint64_t u) { return (u & 1) ? -(int64_t)(u >> 1) - 1 : (int64_t)(u >> 1); }
static inline int rs_tok(uint64_t u) {
    if (u < 16) return (int)u;
    int n = 63 - __builtin_clzll(u);
    return 16 + 2 * (n - 4) + (int)((u >> (n - 1)) & 1);
}

typedef struct {
    /* encoder: the values to code */
    uint8_t *ctx; uint64_t *u; int64_t n; int over;
    /* decoder */
    const uint8_t *in; int64_t pos, len; int bad;
    uint32_t x[RS_NS]; int64_t k;
    uint16_t (*freq)[RS_ALPH], (*cum)[RS_ALPH];
    uint8_t (*sym)[RS_M];
} RS;

static inline uint8_t rs_byte(RS *r) { if (r->pos < r->len) return r->in[r->pos++]; r->bad = 1; return 0; }

static inline uint32_t rs_dec_raw(RS *r, int b) { /* b in 1..12 */
    uint32_t *x = &r->x[r->k++ & (RS_NS - 1)];
    uint32_t slot = *x & (RS_M - 1), sh = RS_BITS - b;
    *x = (*x >> RS_BITS << sh) + (slot & ((1u << sh) - 1));
    while (*x < RS_L) *x = (*x << 8) | rs_byte(r);
    return slot >> sh;
}

/* encoding appends (ctx, *u); decoding writes u of context ctx to *u */
static inline void rs_code(RS *r, int ctx, uint64_t *u) {
    if (r->ctx) { r->over |= *u >> 35 != 0; r->ctx[r->n] = (uint8_t)ctx; r->u[r->n++] = *u; return; }
    uint32_t *x = &r->x[r->k++ & (RS_NS - 1)];
    uint32_t slot = *x & (RS_M - 1);
    int s = r->sym[ctx][slot];
    *x = (uint32_t)r->freq[ctx][s] * (*x >> RS_BITS) + slot - r->cum[ctx][s];
    while (*x < RS_L) *x = (*x << 8) | rs_byte(r);
    if (s < 16) { *u = (uint64_t)s; return; }
    int nb = (s - 16) / 2 + 3;
    uint64_t v = (uint64_t)(2 | ((s - 16) & 1));
    while (nb > 0) { int b = nb < 12 ? nb : 12; v = (v << b) | rs_dec_raw(r, b); nb -= b; }
    *u = v;
}

static inline int rs_value(RS *r, int ctx, int64_t *v, int64_t pred, int64_t lo, int64_t hi, int64_t *e) {
    uint64_t u;
    if (r->ctx) { *e = *v - pred; u = rs_zz(*e); rs_code(r, ctx, &u); return 0; }
    rs_code(r, ctx, &u);
    *e = rs_unzz(u);
    *v = pred + *e;
    return *v >= lo && *v < hi ? 0 : -1;
}

/* contexts, relative to the stream's first */
static inline int rs_r_ctx(int lv, int hasB, int64_t B, int64_t Bp, int reset, int64_t dc, int64_t dtyp, int64_t peR) {
    int dcb = reset ? 2 : (dc > dtyp), q = imin(lg(peR), 3);
    if (lv == 1) return reset ? 2 : (lg(peR) >= 2);
    if (lv == 2) return dcb * 4 + q;
    if (!hasB) return q;
    int act = imin(lg(B - Bp), 3);
    if (lv == 3) return 4 + (act * 3 + dcb) * 4 + q;
    return 4 + ((act * 3 + dcb) * 2 + (B >= 1024)) * 4 + q;
}
static inline int rs_o_ctx(int lv, int64_t eR, int reset, int64_t prev) {
    if (lv == 1) return reset;
    if (lv == 2) return imin(lg(eR), 2) + 3 * reset;
    if (lv == 3) return (imin(lg(eR), 1) + 2 * reset) * 3 + imin(lg(prev), 2);
    return (imin(lg(eR), 3) + 4 * reset) * 3 + imin(lg(prev), 2);
}
static inline int rs_kb_ctx(int lv, int g, int64_t pd) {
    if (lv == 1) return 0;
    if (lv == 2) return imin(lg(pd), 1);
    if (lv == 3) return (g >> 2) * 2 + imin(lg(pd), 1);
    return g;
}
static inline int rs_kl_ctx(int lv, int hl, int g, int64_t ka, int64_t kb, int64_t pk) {
    if (lv == 1) return 0;
    if (lv == 2) return hl * 3 + imin(lg(ka - kb), 2);
    if (lv == 3) return (hl * 4 + imin(lg(ka - kb), 3)) * 2 + ((g & 3) != 0);
    int pb = lg(pk) - 3;
    return (hl * 5 + imin(lg(ka - kb), 4)) * 4 + (pb < 0 ? 0 : (pb > 3 ? 3 : pb));
}

/* The traversal of run() (level 5) with these contexts. */
static int64_t rs_run(RS *r, int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int64_t *c,
                      int64_t *R, int64_t *X, int64_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *gcls) {
    const int *o = rs_off[lv];
    int64_t start = 0, pstart = -1, pend = -1;
    for (int64_t a = 0; a < L; a++) {
        int64_t n = counts[a], end = start + n, j = pstart;
        int hasref = pstart >= 0;
        int64_t pdc = dtyp, Bp = 0, peR = 0, peX = 0;
        for (int64_t i = start; i < end; i++) {
            int t = (int)(i - start);
            int64_t dc, eR, eX, eY;
            uint64_t u = t ? (uint64_t)(c[i] - c[i - 1]) : (uint64_t)c[i];
            rs_code(r, o[0] + (lv == 1 ? t != 0 : dc_ctx(t, pdc, dtyp, treset)), &u);
            if (!r->ctx) {
                if (u >= (uint64_t)LIM31) return -1;
                c[i] = t ? c[i - 1] + (int64_t)u : (int64_t)u;
                if (c[i] >= LIM31) return -1;
            }
            dc = (int64_t)u;
            int reset = t == 0 || dc > treset;
            int64_t jr = hasref ? nearest(c, pend, &j, c[i]) : -1;
            int64_t B = hasref ? R[jr] : 0;
            if (t == 0) Bp = B;
            int64_t pred = reset ? B : R[i - 1];
            if (rs_value(r, o[1] + rs_r_ctx(lv, hasref, B, Bp, reset, dc, dtyp, peR), &R[i], pred, 0, LIM31, &eR)) return -1;
            int64_t px = reset ? 0 : X[i - 1], py = reset ? 0 : Y[i - 1];
            if (rs_value(r, o[2] + rs_o_ctx(lv, eR, reset, peX), &X[i], px, 1 - LIM31, LIM31, &eX)) return -1;
            if (rs_value(r, o[3] + rs_o_ctx(lv, eR, reset, eX), &Y[i], py, 1 - LIM31, LIM31, &eY)) return -1;
            if (gcls) gcls[i] = (uint8_t)(imin(lg(eR), 3) + 4 * reset);
            pdc = t ? dc : dtyp; Bp = B; peR = eR; peX = eX;
        }
        if (n) { pstart = start; pend = end; }
        start = end;
    }
    if (K) {
        start = 0;
        for (int64_t a = 0; a < L; a++) {
            int64_t n = counts[a], prev = 0, pd = 0, e;
            for (int64_t t = 0; t < n; t += 8) {
                int64_t i = start + t;
                if (rs_value(r, o[4] + rs_kb_ctx(lv, gcls[i], pd), &K[i], prev, 0, LIM33, &e)) return -1;
                prev = K[i]; pd = e;
            }
            for (int h = 4, hl = 0; h >= 1; h >>= 1, hl++) {
                for (int64_t t = h; t < n; t += 2 * h) {
                    int64_t i = start + t, ka = K[i - h], kb = t + h < n ? K[i + h] : ka, pk = (ka + kb) >> 1;
                    if (rs_value(r, o[5] + rs_kl_ctx(lv, hl, gcls[i], ka, kb, pk), &K[i], pk, 0, LIM33, &e)) return -1;
                }
            }
            start += n;
        }
    }
    if (Krest) {
        int64_t prev = 0, pd = 0, e;
        for (int64_t i = 0; i < nrest; i++) {
            if (rs_value(r, o[6] + (lv == 1 ? 0 : imin(lg(pd), 1)), &Krest[i], prev, 0, LIM33, &e)) return -1;
            prev = Krest[i]; pd = e;
        }
    }
    return 0;
}

/* Frequencies summing to 4096 for the counts h[0..ns) (total > 0): floor(h * 4096 / total), at
 * least 1 where h > 0; the difference to 4096 goes to, or comes one at a time from, the largest
 * (first of equals). */
static void rs_normalize(const uint32_t *h, int ns, uint32_t *f) {
    uint64_t tot = 0;
    for (int s = 0; s < ns; s++) tot += h[s];
    int64_t sum = 0;
    for (int s = 0; s < ns; s++) {
        f[s] = h[s] ? (uint32_t)((uint64_t)h[s] * RS_M / tot) : 0;
        if (h[s] && !f[s]) f[s] = 1;
        sum += f[s];
    }
    while (sum != RS_M) {
        int b = 0;
        for (int s = 1; s < ns; s++) if (f[s] > f[b]) b = s;
        if (sum < RS_M) { f[b] += (uint32_t)(RS_M - sum); sum = RS_M; }
        else { f[b]--; sum--; }
    }
}

/* An encoding symbol: x -> (x / freq) * 4096 + x % freq + start with the quotient from a
 * reciprocal multiply (exact, as ryg_rans does). */
typedef struct { uint32_t xmax, rcp, bias; uint16_t cmpl, shift; } RSym;
static void rs_sym(RSym *s, uint32_t start, uint32_t freq) {
    s->xmax = ((RS_L >> RS_BITS) << 8) * freq;
    s->cmpl = (uint16_t)(RS_M - freq);
    if (freq < 2) { s->rcp = ~0u; s->shift = 0; s->bias = start + RS_M - 1; return; }
    uint32_t sh = 0;
    while (freq > (1u << sh)) sh++;
    s->rcp = (uint32_t)(((1ull << (sh + 31)) + freq - 1) / freq);
    s->shift = (uint16_t)(sh - 1);
    s->bias = start;
}
static inline void rs_put(uint32_t *x, uint8_t **p, const RSym *s) {
    uint32_t v = *x;
    while (v >= s->xmax) { *--*p = (uint8_t)v; v >>= 8; }
    uint32_t q = (uint32_t)(((uint64_t)v * s->rcp) >> 32) >> s->shift;
    *x = v + s->bias + q * s->cmpl;
}
static inline void rs_put_raw(uint32_t *x, uint8_t **p, uint32_t val, int b) { /* b bits, 1..12 */
    uint32_t v = *x, sh = RS_BITS - b, xmax = ((RS_L >> RS_BITS) << 8) << sh;
    while (v >= xmax) { *--*p = (uint8_t)v; v >>= 8; }
    *x = ((v >> sh) << RS_BITS) + (v & ((1u << sh) - 1)) + (val << sh);
}

/* Returns bytes written, -3 when cap is too small, -2 out of memory, -5 for values out of range. */
static int64_t rs_encode(int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int64_t *c, int64_t *R,
                         int64_t *X, int64_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *out, int64_t cap) {
    int64_t nr = 0;
    for (int64_t a = 0; a < L; a++) nr += counts[a];
    int64_t nv = 4 * nr + (K ? nr : 0) + (Krest ? nrest : 0);
    RS r = {0};
    r.ctx = (uint8_t *)malloc((size_t)(nv + 1));
    r.u = (uint64_t *)malloc((size_t)(nv + 1) * sizeof(uint64_t));
    uint8_t *gcls = K ? (uint8_t *)malloc((size_t)(nr + 1)) : NULL;
    uint8_t *tok = (uint8_t *)malloc((size_t)(nv + 1));
    int nctx = rs_off[lv][7];
    uint32_t (*hist)[RS_ALPH] = calloc((size_t)nctx, sizeof *hist), (*fr)[RS_ALPH] = calloc((size_t)nctx, sizeof *fr);
    RSym (*es)[RS_ALPH] = calloc((size_t)nctx, sizeof *es);
    uint8_t *buf = NULL;
    int64_t rc = -2;
    if (!r.ctx || !r.u || (K && !gcls) || !tok || !hist || !fr || !es) goto done;
    rs_run(&r, lv, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, gcls);
    if (r.over) { rc = -5; goto done; } /* a value the format cannot hold: columns must not decrease */
    int64_t nel = 0;
    for (int64_t v = 0; v < r.n; v++) {
        int t = rs_tok(r.u[v]);
        tok[v] = (uint8_t)t;
        hist[r.ctx[v]][t]++;
        nel += 1 + (t < 16 ? 0 : ((t - 16) / 2 + 3 + 11) / 12);
    }
    int64_t pos = 0;
    for (int x = 0; x < nctx; x++) {
        int ns = 0;
        for (int s = 0; s < RS_ALPH; s++) if (hist[x][s]) ns = s + 1;
        if (pos + 1 + 2 * ns > cap) { rc = -3; goto done; }
        out[pos++] = (uint8_t)ns;
        if (!ns) continue;
        rs_normalize(hist[x], ns, fr[x]);
        uint32_t acc = 0;
        for (int s = 0; s < ns; s++) {
            uint32_t f = fr[x][s];
            if (f) rs_sym(&es[x][s], acc, f);
            acc += f;
            if (f < 128) out[pos++] = (uint8_t)f;
            else { out[pos++] = (uint8_t)(128 | (f & 127)); out[pos++] = (uint8_t)(f >> 7); }
        }
    }
    int64_t bcap = 2 * nel + 64;
    buf = (uint8_t *)malloc((size_t)bcap);
    if (!buf) goto done;
    uint8_t *p = buf + bcap;
    uint32_t x[RS_NS];
    for (int s = 0; s < RS_NS; s++) x[s] = RS_L;
    int64_t k = nel;
    for (int64_t v = r.n - 1; v >= 0; v--) {
        int t = tok[v];
        if (t >= 16) { /* chunks, last first */
            int nb = (t - 16) / 2 + 3, nch = (nb + 11) / 12, last = nb - 12 * (nch - 1);
            uint64_t w = r.u[v];
            for (int ch = nch - 1; ch >= 0; ch--) {
                int b = ch == nch - 1 ? last : 12, sh = ch == nch - 1 ? 0 : last + 12 * (nch - 2 - ch);
                uint32_t val = (uint32_t)((w >> sh) & ((1u << b) - 1));
                k--;
                rs_put_raw(&x[k & (RS_NS - 1)], &p, val, b);
            }
        }
        k--;
        rs_put(&x[k & (RS_NS - 1)], &p, &es[r.ctx[v]][t]);
    }
    for (int s = RS_NS - 1; s >= 0; s--) {
        *--p = (uint8_t)(x[s] >> 24); *--p = (uint8_t)(x[s] >> 16); *--p = (uint8_t)(x[s] >> 8); *--p = (uint8_t)x[s];
    }
    int64_t nb = buf + bcap - p;
    if (pos + nb > cap) { rc = -3; goto done; }
    memcpy(out + pos, p, (size_t)nb);
    rc = pos + nb;
done:
    free(r.ctx); free(r.u); free(gcls); free(tok); free(hist); free(fr); free(es); free(buf);
    return rc;
}

/* Returns bytes consumed, -1 for a malformed stream, -2 out of memory. */
static int64_t rs_decode(int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int64_t *c, int64_t *R,
                         int64_t *X, int64_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, const uint8_t *in, int64_t len) {
    int64_t nr = 0;
    for (int64_t a = 0; a < L; a++) nr += counts[a];
    int nctx = rs_off[lv][7];
    RS r = {0};
    r.in = in; r.len = len;
    r.freq = calloc((size_t)nctx, sizeof *r.freq);
    r.cum = calloc((size_t)nctx, sizeof *r.cum);
    r.sym = calloc((size_t)nctx, sizeof *r.sym);
    uint8_t *gcls = K ? (uint8_t *)malloc((size_t)(nr + 1)) : NULL;
    int64_t rc = -2;
    if (!r.freq || !r.cum || !r.sym || (K && !gcls)) goto done;
    rc = -1;
    for (int x = 0; x < nctx; x++) {
        int ns = rs_byte(&r);
        if (ns > RS_ALPH) goto done;
        uint32_t acc = 0;
        for (int s = 0; s < ns; s++) {
            uint32_t f = rs_byte(&r);
            if (f >= 128) f = (f & 127) | ((uint32_t)rs_byte(&r) << 7);
            if (f > RS_M - acc) goto done;
            r.freq[x][s] = (uint16_t)f; r.cum[x][s] = (uint16_t)acc;
            memset(r.sym[x] + acc, s, f);
            acc += f;
        }
        if (ns && acc != RS_M) goto done;
    }
    for (int s = 0; s < RS_NS; s++) {
        uint32_t v = rs_byte(&r);
        v |= (uint32_t)rs_byte(&r) << 8; v |= (uint32_t)rs_byte(&r) << 16; v |= (uint32_t)rs_byte(&r) << 24;
        if (v < RS_L || v >= (RS_L << 8)) goto done;
        r.x[s] = v;
    }
    if (r.bad) goto done;
    /* a context without a table is unused in a valid stream: give it one that decodes zeros and
     * leaves the states where the end check rejects them */
    for (int x = 0; x < nctx; x++) {
        int used = 0;
        for (int s = 0; s < RS_ALPH; s++) used |= r.freq[x][s] != 0;
        if (!used) { r.freq[x][0] = 1; memset(r.sym[x], 0, RS_M); }
    }
    if (rs_run(&r, lv, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, gcls)) goto done;
    if (r.bad) goto done;
    for (int s = 0; s < RS_NS; s++) if (r.x[s] != RS_L) goto done;
    rc = r.pos;
done:
    free(r.freq); free(r.cum); free(r.sym); free(gcls);
    return rc;
}
