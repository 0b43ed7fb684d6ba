/* Levels 1-4 of the points core: static per-frame tables and four interleaved rANS states.
 * Included by _core.c (it uses lg, imin, nearest, dc_ctx and the limits defined there);
 * levels_rans.py is the pure-Python reference and writes the same bytes.
 *
 * The traversal and predictions of level 5 give, per value, a context and an unsigned integer u
 * (the zigzag of a signed residual, or the column step). u is sent as a token: u itself below 16,
 * else 16 + 2 (n - 4) + the bit under the leading one (n = floor(log2 u)); the token is coded with
 * its context's table by rANS state (value index mod 4), and the n - 1 lower bits go raw to a bit
 * stream (least significant bit first, packed from each byte's low bit).
 *
 * Stream: the tables, coded with level 5's range coder and integers (model 0: per context nsym,
 * 0 when unused; model 1: b - 7, the table's precision b in 7..12; model 2 + min(s, 21): the
 * frequency of symbol s, the nsym of them summing to 2^b and used as f * 2^(12 - b)); the length of the
 * rANS part (LEB128); the rANS part: the four 32-bit states, little-endian, then the renormalisation
 * bytes; the raw bits, zero-padded to a byte. The decoder requires every state to end at 2^23 and
 * every byte to be used. */
#define RS_BITS 12
#define RS_M (1u << RS_BITS)
#define RS_L (1u << 23)
#define RS_NS 4
#define RS_ALPH 78
#define RS_TM 24 /* adaptive models of the tables */

/* per level: first context of dc, R, X, Y, intensity base, intensity lifting, other intensity; total */
static const int rs_off[5][8] = {{0}, {0, 2, 5, 7, 9, 10, 11, 12}, {0, 5, 17, 23, 29, 31, 40, 42},
                                 {0, 5, 57, 69, 81, 85, 109, 111}, {0, 5, 105, 129, 153, 161, 221, 223}};
#define RS_NCTX_MAX 223

static inline uint64_t rs_zz(int64_t e) { return e >= 0 ? (uint64_t)e << 1 : (((uint64_t)(-(e + 1))) << 1) | 1; }
static inline int64_t rs_unzz(uint64_t u) { return (u & 1) ? -(int64_t)(u >> 1) - 1 : (int64_t)(u >> 1); }

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
static inline uint64_t rs_load64(const uint8_t *p) { uint64_t v; memcpy(&v, p, 8); return v; }
static inline void rs_store64(uint8_t *p, uint64_t v) { memcpy(p, &v, 8); }
#else
static inline uint64_t rs_load64(const uint8_t *p) {
    uint64_t v = 0;
    for (int k = 7; k >= 0; k--) v = (v << 8) | p[k];
    return v;
}
static inline void rs_store64(uint8_t *p, uint64_t v) { for (int k = 0; k < 8; k++) p[k] = (uint8_t)(v >> (8 * k)); }
#endif

typedef struct {
    /* encoder: per value its symbol (context * RS_ALPH + token), the token counts, the raw bits */
    uint16_t *sym; int64_t n; int over;
    uint32_t *hist;
    uint8_t *bits; int64_t bpos; uint64_t acc; int nacc; /* bits: 8 bytes to spare past the last */
    /* decoder: the rANS part in[pos, end) (pos runs on past end on a corrupt stream, zero bytes),
     * the raw bits from bit bp of rin[0, rlen) (zero bits past the end), x0 the state of the next value */
    const uint8_t *in; int64_t pos, end;
    const uint8_t *rin; uint64_t bp; int64_t rlen;
    uint32_t x0, x1, x2, x3;
    const uint32_t *const *tab; /* per context and slot: frequency | (slot - start) << 13 | symbol << 25 */
} RS;

