/* Levels 6-9 of the points core: level 5's geometry and range coder, and intensity coded with
 * several context models per binary decision mixed in the logistic domain (levels 6, 7, 8, 9: the
 * first 3, 4, 6, 10 models below). Included by _core.c (it uses the range coder, lg, imin and
 * nearest defined there); levels_cm.py is the pure-Python reference.
 *
 * Intensity keeps level 5's lifting order and predictions (per ring: every 8th point from the
 * previous one, then levels h = 4, 2, 1 from the mean of the two neighbours). The residual is
 * binarised as zero flag, sign, unary exponent n, three modelled mantissa bits (a tree) and the
 * other n - 3 bits raw. Each decision's probability mixes the models' estimates: stretch (ln odds,
 * 12-bit table), a weighted sum with weights chosen by the decision kind, the lifting level and
 * the neighbours' spread, squash; the weights learn online and every model slot adapts at a rate
 * 1/(visits + 1.5) down to 1/31.5. Every step is integer arithmetic. Model contexts come from the
 * decoded geometry and intensity: the neighbours' intensities and their spread, the residuals of
 * the points coded before in the same pass and of the neighbours, this point's range R and the
 * range steps to its neighbours (edges), the point of the ring coded before at the nearest column
 * (intensity, range step), the laser (ring), and the geometry class of level 5. */
#define CM_MB 3 /* modelled mantissa bits */
#define CM_NEXP 16 /* exponent nodes; larger exponents share the last */
#define CM_NMANT 12 /* exponents with modelled mantissa bits */
#define CM_TREE ((1 << CM_MB) - 1)
#define CM_NODES (2 + CM_NEXP + CM_NMANT * CM_TREE)
#define CM_NM 10
#define CM_NSETS (10 * 4 * 4)

/* probability of a 1 in 1/65536 (held as p ^ 32768, so that a slot starts zeroed), visits */
typedef struct { uint16_t px; uint8_t n; } CmSlot;
#define CM_PX 32768u

static uint16_t cm_rt[256]; /* the adaptation rate after n visits: 131072 / (2n + 3) */
static int16_t cm_stretch_t[4096], cm_squash_t[4095]; /* filled once when the library loads (squash of d at d + 2047) */
static int cm_squash(int d) { /* 12-bit probability of ln odds d / 256 */
    static const int t[33] = {1, 2, 3, 6, 10, 16, 27, 45, 73, 120, 194, 310, 488, 747, 1101, 1546, 2047,
                              2549, 2994, 3348, 3607, 3785, 3901, 3975, 4022, 4050, 4068, 4079, 4085, 4089, 4092, 4093, 4094};
    if (d > 2047) return 4095;
    if (d < -2047) return 1;
    int w = d & 127, k = (d >> 7) + 16;
    return (t[k] * (128 - w) + t[k + 1] * w + 64) >> 7;
}
__attribute__((constructor)) static void cm_init(void) {
    int pi = 0;
    for (int x = -2047; x <= 2047; x++) {
        int v = cm_squash(x);
        for (int i = pi; i <= v; i++) cm_stretch_t[i] = (int16_t)x;
        pi = v + 1;
    }
    for (int i = pi; i < 4096; i++) cm_stretch_t[i] = 2047;
    for (int x = -2047; x <= 2047; x++) cm_squash_t[x + 2047] = (int16_t)cm_squash(x);
    for (int n = 0; n < 256; n++) cm_rt[n] = (uint16_t)(131072 / (2 * n + 3));
}
static inline int64_t cm_asr(int64_t v, int s) { return v >= 0 ? v >> s : -((-v - 1) >> s) - 1; } /* floor(v / 2^s) */

/* per level: number of models, mixer learning rate, visit limit of the models */
static const int cm_nm[10] = {0, 0, 0, 0, 0, 0, 3, 4, 6, 10};
#define CM_LR 8
#define CM_LIMIT 30
#define CM_SH 16

