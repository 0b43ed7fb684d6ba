/* The points encoder's per-point path before the entropy coder (path.py has the numpy reference):
 *
 * rpt_azimuth:     atan2(y, x) of every point by the same IEEE operations as numpy's version;
 * rpt_lookup:      ring of each point from a fixed laser table (slopes against mid-laser slopes);
 * rpt_phases:      per ring, the circular mean of the azimuth on the column grid;
 * rpt_ring_points: quantize every ring point (geometry.py's Frame), keep those within their
 *                  error limit, and put them in coding order (ring rank, column, azimuth offset,
 *                  input order) with a counting sort by ring and a radix sort within a ring;
 * rpt_xyz_fast:    the decoder's points back from the integers.
 * The per-point arithmetic runs two points at a time with SSE2 where the target has it, with the
 * same results as the scalar code. Called through ctypes.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>

/* SSE2 (the x86-64 baseline) with GCC: two points a lane pair in GCC vector types; the same IEEE
 * operations as the scalar code, which the other targets run. */
#if defined(__SSE2__) && defined(__GNUC__) && !defined(__clang__)
#include <emmintrin.h>
#define P_SIMD 1
typedef double v2d __attribute__((vector_size(16)));
typedef int64_t v2i __attribute__((vector_size(16)));
#define B(s) ((v2d){(s), (s)})
static inline v2d v_ld(const double *p) { v2d v; memcpy(&v, p, 16); return v; }
static inline void v_st(double *p, v2d v) { memcpy(p, &v, 16); }
static inline void v_sti(int64_t *p, v2i v) { memcpy(p, &v, 16); }
static inline v2d v_sqrt(v2d a) { return (v2d)_mm_sqrt_pd((__m128d)a); }
static inline v2d v_abs(v2d a) { return (v2d)((v2i)a & (v2i){INT64_MAX, INT64_MAX}); }
static inline v2d v_sel(v2i m, v2d a, v2d b) { return (v2d)((m & (v2i)a) | (~m & (v2i)b)); } /* m ? a : b */
static inline int v_any(v2i m) { return (m[0] | m[1]) != 0; }
#else
#define P_SIMD 0
#endif

static inline double p_rint(double v) { /* round half to even; default rounding mode */
    const double m = 6755399441055744.0; /* 1.5 * 2^52 */
    return fabs(v) < 1e15 ? (v + m) - m : nearbyint(v);
}
static inline int64_t p_i64(double v) { return (int64_t)(v > 9.2e18 ? 9.2e18 : (v < -9.2e18 ? -9.2e18 : (v == v ? v : 0))); }

static inline void p_sincos(double d, double *sn, double *cs) { /* |d| small: series; else libm */
    double d2 = d * d;
    if (d2 < 1e-4) {
        *sn = d * (1 - d2 * (1.0 / 6) * (1 - d2 * (1.0 / 20) * (1 - d2 * (1.0 / 42))));
        *cs = 1 - d2 * 0.5 * (1 - d2 * (1.0 / 12) * (1 - d2 * (1.0 / 30)));
        return;
    }
    *sn = sin(d); *cs = cos(d);
}
#if P_SIMD
/* p_sincos' series on two lanes, stored to sn and cs; returns the lanes off the series */
static inline v2i v_sincos(v2d d, double *sn, double *cs) {
    v2d d2 = d * d;
    v_st(sn, d * (B(1.0) - d2 * B(1.0 / 6) * (B(1.0) - d2 * B(1.0 / 20) * (B(1.0) - d2 * B(1.0 / 42)))));
    v_st(cs, B(1.0) - d2 * B(0.5) * (B(1.0) - d2 * B(1.0 / 12) * (B(1.0) - d2 * B(1.0 / 30))));
    return ~(d2 < B(1e-4));
}
/* the maths library for the angles d[0..n) off the series, as p_sincos */
static void sincos_fix(int n, const double *d, double *sn, double *cs) {
    for (int i = 0; i < n; i++) {
        double v = d[i];
        if (!(v * v < 1e-4)) { sn[i] = sin(v); cs[i] = cos(v); }
    }
}
#endif
static inline double p_atan(double num, double den) {
    if (den > 0 && fabs(num) < 0.01 * den) { /* five terms: error below 1e-23 */
        double t = num / den, t2 = t * t;
        return t * (1 - t2 * (1.0 / 3 - t2 * (1.0 / 5 - t2 * (1.0 / 7 - t2 * (1.0 / 9)))));
    }
    if (den > 0 && fabs(num) < 0.08 * den) {
        double t = num / den, t2 = t * t;
        return t * (1 - t2 * (1.0 / 3 - t2 * (1.0 / 5 - t2 * (1.0 / 7 - t2 * (1.0 / 9 - t2 * (1.0 / 11 - t2 * (1.0 / 13 - t2 * (1.0 / 15))))))));
    }
    return atan2(num, den);
}

/* atan2(y, x) by reduction to |u| <= tan(pi/16) and an odd series (error below 1e-15): the same
 * IEEE operations as path.azimuth's numpy version, so both give the same bits on every machine. */
static const double AZ_T1 = 0x1.975f5e0553158p-3, AZ_T2 = 0x1.561b82ab7f990p-1; /* tan(pi/16), tan(3pi/16) */
static const double AZ_C1 = 0x1.a827999fcef32p-2, AZ_A1 = 0x1.921fb54442d18p-2, AZ_A2 = 0x1.921fb54442d18p-1;
static inline double p_azimuth(double y, double x) {
    double ax = fabs(x), ay = fabs(y);
    int swap = ay > ax;
    double num = swap ? ax : ay, den = swap ? ay : ax;
    double t = num / (den > 0 ? den : 1.0);
    int hi = t > AZ_T2, mid = t > AZ_T1;
    double ck = hi ? 1.0 : (mid ? AZ_C1 : 0.0), base = hi ? AZ_A2 : (mid ? AZ_A1 : 0.0);
    double u = (t - ck) / (1 + t * ck), u2 = u * u, s = 1.0 / 19;
    s = 1.0 / 17 - u2 * s; s = 1.0 / 15 - u2 * s; s = 1.0 / 13 - u2 * s; s = 1.0 / 11 - u2 * s;
    s = 1.0 / 9 - u2 * s; s = 1.0 / 7 - u2 * s; s = 1.0 / 5 - u2 * s; s = 1.0 / 3 - u2 * s;
    double a = base + u * (1 - u2 * s);
    a = swap ? M_PI / 2 - a : a;
    a = x < 0 ? M_PI - a : a;
    return y < 0 ? -a : a;
}