static inline void rs_put_bits(RS *r, uint64_t v, int nb) { /* nb <= 34, r->nacc < 8 */
    r->acc |= v << r->nacc;
    r->nacc += nb;
    rs_store64(r->bits + r->bpos, r->acc);
    int k = r->nacc >> 3;
    r->bpos += k;
    r->acc >>= 8 * k;
    r->nacc &= 7;
}
static inline uint64_t rs_get_bits(RS *r, int nb) { /* nb <= 33 */
    uint64_t at = r->bp >> 3, w;
    if (__builtin_expect(at + 8 <= (uint64_t)r->rlen, 1)) w = rs_load64(r->rin + at);
    else {
        w = 0;
        for (int k = 0; k < 8; k++) if (at + k < (uint64_t)r->rlen) w |= (uint64_t)r->rin[at + k] << (8 * k);
    }
    w >>= r->bp & 7;
    r->bp += (uint64_t)nb;
    return w & ((1ull << nb) - 1);
}

/* encoding records the symbol and writes the raw bits; decoding writes u of context ctx to *u */
#define RS_INLINE static inline __attribute__((always_inline))
RS_INLINE void rs_code(RS *r, int enc, int ctx, uint64_t *u, int bl) { /* bl: without branches */
    if (enc) {
        uint64_t v = *u;
        int t = (int)v;
        if (v >= 16) {
            int n = 63 - __builtin_clzll(v);
            t = 16 + 2 * (n - 4) + (int)((v >> (n - 1)) & 1);
            if (__builtin_expect(n > 34, 0)) { r->over = 1; t = 0; }
            else rs_put_bits(r, v & ((1ull << (n - 1)) - 1), n - 1);
        }
        int sy = ctx * RS_ALPH + t;
        r->sym[r->n++] = (uint16_t)sy;
        r->hist[sy]++;
        return;
    }
    uint32_t x = r->x0;
    uint32_t te = r->tab[ctx][x & (RS_M - 1)];
    int s = (int)(te >> 25);
    x = (te & 0x1FFF) * (x >> RS_BITS) + ((te >> 13) & 0xFFF); /* >= 2^11: at most two bytes to read */
    if (__builtin_expect(r->pos + 2 <= r->end, 1)) {
        if (bl) {
            int n = (x < RS_L) + (x < (RS_L >> 8));
            uint64_t w = ((uint64_t)x << 16) | (uint32_t)r->in[r->pos] << 8 | r->in[r->pos + 1];
            x = (uint32_t)(w >> (16 - 8 * n));
            r->pos += n;
        } else if (x < RS_L) { x = (x << 8) | r->in[r->pos++]; if (x < RS_L) x = (x << 8) | r->in[r->pos++]; }
    } else {
        while (x < RS_L) { x = (x << 8) | (r->pos < r->end ? r->in[r->pos] : 0); r->pos++; }
    }
    /* this state codes again four values on, mostly under the same context: fetch its entry early */
    __builtin_prefetch(&r->tab[ctx][x & (RS_M - 1)]);
    r->x0 = r->x1; r->x1 = r->x2; r->x2 = r->x3; r->x3 = x;
    if (bl) { /* u = s below 16, else (2 + m) << nb | nb raw bits, with masks */
        uint32_t big = -(uint32_t)(s >= 16);
        int nb = (int)((uint32_t)(((s - 16) >> 1) + 3) & big);
        uint64_t v = ((uint64_t)(2 | (s & 1)) << nb) | rs_get_bits(r, nb);
        *u = (uint64_t)s ^ ((v ^ (uint64_t)s) & (uint64_t)(int64_t)(int32_t)big);
        return;
    }
    int big = s >= 16, nb = big ? ((s - 16) >> 1) + 3 : 0;
    uint64_t raw = rs_get_bits(r, nb);
    *u = big ? ((uint64_t)(2 | (s & 1)) << nb) | raw : (uint64_t)s;
}

RS_INLINE int rs_value(RS *r, int enc, int ctx, int64_t *v, int64_t pred, int64_t lo, int64_t hi, int64_t *e, int bl) {
    uint64_t u;
    if (enc) { *e = *v - pred; u = rs_zz(*e); rs_code(r, 1, ctx, &u, bl); return 0; }
    rs_code(r, 0, ctx, &u, bl);
    *e = rs_unzz(u);
    *v = pred + *e;
    return *v >= lo && *v < hi ? 0 : -1;
}