typedef struct {
    int nm;
    CmSlot *slot[CM_NM]; int nctx[CM_NM];
    int32_t w[CM_NSETS][CM_NM];
    int ctx[CM_NM], hl, ws; /* contexts of the value being coded, its mixer weight set */
    CmSlot *row[CM_NM]; /* each model's slots of its context */
} Cm;

#define CM_INLINE static inline __attribute__((always_inline))
static int cm_alloc(Cm *m, int lv) {
    static const int nctx[CM_NM] = {6 * 8 * 4 * 4, 4 * 24 * 4, 4 * 24 * 24, 4 * 9 * 24, 4 * 9 * 13 * 3, 4 * 24 * 24,
                                    128 * 4 * 3, 4 * 8 * 6 * 3, 4 * 9 * 2 * 2 * 16, 128 * 24};
    memset(m, 0, sizeof *m);
    m->nm = cm_nm[lv];
    for (int i = 0; i < m->nm; i++) {
        m->nctx[i] = nctx[i];
        m->slot[i] = (CmSlot *)calloc((size_t)nctx[i] * CM_NODES, sizeof(CmSlot)); /* p = 32768, no visits */
        if (!m->slot[i]) return -1;
    }
    for (int s = 0; s < CM_NSETS; s++) for (int i = 0; i < CM_NM; i++) m->w[s][i] = 65536 / m->nm;
    return 0;
}
static void cm_free(Cm *m) { for (int i = 0; i < CM_NM; i++) free(m->slot[i]); }

/* One binary decision at node (kind: 0 zero, 1 sign, 2.. exponent, 9 mantissa) with nm models (a
 * constant in each copy); encoding (e set) codes bit, decoding (d set) returns it. */
CM_INLINE int cm_bit(Cm *m, const int nm, Enc *e, Dec *d, int node, int kind, int bit) {
    CmSlot *s[CM_NM];
    int st[CM_NM];
    int32_t *w = m->w[kind * 16 + m->ws];
    int64_t dot = 0;
    for (int i = 0; i < nm; i++) {
        s[i] = m->row[i] + node;
        st[i] = cm_stretch_t[(s[i]->px ^ CM_PX) >> 4];
        dot += (int64_t)w[i] * st[i];
    }
    int64_t dd = cm_asr(dot, 16);
    int p1 = cm_squash_t[(dd > 2047 ? 2047 : (dd < -2047 ? -2047 : dd)) + 2047];
    uint32_t p0 = (uint32_t)(4096 - p1) << 4;
    if (e) {
        uint32_t bound = (e->range >> 16) * p0;
        if (!bit) e->range = bound; else { e->low += bound; e->range -= bound; }
        while (e->range < TOP) { e->range <<= 8; shift_low(e); }
    } else {
        uint32_t bound = (d->range >> 16) * p0;
        if (d->code < bound) { d->range = bound; bit = 0; }
        else { d->code -= bound; d->range -= bound; bit = 1; }
        while (d->range < TOP) { d->range <<= 8; d->code = (d->code << 8) | get_byte(d); }
    }
    int64_t err = (int64_t)((bit << 12) - p1) * CM_LR;
    for (int i = 0; i < nm; i++) {
        int64_t nw = w[i] + cm_asr(st[i] * err, CM_SH);
        w[i] = (int32_t)(nw > (1 << 22) ? (1 << 22) : (nw < -(1 << 22) ? -(1 << 22) : nw));
        CmSlot *q = s[i];
        uint32_t p = q->px ^ CM_PX, n = q->n, r = cm_rt[n];
        uint32_t up = p + (((65535u - p) * r) >> 16), dn = p - ((p * r) >> 16);
        q->px = (uint16_t)((bit ? up : dn) ^ CM_PX);
        q->n = (uint8_t)(n + (n < CM_LIMIT));
    }
    return bit;
}