/* coordinate k of point i of an N x 3 float32 (f32) or float64 array */
#define PT(i, k) (f32 ? (double)((const float *)pv)[3 * (i) + (k)] : ((const double *)pv)[3 * (i) + (k)])

/* The loops below work on blocks of BLK points: a gather into per-coordinate arrays, then
 * branch-free arithmetic over the block that the compiler vectorizes (the same IEEE operations
 * per point as the scalar code), then the rare points off the fast path redone by the scalar code. */
#define BLK 256
#define RBLK 128 /* rpt_ring_points' blocks, with more arrays */

#if P_SIMD
/* p_azimuth of two points in two steps (short chains, for the loops over a block to overlap):
 * the reduced argument u with its base angle, then the series and the octant */
static inline void v_azimuth_u(v2d y, v2d x, v2d *u, v2d *base, v2i *swap) {
    v2d ax = v_abs(x), ay = v_abs(y);
    v2i sw = ay > ax;
    v2d num = v_sel(sw, ax, ay), den = v_sel(sw, ay, ax);
    v2d t = num / v_sel(den > B(0.0), den, B(1.0));
    v2i hi = t > B(AZ_T2), mid = t > B(AZ_T1);
    v2d ck = v_sel(hi, B(1.0), v_sel(mid, B(AZ_C1), B(0.0)));
    *base = v_sel(hi, B(AZ_A2), v_sel(mid, B(AZ_A1), B(0.0)));
    *u = (t - ck) / (B(1.0) + t * ck);
    *swap = sw;
}
static inline v2d v_azimuth_a(v2d y, v2d x, v2d u, v2d base, v2i swap) {
    v2d u2 = u * u, s = B(1.0 / 19);
    s = B(1.0 / 17) - u2 * s; s = B(1.0 / 15) - u2 * s; s = B(1.0 / 13) - u2 * s; s = B(1.0 / 11) - u2 * s;
    s = B(1.0 / 9) - u2 * s; s = B(1.0 / 7) - u2 * s; s = B(1.0 / 5) - u2 * s; s = B(1.0 / 3) - u2 * s;
    v2d a = base + u * (B(1.0) - u2 * s);
    a = v_sel(swap, B(M_PI / 2) - a, a);
    a = v_sel(x < B(0.0), B(M_PI) - a, a);
    return v_sel(y < B(0.0), -a, a);
}
#endif

/* the points of a block of an N x 3 float32 (f32) or float64 array into per-coordinate arrays */
static inline void p_gather(const void *pv, int64_t f32, int64_t i0, int nb, double *bx, double *by, double *bz) {
    if (f32) { const float *p = (const float *)pv + 3 * i0; for (int i = 0; i < nb; i++) { bx[i] = p[3 * i]; by[i] = p[3 * i + 1]; bz[i] = p[3 * i + 2]; } }
    else { const double *p = (const double *)pv + 3 * i0; for (int i = 0; i < nb; i++) { bx[i] = p[3 * i]; by[i] = p[3 * i + 1]; bz[i] = p[3 * i + 2]; } }
    if (nb & 1) { bx[nb] = bx[nb - 1]; by[nb] = by[nb - 1]; bz[nb] = bz[nb - 1]; } /* an even count of lanes */
}

void rpt_azimuth(int64_t n, const void *pv, int64_t f32, double *phi) {
    double bx[BLK], by[BLK], bz[BLK], bo[BLK];
#if P_SIMD
    double bu[BLK], bb[BLK];
    int64_t bw[BLK];
#endif
    for (int64_t i0 = 0; i0 < n; i0 += BLK) {
        int nb = n - i0 < BLK ? (int)(n - i0) : BLK;
        p_gather(pv, f32, i0, nb, bx, by, bz);
#if P_SIMD
        for (int i = 0; i < nb; i += 2) {
            v2d u, base;
            v2i sw;
            v_azimuth_u(v_ld(by + i), v_ld(bx + i), &u, &base, &sw);
            v_st(bu + i, u); v_st(bb + i, base); v_sti(bw + i, sw);
        }
        for (int i = 0; i < nb; i += 2) {
            v2i sw;
            memcpy(&sw, bw + i, 16);
            v_st(bo + i, v_azimuth_a(v_ld(by + i), v_ld(bx + i), v_ld(bu + i), v_ld(bb + i), sw));
        }
#else
        for (int i = 0; i < nb; i++) bo[i] = p_azimuth(by[i], bx[i]);
#endif
        memcpy(phi + i0, bo, (size_t)nb * sizeof(double));
    }
}

/* count of asc[0..m) <= v (asc ascending), as numpy's searchsorted(asc, v, side="right") */
static inline int64_t p_right(const double *asc, int64_t m, double v) {
    int64_t lo = 0, hi = m;
    while (lo < hi) { int64_t mid = (lo + hi) >> 1; if (asc[mid] <= v) lo = mid + 1; else hi = mid; }
    return lo;
}
/* the same count without data-dependent branches, for asc sorted without NaN (m > 0) */
static inline int64_t p_right_sorted(const double *asc, int64_t m, double v) {
    const double *b = asc;
    for (int64_t len = m; len > 1;) {
        int64_t h = len >> 1;
        b = b[h - 1] <= v ? b + h : b;
        len -= h;
    }
    return (b - asc) + (b[0] <= v);
}

/* the same with a guess h, checked first */
static inline int64_t p_right_hint(const double *asc, int64_t m, double v, int64_t h) {
    if ((h == 0 || asc[h - 1] <= v) && (h == m || !(asc[h] <= v))) return h;
    return p_right_sorted(asc, m, v);
}

/* ring[i] = the table laser of point i or -1. Lasers by rank (decreasing elevation); masc the L-1
 * slopes between neighbouring ranks, ascending (rank L-1 .. 0); orank, lo, hi per rank: the
 * offset and the accepted slope interval; lid[rank] the table index. */
