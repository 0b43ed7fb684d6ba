/* The points encoder's per-point path before the entropy coder (path.py has the numpy reference):
 *
 * rpt_lookup:      ring of each point from a fixed laser table (slopes against mid-laser slopes);
 * rpt_phases:      per ring, the circular mean of the azimuth on the column grid;
 * rpt_ring_points: quantize every ring point (geometry.py's Frame), keep those within their
 *                  error limit, and put them in coding order (ring rank, column, azimuth offset,
 *                  input order) with a counting sort by ring and a radix sort within a ring.
 * Called through ctypes.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>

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

void rpt_azimuth(int64_t n, const void *pv, int64_t f32, double *phi) {
    if (f32) { const float *p = (const float *)pv; for (int64_t i = 0; i < n; i++) phi[i] = p_azimuth(p[3 * i + 1], p[3 * i]); }
    else { const double *p = (const double *)pv; for (int64_t i = 0; i < n; i++) phi[i] = p_azimuth(p[3 * i + 1], p[3 * i]); }
}

/* count of asc[0..m) <= v (asc ascending), as numpy's searchsorted(asc, v, side="right") */
static inline int64_t p_right(const double *asc, int64_t m, double v) {
    int64_t lo = 0, hi = m;
    while (lo < hi) { int64_t mid = (lo + hi) >> 1; if (asc[mid] <= v) lo = mid + 1; else hi = mid; }
    return lo;
}

/* ring[i] = the table laser of point i or -1. Lasers by rank (decreasing elevation); masc the L-1
 * slopes between neighbouring ranks, ascending (rank L-1 .. 0); orank, lo, hi per rank: the
 * offset and the accepted slope interval; lid[rank] the table index. */