/* the signed residual e (encoding) or the decoded one; 0, or -1 for a malformed stream */
CM_INLINE int cm_sint(Cm *m, const int nm, Enc *enc, Dec *dec, int64_t *ev) {
    int64_t e = enc ? *ev : 0;
    if (!cm_bit(m, nm, enc, dec, 0, 0, e != 0)) { *ev = 0; return 0; }
    int neg = cm_bit(m, nm, enc, dec, 1, 1, e < 0);
    uint64_t w = enc ? (uint64_t)i64abs(e) : 0; /* |e| >= 1 is w, leading one at n */
    int n = enc ? 63 - __builtin_clzll(w) : 0;
    if (enc) {
        for (int k = 0; k < n; k++) cm_bit(m, nm, enc, dec, 2 + imin(k, CM_NEXP - 1), 2 + imin(k, 6), 1);
        cm_bit(m, nm, enc, dec, 2 + imin(n, CM_NEXP - 1), 2 + imin(n, 6), 0);
    } else {
        while (cm_bit(m, nm, enc, dec, 2 + imin(n, CM_NEXP - 1), 2 + imin(n, 6), 0)) if (++n >= NEXP) return -1;
    }
    uint64_t v = 1;
    int mb = n <= CM_NMANT ? imin(n, CM_MB) : 0, base = 2 + CM_NEXP + (n - 1) * CM_TREE;
    for (int k = 0; k < mb; k++) {
        int b = enc ? (int)((w >> (n - 1 - k)) & 1) : 0;
        b = cm_bit(m, nm, enc, dec, base + (int)v - 1, 9, b);
        v = (v << 1) | (uint64_t)b;
    }
    if (n > mb) {
        if (enc) edirect(enc, w, n - mb);
        else v = (v << (n - mb)) | ddirect(dec, n - mb);
    }
    if (!enc) *ev = neg ? -(int64_t)v : (int64_t)v;
    return 0;
}

static inline int cm_clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }
static inline int cm_kq(int64_t k) { /* fine intensity bucket, 0..23 */
    if (k < 64) return k < 0 ? 0 : (int)(k >> 2);
    return imin(16 + lg(k) - 6, 23);
}