void rpt_lookup(int64_t n, const void *pv, int64_t f32, double ta, double tb, int64_t L, const double *masc,
                const double *orank, const double *lo, const double *hi, const int64_t *lid, int64_t *ring) {
    int sorted = L > 1;
    for (int64_t k = 0; k + 1 < L - 1; k++) sorted &= masc[k] <= masc[k + 1];
    for (int64_t k = 0; k < L - 1; k++) sorted &= masc[k] == masc[k];
    int64_t h1 = 0, h2 = 0; /* the last counts: neighbouring points mostly share their laser */
    double bx[BLK], by[BLK], bz[BLK], br[BLK], bs[BLK], bv[BLK];
    int64_t bg[BLK];
    for (int64_t i0 = 0; i0 < n; i0 += BLK) {
        int nb = n - i0 < BLK ? (int)(n - i0) : BLK;
        p_gather(pv, f32, i0, nb, bx, by, bz);
#if P_SIMD
        for (int i = 0; i < nb; i += 2) {
            v2d x = v_ld(bx + i), y = v_ld(by + i), z = v_ld(bz + i);
            v2d rxy = v_sqrt(x * x + y * y);
            v_sti(bg + i, (rxy > B(1e-3)) & (rxy < B(1e30)) & (v_abs(z) < B(1e30)));
            v2d s = (B(ta) * x + B(tb) * y) / rxy;
            v_st(br + i, rxy); v_st(bs + i, s); v_st(bv + i, z / rxy - s);
        }
#else
        for (int i = 0; i < nb; i++) {
            double x = bx[i], y = by[i], z = bz[i];
            double rxy = sqrt(x * x + y * y);
            bg[i] = (rxy > 1e-3) && (rxy < 1e30) && (fabs(z) < 1e30);
            double s = (ta * x + tb * y) / rxy;
            br[i] = rxy; bs[i] = s; bv[i] = z / rxy - s;
        }
#endif
        int64_t *out = ring + i0;
        for (int i = 0; i < nb; i++) {
            out[i] = -1;
            if (!bg[i]) continue;
            double rxy = br[i], s = bs[i], v = bv[i];
            int64_t k = (L - 1) - (sorted ? (h1 = p_right_hint(masc, L - 1, v, h1)) : p_right(masc, L - 1, v));
            v = (bz[i] - orank[k]) / rxy - s;
            k = (L - 1) - (sorted ? (h2 = p_right_hint(masc, L - 1, v, h2)) : p_right(masc, L - 1, v));
            if (v >= lo[k] && v <= hi[k]) out[i] = lid[k];
        }
    }
}

/* Per ring (table index), the grid phase from every 4th point: the circular mean of phi / daz. */
void rpt_phases(int64_t n, const double *phi, const int64_t *ring, int64_t L, double daz, double *cs, double *sn) {
    const double w = 2 * M_PI / daz;
    memset(cs, 0, (size_t)L * sizeof(double));
    memset(sn, 0, (size_t)L * sizeof(double));
    for (int64_t i = 0; i < n; i += 4) {
        int64_t k = ring[i] < 0 ? 0 : ring[i];
        double a = phi[i] * w;
        cs[k] += cos(a); sn[k] += sin(a);
    }
}

static void radix_ring(uint64_t *key, int64_t *idx, uint64_t *tk, int64_t *ti, int64_t m, int bits) {
    /* stable LSD radix sort of (key, idx) by key, 11 bits a pass */
    for (int sh = 0; sh < bits; sh += 11) {
        int64_t cnt[2049] = {0};
        for (int64_t i = 0; i < m; i++) cnt[((key[i] >> sh) & 2047) + 1]++;
        for (int b = 0; b < 2048; b++) cnt[b + 1] += cnt[b];
        for (int64_t i = 0; i < m; i++) { int64_t d = cnt[(key[i] >> sh) & 2047]++; tk[d] = key[i]; ti[d] = idx[i]; }
        memcpy(key, tk, (size_t)m * sizeof(uint64_t));
        memcpy(idx, ti, (size_t)m * sizeof(int64_t));
    }
}

/* The constants of rpt_ring_points' quantization. */
typedef struct {
    double two_pi, tilt, isr, ist, idaz, s_r, s_t, daz, ta, tb, ncm1, e, lim64, slack_k, tol;
    int64_t out32;
} rq_consts;

/* One point's quantization (Rq, cq, Yq, Xq as rounded doubles, its error bound and rho): the
 * reference for the block loop in rpt_ring_points, which takes its fast path for most points. */
static void rq_point(const rq_consts *K, double x, double y, double z, double phi, double off, double phase,
                     double ce, double se, double ice, double *o) {
    const double s_r = K->s_r, s_t = K->s_t, daz = K->daz, ta = K->ta, tb = K->tb;
    double zz = z - off;
    double rxy2 = x * x + y * y, rxy = sqrt(rxy2), r = sqrt(rxy2 + zz * zz), irxy = 1 / rxy;
    double cphi = x * irxy, sphi = y * irxy;
    double Rq = p_rint(r * K->isr), rho = (Rq + 0.5) * s_r, irho = 1 / rho;
    double u = phi - phase + daz / 2;
    if (u < 0) u += K->two_pi;
    if (u >= K->two_pi) u -= K->two_pi;
    u -= daz / 2;
    double cq = p_rint(u * K->idaz);
    if (!(cq >= 0)) cq = 0;
    if (cq > K->ncm1) cq = K->ncm1;
    double sy = rho * ce * K->ist, du = u - cq * daz;
    double Yq = p_rint(du * sy), dphi = du - Yq * s_t * irho * ice;
    double sd, cd;
    p_sincos(ta * cphi + tb * sphi, &sd, &cd);
    double sm = se * cd + ce * sd, cm = ce * cd - se * sd;
    double dth = p_atan(zz * cm - rxy * sm, rxy * cm + zz * sm);
    double Xq = p_rint(dth * rho * K->ist);
    double eth = fabs(dth - Xq * s_t * irho) + K->tilt * fabs(dphi);
    double rh = Rq * s_r, cth = r > 1e-300 ? rxy / r : 0, mm = cth + eth;
    double err = sqrt((r - rh) * (r - rh) + r * rh * (eth * eth + cth * (mm < 1.0 ? mm : 1.0) * dphi * dphi));
    o[0] = Rq; o[1] = cq; o[2] = Yq; o[3] = Xq; o[4] = err; o[5] = rho;
}

/* Whether a quantized point (o: rq_point's) is kept: its error bound within the limit (e less
 * the float32 rounding room when out32), its integers within 31 bits and, with tol > 0, close
 * enough to its laser; iv: its column, R, X, Y. */