void rpt_lookup(int64_t n, const void *pv, int64_t f32, double ta, double tb, int64_t L, const double *masc,
                const double *orank, const double *lo, const double *hi, const int64_t *lid, int64_t *ring) {
    for (int64_t i = 0; i < n; i++) {
        double x = PT(i, 0), y = PT(i, 1), z = PT(i, 2);
        double rxy = sqrt(x * x + y * y);
        ring[i] = -1;
        if (!(rxy > 1e-3) || !(rxy < 1e30) || !(fabs(z) < 1e30)) continue;
        double s = (ta * x + tb * y) / rxy;
        double v = z / rxy - s;
        int64_t k = (L - 1) - p_right(masc, L - 1, v);
        v = (z - orank[k]) / rxy - s;
        k = (L - 1) - p_right(masc, L - 1, v);
        if (v >= lo[k] && v <= hi[k]) ring[i] = lid[k];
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

/* Quantize the points with ring[i] >= 0 (table index), keep those whose error bound is within the
 * limit (e minus float32 rounding room when out32) and, with tol > 0, whose elevation residual is
 * within tol (|X|·s_t <= tol·ρ), and write them in coding order: rp (input
 * index), c, R, X, Y; counts per rank. Returns the number kept, or -2 out of memory. */
int64_t rpt_ring_points(int64_t n, const void *pv, int64_t f32, const double *phi, const int64_t *ring, int64_t L,
                        const int64_t *rank, const double *el, const double *off, const double *phase,
                        const double *cos_el, double ta, double tb, double s_r, double s_t, double daz, int64_t ncol,
                        double e, int64_t out32, double tol, int64_t *rp, int64_t *c, int64_t *R, int64_t *X, int64_t *Y,
                        int64_t *counts) {
    const double two_pi = 2 * M_PI, tilt = hypot(ta, tb), isr = 1 / s_r, ist = 1 / s_t, idaz = 1 / daz;
    const double slack_k = 2.0 * sqrt(3.0), lim64 = e * (1 - 1e-9);
    double *sin_el = (double *)malloc((size_t)L * sizeof(double)), *ice = (double *)malloc((size_t)L * sizeof(double));
    int32_t *qc = (int32_t *)malloc((size_t)(n ? n : 1) * 5 * sizeof(int32_t));
    int64_t *start = (int64_t *)calloc((size_t)L + 1, sizeof(int64_t));
    if (!sin_el || !ice || !qc || !start) { free(sin_el); free(ice); free(qc); free(start); return -2; }
    for (int64_t k = 0; k < L; k++) { sin_el[k] = sin(el[k]); ice[k] = 1 / cos_el[k]; }
    memset(counts, 0, (size_t)L * sizeof(int64_t));
    int64_t m = 0; /* kept points, input order, in qc: idx, c, R, X, Y */
    for (int64_t j = 0; j < n; j++) {
        int64_t k = ring[j];
        if (k < 0) continue;
        double x = PT(j, 0), y = PT(j, 1), z = PT(j, 2), zz = z - off[k];
        double rxy2 = x * x + y * y, rxy = sqrt(rxy2), r = sqrt(rxy2 + zz * zz), irxy = 1 / rxy;
        double cphi = x * irxy, sphi = y * irxy;
        double Rq = p_rint(r * isr), rho = (Rq + 0.5) * s_r, irho = 1 / rho;
        double u = phi[j] - phase[k] + daz / 2;
        if (u < 0) u += two_pi;
        if (u >= two_pi) u -= two_pi;
        u -= daz / 2;
        double cq = p_rint(u * idaz);
        if (!(cq >= 0)) cq = 0;
        if (cq > (double)(ncol - 1)) cq = (double)(ncol - 1);
        double sy = rho * cos_el[k] * ist, du = u - cq * daz;
        double Yq = p_rint(du * sy), dphi = du - Yq * s_t * irho * ice[k];
        double sd, cd;
        p_sincos(ta * cphi + tb * sphi, &sd, &cd);
        double se = sin_el[k], ce = cos_el[k];
        double sm = se * cd + ce * sd, cm = ce * cd - se * sd;
        double dth = p_atan(zz * cm - rxy * sm, rxy * cm + zz * sm);
        double Xq = p_rint(dth * rho * ist);
        double eth = fabs(dth - Xq * s_t * irho) + tilt * fabs(dphi);
        double rh = Rq * s_r, cth = r > 1e-300 ? rxy / r : 0, mm = cth + eth;
        double err = sqrt((r - rh) * (r - rh) + r * rh * (eth * eth + cth * (mm < 1.0 ? mm : 1.0) * dphi * dphi));
        double lim = lim64;
        if (out32) { /* 1: from the largest coordinate; 2: from the norm (the point is rotated back) */
            double a = fabs(x), b = fabs(y), cz = fabs(z), mx = (a > b ? a : b);
            mx = out32 == 2 ? sqrt(x * x + y * y + z * z) + e : (mx > cz ? mx : cz) + e;
            float f = (float)mx; /* its float32 spacing, 2^(exponent - 23) */
            uint32_t fb;
            memcpy(&fb, &f, 4);
            uint64_t db = (uint64_t)((fb >> 23) & 255) + 1023 - 127 - 23;
            double sp;
            db <<= 52;
            memcpy(&sp, &db, 8);
            lim = e - slack_k * sp;
        }
        if (tol > 0 && fabs(Xq) * s_t > tol * rho) continue; /* too far from its laser */
        int64_t Ri = p_i64(Rq), Xi = p_i64(Xq), Yi = p_i64(Yq);
        const int64_t L31 = (int64_t)1 << 31;
        if (!(err <= lim) || Ri >= L31 || Xi >= L31 || Xi <= -L31 || Yi >= L31 || Yi <= -L31) continue;
        int32_t *q = qc + 5 * m++; /* every value fits 31 bits, the index too (n < 2^26) */
        q[0] = (int32_t)j; q[1] = (int32_t)cq; q[2] = (int32_t)Ri; q[3] = (int32_t)Xi; q[4] = (int32_t)Yi;
        counts[rank[k]]++;
    }
    /* coding order: a stable counting sort by (rank, column) straight into the outputs, then
     * insertion sort of equal (rank, column) runs by the clipped azimuth offset */
    for (int64_t k = 0; k < L; k++) start[k + 1] = start[k] + counts[k];
    int64_t nb = L * ncol;
    if (m && nb <= 4 * m + (1 << 22)) {
        int64_t *cnt = (int64_t *)calloc((size_t)nb + 1, sizeof(int64_t));
        if (!cnt) { free(sin_el); free(ice); free(qc); free(start); return -2; }
        for (int64_t i = 0; i < m; i++) { const int32_t *q = qc + 5 * i; cnt[rank[ring[q[0]]] * ncol + q[1] + 1]++; }
        for (int64_t b = 0; b < nb; b++) cnt[b + 1] += cnt[b];
        for (int64_t i = 0; i < m; i++) {
            const int32_t *q = qc + 5 * i;
            int64_t d = cnt[rank[ring[q[0]]] * ncol + q[1]]++;
            rp[d] = q[0]; c[d] = q[1]; R[d] = q[2]; X[d] = q[3]; Y[d] = q[4];
        }
        free(cnt);
    } else {
        /* a very fine azimuth grid: by rank, then a stable radix sort of each ring's keys */
        int64_t *pos = (int64_t *)malloc((size_t)(L ? L : 1) * sizeof(int64_t));
        int64_t *ord = (int64_t *)malloc((size_t)(m ? m : 1) * 2 * sizeof(int64_t));
        uint64_t *key = (uint64_t *)malloc((size_t)(m ? m : 1) * 2 * sizeof(uint64_t));
        if (!pos || !ord || !key) { free(sin_el); free(ice); free(qc); free(start); free(pos); free(ord); free(key); return -2; }
        memcpy(pos, start, (size_t)L * sizeof(int64_t));
        for (int64_t i = 0; i < m; i++) {
            const int32_t *q = qc + 5 * i;
            int64_t d = pos[rank[ring[q[0]]]]++;
            key[d] = (uint64_t)q[1] << 24; /* the column; the offsets are ordered below */
            ord[d] = i;
        }
        for (int64_t k = 0; k < L; k++) {
            int64_t a = start[k], b = start[k + 1];
            uint64_t mx = 0;
            for (int64_t i = a; i < b; i++) mx = key[i] > mx ? key[i] : mx;
            radix_ring(key + a, ord + a, key + m, ord + m, b - a, 64 - __builtin_clzll(mx | 1));
        }
        for (int64_t d = 0; d < m; d++) {
            const int32_t *q = qc + 5 * ord[d];
            rp[d] = q[0]; c[d] = q[1]; R[d] = q[2]; X[d] = q[3]; Y[d] = q[4];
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
            int64_t t0 = rp[i], t1 = c[i], t2 = R[i], t3 = X[i], t4 = Y[i];
            for (int64_t h = i; h > j; h--) { rp[h] = rp[h - 1]; c[h] = c[h - 1]; R[h] = R[h - 1]; X[h] = X[h - 1]; Y[h] = Y[h - 1]; }
            rp[j] = t0; c[j] = t1; R[j] = t2; X[j] = t3; Y[j] = t4;
        }
    }
    free(sin_el); free(ice); free(qc); free(start);
    return m;
}

/* Decoded points (geometry.py's Frame.xyz) of rings in coding order (counts points each, laser
 * ids ringid), written as float64 or float32 rows. The column angles come from one table of
 * cos/sin(c·daz) rotated by each laser's phase, and one division a point. Returns 0, or -2. */
int64_t rpt_xyz_fast(int64_t L, const int64_t *counts, const int64_t *ringid, const double *el, const double *off,
                     const double *phase, double ta, double tb, double s_r, double s_t, double daz, int64_t ncol,
                     const int64_t *c, const int64_t *R, const int64_t *X, const int64_t *Y, double *out64, float *out32) {
    double *tc = (double *)malloc((size_t)(ncol > 0 ? ncol : 1) * 2 * sizeof(double));
    if (!tc) return -2;
    double *ts = tc + ncol;
    for (int64_t k = 0; k < ncol; k++) { tc[k] = cos((double)k * daz); ts[k] = sin((double)k * daz); }
    int tilted = ta != 0 || tb != 0;
    int64_t i = 0;
    for (int64_t a = 0; a < L; a++) {
        int64_t k = ringid[a];
        double se = sin(el[k]), ce = cos(el[k]), cp0 = cos(phase[k]), sp0 = sin(phase[k]), yk = s_t / ce, ok = off[k];
        for (int64_t e = i + counts[a]; i < e; i++) {
            int64_t col = c[i];
            if (col < 0 || col >= ncol) col = 0; /* the payload checked the columns */
            double Rd = (double)R[i], irho = 1.0 / ((Rd + 0.5) * s_r);
            double ca = cp0 * tc[col] - sp0 * ts[col], sa = sp0 * tc[col] + cp0 * ts[col];
            double sdp, cdp;
            p_sincos((double)Y[i] * yk * irho, &sdp, &cdp);
            double cp = ca * cdp - sa * sdp, sp = sa * cdp + ca * sdp;
            double dt = (double)X[i] * s_t * irho;
            if (tilted) dt += ta * cp + tb * sp;
            double sdt, cdt;
            p_sincos(dt, &sdt, &cdt);
            double r = Rd * s_r, rxy = r * (ce * cdt - se * sdt);
            double x = rxy * cp, y = rxy * sp, z = ok + r * (se * cdt + ce * sdt);
            if (out64) { out64[3 * i] = x; out64[3 * i + 1] = y; out64[3 * i + 2] = z; }
            else { out32[3 * i] = (float)x; out32[3 * i + 1] = (float)y; out32[3 * i + 2] = (float)z; }
        }
    }
    free(tc);
    return 0;
}

/* A Python extension module only so that setuptools builds and installs it; ctypes calls the functions above. */
static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_path", "points encoder path (ctypes)", -1, NULL};
PyMODINIT_FUNC PyInit__path(void) { return PyModule_Create(&moddef); }