/* Intensity of ring points (levels 6-9), after the geometry, in level 5's order. */
CM_INLINE int64_t intensity_cm_of(const int nm, int is_enc, Enc *enc0, Dec *dec0, int lv, int64_t L, const int64_t *counts,
                                  int64_t *K, const uint8_t *g, const int64_t *R, const int64_t *c) {
    Cm m;
    Enc el; Dec dl; /* the coder in registers */
    if (is_enc) el = *enc0; else dl = *dec0;
    Enc *enc = is_enc ? &el : NULL;
    Dec *dec = is_enc ? NULL : &dl;
    int64_t nr = 0;
    for (int64_t a = 0; a < L; a++) nr += counts[a];
    uint8_t *elg = (uint8_t *)calloc((size_t)(nr + 1), 1); /* lg of each point's residual */
    if (!elg || cm_alloc(&m, lv)) { free(elg); cm_free(&m); return -2; }
    int64_t start = 0, pstart = -1, pend = -1, rc = 0;
    for (int64_t a = 0; a < L && !rc; a++) {
        int64_t n = counts[a], prev = 0;
        int ring = (int)(a < 127 ? a : 127);
        for (int hl = 3; hl >= 0 && !rc; hl--) { /* 3: every 8th point, then h = 4, 2, 1 */
            int h = hl == 3 ? 8 : 1 << hl, step = hl == 3 ? 8 : 2 * h, t0 = hl == 3 ? 0 : h;
            int64_t j = pstart, pe = 0; /* pe: the residual of the pass's previous point */
            for (int64_t t = t0; t < n; t += step) {
                int64_t i = start + t, ka, kb, pk, dA, dB;
                if (hl == 3) { ka = kb = pk = prev; dA = dB = t ? i64abs(R[i] - R[i - 8]) : 0; }
                else {
                    ka = K[i - h]; kb = t + h < n ? K[i + h] : ka; pk = (ka + kb) >> 1;
                    dA = i64abs(R[i] - R[i - h]); dB = t + h < n ? i64abs(R[i] - R[i + h]) : dA;
                }
                int64_t up = pk, dup = 1 << 20;
                if (pstart >= 0) { int64_t jr = nearest(c, pend, &j, c[i]); up = K[jr]; dup = i64abs(R[i] - R[jr]); }
                int64_t dn = dA < dB ? dA : dB, du = up - pk;
                int edge = dA * 4 < dB ? 1 : (dB * 4 < dA ? 2 : 0);
                int gi = g[i], act = imin(lg(ka - kb), 5), kq = cm_kq(pk);
                int sp = pe < 0 ? 4 - imin(lg(pe), 4) : 4 + imin(lg(pe), 4);
                m.hl = hl;
                m.ws = hl * 4 + imin(act, 3);
                int na = hl == 3 ? (t ? elg[i - 8] : 0) : elg[i - h], nb = hl == 3 ? na : (t + h < n ? elg[i + h] : na);
                m.ctx[0] = ((act * 8 + imin(lg(pk), 7)) * 4 + hl) * 4 + (gi >> 2) * 2 + ((gi & 3) != 0);
                m.ctx[1] = (hl * 24 + kq) * 4 + imin(act, 3);
                m.ctx[2] = (hl * 24 + cm_kq(t >= step ? K[i - step] : pk)) * 24 + kq;
                m.ctx[3] = (hl * 9 + sp) * 24 + kq;
                m.ctx[4] = ((hl * 9 + sp) * 13 + imin(na + nb, 12)) * 3 + imin(act, 2);
                m.ctx[5] = (hl * 24 + cm_kq(ka)) * 24 + cm_kq(kb);
                m.ctx[6] = (ring * 4 + hl) * 3 + imin(act, 2);
                m.ctx[7] = ((hl * 8 + cm_clampi(lg(R[i]) - 6, 0, 7)) * 6 + imin(lg(dn), 5)) * 3 + edge;
                m.ctx[8] = (((hl * 9 + (du < 0 ? 4 - imin(lg(du), 4) : 4 + imin(lg(du), 4))) * 2 + (dup < 8)) * 2 + ((gi & 3) != 0)) * 16 + imin(cm_kq(up), 15);
                m.ctx[9] = ring * 24 + kq;
                for (int q = 0; q < nm; q++) { /* each model's slots of this value, fetched while the first is coded */
                    m.row[q] = m.slot[q] + (int64_t)m.ctx[q] * CM_NODES;
                    __builtin_prefetch(m.row[q]);
                    __builtin_prefetch(m.row[q] + 16);
                }
                int64_t e = K[i] - pk;
                if (cm_sint(&m, nm, enc, dec, &e)) { rc = -1; break; }
                if (!enc) { K[i] = pk + e; if (K[i] < 0 || K[i] >= LIM33) { rc = -1; break; } }
                if (hl == 3) prev = K[i];
                pe = e;
                elg[i] = (uint8_t)imin(lg(e), 6);
            }
        }
        if (n) { pstart = start; pend = start + n; }
        start += n;
    }
    cm_free(&m);
    free(elg);
    if (is_enc) *enc0 = el; else *dec0 = dl;
    return rc;
}

/* intensity_cm_of specialised per direction and number of models */
static int64_t intensity_cm(Enc *enc, Dec *dec, int lv, int64_t L, const int64_t *counts, int64_t *K, const uint8_t *g,
                            const int64_t *R, const int64_t *c) {
#define CM_CASE(n) if (cm_nm[lv] == n) return enc ? intensity_cm_of(n, 1, enc, NULL, lv, L, counts, K, g, R, c) \
                                            : intensity_cm_of(n, 0, NULL, dec, lv, L, counts, K, g, R, c)
    CM_CASE(3); CM_CASE(4); CM_CASE(6); CM_CASE(10);
#undef CM_CASE
    return -1;
}