static int64_t rq_keep(const rq_consts *K, double x, double y, double z, const double *o, int32_t *iv) {
    const double e = K->e;
    double Rq = o[0], Yq = o[2], Xq = o[3], lim = K->lim64;
    if (K->out32) { /* 1: from the largest coordinate; 2: from the norm (the point is rotated back) */
        double a = fabs(x), b = fabs(y), cz = fabs(z), mx = (a > b ? a : b);
        mx = K->out32 == 2 ? sqrt(x * x + y * y + z * z) + e : (mx > cz ? mx : cz) + e;
        float f = (float)mx; /* its float32 spacing, 2^(exponent - 23) */
        uint32_t fb;
        memcpy(&fb, &f, 4);
        uint64_t db = (uint64_t)((fb >> 23) & 255) + 1023 - 127 - 23;
        double sp;
        db <<= 52;
        memcpy(&sp, &db, 8);
        lim = e - K->slack_k * sp;
    }
    int64_t Ri = p_i64(Rq), Xi = p_i64(Xq), Yi = p_i64(Yq);
    const int64_t L31 = (int64_t)1 << 31;
    iv[0] = (int32_t)o[1]; iv[1] = (int32_t)Ri; iv[2] = (int32_t)Xi; iv[3] = (int32_t)Yi;
    return o[4] <= lim && Ri < L31 && Xi < L31 && Xi > -L31 && Yi < L31 && Yi > -L31 &&
           !(K->tol > 0 && fabs(Xq) * K->s_t > K->tol * o[5]);
}

/* Quantize the points with ring[i] >= 0 (table index), keep those whose error bound is within the
 * limit (e minus float32 rounding room when out32) and, with tol > 0, whose elevation residual is
 * within tol (|X|·s_t <= tol·ρ), and write them in coding order: rp (input
 * index), c, R, X, Y (int32); counts per rank. Returns the number kept, or -2 out of memory. */