RS_INLINE int rs_value32(RS *r, int enc, int ctx, int32_t *v, int64_t pred, int64_t lo, int64_t hi, int64_t *e, int bl) {
    uint64_t u;
    if (enc) { *e = *v - pred; u = rs_zz(*e); rs_code(r, 1, ctx, &u, bl); return 0; }
    rs_code(r, 0, ctx, &u, bl);
    *e = rs_unzz(u);
    int64_t w = pred + *e;
    if (w < lo || w >= hi) return -1;
    *v = (int32_t)w;
    return 0;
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
RS_INLINE int64_t rs_run_of(RS *r, int enc, int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c,
                      int32_t *R, int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *gcls) {
    const int *o = rs_off[lv];
    int64_t start = 0, pstart = -1, pend = -1;
    for (int64_t a = 0; a < L; a++) {
        int64_t n = counts[a], end = start + n, j = pstart;
        int hasref = pstart >= 0;
        int64_t pdc = dtyp, Bp = 0, peR = 0, peX = 0;
        for (int64_t i = start; i < end; i++) {
            int t = (int)(i - start);
            int64_t dc, eR, eX, eY;
            uint64_t u = t ? (uint64_t)((int64_t)c[i] - c[i - 1]) : (uint64_t)(int64_t)c[i];
            rs_code(r, enc, o[0] + (lv == 1 ? t != 0 : dc_ctx(t, pdc, dtyp, treset)), &u, 0);
            if (!enc) {
                if (u >= (uint64_t)LIM31) return -1;
                int64_t cv = t ? c[i - 1] + (int64_t)u : (int64_t)u;
                if (cv >= LIM31) return -1;
                c[i] = (int32_t)cv;
            }
            dc = (int64_t)u;
            int reset = t == 0 || dc > treset;
            /* levels 1-2 need the reference only at a reset (the walk gives the same point either way) */
            int64_t B = hasref && (lv >= 3 || reset) ? R[nearest32(c, pend, &j, c[i])] : 0;
            if (t == 0) Bp = B;
            int64_t pred = reset ? B : R[i - 1];
            if (rs_value32(r, enc, o[1] + rs_r_ctx(lv, hasref, B, Bp, reset, dc, dtyp, peR), &R[i], pred, 0, LIM31, &eR, 0)) return -1;
            int64_t px = reset ? 0 : X[i - 1], py = reset ? 0 : Y[i - 1];
            if (rs_value32(r, enc, o[2] + rs_o_ctx(lv, eR, reset, peX), &X[i], px, 1 - LIM31, LIM31, &eX, 0)) return -1;
            if (rs_value32(r, enc, o[3] + rs_o_ctx(lv, eR, reset, eX), &Y[i], py, 1 - LIM31, LIM31, &eY, 0)) return -1;
            if (lv >= 3 && gcls) gcls[i] = (uint8_t)(imin(lg(eR), 3) + 4 * reset);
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
                if (rs_value(r, enc, o[4] + rs_kb_ctx(lv, lv >= 3 ? gcls[i] : 0, pd), &K[i], prev, 0, LIM33, &e, 1)) return -1;
                prev = K[i]; pd = e;
            }
            for (int h = 4, hl = 0; h >= 1; h >>= 1, hl++) {
                for (int64_t t = h; t < n; t += 2 * h) {
                    int64_t i = start + t, ka = K[i - h], kb = t + h < n ? K[i + h] : ka, pk = (ka + kb) >> 1;
                    if (rs_value(r, enc, o[5] + rs_kl_ctx(lv, hl, lv >= 3 ? gcls[i] : 0, ka, kb, pk), &K[i], pk, 0, LIM33, &e, 1)) return -1;
                }
            }
            start += n;
        }
    }
    if (Krest) {
        int64_t prev = 0, pd = 0, e;
        for (int64_t i = 0; i < nrest; i++) {
            if (rs_value(r, enc, o[6] + (lv == 1 ? 0 : imin(lg(pd), 1)), &Krest[i], prev, 0, LIM33, &e, 1)) return -1;
            prev = Krest[i]; pd = e;
        }
    }
    return 0;
}

