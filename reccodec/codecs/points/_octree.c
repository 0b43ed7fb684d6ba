/* Octree geometry and attribute coding core (octree.py is the pure-Python reference giving the
 * same bytes). Called through ctypes; only integer arithmetic decides anything.
 *
 * Geometry: sorted distinct Morton keys (x bit above y bit above z bit at every level) of a
 * depth-D octree, coded breadth first. Each occupied node codes a single-child flag, then the
 * child's x, y and z bits, or else its eight child bits, with an adaptive binary range coder
 * (LZMA-style carry). Each decision's probability mixes two-rate adaptive models in the
 * logistic domain (weights learnt online). Model contexts: the six face neighbours of the node
 * at its depth, the full occupancy byte of each lower face neighbour (coded before the node in
 * Morton order), whether the children are leaves and the bits already coded; for the eight-bit
 * form also the child position, the bits already set and the occupancy of the child's three
 * lower face neighbours one level down (siblings coded before it, or children of the node's
 * lower neighbours). A node without face neighbours and two levels or more above the leaves
 * first codes a direct flag: one or two points then follow as raw bits. Every point (leaf or
 * direct) codes its duplicate count as a flag and an integer.
 *
 * Attributes: one integer per point in Morton order. Coder 1: predicted as the inverse-distance
 * mean of the three nearest of the previous KW points, the residual coded under a context of
 * the nearest distance, the neighbours' spread and the previous residual. Coder 2 (flagged by
 * bit 7 of the stream's first byte): the four nearest of the previous KW2 points, each bit of
 * the residual mixing three models (attrs2).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#define NEXP 41
#include "_rangecoder.h"
#define DMAX 1          /* most distinct points the encoder sends as a direct node (the stream allows 2) */
#define KW 32           /* attribute look-back window */
#define KLIM ((int64_t)1 << 40)
#define N_OCC (2 * 3 * 64 * 8 * 8)
#define N_KM (1 + 6 * 8 * 4)

typedef struct { Bit zero, sign, exp[NEXP + 1], mant[NEXP + 1][3]; } Model;
#define N_PART (256 * 8)
#define NIN 5            /* models mixed for an occupancy bit */
#define N_NBO (257 * 256)
#define WMAX (1 << 22)   /* mixing weights stay within +-WMAX */
/* per call, so that concurrent calls share no state: SQUASH[x + 2047] = squash(x) */
typedef struct { int16_t STRETCH[4096], SQUASH[4095]; } Mix;
typedef struct {
    Bit occ[N_OCC], part[N_PART], nbo[3][N_NBO]; /* the eight-bit form */
    Bit sfl[128], spf[2 * 64 * 8], spn[3][257 * 8]; /* the single-child flag and position bits */
    Bit dflag[12], two, dupf[2];
    Model dup;
    Mix mix;
} GModels;

static void init_bits(void *p, size_t bytes) {
    uint16_t *q = (uint16_t *)p;
    for (size_t i = 0; i < bytes / 2; i++) q[i] = HALF;
}
static inline int lg(int64_t v) {
    uint64_t u = (uint64_t)(v < 0 ? -v : v) + 1;
    return 63 - __builtin_clzll(u);
}
static inline int imin(int a, int b) { return a < b ? a : b; }
static inline int pop8(unsigned v) { /* bits set in a byte (no popcount instruction without -march) */
    static const uint8_t t[16] = {0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4};
    return t[v & 15] + t[(v >> 4) & 15];
}

/* ------------------------------------------------------------------ range coder */