int64_t rpt_ring_points(int64_t n, const void *pv, int64_t f32, const double *phi, const int64_t *ring, int64_t L,
                        const int64_t *rank, const double *el, const double *off, const double *phase,
                        const double *cos_el, double ta, double tb, double s_r, double s_t, double daz, int64_t ncol,
                        double e, int64_t out32, double tol, int32_t *rp, int32_t *c, int32_t *R, int32_t *X, int32_t *Y,
                        int64_t *counts) {
    const double two_pi = 2 * M_PI, tilt = hypot(ta, tb), isr = 1 / s_r, ist = 1 / s_t, idaz = 1 / daz;
    const double slack_k = 2.0 * sqrt(3.0), lim64 = e * (1 - 1e-9), ncm1 = (double)(ncol - 1);
#if P_SIMD
    const double M = 6755399441055744.0, hdaz = daz / 2; /* p_rint's 1.5 * 2^52 */
#endif
    const rq_consts K = {two_pi, tilt, isr, ist, idaz, s_r, s_t, daz, ta, tb, ncm1, e, lim64, slack_k, tol, out32};
    /* per ring: off, phase, cos, sin, 1 / cos of the elevation; the rank */
    double *rc = (double *)calloc((size_t)(L ? L : 1) * 5, sizeof(double));
    int32_t *rkk = (int32_t *)calloc((size_t)(L ? L : 1), sizeof(int32_t));
    int32_t *qc = (int32_t *)malloc((size_t)(n ? n : 1) * 6 * sizeof(int32_t));
    int64_t *start = (int64_t *)calloc((size_t)L + 1, sizeof(int64_t));
    if (!rc || !rkk || !qc || !start) { free(rc); free(rkk); free(qc); free(start); return -2; }
    for (int64_t k = 0; k < L; k++) {
        double *q = rc + 5 * k;
        q[0] = off[k]; q[1] = phase[k]; q[2] = cos_el[k]; q[3] = sin(el[k]); q[4] = 1 / cos_el[k]; rkk[k] = (int32_t)rank[k];
    }
    memset(counts, 0, (size_t)L * sizeof(int64_t));
    /* kept points, input order: index, column, R, X, Y, rank */
    int32_t *qj = qc, *qcol = qc + n, *qR = qc + 2 * n, *qX = qc + 3 * n, *qY = qc + 4 * n, *qr = qc + 5 * n;
    /* the (rank, column) histogram of the counting sort below, counted on the way when it is small */
    int64_t nb = L * ncol;
    int32_t *cnt = nb >= 0 && nb <= (1 << 22) ? (int32_t *)calloc((size_t)nb + 1, sizeof(int32_t)) : NULL;
    int64_t m = 0;
    double bx[RBLK], by[RBLK], bz[RBLK], bphi[RBLK], boff[RBLK], bph[RBLK], bce[RBLK], bse[RBLK], bice[RBLK];
    int64_t bkeep[RBLK], bj[RBLK];
    int32_t brk[RBLK];
#if P_SIMD
    double tzz[RBLK], trxy[RBLK], tr[RBLK], tirho[RBLK], td[RBLK], tsd[RBLK], tcd[RBLK], tdphi[RBLK], tnum[RBLK], tden[RBLK], tt[RBLK], tdth[RBLK];
    double oR[RBLK], oc[RBLK], oY[RBLK], orho[RBLK];
    int64_t bslow[RBLK];
#endif
    int32_t ic[RBLK], iR[RBLK], iX[RBLK], iY[RBLK];
    for (int64_t j0 = 0; j0 < n;) {
        int nb = 0; /* the next RBLK ring points, written in place and kept when on a ring */
#define RP_GATHER(T)                                                                                   \
    {                                                                                                  \
        const T *p = (const T *)pv;                                                                    \
        for (; j0 < n && nb < RBLK; j0++) {                                                            \
            int64_t k = ring[j0], kk = k < 0 ? 0 : k;                                                  \
            const double *q = rc + 5 * kk;                                                             \
            bj[nb] = j0; bx[nb] = p[3 * j0]; by[nb] = p[3 * j0 + 1]; bz[nb] = p[3 * j0 + 2]; bphi[nb] = phi[j0]; \
            boff[nb] = q[0]; bph[nb] = q[1]; bce[nb] = q[2]; bse[nb] = q[3]; bice[nb] = q[4]; brk[nb] = rkk[kk]; \
            nb += k >= 0;                                                                              \
        }                                                                                              \
    }
        if (f32) RP_GATHER(float) else RP_GATHER(double)
#undef RP_GATHER
        if (nb & 1) { /* an even count of lanes */
            bx[nb] = bx[nb - 1]; by[nb] = by[nb - 1]; bz[nb] = bz[nb - 1]; bphi[nb] = bphi[nb - 1]; boff[nb] = boff[nb - 1];
            bph[nb] = bph[nb - 1]; bce[nb] = bce[nb - 1]; bse[nb] = bse[nb - 1]; bice[nb] = bice[nb - 1];
        }
#if P_SIMD
        /* rq_point in steps over the block (short dependency chains), on p_rint's fast path:
         * slow marks the other points, which rq_point redoes; p_sincos' and p_atan's maths
         * library branches are taken point by point */
        v2i slow = {0, 0}, fix = {0, 0};
        for (int i = 0; i < nb; i += 2) { /* ranges, the range step, the tilt's angle */
            v2d x = v_ld(bx + i), y = v_ld(by + i), zz = v_ld(bz + i) - v_ld(boff + i);
            v2d rxy2 = x * x + y * y, rxy = v_sqrt(rxy2), r = v_sqrt(rxy2 + zz * zz), irxy = B(1.0) / rxy;
            v2d cphi = x * irxy, sphi = y * irxy;
            v2d ar = r * B(isr), Rq = (ar + B(M)) - B(M), rho = (Rq + B(0.5)) * B(s_r);
            v_st(tzz + i, zz); v_st(trxy + i, rxy); v_st(tr + i, r); v_st(oR + i, Rq); v_st(orho + i, rho);
            v_st(tirho + i, B(1.0) / rho); v_st(td + i, B(ta) * cphi + B(tb) * sphi);
            v2i sl = ~(v_abs(ar) < B(1e15));
            v_sti(bslow + i, sl);
            slow |= sl;
        }
        for (int i = 0; i < nb; i += 2) fix |= v_sincos(v_ld(td + i), tsd + i, tcd + i);
        if (v_any(fix)) sincos_fix(nb, td, tsd, tcd);
        for (int i = 0; i < nb; i += 2) { /* the column and the azimuth offset */
            v2d rho = v_ld(orho + i);
            v2d u = v_ld(bphi + i) - v_ld(bph + i) + B(hdaz);
            u = v_sel(u < B(0.0), u + B(two_pi), u);
            u = v_sel(u >= B(two_pi), u - B(two_pi), u);
            u = u - B(hdaz);
            v2d ac = u * B(idaz), cq = (ac + B(M)) - B(M);
            cq = v_sel(cq >= B(0.0), cq, B(0.0));
            cq = v_sel(cq > B(ncm1), B(ncm1), cq);
            v2d sy = rho * v_ld(bce + i) * B(ist), du = u - cq * B(daz);
            v2d ay = du * sy, Yq = (ay + B(M)) - B(M);
            v_st(oc + i, cq); v_st(oY + i, Yq); v_st(tdphi + i, du - Yq * B(s_t) * v_ld(tirho + i) * v_ld(bice + i));
            v2i sl = ~(v_abs(ac) < B(1e15)) | ~(v_abs(ay) < B(1e15));
            v2i o;
            memcpy(&o, bslow + i, 16);
            v_sti(bslow + i, o | sl);
            slow |= sl;
        }
        fix = (v2i){0, 0};
        for (int i = 0; i < nb; i += 2) { /* the elevation offset's tangent */
            v2d zz = v_ld(tzz + i), rxy = v_ld(trxy + i), ce = v_ld(bce + i), se = v_ld(bse + i), sd = v_ld(tsd + i), cd = v_ld(tcd + i);
            v2d sm = se * cd + ce * sd, cm = ce * cd - se * sd;
            v2d num = zz * cm - rxy * sm, den = rxy * cm + zz * sm;
            v_st(tnum + i, num); v_st(tden + i, den); v_st(tt + i, num / den);
            fix |= ~(den > B(0.0)) | ~(v_abs(num) < B(0.08) * den);
        }
        for (int i = 0; i < nb; i += 2) { /* p_atan's series */
            v2d t = v_ld(tt + i), t2 = t * t;
            v2d a5 = t * (B(1.0) - t2 * (B(1.0 / 3) - t2 * (B(1.0 / 5) - t2 * (B(1.0 / 7) - t2 * B(1.0 / 9)))));
            v2d a8 = t * (B(1.0) - t2 * (B(1.0 / 3) - t2 * (B(1.0 / 5) - t2 * (B(1.0 / 7) - t2 * (B(1.0 / 9) - t2 * (B(1.0 / 11) - t2 * (B(1.0 / 13) - t2 * B(1.0 / 15))))))));
            v_st(tdth + i, v_sel(v_abs(v_ld(tnum + i)) < B(0.01) * v_ld(tden + i), a5, a8));
        }
        for (int i = 0; v_any(fix) && i < nb; i++) {
            double num = tnum[i], den = tden[i];
            if (!(den > 0 && fabs(num) < 0.08 * den)) tdth[i] = atan2(num, den);
        }
        for (int i = 0; i < nb; i += 2) { /* the elevation offset, the error bound, rq_keep */
            v2d dth = v_ld(tdth + i), rho = v_ld(orho + i), irho = v_ld(tirho + i), r = v_ld(tr + i), rxy = v_ld(trxy + i);
            v2d dphi = v_ld(tdphi + i), Rq = v_ld(oR + i), Yq = v_ld(oY + i);
            v2d ax = dth * rho * B(ist), Xq = (ax + B(M)) - B(M);
            v2d eth = v_abs(dth - Xq * B(s_t) * irho) + B(tilt) * v_abs(dphi);
            v2d rh = Rq * B(s_r), cth = v_sel(r > B(1e-300), rxy / r, B(0.0)), mm = cth + eth;
            v2d err = v_sqrt((r - rh) * (r - rh) + r * rh * (eth * eth + cth * v_sel(mm < B(1.0), mm, B(1.0)) * dphi * dphi));
            v2d lim = B(lim64);
            if (out32) {
                v2d x = v_ld(bx + i), y = v_ld(by + i), z = v_ld(bz + i);
                v2d a = v_abs(x), b = v_abs(y), cz = v_abs(z), mx = v_sel(a > b, a, b);
                mx = out32 == 2 ? v_sqrt(x * x + y * y + z * z) + B(e) : v_sel(mx > cz, mx, cz) + B(e);
                __m128i fb = _mm_castps_si128(_mm_cvtpd_ps((__m128d)mx));
                __m128i ex = _mm_unpacklo_epi32(_mm_and_si128(_mm_srli_epi32(fb, 23), _mm_set1_epi32(255)), _mm_setzero_si128());
                v2d sp = (v2d)_mm_slli_epi64(_mm_add_epi64(ex, _mm_set1_epi64x(1023 - 127 - 23)), 52);
                lim = B(e) - B(slack_k) * sp;
            }
            /* a NaN integer has a NaN bound; the integers are exact once kept (the range's below
             * -2^31 by rq_keep) */
            const double T31 = 2147483648.0;
            v2i keep = (err <= lim) & (Rq < B(T31)) & (Xq < B(T31)) & (Xq > B(-T31)) & (Yq < B(T31)) & (Yq > B(-T31));
            if (tol > 0) keep &= ~(v_abs(Xq) * B(s_t) > B(tol) * rho);
            v_sti(bkeep + i, keep);
            _mm_storel_epi64((__m128i *)(ic + i), _mm_cvttpd_epi32((__m128d)v_ld(oc + i)));
            _mm_storel_epi64((__m128i *)(iR + i), _mm_cvttpd_epi32((__m128d)Rq));
            _mm_storel_epi64((__m128i *)(iX + i), _mm_cvttpd_epi32((__m128d)Xq));
            _mm_storel_epi64((__m128i *)(iY + i), _mm_cvttpd_epi32((__m128d)Yq));
            v2i sl = ~(v_abs(ax) < B(1e15)) | ~(Rq > B(-T31));
            v2i o;
            memcpy(&o, bslow + i, 16);
            v_sti(bslow + i, o | sl);
            slow |= sl;
        }
        for (int i = 0; v_any(slow) && i < nb; i++) {
            if (!bslow[i]) continue;
#else
        for (int i = 0; i < nb; i++) {
#endif
            double o[6];
            int32_t iv[4];
            rq_point(&K, bx[i], by[i], bz[i], bphi[i], boff[i], bph[i], bce[i], bse[i], bice[i], o);
            bkeep[i] = rq_keep(&K, bx[i], by[i], bz[i], o, iv);
            ic[i] = iv[0]; iR[i] = iv[1]; iX[i] = iv[2]; iY[i] = iv[3];
        }
        for (int i = 0; i < nb; i++) { /* every value fits 31 bits, the index too (n < 2^26) */
            int32_t k = (int32_t)(bkeep[i] & 1), rk = brk[i], col = ic[i];
            qj[m] = (int32_t)bj[i]; qcol[m] = col; qR[m] = iR[i]; qX[m] = iX[i]; qY[m] = iY[i]; qr[m] = rk;
            counts[rk] += k;
            if (cnt) cnt[(int64_t)rk * ncol + col + 1] += k;
            m += k;
        }
    }
    /* coding order: a stable counting sort by (rank, column) straight into the outputs, then
     * insertion sort of equal (rank, column) runs by the clipped azimuth offset */
    for (int64_t k = 0; k < L; k++) start[k + 1] = start[k] + counts[k];
    if (m && nb <= 4 * m + (1 << 22)) {
        if (!cnt) { /* not counted above */
            cnt = (int32_t *)calloc((size_t)nb + 1, sizeof(int32_t));
            if (!cnt) { free(rc); free(rkk); free(qc); free(start); return -2; }
            for (int64_t i = 0; i < m; i++) cnt[(int64_t)qr[i] * ncol + qcol[i] + 1]++;
        }
        int32_t sum = 0;
        for (int64_t b = 0; b <= nb; b++) { sum += cnt[b]; cnt[b] = sum; }
        for (int64_t i = 0; i < m; i++) {
            int64_t d = cnt[(int64_t)qr[i] * ncol + qcol[i]]++;
            rp[d] = qj[i]; c[d] = qcol[i]; R[d] = qR[i]; X[d] = qX[i]; Y[d] = qY[i];
        }
    } else {
        /* a very fine azimuth grid: by rank, then a stable radix sort of each ring's keys */
        int64_t *pos = (int64_t *)malloc((size_t)(L ? L : 1) * sizeof(int64_t));
        int64_t *ord = (int64_t *)malloc((size_t)(m ? m : 1) * 2 * sizeof(int64_t));
        uint64_t *key = (uint64_t *)malloc((size_t)(m ? m : 1) * 2 * sizeof(uint64_t));
        if (!pos || !ord || !key) { free(rc); free(rkk); free(qc); free(start); free(cnt); free(pos); free(ord); free(key); return -2; }
        memcpy(pos, start, (size_t)L * sizeof(int64_t));
        for (int64_t i = 0; i < m; i++) {
            int64_t d = pos[qr[i]]++;
            key[d] = (uint64_t)qcol[i] << 24; /* the column; the offsets are ordered below */
            ord[d] = i;
        }
        for (int64_t k = 0; k < L; k++) {
            int64_t a = start[k], b = start[k + 1];
            uint64_t mx = 0;
            for (int64_t i = a; i < b; i++) mx = key[i] > mx ? key[i] : mx;
            radix_ring(key + a, ord + a, key + m, ord + m, b - a, 64 - __builtin_clzll(mx | 1));
        }
        for (int64_t d = 0; d < m; d++) {
            int64_t i = ord[d];
            rp[d] = qj[i]; c[d] = qcol[i]; R[d] = qR[i]; X[d] = qX[i]; Y[d] = qY[i];
        }
        free(pos); free(ord); free(key);
    }
    /* ties of (rank, column): by the clipped offset Y + 2^23, then input order (stable) */
    for (int64_t k = 0; k < L; k++) {
        for (int64_t i = start[k] + 1; i < start[k + 1]; i++) {
            if (c[i] != c[i - 1]) continue;
            int64_t j = i, y0 = Y[i] + ((int64_t)1 << 23);
            y0 = y0 < 0 ? 0 : (y0 > ((int64_t)1 << 24) - 1 ? ((int64_t)1 << 24) - 1 : y0);
            while (j > start[k] && c[j - 1] == c[i]) {
                int64_t y1 = Y[j - 1] + ((int64_t)1 << 23);
                y1 = y1 < 0 ? 0 : (y1 > ((int64_t)1 << 24) - 1 ? ((int64_t)1 << 24) - 1 : y1);
                if (y1 <= y0) break;
                j--;
            }
            if (j == i) continue;
            int32_t t0 = rp[i], t1 = c[i], t2 = R[i], t3 = X[i], t4 = Y[i];
            for (int64_t h = i; h > j; h--) { rp[h] = rp[h - 1]; c[h] = c[h - 1]; R[h] = R[h - 1]; X[h] = X[h - 1]; Y[h] = Y[h - 1]; }
            rp[j] = t0; c[j] = t1; R[j] = t2; X[j] = t3; Y[j] = t4;
        }
    }
    free(rc); free(rkk); free(qc); free(start); free(cnt);
    return m;
}

/* The input indices (ascending) of the n points not among the m of rp (rp: distinct, < n) into rest
 * (n - m of them). Returns 0, or -2 out of memory. */
int64_t rpt_rest(int64_t n, int64_t m, const int32_t *rp, int64_t *rest) {
    uint8_t *t = (uint8_t *)calloc((size_t)(n ? n : 1), 1);
    if (!t) return -2;
    for (int64_t i = 0; i < m; i++) t[rp[i]] = 1;
    for (int64_t i = 0, k = 0; i < n; i++) if (!t[i]) rest[k++] = i;
    free(t);
    return 0;
}

/* The median column step within rings (numeric.median_int of c[i] - c[i - 1] over the points past
 * each ring's first, L rings of counts points), at least 1; -1 when a step is negative or beyond
 * max(4·steps, 2^16) (median_int's own fallback), -2 out of memory. */
int64_t rpt_typical_step(int64_t L, const int64_t *counts, const int32_t *c) {
    int64_t m = 0, hi = 0, s = 0;
    for (int64_t a = 0; a < L; a++) {
        for (int64_t i = s + 1; i < s + counts[a]; i++) {
            int64_t d = (int64_t)c[i] - c[i - 1];
            if (d < 0) return -1;
            hi = d > hi ? d : hi;
        }
        m += counts[a] > 0 ? counts[a] - 1 : 0;
        s += counts[a];
    }
    if (!m) return 1;
    if (hi > (4 * m > 65536 ? 4 * m : 65536)) return -1;
    int64_t *cnt = (int64_t *)calloc((size_t)hi + 1, sizeof(int64_t));
    if (!cnt) return -2;
    s = 0;
    for (int64_t a = 0; a < L; a++) {
        for (int64_t i = s + 1; i < s + counts[a]; i++) cnt[(int64_t)c[i] - c[i - 1]]++;
        s += counts[a];
    }
    /* the values at sorted indices k - 1 and k (k = m / 2) */
    int64_t k = m / 2, acc = 0, vlo = -1, vhi = -1;
    for (int64_t v = 0; v <= hi && vhi < 0; v++) {
        acc += cnt[v];
        if (vlo < 0 && acc > k - 1) vlo = v;
        if (acc > k) vhi = v;
    }
    free(cnt);
    int64_t med = m % 2 ? vhi : (vlo + vhi) / 2; /* int() of a non-negative half-integer */
    return med > 1 ? med : 1;
}

/* Whether every value of v is off + k·s exactly in float32 (off = base·s, k = rint(v / s) − base:
 * intensity.py's _on_grid, the same operations), writing k when given; 1 or 0. */
int64_t rpt_on_grid(int64_t n, const float *v, double s, double base, int64_t *k) {
    const double off = base * s, M = 6755399441055744.0; /* p_rint's 1.5 * 2^52 */
    double q[BLK];
    for (int64_t i0 = 0; i0 < n; i0 += BLK) {
        int nb = n - i0 < BLK ? (int)(n - i0) : BLK, bad = 0;
        for (int j = 0; j < nb; j++) { /* p_rint's fast path, k kept as a double (exact below 2^53) */
            double a = (double)v[i0 + j] / s, qq = ((a + M) - M) - base;
            q[j] = qq;
            bad |= !(fabs(a) < 1e15) | !(fabs(qq) < 9e15) | !((float)(off + qq * s) == v[i0 + j]);
        }
        if (!bad) {
            if (k) for (int j = 0; j < nb; j++) k[i0 + j] = (int64_t)q[j];
            continue;
        }
        for (int j = 0; j < nb; j++) { /* the reference, value by value */
            double qq = p_rint((double)v[i0 + j] / s) - base;
            if (!(fabs(qq) < 9.2e18)) return 0;
            int64_t ki = (int64_t)qq;
            if (!((float)(off + (double)ki * s) == v[i0 + j])) return 0;
            if (k) k[i0 + j] = ki;
        }
    }
    return 1;
}

/* ring.py's _refit sums per ring (numpy's bincount order, the same products): n, Σw·ρ, Σ(w·ρ)·ρ,
 * Σw·z, Σ(w·ρ)·z into out[0..5L). Returns 0, or -1 for a ring outside 0..L-1 (nothing summed). */
int64_t rpt_ring_sums(int64_t m, const int64_t *ring, const double *w, const double *rxy, const double *z, int64_t L,
                      double *out) {
    for (int64_t i = 0; i < m; i++) if (ring[i] < 0 || ring[i] >= L) return -1;
    double *n = out, *sx = out + L, *sxx = out + 2 * L, *sz = out + 3 * L, *sxz = out + 4 * L;
    memset(out, 0, (size_t)(5 * L) * sizeof(double));
    for (int64_t i = 0; i < m; i++) {
        int64_t k = ring[i];
        double wr = w[i] * rxy[i];
        n[k] += w[i]; sx[k] += wr; sxx[k] += wr * rxy[i]; sz[k] += w[i] * z[i]; sxz[k] += wr * z[i];
    }
    return 0;
}

/* The constants of one ring of rpt_xyz_fast. */
typedef struct {
    double se, ce, cp0, sp0, yk, ok, ta, tb, s_r, s_t;
    int tilted;
} xq_consts;

/* One decoded point from its range Rd, offsets Xd, Yd and its column's cos/sin (tcc, tsc). */
static inline void xyz_point(const xq_consts *K, double Rd, double Xd, double Yd, double tcc, double tsc, double *o) {
    const double se = K->se, ce = K->ce, cp0 = K->cp0, sp0 = K->sp0, s_t = K->s_t;
    double irho = 1.0 / ((Rd + 0.5) * K->s_r);
    double ca = cp0 * tcc - sp0 * tsc, sa = sp0 * tcc + cp0 * tsc;
    double sdp, cdp;
    p_sincos(Yd * K->yk * irho, &sdp, &cdp);
    double cp = ca * cdp - sa * sdp, sp = sa * cdp + ca * sdp;
    double dt = Xd * s_t * irho;
    if (K->tilted) dt += K->ta * cp + K->tb * sp;
    double sdt, cdt;
    p_sincos(dt, &sdt, &cdt);
    double r = Rd * K->s_r, rxy = r * (ce * cdt - se * sdt);
    o[0] = rxy * cp; o[1] = rxy * sp; o[2] = K->ok + r * (se * cdt + ce * sdt);
}

/* Decoded points (geometry.py's Frame.xyz) of rings in coding order (counts points each, laser
 * ids ringid), written as float64 or float32 rows. The column angles come from one table of
 * cos/sin(c·daz) rotated by each laser's phase, and one division a point. Returns 0, or -2. */
int64_t rpt_xyz_fast(int64_t L, const int64_t *counts, const int64_t *ringid, const double *el, const double *off,
                     const double *phase, double ta, double tb, double s_r, double s_t, double daz, int64_t ncol,
                     const int32_t *c, const int32_t *R, const int32_t *X, const int32_t *Y, double *out64, float *out32) {
    double *tc = (double *)malloc((size_t)(ncol > 0 ? ncol : 1) * 2 * sizeof(double));
    if (!tc) return -2;
    double *ts = tc + ncol;
    for (int64_t k = 0; k < ncol; k++) { tc[k] = cos((double)k * daz); ts[k] = sin((double)k * daz); }
    int tilted = ta != 0 || tb != 0;
    double bR[BLK], bX[BLK], bY[BLK], btc[BLK], bts[BLK], ox[BLK], oy[BLK], oz[BLK];
#if P_SIMD
    double tir[BLK], td[BLK], tsd[BLK], tcd[BLK], tcp[BLK], tsp[BLK];
#endif
    int64_t i = 0;
    for (int64_t a = 0; a < L; a++) {
        int64_t k = ringid[a];
        double se = sin(el[k]), ce = cos(el[k]), cp0 = cos(phase[k]), sp0 = sin(phase[k]), yk = s_t / ce, ok = off[k];
        for (int64_t e = i + counts[a]; i < e; i += BLK < e - i ? BLK : e - i) {
            int nb = e - i < BLK ? (int)(e - i) : BLK;
            for (int j = 0; j < nb; j++) {
                int64_t col = c[i + j];
                if (col < 0 || col >= ncol) col = 0; /* the payload checked the columns */
                btc[j] = tc[col]; bts[j] = ts[col];
                bR[j] = (double)R[i + j]; bX[j] = (double)X[i + j]; bY[j] = (double)Y[i + j];
            }
#if P_SIMD
            if (nb & 1) { btc[nb] = btc[nb - 1]; bts[nb] = bts[nb - 1]; bR[nb] = bR[nb - 1]; bX[nb] = bX[nb - 1]; bY[nb] = bY[nb - 1]; }
            /* xyz_point in steps over the block (short dependency chains), p_sincos' maths library
             * branch taken point by point */
            v2i fix = {0, 0};
            for (int j = 0; j < nb; j += 2) { /* the range step, the azimuth offset's angle (series) */
                v2d irho = B(1.0) / ((v_ld(bR + j) + B(0.5)) * B(s_r));
                v2d d = v_ld(bY + j) * B(yk) * irho;
                v_st(tir + j, irho); v_st(td + j, d);
                fix |= v_sincos(d, tsd + j, tcd + j);
            }
            if (v_any(fix)) sincos_fix(nb, td, tsd, tcd);
            fix = (v2i){0, 0};
            for (int j = 0; j < nb; j += 2) { /* the azimuth, the elevation offset's angle (series) */
                v2d tcc = v_ld(btc + j), tsc = v_ld(bts + j), sdp = v_ld(tsd + j), cdp = v_ld(tcd + j);
                v2d ca = B(cp0) * tcc - B(sp0) * tsc, sa = B(sp0) * tcc + B(cp0) * tsc;
                v2d cp = ca * cdp - sa * sdp, sp = sa * cdp + ca * sdp;
                v2d dt = v_ld(bX + j) * B(s_t) * v_ld(tir + j);
                if (tilted) dt = dt + (B(ta) * cp + B(tb) * sp);
                v_st(tcp + j, cp); v_st(tsp + j, sp); v_st(td + j, dt);
                fix |= v_sincos(dt, tsd + j, tcd + j);
            }
            if (v_any(fix)) sincos_fix(nb, td, tsd, tcd);
            for (int j = 0; j < nb; j += 2) {
                v2d sdt = v_ld(tsd + j), cdt = v_ld(tcd + j), cp = v_ld(tcp + j), sp = v_ld(tsp + j);
                v2d r = v_ld(bR + j) * B(s_r), rxy = r * (B(ce) * cdt - B(se) * sdt);
                v_st(ox + j, rxy * cp); v_st(oy + j, rxy * sp); v_st(oz + j, B(ok) + r * (B(se) * cdt + B(ce) * sdt));
            }
#else
            const xq_consts K = {se, ce, cp0, sp0, yk, ok, ta, tb, s_r, s_t, tilted};
            for (int j = 0; j < nb; j++) {
                double o[3];
                xyz_point(&K, bR[j], bX[j], bY[j], btc[j], bts[j], o);
                ox[j] = o[0]; oy[j] = o[1]; oz[j] = o[2];
            }
#endif
            if (out64) { double *q = out64 + 3 * i; for (int j = 0; j < nb; j++) { q[3 * j] = ox[j]; q[3 * j + 1] = oy[j]; q[3 * j + 2] = oz[j]; } }
            else { float *q = out32 + 3 * i; for (int j = 0; j < nb; j++) { q[3 * j] = (float)ox[j]; q[3 * j + 1] = (float)oy[j]; q[3 * j + 2] = (float)oz[j]; } }
        }
    }
    free(tc);
    return 0;
}

/* A Python extension module only so that setuptools builds and installs it; ctypes calls the functions above. */
static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_path", "points encoder path (ctypes)", -1, NULL};
PyMODINIT_FUNC PyInit__path(void) { return PyModule_Create(&moddef); }