/* rs_run_of specialised per direction and level, on a local copy of the coder (kept in registers) */
#define RS_CASE(e, l) if (enc == e && lv == l) { RS s = *r; int64_t rc = rs_run_of(&s, e, l, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, gcls); *r = s; return rc; }
static int64_t rs_run(RS *r, int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c,
                      int32_t *R, int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *gcls) {
    int enc = r->sym != NULL;
    RS_CASE(1, 1); RS_CASE(1, 2); RS_CASE(1, 3); RS_CASE(1, 4);
    RS_CASE(0, 1); RS_CASE(0, 2); RS_CASE(0, 3); RS_CASE(0, 4);
    return -1;
}
#undef RS_CASE

/* Frequencies summing to m = 2^b for the counts h[0..ns) (total > 0, ns <= 128 <= m): floor(h m /
 * total), at least 1 where h > 0; the difference to m goes to, or comes one at a time from, the
 * largest (first of equals). */
static void rs_normalize(const uint32_t *h, int ns, uint32_t m, uint32_t *f) {
    uint64_t tot = 0;
    for (int s = 0; s < ns; s++) tot += h[s];
    int64_t sum = 0;
    for (int s = 0; s < ns; s++) {
        f[s] = h[s] ? (uint32_t)((uint64_t)h[s] * m / tot) : 0;
        if (h[s] && !f[s]) f[s] = 1;
        sum += f[s];
    }
    while (sum != (int64_t)m) {
        int b = 0;
        for (int s = 1; s < ns; s++) if (f[s] > f[b]) b = s;
        if (sum < (int64_t)m) { f[b] += (uint32_t)((int64_t)m - sum); sum = m; }
        else { f[b]--; sum--; }
    }
}
static inline int rs_precision(uint64_t total) { /* b = bit length of total, within 7..12 */
    int b = 64 - __builtin_clzll(total);
    return b < 7 ? 7 : (b > 12 ? 12 : b);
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
#define RS_PUT(x, p, sy) do { uint32_t v_ = (x); const RSym *s_ = (sy); /* at most two bytes out, two bytes of room */ \
    int n_ = (v_ >= s_->xmax) + ((v_ >> 8) >= s_->xmax); \
    (p)[-1] = (uint8_t)v_; (p)[-2] = (uint8_t)(v_ >> 8); (p) -= n_; v_ >>= 8 * n_; \
    (x) = v_ + s_->bias + (uint32_t)((((uint64_t)v_ * s_->rcp) >> 32) >> s_->shift) * s_->cmpl; } while (0)