/* ------------------------------------------------------------------ logistic mixing (12-bit probabilities of a 1) */
static int squash(int x) {
    static const int t[33] = {1, 2, 3, 6, 10, 16, 27, 45, 73, 120, 194, 310, 488, 747, 1101, 1546, 2047, 2549, 2994,
                              3348, 3607, 3785, 3901, 3975, 4024, 4050, 4068, 4079, 4085, 4089, 4092, 4093, 4094};
    if (x > 2047) return 4095;
    if (x < -2047) return 1;
    int w = x & 127, k = (x >> 7) + 16;
    return (t[k] * (128 - w) + t[k + 1] * w + 64) >> 7;
}
static void make_mix(Mix *t) {
    int16_t *STRETCH = t->STRETCH, *SQUASH = t->SQUASH;
    int pi = 0;
    for (int x = -2047; x <= 2047; x++) {
        int v = squash(x);
        for (int i = pi; i <= v; i++) STRETCH[i] = (int16_t)x;
        pi = v + 1;
    }
    for (int i = pi; i < 4096; i++) STRETCH[i] = 2047;
    STRETCH[0] = STRETCH[1]; /* probabilities below 1/4096 count as 1/4096 */
    for (int x = -2047; x <= 2047; x++) SQUASH[x + 2047] = (int16_t)squash(x);
}
/* one bit under NIN adaptive models mixed in the logistic domain by the weight set w */
static __attribute__((always_inline)) inline int mbit(Enc *e, Dec *d, const Mix *t, Bit **b, int32_t *w, int bit, const int nin) {
    int st[NIN];
    int64_t dot = 0;
    for (int k = 0; k < nin; k++) {
        st[k] = t->STRETCH[(65536 - prob(b[k])) >> 4]; /* prob is within [15, 65521] */
        dot += (int64_t)w[k] * st[k];
    }
    dot >>= 16;
    int p1 = t->SQUASH[(dot < -2047 ? -2047 : (dot > 2047 ? 2047 : dot)) + 2047];
    uint32_t p0 = (uint32_t)(4096 - p1) << 4;
    if (e) {
        uint32_t bound = (e->range >> 16) * p0;
        if (!bit) e->range = bound;
        else { e->low += bound; e->range -= bound; }
        while (e->range < TOP) { e->range <<= 8; shift_low(e); }
    } else {
        uint32_t bound = (d->range >> 16) * p0;
        if (d->code < bound) { d->range = bound; bit = 0; }
        else { d->code -= bound; d->range -= bound; bit = 1; }
        while (d->range < TOP) { d->range <<= 8; d->code = (d->code << 8) | get_byte(d); }
    }
    int err = (bit << 12) - p1;
    for (int k = 0; k < nin; k++) {
        int32_t v = w[k] + ((st[k] * err) >> 11);
        w[k] = v < -WMAX ? -WMAX : (v > WMAX ? WMAX : v);
        adapt(b[k], bit);
    }
    return bit;
}
/* n raw bits of v, most significant first */
static __attribute__((always_inline)) inline uint64_t cdirect(Enc *e, Dec *d, uint64_t v, int n) {
    uint64_t out = 0;
    for (int k = n - 1; k >= 0; k--) {
        int bit;
        if (e) {
            e->range >>= 1;
            bit = (int)((v >> k) & 1);
            if (bit) e->low += e->range;
            while (e->range < TOP) { e->range <<= 8; shift_low(e); }
        } else {
            d->range >>= 1;
            bit = d->code >= d->range;
            if (bit) d->code -= d->range;
            while (d->range < TOP) { d->range <<= 8; d->code = (d->code << 8) | get_byte(d); }
        }
        out = (out << 1) | (uint64_t)bit;
    }
    return out;
}
/* v < 2^41 - 1: unary exponent, two modelled mantissa bits, the rest raw; -1 when malformed */
static __attribute__((always_inline)) inline int cuint(Enc *e, Dec *d, Model *m, uint64_t *v) {
    uint64_t w = e ? *v + 1 : 0;
    int n = 0;
    if (e) {
        n = 63 - __builtin_clzll(w);
        for (int k = 0; k < n; k++) code_bit(e, d, &m->exp[k], 1);
        code_bit(e, d, &m->exp[n], 0);
    } else {
        while (code_bit(e, d, &m->exp[n], 0)) if (++n >= NEXP) return -1;
    }
    uint64_t r = 1;
    if (n >= 1) {
        int b1 = code_bit(e, d, &m->mant[n][0], (int)((w >> (n - 1)) & 1));
        r = (r << 1) | (uint64_t)b1;
        if (n >= 2) {
            r = (r << 1) | (uint64_t)code_bit(e, d, &m->mant[n][1 + b1], (int)((w >> (n - 2)) & 1));
            r = (r << (n - 2)) | cdirect(e, d, w, n - 2);
        }
    }
    *v = r - 1;
    return 0;
}
static __attribute__((always_inline)) inline int csint(Enc *e, Dec *d, Model *m, int64_t *v) {
    int nz = code_bit(e, d, &m->zero, e ? *v != 0 : 0);
    if (!nz) { *v = 0; return 0; }
    int neg = code_bit(e, d, &m->sign, e ? *v < 0 : 0);
    uint64_t u = e ? (uint64_t)(*v < 0 ? -*v : *v) - 1 : 0;
    if (cuint(e, d, m, &u)) return -1;
    *v = neg ? -(int64_t)(u + 1) : (int64_t)(u + 1);
    return 0;
}

/* ------------------------------------------------------------------ geometry */
/* One level's nodes in Morton order: the lower face neighbours (-x, -y, -z; -1 none), first
 * child's index, occupancy, fl, and the key (decoder) or the first distinct key's index
 * (encoder); a node's keys are those sharing its prefix. fl: the parent's child count (bits 0-3),
 * whether the +x, +y, +z neighbours exist (bits 4-6: the nodes whose lower neighbour it is),
 * a direct node (bit 7). */
typedef struct { uint64_t *key; int32_t *nb, *fc; uint8_t *occ, *fl; int64_t *st; int64_t cnt; } Level;
#define FL_UP 16
#define FL_DIR 128 /* in fl; code_node flags a direct node with 256 */
#define DIRECT 256

static void free_level(Level *L) {
    free(L->key); free(L->nb); free(L->fc); free(L->occ); free(L->fl); free(L->st);
    memset(L, 0, sizeof *L);
}
static int alloc_level(Level *L, int64_t cnt, int enc) {
    size_t c = (size_t)cnt + 1;
    L->nb = malloc(c * 12); L->fc = malloc(c * 4); L->occ = malloc(c); L->fl = malloc(c);
    if (enc) L->st = malloc(c * 8); else L->key = malloc(c * 8);
    L->cnt = cnt;
    return L->nb && L->fc && L->occ && L->fl && (enc ? L->st != NULL : L->key != NULL) ? 0 : -1;
}
static inline int32_t child_at(const Level *A, int32_t q, int c) {
    if (q < 0 || (A->fl[q] & FL_DIR) || !((A->occ[q] >> c) & 1)) return -1;
    return A->fc[q] + pop8(A->occ[q] & ((1u << c) - 1));
}
/* the lower face neighbours of child c of A's node i */
static inline void child_nb(const Level *A, int64_t i, int c, int32_t *bn) {
    static const int AX[3] = {4, 2, 1};
    for (int a = 0; a < 3; a++) {
        int m = AX[a];
        bn[a] = (c & m) ? child_at(A, (int32_t)i, c ^ m) : child_at(A, A->nb[3 * i + a], c | m);
    }
}
/* the upper neighbours' flags: node q has one along axis a where q is a lower neighbour */
static inline void mark_up(uint8_t *fl, const int32_t *bn) {
    for (int a = 0; a < 3; a++) if (bn[a] >= 0) fl[bn[a]] |= (uint8_t)(FL_UP << a);
}

/* duplicate count of one point: a flag after the previous point's flag, then count - 2 */
static __attribute__((always_inline)) inline int code_dup(Enc *e, Dec *d, GModels *g, int *prev, int64_t *cnt, int64_t left) {
    int f = code_bit(e, d, &g->dupf[*prev], e ? *cnt > 1 : 0);
    *prev = f;
    if (!f) { *cnt = 1; return left >= 1 ? 0 : -1; }
    uint64_t u = e ? (uint64_t)(*cnt - 2) : 0;
    if (cuint(e, d, &g->dup, &u)) return -1;
    if (!e && (int64_t)u > left - 2) return -1;
    *cnt = (int64_t)u + 2;
    return 0;
}

/* the end of the run of equal keys at U[j] (n keys) */
static inline int64_t run_end(const uint64_t *U, int64_t n, int64_t j) {
    uint64_t v = U[j];
    while (++j < n && U[j] == v) {}
    return j;
}

/* the coder's state over one geometry stream */
typedef struct {
    Enc *e; Dec *d; GModels *g;
    const uint64_t *U; int64_t nd, n, cap, nout, total; /* encoder: nd sorted keys U, repeats kept */
    uint64_t *okey; int64_t *ocnt;
    int prevdup;
    int32_t W[6 * NIN]; /* weight sets by bits set so far and whether the node has face neighbours */
    int32_t WS[2 * 4], WP[3 * 4]; /* single-child flag (by face neighbours present), position bits (by axis) */
} Geo;

/* One node of height r >= 1 (its level's occupancy so far in locc, its lower neighbours nb, its
 * fl, its key or first key index st): its occupancy (of a direct node: its points' children),
 * DIRECT added for a direct node; -1 malformed, -3 more than cap points. */
static __attribute__((always_inline)) inline int code_node(Geo *s, int r, const uint8_t *locc, const int32_t *nb,
                                                           int fl, uint64_t key, int64_t st) {
    static const int AX[3] = {4, 2, 1};
    Enc *e = s->e; Dec *d = s->d; GModels *g = s->g;
    const uint64_t *U = s->U;
    if (d && d->pos > d->len + 8) return -1;
    int shift = 3 * (r - 1), rb = r > 1;
    uint64_t pre = e ? U[st] >> (3 * r) : 0;
    int ppc = fl & 15, n6 = 0; /* the six face neighbours present: -x, +x, -y, +y, -z, +z */
    for (int a = 0; a < 3; a++) n6 |= ((nb[a] >= 0) | (((fl >> (4 + a)) & 1) << 1)) << (2 * a);
    if (r >= 2 && n6 == 0) {
        int64_t ndi = 1; /* distinct keys, up to 3 */
        if (e) for (int64_t j = st + 1; ndi < 3 && j < s->nd && (U[j] >> (3 * r)) == pre; j++) ndi += U[j] != U[j - 1];
        if (code_bit(e, d, &g->dflag[(imin(ppc, 3) - 1) * 4 + imin(r - 2, 3)], e ? ndi <= DMAX : 0)) {
            int two = code_bit(e, d, &g->two, e ? ndi == 2 : 0), vocc = 0;
            uint64_t prev = 0;
            for (int p = 0, q = 0; p <= two; p++) {
                int64_t q1 = e ? run_end(U, s->nd, st + q) : 0;
                uint64_t rel = cdirect(e, d, e ? U[st + q] : 0, 3 * r) & ((((uint64_t)1) << (3 * r)) - 1);
                if (p && rel <= prev) return -1;
                prev = rel;
                vocc |= 1 << (rel >> shift);
                int64_t c = e ? q1 - (st + q) : 0;
                q = (int)(q1 - st);
                if (code_dup(e, d, g, &s->prevdup, &c, s->n - s->total)) return -1;
                s->total += c;
                if (!e) {
                    if (s->nout >= s->cap) return -3;
                    s->okey[s->nout] = (key << (3 * r)) | rel; s->ocnt[s->nout++] = c;
                }
            }
            return vocc | DIRECT;
        }
    }
    int occ = 0, part = 0, pc = 0;
    if (e) for (int64_t j = st; j < s->nd && (U[j] >> (3 * r)) == pre; j++) occ |= 1 << ((U[j] >> shift) & 7);
    Bit *base = g->occ + (size_t)((rb * 3) * 64 + n6) * 64;
    /* the lower face neighbours' occupancy (256: no such neighbour) */
    int ox = nb[0] >= 0 ? locc[nb[0]] : 256, oy = nb[1] >= 0 ? locc[nb[1]] : 256;
    int oz = nb[2] >= 0 ? locc[nb[2]] : 256;
    /* one child: a flag, then its x, y and z bits (tn2: the bits so far under a leading 1) */
    int single = pop8(occ) == 1;
    {
        Bit *bs[4] = {g->sfl + rb * 64 + n6, g->nbo[0] + ox * 256, g->nbo[1] + oy * 256, g->nbo[2] + oz * 256};
        single = mbit(e, d, &g->mix, bs, s->WS + (n6 == 0) * 4, single, 4);
    }
    if (single) {
        int tn2 = 1;
        for (int j = 0; j < 3; j++) {
            Bit *bs[4] = {g->spf + (rb * 64 + n6) * 8 + tn2, g->spn[0] + ox * 8 + tn2, g->spn[1] + oy * 8 + tn2,
                          g->spn[2] + oz * 8 + tn2};
            int cc = e ? __builtin_ctz(occ) : 0;
            int b = mbit(e, d, &g->mix, bs, s->WP + j * 4, (cc >> (2 - j)) & 1, 4);
            tn2 = (tn2 << 1) | b;
        }
        return 1 << (tn2 & 7);
    }
    /* two children or more: the eight bits, the last ones forced where they must be set */
    for (int c = 0; c < 8; c++) {
        int l3 = 0;
        for (int a = 0; a < 3; a++) {
            int m = AX[a], lo;
            if (c & m) lo = (part >> (c ^ m)) & 1;
            else { int32_t q = nb[a]; lo = q >= 0 && ((locc[q] >> (c | m)) & 1); }
            l3 |= lo << a;
        }
        int bit = 1;
        if (pc >= 2 || 8 - c > 2 - pc) {
            int tn = (1 << c) | part; /* the bits coded so far and their count, as one index */
            Bit *bs[NIN] = {base + (size_t)imin(pc, 2) * 64 * 64 + c * 8 + l3, g->part + (tn * 8 + l3),
                            g->nbo[0] + ox * 256 + tn, g->nbo[1] + oy * 256 + tn, g->nbo[2] + oz * 256 + tn};
            bit = mbit(e, d, &g->mix, bs, s->W + (imin(pc, 2) * 2 + (n6 == 0)) * NIN, (occ >> c) & 1, NIN);
        }
        part |= bit << c;
        pc += bit;
    }
    return part;
}