/* Returns bytes written, -3 when cap is too small, -2 out of memory, -5 for values out of range. */
static int64_t rs_encode(int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c, int32_t *R,
                         int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, uint8_t *out, int64_t cap) {
    int64_t nr = 0;
    for (int64_t a = 0; a < L; a++) nr += counts[a];
    int64_t nv = 4 * nr + (K ? nr : 0) + (Krest ? nrest : 0);
    int nctx = rs_off[lv][7];
    RS r = {0};
    r.sym = (uint16_t *)malloc((size_t)(nv + 1) * sizeof *r.sym);
    r.hist = (uint32_t *)calloc((size_t)nctx * RS_ALPH, sizeof *r.hist);
    r.bits = (uint8_t *)malloc((size_t)(5 * nv + 24)); /* at most 34 bits a value, 8 bytes to spare */
    uint8_t *gcls = K ? (uint8_t *)malloc((size_t)(nr + 1)) : NULL;
    RSym *es = (RSym *)calloc((size_t)nctx * RS_ALPH, sizeof *es);
    int64_t bufcap = 2 * nv + 64;
    uint8_t *buf = (uint8_t *)malloc((size_t)bufcap);
    uint32_t f[RS_ALPH];
    int64_t rc = -2;
    if (!r.sym || !r.hist || !r.bits || (K && !gcls) || !es || !buf) goto done;
    rs_run(&r, lv, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, gcls);
    rs_put_bits(&r, 0, 7); /* flush */
    if (r.over) { rc = -5; goto done; } /* a value the format cannot hold: columns must not decrease */
    Model tm[RS_TM];
    init_models(tm, RS_TM);
    Enc te = {0, 0xFFFFFFFFu, 0, 1, out, 0, cap, 0};
    for (int x = 0; x < nctx; x++) {
        int ns = 0;
        uint64_t tot = 0;
        const uint32_t *h = r.hist + (size_t)x * RS_ALPH;
        for (int s = 0; s < RS_ALPH; s++) if (h[s]) { ns = s + 1; tot += h[s]; }
        euint(&te, &tm[0], (uint64_t)ns);
        if (!ns) continue;
        int b = rs_precision(tot);
        euint(&te, &tm[1], (uint64_t)(b - 7));
        rs_normalize(h, ns, 1u << b, f);
        uint32_t acc = 0;
        for (int s = 0; s < ns; s++) {
            euint(&te, &tm[2 + imin(s, RS_TM - 3)], f[s]);
            uint32_t f12 = f[s] << (12 - b);
            if (f12) rs_sym(&es[(size_t)x * RS_ALPH + s], acc, f12);
            acc += f12;
        }
    }
    for (int k = 0; k < 5; k++) shift_low(&te);
    if (te.over) { rc = -3; goto done; }
    int64_t pos = te.pos;
    uint8_t *p = buf + bufcap;
    uint32_t x0 = RS_L, x1 = RS_L, x2 = RS_L, x3 = RS_L;
    int64_t v = r.n;
    for (; v & 3; v--) { /* the last values, state (v - 1) mod 4 */
        const RSym *sy = &es[r.sym[v - 1]];
        switch ((v - 1) & 3) { case 0: RS_PUT(x0, p, sy); break; case 1: RS_PUT(x1, p, sy); break; default: RS_PUT(x2, p, sy); }
    }
    for (; v > 0; v -= 4) {
        RS_PUT(x3, p, &es[r.sym[v - 1]]);
        RS_PUT(x2, p, &es[r.sym[v - 2]]);
        RS_PUT(x1, p, &es[r.sym[v - 3]]);
        RS_PUT(x0, p, &es[r.sym[v - 4]]);
    }
    uint32_t xs[RS_NS] = {x0, x1, x2, x3};
    for (int s = RS_NS - 1; s >= 0; s--) {
        *--p = (uint8_t)(xs[s] >> 24); *--p = (uint8_t)(xs[s] >> 16); *--p = (uint8_t)(xs[s] >> 8); *--p = (uint8_t)xs[s];
    }
    uint64_t nb = (uint64_t)(buf + bufcap - p);
    if (pos + 10 + (int64_t)nb + r.bpos > cap) { rc = -3; goto done; }
    for (uint64_t w = nb; ; w >>= 7) { if (w < 128) { out[pos++] = (uint8_t)w; break; } out[pos++] = (uint8_t)(128 | (w & 127)); }
    memcpy(out + pos, p, (size_t)nb); pos += (int64_t)nb;
    memcpy(out + pos, r.bits, (size_t)r.bpos); pos += r.bpos;
    rc = pos;
done:
    free(r.sym); free(r.hist); free(r.bits); free(gcls); free(es); free(buf);
    return rc;
}

static inline uint8_t rs_byte(const uint8_t *in, int64_t *pos, int64_t end, int *bad) {
    if (*pos < end) return in[(*pos)++];
    *bad = 1;
    return 0;
}