/* the leaves under a node of height 1 (occupancy occ, key or first key index st) */
static inline int code_leaves(Geo *s, uint64_t key, int64_t st, int occ) {
    for (int c = 0; c < 8; c++) {
        if (!((occ >> c) & 1)) continue;
        int64_t cnt = 0;
        if (s->e) { int64_t j = run_end(s->U, s->nd, st); cnt = j - st; st = j; }
        if (code_dup(s->e, s->d, s->g, &s->prevdup, &cnt, s->n - s->total)) return -1;
        s->total += cnt;
        if (!s->e) {
            if (s->nout >= s->cap) return -3;
            s->okey[s->nout] = (key << 3) | (uint64_t)c; s->ocnt[s->nout++] = cnt;
        }
    }
    return 0;
}

/* first child indices of A's nodes; their count */
static int64_t first_children(Level *A) {
    int64_t tot = 0;
    for (int64_t i = 0; i < A->cnt; i++) {
        A->fc[i] = (int32_t)tot;
        if (!(A->fl[i] & FL_DIR)) tot += pop8(A->occ[i]);
    }
    return tot;
}

/* Encoder (e != NULL): nd sorted keys U (a key's repeats are its duplicates). Decoder: up to cap distinct
 * points into okey/ocnt, n points in all. Returns the number of points written (decoder), 0
 * (encoder), -1 malformed, -2 out of memory, -3 more than cap distinct points. Two levels are
 * held at a time; the level above the leaves keeps only its occupancy (its neighbours and keys
 * come from its parents when needed), and the leaves none. */
static __attribute__((always_inline)) inline int64_t geom(Enc *e, Dec *d, int D, const uint64_t *U, int64_t nd, int64_t n, int64_t cap, uint64_t *okey, int64_t *ocnt) {
    Geo *s = malloc(sizeof(Geo));
    GModels *g = malloc(sizeof(GModels));
    Level A, B;
    memset(&A, 0, sizeof A); memset(&B, 0, sizeof B);
    uint8_t *locc = NULL;
    int64_t rc = 0;
    if (e) cap = nd;
    if (!g || !s || alloc_level(&A, 1, e != NULL)) { rc = -2; goto done; }
    memset(s, 0, sizeof *s);
    s->e = e; s->d = d; s->g = g; s->U = U; s->nd = nd; s->n = n; s->cap = cap; s->okey = okey; s->ocnt = ocnt;
    init_bits(g, sizeof(GModels));
    make_mix(&g->mix);
    for (int k = 0; k < 6 * NIN; k++) s->W[k] = 65536 / NIN;
    for (int k = 0; k < 8; k++) s->WS[k] = 65536 / 4;
    for (int k = 0; k < 12; k++) s->WP[k] = 65536 / 4;
    if (e) A.st[0] = 0; else A.key[0] = 0;
    A.fl[0] = 1;
    for (int k = 0; k < 3; k++) A.nb[k] = -1;
    if (D == 0) { /* the root is a leaf */
        int64_t c = e ? nd : 0;
        if (code_dup(e, d, g, &s->prevdup, &c, n)) { rc = -1; goto done; }
        s->total = c;
        if (!e) { if (cap < 1) { rc = -3; goto done; } okey[0] = 0; ocnt[0] = c; s->nout = 1; }
    }
    for (int l = 0; l < D; l++) {
        int r = D - l;
        for (int64_t i = 0; i < A.cnt; i++) {
            int o = code_node(s, r, A.occ, A.nb + 3 * i, A.fl[i], e ? 0 : A.key[i], e ? A.st[i] : 0);
            if (o < 0) { rc = o; goto done; }
            A.occ[i] = (uint8_t)o;
            A.fl[i] = (uint8_t)(A.fl[i] | (o & DIRECT ? FL_DIR : 0));
        }
        int64_t tot = first_children(&A);
        if (tot > cap) { rc = e ? -1 : -3; goto done; }
        if (r == 1) { /* D == 1: the root's leaves */
            for (int64_t i = 0; i < A.cnt; i++)
                if ((rc = code_leaves(s, e ? 0 : A.key[i], e ? A.st[i] : 0, A.occ[i]))) goto done;
            break;
        }
        int shift = 3 * (r - 1);
        if (r == 2) { /* the level above the leaves, from A: its occupancy, then its leaves */
            if (!(locc = malloc(2 * (size_t)tot + 1))) { rc = -2; goto done; }
            uint8_t *lfl = locc + tot;
            memset(lfl, 0, (size_t)tot);
            for (int pass = -1; pass < 2; pass++) {
                int64_t k = 0, ntot = 0;
                for (int64_t i = 0; i < A.cnt; i++) {
                    if (A.fl[i] & FL_DIR) continue;
                    int64_t j = e ? A.st[i] : 0;
                    int occ = A.occ[i], pcnt = pop8(occ);
                    for (int c = 0; c < 8; c++) {
                        if (!((occ >> c) & 1)) continue;
                        int32_t bn[3];
                        if (pass < 0) { child_nb(&A, i, c, bn); mark_up(lfl, bn); k++; continue; }
                        uint64_t key = e ? 0 : (A.key[i] << 3) | (uint64_t)c;
                        int64_t st = j;
                        if (e) { uint64_t ck = (U[j] >> shift); while (j < nd && (U[j] >> shift) == ck) j++; }
                        if (pass == 0) {
                            child_nb(&A, i, c, bn);
                            int o = code_node(s, 1, locc, bn, pcnt | lfl[k], key, st);
                            if (o < 0) { rc = o; goto done; }
                            locc[k] = (uint8_t)o;
                            ntot += pop8(o);
                        } else if ((rc = code_leaves(s, key, st, locc[k]))) goto done;
                        k++;
                    }
                }
                if (pass == 0 && ntot > cap) { rc = e ? -1 : -3; goto done; }
            }
            break;
        }
        /* the next level: children in Morton order, with their lower neighbours, then the upper ones' flags */
        if (alloc_level(&B, tot, e != NULL)) { rc = -2; goto done; }
        for (int64_t i = 0; i < A.cnt; i++) {
            if (A.fl[i] & FL_DIR) continue;
            int64_t j = e ? A.st[i] : 0, k = A.fc[i];
            int occ = A.occ[i], pcnt = pop8(occ);
            for (int c = 0; c < 8; c++) {
                if (!((occ >> c) & 1)) continue;
                if (e) { B.st[k] = j; uint64_t ck = U[j] >> shift; while (j < nd && (U[j] >> shift) == ck) j++; }
                else B.key[k] = (A.key[i] << 3) | (uint64_t)c;
                B.fl[k] = (uint8_t)pcnt;
                child_nb(&A, i, c, B.nb + 3 * k);
                k++;
            }
        }
        for (int64_t k = 0; k < B.cnt; k++) mark_up(B.fl, B.nb + 3 * k);
        free_level(&A);
        A = B;
        memset(&B, 0, sizeof B);
    }
    if (s->total != n) rc = -1;
    else if (!e) rc = s->nout;
done:
    free_level(&A); free_level(&B); free(locc); free(g); free(s);
    return rc;
}

static void enc_init(Enc *e, uint8_t *out, int64_t cap) {
    e->low = 0; e->range = 0xFFFFFFFFu; e->cache = 0; e->csize = 1; e->out = out; e->pos = 0; e->cap = cap; e->over = 0;
}
static void dec_init(Dec *d, const uint8_t *in, int64_t len) {
    d->in = in; d->len = len; d->pos = 0; d->range = 0xFFFFFFFFu; d->code = 0;
    for (int k = 0; k < 5; k++) d->code = (d->code << 8) | get_byte(d);
}
static int64_t enc_finish(Enc *e) {
    for (int k = 0; k < 5; k++) shift_low(e);
    return e->pos > e->cap ? -3 : e->pos;
}

/* distinct points decoded (keys in okey, counts in ocnt), -1 malformed (or not every byte read),
 * -2 out of memory, -3 more than cap distinct points */
int64_t oct_geom_decode(int D, int64_t n, const uint8_t *in, int64_t len, int64_t cap, uint64_t *okey, int64_t *ocnt) {
    Dec d;
    dec_init(&d, in, len);
    int64_t rc = geom(NULL, &d, D, NULL, 0, n, cap, okey, ocnt);
    if (rc >= 0 && d.pos != len) return -1;
    return rc;
}

/* ------------------------------------------------------------------ Morton order */
static inline uint64_t spread3(uint64_t v) {
    v &= 0x1FFFFF;
    v = (v | (v << 32)) & 0x1F00000000FFFFull;
    v = (v | (v << 16)) & 0x1F0000FF0000FFull;
    v = (v | (v << 8)) & 0x100F00F00F00F00Full;
    v = (v | (v << 4)) & 0x10C30C30C30C30C3ull;
    return (v | (v << 2)) & 0x1249249249249249ull;
}
/* keys (sorted) and order (may be NULL): the Morton keys of n cells (coordinates below 2^D) in
 * stable sorted order, by an LSD radix sort of 11-bit digits. Returns 0, or -2 out of memory. */