/* Returns bytes consumed, -1 for a malformed stream, -2 out of memory. */
static int64_t rs_decode(int lv, int64_t L, const int64_t *counts, int64_t dtyp, int64_t treset, int32_t *c, int32_t *R,
                         int32_t *X, int32_t *Y, int64_t *K, int64_t nrest, int64_t *Krest, const uint8_t *in, int64_t len) {
    int64_t nr = 0;
    for (int64_t a = 0; a < L; a++) nr += counts[a];
    int nctx = rs_off[lv][7];
    RS r = {0};
    const uint32_t **tab = (const uint32_t **)malloc((size_t)nctx * sizeof *tab);
    uint32_t *tabs = (uint32_t *)malloc((size_t)(nctx + 1) * RS_M * sizeof *tabs), *dummy = tabs + (size_t)nctx * RS_M;
    uint8_t *gcls = K ? (uint8_t *)malloc((size_t)(nr + 1)) : NULL;
    int64_t rc = -2;
    if (!tab || !tabs || (K && !gcls)) goto done;
    for (uint32_t k = 0; k < RS_M; k++) dummy[k] = 1 | k << 13; /* an unused context decodes zeros, fails the end check */
    rc = -1;
    Model tm[RS_TM];
    init_models(tm, RS_TM);
    Dec td = {0, 0xFFFFFFFFu, in, 0, len};
    for (int k = 0; k < 5; k++) td.code = (td.code << 8) | get_byte(&td);
    for (int x = 0; x < nctx; x++) {
        uint64_t ns, b, f;
        if (duint(&td, &tm[0], &ns) || ns > RS_ALPH) goto done;
        tab[x] = dummy;
        if (!ns) continue;
        uint32_t *t = tabs + (size_t)x * RS_M;
        tab[x] = t;
        if (duint(&td, &tm[1], &b) || b > 5) goto done;
        b += 7;
        uint32_t acc = 0;
        for (int s = 0; s < (int)ns; s++) {
            if (duint(&td, &tm[2 + imin(s, RS_TM - 3)], &f) || f > (1u << b) || (f << (12 - b)) > RS_M - acc) goto done;
            f <<= 12 - b;
            for (uint32_t k = 0; k < f; k++) t[acc + k] = (uint32_t)f | k << 13 | (uint32_t)s << 25;
            acc += (uint32_t)f;
        }
        if (acc != RS_M) goto done;
    }
    if (td.pos > len) goto done;
    int64_t pos = td.pos;
    int bad = 0;
    uint64_t nb = 0;
    for (int sh = 0; ; sh += 7) {
        uint8_t b = rs_byte(in, &pos, len, &bad);
        if (sh > 56) goto done;
        nb |= (uint64_t)(b & 127) << sh;
        if (!(b & 128)) break;
    }
    if (bad || nb > (uint64_t)(len - pos) || nb < 4 * RS_NS) goto done;
    int64_t end = pos + (int64_t)nb;
    uint32_t xs[RS_NS];
    for (int s = 0; s < RS_NS; s++) {
        uint32_t v = rs_byte(in, &pos, end, &bad);
        v |= (uint32_t)rs_byte(in, &pos, end, &bad) << 8; v |= (uint32_t)rs_byte(in, &pos, end, &bad) << 16;
        v |= (uint32_t)rs_byte(in, &pos, end, &bad) << 24;
        if (v < RS_L || v >= (RS_L << 8)) goto done;
        xs[s] = v;
    }
    r.in = in; r.pos = pos; r.end = end;
    r.rin = in + end; r.rlen = len - end; r.bp = 0;
    r.x0 = xs[0]; r.x1 = xs[1]; r.x2 = xs[2]; r.x3 = xs[3];
    r.tab = tab;
    if (rs_run(&r, lv, L, counts, dtyp, treset, c, R, X, Y, K, nrest, Krest, gcls)) goto done;
    /* every rANS byte read and none past the part; every raw byte used, fewer than 8 zero padding bits */
    if (r.pos != r.end || (r.bp + 7) >> 3 != (uint64_t)r.rlen) goto done;
    if ((r.bp & 7) && (r.rin[r.rlen - 1] >> (r.bp & 7))) goto done;
    if (r.x0 != RS_L || r.x1 != RS_L || r.x2 != RS_L || r.x3 != RS_L) goto done;
    rc = len;
done:
    free(tab); free(tabs); free(gcls);
    return rc;
}