#define RDX 11
/* coordinate i of cells stored as int32 (w 4) or int64 (w 8) */
static inline uint64_t cell(const void *xyz, int w, int64_t i) {
    return w == 4 ? (uint64_t)((const int32_t *)xyz)[i] : (uint64_t)((const int64_t *)xyz)[i];
}
static int sort_keys(int64_t n, int D, const void *xyz, int w, uint64_t *keys, int64_t *order) {
    uint64_t *k2 = malloc((size_t)(n ? n : 1) * 8);
    int64_t *o2 = order ? malloc((size_t)(n ? n : 1) * 8) : NULL, *cnt = malloc(((1 << RDX) + 1) * 8);
    if (!k2 || !cnt || (order && !o2)) { free(k2); free(o2); free(cnt); return -2; }
    for (int64_t i = 0; i < n; i++) {
        keys[i] = (spread3(cell(xyz, w, 3 * i)) << 2) | (spread3(cell(xyz, w, 3 * i + 1)) << 1) | spread3(cell(xyz, w, 3 * i + 2));
        if (order) order[i] = i;
    }
    uint64_t *ka = keys, *kb = k2;
    int64_t *oa = order, *ob = o2;
    const uint64_t mask = (1u << RDX) - 1;
    for (int sh = 0; sh < 3 * D; sh += RDX) {
        memset(cnt, 0, ((1 << RDX) + 1) * 8);
        for (int64_t i = 0; i < n; i++) cnt[((ka[i] >> sh) & mask) + 1]++;
        if (cnt[((ka[0] >> sh) & mask) + 1] == n) continue; /* one digit value: the order stands */
        for (int v = 0; v < (1 << RDX); v++) cnt[v + 1] += cnt[v];
        if (order)
            for (int64_t i = 0; i < n; i++) { int64_t t = cnt[(ka[i] >> sh) & mask]++; kb[t] = ka[i]; ob[t] = oa[i]; }
        else
            for (int64_t i = 0; i < n; i++) kb[cnt[(ka[i] >> sh) & mask]++] = ka[i];
        uint64_t *tk = ka; ka = kb; kb = tk;
        int64_t *to = oa; oa = ob; ob = to;
    }
    if (ka != keys) { memcpy(keys, ka, (size_t)n * 8); if (order) memcpy(order, oa, (size_t)n * 8); }
    free(k2); free(o2); free(cnt);
    return 0;
}
int64_t oct_morton_sort(int64_t n, int D, const void *xyz, int64_t w, uint64_t *keys, int64_t *order) {
    return n ? sort_keys(n, D, xyz, (int)w, keys, order) : 0;
}

/* The pieces of estimate_bits: the distinct cells' count and those with duplicates (stats[0],
 * stats[1]), and per level the pairs of consecutive distinct keys that first separate there
 * (hist, D values) for pairs whose highest differing bit is below 40; the others' key xors go to
 * big (stats[2] of them; octree.py bins them as before). 0, -2 out of memory, -3 more than bcap. */
int64_t oct_estimate(int64_t n, int D, const void *xyz, int64_t w, int64_t *hist, int64_t *stats, uint64_t *big,
                     int64_t bcap) {
    uint64_t *k = malloc((size_t)(n ? n : 1) * 8);
    if (!k) return -2;
    if (n && sort_keys(n, D, xyz, (int)w, k, NULL)) { free(k); return -2; }
    int64_t nd = n ? 1 : 0, dup = 0, nb = 0, rc = 0;
    for (int l = 0; l < D; l++) hist[l] = 0;
    int run = 1;
    for (int64_t i = 1; i < n; i++) {
        uint64_t x = k[i] ^ k[i - 1];
        if (!x) { run++; continue; }
        dup += run > 1; run = 1; nd++;
        int m = 63 - __builtin_clzll(x);
        if (m < 40) hist[D - 1 - m / 3]++;
        else if (nb < bcap) big[nb++] = x;
        else { rc = -3; break; }
    }
    dup += n && run > 1;
    stats[0] = nd; stats[1] = dup; stats[2] = nb;
    free(k);
    return rc;
}

/* The whole encoder: the cells' stable Morton order (into order), the geometry stream and, with
 * K, the attribute stream of coder 1 or 2, into buffers the caller frees with oct_free (res:
 * geometry pointer and length, attribute pointer and length). 0, -2 out of memory, -4 encoder
 * state, -5 more than max_distinct distinct cells. */
void oct_free(void *p) { free(p); }
static __attribute__((always_inline)) inline int64_t attrs(Enc *e, Dec *d, int64_t n, const int64_t *xyz, int64_t *K);
static __attribute__((always_inline)) inline int64_t attrs2(Enc *e, Dec *d, int64_t n, const void *xyz, int w, int64_t *K,
                                                            const int64_t *order);
int64_t oct_encode(int D, int64_t n, const void *xyz, int64_t w, const int64_t *K, int64_t coder, int64_t *order,
                   int64_t max_distinct, int64_t *res) {
    uint64_t *U = malloc((size_t)(n ? n : 1) * 8);
    int64_t rc = 0, nd = 0;
    uint8_t *gb = NULL, *kb = NULL;
    res[0] = res[1] = res[2] = res[3] = 0;
    if (!U || sort_keys(n, D, xyz, (int)w, U, order)) { rc = -2; goto fail; }
    for (int64_t i = 0; i < n; i++) nd += !i || U[i] != U[i - 1];
    if (nd > max_distinct) { rc = -5; goto fail; }
    for (int t = 0; t < 2; t++) {
        int64_t cap = 4096 + 16 * nd + (t ? 64 * nd * (D > 1 ? D : 1) : 0);
        free(gb);
        if (!(gb = malloc((size_t)cap))) { rc = -2; goto fail; }
        Enc e;
        enc_init(&e, gb, cap);
        int64_t r = geom(&e, NULL, D, U, n, n, n, NULL, NULL);
        if (r == -2) { rc = -2; goto fail; }
        if (r < 0) { rc = -4; goto fail; }
        if ((r = enc_finish(&e)) >= 0) { res[1] = r; break; }
        if (t) { rc = -4; goto fail; }
    }
    free(U); U = NULL;
    res[0] = (int64_t)(intptr_t)gb;
    if (K) {
        for (int t = 0; t < 2; t++) {
            int64_t cap = 4096 + (t ? 80 : 8) * n;
            free(kb);
            if (!(kb = malloc((size_t)cap))) { rc = -2; goto fail; }
            Enc e;
            enc_init(&e, kb, cap);
            int64_t r;
            if (coder == 2) r = attrs2(&e, NULL, n, xyz, (int)w, (int64_t *)K, order);
            else {
                int64_t *xs = malloc((size_t)(n ? n : 1) * 32), *ks = xs + 3 * n;
                if (!xs) { rc = -2; goto fail; }
                for (int64_t i = 0; i < n; i++) {
                    int64_t s = order[i];
                    for (int a = 0; a < 3; a++) xs[3 * i + a] = (int64_t)cell(xyz, (int)w, 3 * s + a);
                    ks[i] = K[s];
                }
                r = attrs(&e, NULL, n, xs, ks);
                free(xs);
            }
            if (r == -2) { rc = -2; goto fail; }
            if (r < 0) { rc = -4; goto fail; }
            if ((r = enc_finish(&e)) >= 0) { res[3] = r; break; }
            if (t) { rc = -4; goto fail; }
        }
        res[2] = (int64_t)(intptr_t)kb;
    }
    return 0;
fail:
    free(U); free(gb); free(kb);
    res[0] = res[1] = res[2] = res[3] = 0;
    return rc;
}

/* ------------------------------------------------------------------ attributes */
static __attribute__((always_inline)) inline int64_t attrs(Enc *e, Dec *d, int64_t n, const int64_t *xyz, int64_t *K) {
    Model *M = malloc(N_KM * sizeof(Model));
    if (!M) return -2;
    init_bits(M, N_KM * sizeof(Model));
    int64_t pe = 0;
    for (int64_t i = 0; i < n; i++) {
        if (d && d->pos > d->len + 8) { free(M); return -1; }
        int64_t bd[3], bk[3];
        int nb = 0;
        const int64_t *p = xyz + 3 * i;
        for (int64_t j = i - 1; j >= 0 && j >= i - KW; j--) {
            const int64_t *q = xyz + 3 * j;
            int64_t dd = llabs(p[0] - q[0]) + llabs(p[1] - q[1]) + llabs(p[2] - q[2]);
            int s = nb;
            while (s > 0 && bd[s - 1] > dd) s--;
            if (s >= 3) continue;
            for (int t = (nb < 3 ? nb : 2); t > s; t--) { bd[t] = bd[t - 1]; bk[t] = bk[t - 1]; }
            bd[s] = dd; bk[s] = K[j];
            if (nb < 3) nb++;
        }
        int64_t pred = 0;
        int ctx = 0;
        if (nb) {
            int64_t sw = 0, swk = 0, lo = bk[0], hi = bk[0];
            for (int t = 0; t < nb; t++) {
                int64_t w = 65536 / (1 + bd[t]) + 1;
                sw += w; swk += w * bk[t];
                if (bk[t] < lo) lo = bk[t];
                if (bk[t] > hi) hi = bk[t];
            }
            pred = (swk + sw / 2) / sw;
            ctx = 1 + (imin(lg(bd[0]), 5) * 8 + imin(lg(hi - lo), 7)) * 4 + imin(lg(pe), 3);
        }
        int64_t r = e ? K[i] - pred : 0;
        if (csint(e, d, &M[ctx], &r)) { free(M); return -1; }
        if (!e) {
            if (pred + r < 0 || pred + r >= KLIM) { free(M); return -1; }
            K[i] = pred + r;
        }
        pe = r;
    }
    free(M);
    return 0;
}


/* ------------------------------------------------------------------ attributes, coder 2 */
/* The up to NK2 nearest of the previous KW2 points give the prediction; the residual's bits
 * each mix NIN2 models: the nearest distance and the neighbours' spread, the prediction's level,
 * and the two nearest neighbours' offsets from the prediction. */
#define KW2 64
#define NK2 4
#define NIN2 3
#define N_NODE2 (42 + 16 * 40) /* zero, sign, 40 exponent bits, 16 mantissa nodes per exponent */
#define KM2_A 0                /* 49 models: 1 + 8 * min(lg nearest, 5) + min(lg spread, 7) */
#define KM2_C 49               /* 64: the prediction's level */
#define KM2_F 113              /* 65: the two nearest values' offsets from the prediction */
#define N_KM2 178
#define N_WS2 36 /* weight sets: 18 by bit class, without and with neighbours */
typedef struct { Bit b[N_NODE2]; } Model2;

static inline int level2(int64_t v) { /* v >= 0: v itself below 32, then four steps per octave */
    if (v < 32) return (int)v;
    int l = lg(v);
    return 32 + imin(4 * (l - 5) + (int)(((v + 1) >> (l - 2)) & 3), 31);
}
static inline int sbin(int64_t v) { return 2 * imin(lg(v), 3) + (v < 0); } /* 0..7 */
static inline int k2bit(Enc *e, Dec *d, const Mix *t, Model2 *const *m, int32_t *w, int node, int bit) {
    Bit *bs[NIN2];
    for (int k = 0; k < NIN2; k++) bs[k] = &m[k]->b[node];
    return mbit(e, d, t, bs, w, bit, NIN2);
}

/* order (encoder, may be NULL): row order[i] of xyz (int32 or int64 as w) and K is point i */
static __attribute__((always_inline)) inline int64_t attrs2(Enc *e, Dec *d, int64_t n, const void *xyz, int w, int64_t *K,
                                                            const int64_t *order) {
    Model2 *M = malloc(N_KM2 * sizeof(Model2));
    Mix *mx = malloc(sizeof(Mix));
    int32_t *X = malloc((size_t)(n ? n : 1) * 12); /* the cells (below 2^21) as three int32 rows */
    int64_t *KO = order ? malloc((size_t)(n ? n : 1) * 8) : NULL;
    int64_t rc = 0;
    if (!M || !mx || !X || (order && !KO)) { rc = -2; goto done; }
    init_bits(M, N_KM2 * sizeof(Model2));
    make_mix(mx);
    int32_t *Y = X + n, *Z = X + 2 * n;
    for (int64_t i = 0; i < n; i++) {
        int64_t s = order ? order[i] : i;
        X[i] = (int32_t)cell(xyz, w, 3 * s); Y[i] = (int32_t)cell(xyz, w, 3 * s + 1); Z[i] = (int32_t)cell(xyz, w, 3 * s + 2);
        if (KO) KO[i] = K[s];
    }
    if (KO) K = KO;
    int32_t W[N_WS2 * NIN2];
    for (int k = 0; k < N_WS2 * NIN2; k++) W[k] = 65536 / NIN2;
    for (int64_t i = 0; i < n; i++) {
        if (d && d->pos > d->len + 8) { rc = -1; goto done; }
        int64_t j0 = i > KW2 ? i - KW2 : 0;
        int w = (int)(i - j0);
        int32_t bd[NK2];
        int64_t bk[NK2];
        const int32_t px = X[i], py = Y[i], pz = Z[i];
        /* the NK2 smallest of (distance, age) as one key (distance < 3 * 2^21, age < 64): nearest
         * first, a later point before an earlier one; NK2 minimum passes over the window */
        uint32_t key[KW2], bb[NK2];
        for (int t = 0; t < w; t++) {
            int64_t j = j0 + t;
            int32_t dx = px - X[j], dy = py - Y[j], dz = pz - Z[j];
            uint32_t dd = (uint32_t)((dx < 0 ? -dx : dx) + (dy < 0 ? -dy : dy) + (dz < 0 ? -dz : dz));
            key[t] = (dd << 6) | (uint32_t)(w - 1 - t);
        }
        int nb = w < NK2 ? w : NK2;
        for (int s = 0; s < nb; s++) {
            uint32_t mn = UINT32_MAX;
            for (int t = 0; t < w; t++) mn = key[t] < mn ? key[t] : mn;
            bb[s] = mn;
            key[w - 1 - (int)(mn & 63)] = UINT32_MAX;
        }
        for (int t = 0; t < nb; t++) { bd[t] = (int32_t)(bb[t] >> 6); bk[t] = K[i - 1 - (bb[t] & 63)]; }
        int64_t pred = 0;
        int ca = 0, cc = 0, cf = 0;
        if (nb) {
            int64_t sw = 0, swk = 0, lo = bk[0], hi = bk[0];
            for (int t = 0; t < nb; t++) {
                int64_t wt = 65536 / (1 + (int64_t)bd[t]) + 1;
                sw += wt; swk += wt * bk[t];
                if (bk[t] < lo) lo = bk[t];
                if (bk[t] > hi) hi = bk[t];
            }
            pred = (swk + sw / 2) / sw;
            ca = 1 + imin(lg(bd[0]), 5) * 8 + imin(lg(hi - lo), 7);
            cc = level2(pred);
            cf = 1 + sbin(bk[0] - pred) * 8 + sbin(nb > 1 ? bk[1] - pred : 0);
        }
        Model2 *m[NIN2] = {M + KM2_A + ca, M + KM2_C + cc, M + KM2_F + cf};
        int32_t *ws = W + (nb ? 18 : 0) * NIN2;
        int64_t r = e ? K[i] - pred : 0;
        if (k2bit(e, d, mx, m, ws, 0, r != 0)) {
            int neg = k2bit(e, d, mx, m, ws + NIN2, 1, r < 0);
            uint64_t v = e ? (uint64_t)(r < 0 ? -r : r) : 0;
            int nn = e ? 63 - __builtin_clzll(v) : 0, q = 0;
            while (k2bit(e, d, mx, m, ws + (2 + imin(q, 7)) * NIN2, 2 + q, q < nn))
                if (++q >= 40) { rc = -1; goto done; }
            nn = q;
            int mb = imin(nn, 4);
            uint64_t u = 1;
            for (int t = 0; t < mb; t++)
                u = 2 * u + (uint64_t)k2bit(e, d, mx, m, ws + (10 + imin(nn, 7)) * NIN2, 42 + 16 * nn + (int)u,
                                            (int)((v >> (nn - 1 - t)) & 1));
            if (nn > mb) u = (u << (nn - mb)) | cdirect(e, d, v, nn - mb);
            r = neg ? -(int64_t)u : (int64_t)u;
        } else r = 0;
        if (!e) {
            if (pred + r < 0 || pred + r >= KLIM) { rc = -1; goto done; }
            K[i] = pred + r;
        }
    }
done:
    free(M); free(mx); free(X); free(KO);
    return rc;
}

/* The attribute stream of attribute coder 1 or 2 (coder) decoded into K (oct_encode encodes it). */
int64_t oct_k_decode(int64_t coder, int64_t n, const int64_t *xyz, int64_t *K, const uint8_t *in, int64_t len) {
    Dec d;
    dec_init(&d, in, len);
    int64_t rc = coder == 2 ? attrs2(NULL, &d, n, xyz, 8, K, NULL) : attrs(NULL, &d, n, xyz, K);
    if (rc >= 0 && d.pos != len) return -1;
    return rc;
}

/* A Python extension module only so that setuptools builds and installs it; ctypes calls the functions above. */
static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_octree", "octree geometry coding core (ctypes)", -1, NULL};
PyMODINIT_FUNC PyInit__octree(void) { return PyModule_Create(&moddef); }
