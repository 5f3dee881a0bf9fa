/*
 * tactedge C preprocessing core. Semantics are defined by, and tested against,
 * the numpy twin in tactedge/preprocess/reference.py; keep the two in step.
 *
 * Non-finite policy (both modes): NaN -> 0, +Inf -> +clip, -Inf -> -clip, and
 * every such input value is counted. Fixed mode repeats the numpy reference's
 * float32 operations one for one (bit-identical results; hence -ffp-contract=off
 * in the build). Z-score computes the same float64 statistics by a faster route
 * (see zscore_finite) and agrees with the reference within float32 rounding.
 */
#include "tactedge_core.h"

#include <math.h>
#include <stddef.h>
#include <string.h>

#define TE_MAGIC 0x54454357 /* "TECW": set by init, checked by every call */

/* The build stays portable (no -march): where gcc and glibc's ifunc allow it, the
 * hot loops are also compiled for AVX2 and AVX-512, and the loader picks the best
 * clone the CPU has. Same IEEE operations in the same order: identical results. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define TE_HOT __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define TE_HOT
#endif

int te_version(void) { return TE_VERSION; }

const char *te_version_string(void) { return "tactedge-core 1.0.0"; }

/* x - x is 0 exactly for finite x and NaN for +-Inf/NaN; unlike isfinite() it
 * vectorizes under plain -O3 without -ffast-math. */
#define TE_FINITE(v) ((v) - (v) == 0)

/* Per-window counters are uint32 so that their vector lanes are as wide as the
 * float32 lanes they are computed from (int64 lanes halve the throughput); a
 * window holds at most TE_MAX_WINDOW values, so they cannot wrap. */
#define TE_MAX_WINDOW ((int64_t)1 << 31)

/* ---- one window, fixed mode: y = clip((x - offset) * inv_scale), float32 ---- */
TE_HOT static void norm_fixed(const te_norm *p, const float *x, int64_t length, float *out,
                       te_counts *c) {
    const int64_t P = p->period, n = length * p->taxels;
    const float *restrict off = p->offset, *restrict inv = p->inv_scale;
    const float hi = p->clip, lo = -p->clip;
    /* NaN never compares >=, so a disabled check needs no branch in the loop. */
    const float amax = p->check_saturation ? p->adc_max : NAN;
    uint32_t nonfinite = 0, saturated = 0;
    for (int64_t base = 0; base < n; base += P) {
        const int64_t len = n - base < P ? n - base : P; /* a multiple of taxels */
        const float *xr = x + base;
        float *o = out + base;
        for (int64_t j = 0; j < len; j++) {
            const float v = xr[j];
            const uint32_t fin = TE_FINITE(v);
            nonfinite += 1u - fin;
            saturated += fin & (uint32_t)(v >= amax);
            float y = (v - off[j]) * inv[j];
            y = y > hi ? hi : y;
            y = y < lo ? lo : y;
            o[j] = y == y ? y : 0.0f; /* NaN in -> NaN here -> 0 */
        }
    }
    c->nonfinite += nonfinite;
    c->saturated += saturated;
}

/* Fold the tiled partial sums acc[P] into per-taxel totals. */
static void fold(const double *acc, int64_t P, int64_t T, double *tot) {
    for (int64_t t = 0; t < T; t++) tot[t] = 0.0;
    /* P is a multiple of T: walk it row by row (a 64-bit % per entry costs more
     * than the whole accumulation of a short window) */
    for (int64_t r = 0; r < P; r += T)
        for (int64_t t = 0; t < T; t++) tot[t] += acc[r + t];
}

static void tile(const double *v, int64_t P, int64_t T, double *tiled) {
    for (int64_t r = 0; r < P; r += T)
        for (int64_t t = 0; t < T; t++) tiled[r + t] = v[t];
}

static void count_window(const te_norm *p, const float *x, int64_t n, te_counts *c) {
    const float amax = p->check_saturation ? p->adc_max : NAN;
    uint32_t nonfinite = 0, saturated = 0;
    for (int64_t i = 0; i < n; i++) {
        const float v = x[i];
        const uint32_t fin = TE_FINITE(v);
        nonfinite += 1u - fin;
        saturated += fin & (uint32_t)(v >= amax);
    }
    c->nonfinite += nonfinite;
    c->saturated += saturated;
}

/* Pass 1 of a z-score window, over tiled runs: the sums of d = x - K and d²
 * (K: each taxel's first value) and the count of values >= adc_max. Everything
 * is accumulated in double lanes so the loop vectorizes at one width; a NaN/Inf
 * input shows up as a non-finite sum (finite float32 cannot overflow these). */
TE_HOT static void zscore_sums(const te_norm *p, const float *x, int64_t n, int64_t P,
                               const double *restrict Kt, double *restrict a1,
                               double *restrict a2, double *restrict a3) {
    const float amax = p->check_saturation ? p->adc_max : NAN;
    for (int64_t j = 0; j < P; j++) a1[j] = a2[j] = a3[j] = 0.0;
    for (int64_t base = 0; base < n; base += P) {
        const int64_t len = n - base < P ? n - base : P;
        const float *xr = x + base;
        for (int64_t j = 0; j < len; j++) {
            const float v = xr[j];
            const double d = (double)v - Kt[j];
            a1[j] += d;
            a2[j] += d * d;
            a3[j] += v >= amax ? 1.0 : 0.0;
        }
    }
}

TE_HOT static void zscore_sq_dev(const float *x, int64_t n, int64_t P,
                                 const double *restrict mt, double *restrict a2) {
    for (int64_t j = 0; j < P; j++) a2[j] = 0.0;
    for (int64_t base = 0; base < n; base += P) {
        const int64_t len = n - base < P ? n - base : P;
        const float *xr = x + base;
        for (int64_t j = 0; j < len; j++) {
            const double d = (double)xr[j] - mt[j];
            a2[j] += d * d;
        }
    }
}

TE_HOT static void zscore_emit(const te_norm *p, const float *x, int64_t n, int64_t P,
                               const double *restrict mt, const double *restrict it,
                               float *out) {
    const double hi = p->clip, lo = -(double)p->clip;
    for (int64_t base = 0; base < n; base += P) {
        const int64_t len = n - base < P ? n - base : P;
        const float *xr = x + base;
        float *o = out + base;
        for (int64_t j = 0; j < len; j++) {
            double y = ((double)xr[j] - mt[j]) * it[j];
            y = y > hi ? hi : y;
            y = y < lo ? lo : y;
            o[j] = (float)y;
        }
    }
}

/* The same output in float32 lanes (twice the width of double): the mean is split
 * into hi + lo floats, so x - hi is exact near the mean (Sterbenz) and the result
 * keeps float32 precision relative to |y| even for a large offset; only used when
 * 1/sd fits a float comfortably (see zscore_finite). */
TE_HOT static void zscore_emit32(const te_norm *p, const float *x, int64_t n, int64_t P,
                                 const float *restrict mhi, const float *restrict mlo,
                                 const float *restrict itf, float *out) {
    const float hi = p->clip, lo = -p->clip;
    for (int64_t base = 0; base < n; base += P) {
        const int64_t len = n - base < P ? n - base : P;
        const float *xr = x + base;
        float *o = out + base;
        for (int64_t j = 0; j < len; j++) {
            float y = ((xr[j] - mhi[j]) - mlo[j]) * itf[j];
            y = y > hi ? hi : y;
            y = y < lo ? lo : y;
            o[j] = y;
        }
    }
}

/* A window without NaN/Inf (nearly all), in two passes over the data. The shifted
 * one-pass variance S2/n - (S1/n)² loses about log2(1 + (S1/n)²/var) bits, and
 * since K is one of the values, var >= (S1/n)²/n: at most log2(1 + n) bits, 10 for
 * a 1000-step window. Past 2^20 steps that bound is too weak, so a true second
 * pass over (x - mean)² replaces it whenever the ratio could exceed 2^20.
 * Returns 0, or -1 for a window with NaN/Inf, left untouched for the general path.
 */
static int zscore_finite(const te_norm *p, const float *x, int64_t length, float *out,
                         te_counts *c) {
    const int64_t T = p->taxels, n = length * T, P = p->period < n ? p->period : n;
    double *restrict Kt = p->scratch, *restrict a1 = Kt + P, *restrict a2 = a1 + P;
    double *restrict a3 = a2 + P, *restrict s1 = a3 + P, *restrict s2 = s1 + T;
    double *restrict mean = s2 + T, *restrict inv = mean + T;
    double *restrict mt = a3, *restrict it = a1; /* reused once folded */
    for (int64_t r = 0; r < P; r += T)
        for (int64_t t = 0; t < T; t++) Kt[r + t] = x[t];
    zscore_sums(p, x, n, P, Kt, a1, a2, a3);
    fold(a1, P, T, s1);
    fold(a2, P, T, s2);
    int finite = 1;
    for (int64_t t = 0; t < T; t++) finite &= TE_FINITE(s1[t]) & TE_FINITE(s2[t]);
    if (!finite) return -1;
    double saturated = 0.0;
    for (int64_t j = 0; j < P; j++) saturated += a3[j];
    c->saturated += (int64_t)saturated;
    int second_pass = 0;
    for (int64_t t = 0; t < T; t++) {
        const double m1 = s1[t] / (double)length;
        double var = s2[t] / (double)length - m1 * m1;
        var = var > 0.0 ? var : 0.0;
        mean[t] = Kt[t] + m1;
        second_pass |= m1 * m1 > var * 1048576.0;
        s2[t] = var;
    }
    tile(mean, P, T, mt);
    if (second_pass) {
        zscore_sq_dev(x, n, P, mt, a2);
        fold(a2, P, T, s2);
        for (int64_t t = 0; t < T; t++) s2[t] /= (double)length;
    }
    int narrow = 1;
    for (int64_t t = 0; t < T; t++) {
        const double sd = sqrt(s2[t]);
        inv[t] = sd > 0.0 ? 1.0 / sd : 0.0; /* zero variance -> output 0, defined */
        /* float lanes only where nothing can overflow: |x - mean| <= sqrt(L) sd */
        narrow &= (inv[t] < 1e30) & (fabs(mean[t]) + sqrt((double)length) * sd < 1e37);
    }
    if (narrow) {
        /* a2 (P doubles) holds the hi/lo mean tiles, a1 the float 1/sd tile */
        float *restrict mhi = (float *)a2, *restrict mlo = mhi + P, *restrict itf = (float *)a1;
        for (int64_t r = 0; r < P; r += T)
            for (int64_t t = 0; t < T; t++) {
                const float h = (float)mean[t];
                mhi[r + t] = h;
                mlo[r + t] = (float)(mean[t] - (double)h);
                itf[r + t] = (float)inv[t];
            }
        zscore_emit32(p, x, n, P, mhi, mlo, itf, out);
    } else {
        tile(inv, P, T, it);
        zscore_emit(p, x, n, P, mt, it, out);
    }
    return 0;
}

/* Windows holding NaN/Inf: statistics over the finite values of each taxel only;
 * a taxel with none gets mean 0 and variance 0. Row by row: this path is rare. */
static void zscore_general(const te_norm *p, const float *x, int64_t length, float *out) {
    const int64_t T = p->taxels;
    double *restrict K = p->scratch, *restrict sum = K + T, *restrict cnt = sum + T;
    double *restrict mean = cnt + T, *restrict inv = mean + T;
    const double hi = p->clip, lo = -(double)p->clip;
    int64_t missing = T;
    for (int64_t t = 0; t < T; t++) {
        K[t] = NAN;
        sum[t] = 0.0;
        cnt[t] = 0.0;
    }
    for (int64_t i = 0; i < length && missing > 0; i++) {
        for (int64_t t = 0; t < T; t++) {
            const float v = x[i * T + t];
            if (K[t] != K[t] && TE_FINITE(v)) {
                K[t] = v;
                missing--;
            }
        }
    }
    for (int64_t t = 0; t < T; t++)
        if (K[t] != K[t]) K[t] = 0.0;
    for (int64_t i = 0; i < length; i++) {
        const float *xr = x + i * T;
        for (int64_t t = 0; t < T; t++) {
            const float v = xr[t];
            const int fin = TE_FINITE(v);
            sum[t] += fin ? (double)v - K[t] : 0.0;
            cnt[t] += fin ? 1.0 : 0.0;
        }
    }
    for (int64_t t = 0; t < T; t++) {
        mean[t] = K[t] + sum[t] / (cnt[t] > 0.0 ? cnt[t] : 1.0);
        sum[t] = 0.0; /* reused for the sum of squared deviations */
    }
    for (int64_t i = 0; i < length; i++) {
        const float *xr = x + i * T;
        for (int64_t t = 0; t < T; t++) {
            const float v = xr[t];
            const double d = (double)v - mean[t];
            sum[t] += TE_FINITE(v) ? d * d : 0.0;
        }
    }
    for (int64_t t = 0; t < T; t++) {
        const double sd = sqrt(sum[t] / (cnt[t] > 0.0 ? cnt[t] : 1.0));
        inv[t] = sd > 0.0 ? 1.0 / sd : 0.0;
    }
    for (int64_t i = 0; i < length; i++) {
        const float *xr = x + i * T;
        float *o = out + i * T;
        for (int64_t t = 0; t < T; t++) {
            const float v = xr[t];
            double y = ((double)v - mean[t]) * inv[t];
            y = y > hi ? hi : y;
            y = y < lo ? lo : y;
            /* non-finite inputs follow the policy, whatever the statistics say */
            const double nf = v > 0 ? hi : (v < 0 ? lo : 0.0);
            o[t] = (float)(TE_FINITE(v) ? y : nf);
        }
    }
}

/* ---- one window, z-score per taxel over the window, float64 statistics ----
 * Shifted by the first finite value K of each taxel, so a constant taxel gives
 * exactly mean = K, variance 0 and output 0, and a large offset with a tiny
 * signal (1e7 + noise) loses no digits. */
static void norm_zscore(const te_norm *p, const float *x, int64_t length, float *out,
                        te_counts *c) {
    if (zscore_finite(p, x, length, out, c) != 0) {
        count_window(p, x, length * p->taxels, c);
        zscore_general(p, x, length, out);
    }
}

static void norm_window(const te_norm *p, const float *x, int64_t length, float *out,
                        te_counts *c) {
    if (p->mode == TE_ZSCORE)
        norm_zscore(p, x, length, out, c);
    else
        norm_fixed(p, x, length, out, c);
}

static int check_norm(const te_norm *p, int64_t taxels) {
    if (!p || p->taxels != taxels || !p->offset || !p->inv_scale) return TE_EINVAL;
    if (p->taxels < 1 || p->period < p->taxels || p->period % p->taxels) return TE_EINVAL;
    if (p->mode != TE_FIXED && p->mode != TE_ZSCORE) return TE_EINVAL;
    if (p->mode == TE_ZSCORE && !p->scratch) return TE_EINVAL;
    if (!(p->clip > 0.0f) || !TE_FINITE(p->clip)) return TE_EINVAL;
    return TE_OK;
}

/* Convert `count` raw values into float32 (exact for u8/u16). */
static int to_float(const void *src, int32_t dtype, int64_t count, float *dst) {
    switch (dtype) {
    case TE_U8: {
        const uint8_t *s = (const uint8_t *)src;
        for (int64_t i = 0; i < count; i++) dst[i] = (float)s[i];
        return TE_OK;
    }
    case TE_U16: {
        const uint16_t *s = (const uint16_t *)src;
        for (int64_t i = 0; i < count; i++) dst[i] = (float)s[i];
        return TE_OK;
    }
    case TE_F32:
        memcpy(dst, src, (size_t)count * sizeof(float));
        return TE_OK;
    default: /* float64 is narrowed by the wrapper: out-of-range casts are UB in C */
        return TE_EDTYPE;
    }
}

/* Frames and windows come as u8, u16 or f32; only the statistics take f64. */
static size_t dtype_size(int32_t dtype) {
    switch (dtype) {
    case TE_U8: return 1;
    case TE_U16: return 2;
    case TE_F32: return 4;
    default: return 0;
    }
}

/* ------------------------- the contact gate's statistic ------------------------- */

/* numpy's pairwise summation of float32 (pairwise_sum in its umath loops), step for
 * step: below 8 values a plain running sum; up to 128, eight interleaved partial sums
 * combined as a tree, then the remainder; above, halves at a multiple of 8. The
 * reference ContactGate.frame_statistic is x.mean(axis=-1, dtype=float32), which is
 * that sum followed by one float32 division by the count, so taxel means here are
 * the reference's bit for bit (tests/test_preprocess_gate.py holds them to it, frame
 * by frame and at thresholds set on the statistic's own values). */
static float pairwise_sum_f32(const float *a, int64_t n) {
    if (n < 8) {
        float res = -0.0f;
        for (int64_t i = 0; i < n; i++) res += a[i];
        return res;
    }
    if (n <= 128) {
        float r[8];
        for (int j = 0; j < 8; j++) r[j] = a[j];
        int64_t i = 8;
        for (; i < n - n % 8; i += 8)
            for (int j = 0; j < 8; j++) r[j] += a[i + j];
        float res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i];
        return res;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise_sum_f32(a, n2) + pairwise_sum_f32(a + n2, n - n2);
}

static int64_t frames_above(const float *x, int64_t length, int64_t taxels, float threshold) {
    const float count = (float)taxels;
    int64_t above = 0;
    for (int64_t i = 0; i < length; i++)
        above += pairwise_sum_f32(x + i * taxels, taxels) / count > threshold;
    return above;
}

int te_frames_above(const float *x, int64_t windows, int64_t length, int64_t taxels,
                    float threshold, int64_t *out) {
    if (windows < 0 || length < 1 || taxels < 1 || (windows > 0 && (!x || !out)))
        return TE_EINVAL;
    if (length > TE_MAX_WINDOW / taxels) return TE_EINVAL;
    for (int64_t k = 0; k < windows; k++)
        out[k] = frames_above(x + k * length * taxels, length, taxels, threshold);
    return TE_OK;
}

/* ---------------------------------- softmax ----------------------------------- */

int64_t te_softmax(float *z, int64_t rows, int64_t k, int64_t *argmax) {
    if (rows < 0 || k < 1 || (rows > 0 && !z) || (rows > 1 && !argmax)) return TE_EINVAL;
    int64_t first = 0;
    for (int64_t r = 0; r < rows; r++) {
        float *v = z + r * k;
        /* numpy's max propagates NaN */
        float mx = v[0];
        for (int64_t j = 1; j < k && mx == mx; j++) {
            const float x = v[j];
            mx = x != x ? x : (x > mx ? x : mx);
        }
        for (int64_t j = 0; j < k; j++) v[j] = expf(v[j] - mx);
        const float s = pairwise_sum_f32(v, k);
        for (int64_t j = 0; j < k; j++) v[j] /= s;
        int64_t best = 0;
        for (int64_t j = 1; j < k && v[best] == v[best]; j++)
            if (v[j] > v[best] || v[j] != v[j]) best = j;
        if (argmax) argmax[r] = best;
        if (r == 0) first = best;
    }
    return first;
}

/* ------------------------------- baseline tracker ------------------------------ */

/* Frames in: their raw values join the block's sums (exact integer sums for u8/u16, a
 * float64 running sum for f32), and dst gets each frame in float32 minus the drift;
 * a completed block updates the baseline. tracker_run takes r <= block - filled
 * frames (one drift for all of them), so the dtype is switched on once per run and
 * the loops vectorize across taxels with no per-frame overhead; the windower calls
 * it one frame at a time, fused with the conversion it does anyway. The order of
 * every float operation is tactedge/preprocess/baseline_reference.py's. */
static void tracker_block(te_tracker *tr);

#define TE_TRACK_RUN(T_, ACC_, CAST_)                                                  \
    do {                                                                            \
        const T_ *restrict s = (const T_ *)src;                                     \
        for (int64_t i = 0; i < r; i++) {                                           \
            const T_ *restrict si = s + i * T;                                      \
            float *restrict di = dst + i * T;                                       \
            for (int64_t t = 0; t < T; t++) {                                       \
                ACC_[t] += (CAST_)si[t];                                            \
                di[t] = (float)si[t] - drift[t];                                    \
            }                                                                       \
        }                                                                           \
    } while (0)

static inline void tracker_run_n(te_tracker *restrict tr, const void *restrict src,
                                 int32_t dtype, int64_t r, float *restrict dst,
                                 const int64_t T) {
    const float *restrict drift = tr->drift;
    int32_t *restrict ia = tr->iacc;
    double *restrict acc = tr->acc;
    switch (dtype) {
    case TE_U8: TE_TRACK_RUN(uint8_t, ia, int32_t); break;
    case TE_U16: TE_TRACK_RUN(uint16_t, ia, int32_t); break;
    default: TE_TRACK_RUN(float, acc, double); /* TE_F32, checked by the callers */
    }
    tr->filled += r;
    if (tr->filled == tr->block) tracker_block(tr);
}

/* The default skin's 16 taxels get loops of known length (the sums stay in registers
 * across the frames of a run); any other count, the same code with a run-time length. */
static void tracker_run(te_tracker *restrict tr, const void *restrict src, int32_t dtype,
                        int64_t r, float *restrict dst) {
    if (tr->taxels == 16)
        tracker_run_n(tr, src, dtype, r, dst, 16);
    else
        tracker_run_n(tr, src, dtype, r, dst, tr->taxels);
}

static void tracker_block(te_tracker *tr) {
    const int64_t T = tr->taxels;
    const double ik = tr->inv_block;
    double *restrict b = tr->baseline, *restrict acc = tr->acc, *restrict w = tr->work;
    int32_t *restrict ia = tr->iacc;
    const double *restrict ref = tr->reference, *restrict off = tr->offset;
    const double *restrict inv = tr->inv_scale;
    for (int64_t t = 0; t < T; t++) { /* vectorizes; the in-order sum below cannot */
        const double m = ((double)ia[t] + acc[t]) * ik;
        acc[t] = m; /* the block's mean from here on */
        w[t] = ((m - (b[t] - ref[t])) - off[t]) * inv[t];
    }
    double s = 0.0;
    for (int64_t t = 0; t < T; t++) s += w[t];
    s = s / (double)T;
    tr->blocks++;
    const int contact = !(s <= tr->threshold); /* NaN: contact */
    tr->last_contact = contact;
    if (contact) {
        tr->hold = tr->hold_max;
        tr->contact_blocks++;
    } else if (tr->hold > 0) {
        tr->hold--;
        tr->hold_blocks++;
    } else {
        /* the start-up calibration: the running mean of its blocks, unbounded; then the
           slow average at a bounded rate */
        const int acquiring = tr->acquired < tr->acquire_max;
        const double alpha = acquiring ? 1.0 / (double)(tr->acquired + 1) : tr->alpha;
        const double step = acquiring ? HUGE_VAL : tr->step, band = tr->band;
        int64_t skips = 0;
        for (int64_t t = 0; t < T; t++) { /* branch-free: it vectorizes */
            const double d = acc[t] - b[t];
            const int fin = TE_FINITE(d), ok = fin & (d <= band);
            skips += fin & !ok;
            double u = d * alpha;
            u = u < -step ? -step : u;
            u = u > step ? step : u;
            b[t] = ok ? b[t] + u : b[t];
        }
        tr->band_skips += skips;
        tr->updates++;
        tr->acquired += acquiring;
    }
    for (int64_t t = 0; t < T; t++) {
        tr->drift[t] = (float)(b[t] - ref[t]);
        acc[t] = 0.0;
        ia[t] = 0;
    }
    tr->filled = 0;
}

static int tracker_ok(const te_tracker *tr) { return tr && tr->magic == TE_MAGIC; }

int te_tracker_init(te_tracker *tr) {
    if (!tr || tr->taxels < 1 || tr->block < 1 || tr->block > TE_TRACKER_MAX_BLOCK ||
        tr->hold_max < 0 || tr->acquire_max < 0)
        return TE_EINVAL;
    if (!tr->reference || !tr->offset || !tr->inv_scale || !tr->baseline || !tr->iacc ||
        !tr->acc || !tr->work || !tr->drift)
        return TE_EINVAL;
    if (!(tr->inv_block > 0.0) || !TE_FINITE(tr->inv_block)) return TE_EINVAL;
    if (!(tr->alpha > 0.0 && tr->alpha <= 1.0) || !(tr->step > 0.0) || !TE_FINITE(tr->step) ||
        !(tr->band > 0.0) || !TE_FINITE(tr->band) || !TE_FINITE(tr->threshold))
        return TE_EINVAL;
    tr->magic = TE_MAGIC;
    te_tracker_reset(tr);
    tr->blocks = tr->updates = tr->contact_blocks = tr->hold_blocks = tr->band_skips = 0;
    return TE_OK;
}

void te_tracker_reset(te_tracker *tr) {
    if (!tracker_ok(tr)) return;
    for (int64_t t = 0; t < tr->taxels; t++) {
        tr->baseline[t] = tr->reference[t];
        tr->iacc[t] = 0;
        tr->acc[t] = 0.0;
        tr->drift[t] = 0.0f;
    }
    tr->filled = 0;
    tr->hold = 0;
    tr->acquired = 0;
    tr->last_contact = 0;
}

int te_tracker_push(te_tracker *tr, const void *frames, int32_t dtype, int64_t n, float *out) {
    if (!tracker_ok(tr)) return TE_ESTATE;
    if (n < 0 || (n > 0 && (!frames || !out))) return TE_EINVAL;
    const size_t isz = dtype_size(dtype);
    if (!isz) return TE_EDTYPE;
    const int64_t T = tr->taxels;
    const char *src = (const char *)frames;
    for (int64_t i = 0; i < n;) {
        const int64_t r = n - i < tr->block - tr->filled ? n - i : tr->block - tr->filled;
        tracker_run(tr, src + (size_t)i * (size_t)T * isz, dtype, r, out + i * T);
        i += r;
    }
    return TE_OK;
}

/* ---------------------------------- windower ---------------------------------- */

int te_windower_init(te_windower *w, int64_t length, int64_t stride, int64_t taxels,
                     float *ring) {
    if (!w || !ring || length < 1 || stride < 1 || taxels < 1) return TE_EINVAL;
    if (length > TE_MAX_WINDOW / taxels) return TE_EINVAL;
    w->length = length;
    w->stride = stride;
    w->taxels = taxels;
    w->ring = ring;
    w->magic = TE_MAGIC;
    te_windower_reset(w);
    return TE_OK;
}

void te_windower_reset(te_windower *w) {
    if (!w || w->magic != TE_MAGIC) return;
    w->count = 0;
    w->head = 0;
    w->last_gap = 0;
}

void te_windower_mark_gap(te_windower *w) {
    /* A gap before the very first frame separates nothing. */
    if (w && w->magic == TE_MAGIC && w->count > 0) w->last_gap = w->count;
}

/* Windows end (exclusively) at frame counts e = L, L + S, L + 2S, ... */
int64_t te_windower_count(const te_windower *w, int64_t n) {
    if (!w || w->magic != TE_MAGIC) return TE_ESTATE;
    if (n < 0) return TE_EINVAL;
    const int64_t L = w->length, S = w->stride, first = w->count + 1, last = w->count + n;
    const int64_t e0 = first <= L ? L : L + ((first - L) + S - 1) / S * S;
    return e0 > last ? 0 : (last - e0) / S + 1;
}

int64_t te_windower_push(te_windower *w, const void *frames, int32_t dtype, int64_t n,
                         float *out, int64_t capacity, int64_t *ends, uint8_t *spans_gap,
                         const te_norm *norm, te_counts *counts) {
    return te_windower_push_gated(w, frames, dtype, n, out, capacity, ends, spans_gap, norm,
                                  counts, NULL, NULL);
}

int64_t te_windower_push_gated(te_windower *w, const void *frames, int32_t dtype, int64_t n,
                               float *out, int64_t capacity, int64_t *ends,
                               uint8_t *spans_gap, const te_norm *norm, te_counts *counts,
                               const float *frame_threshold, int64_t *frames_above_out) {
    return te_windower_push_tracked(w, frames, dtype, n, out, capacity, ends, spans_gap, norm,
                                    counts, frame_threshold, frames_above_out, NULL);
}

int64_t te_windower_push_tracked(te_windower *w, const void *frames, int32_t dtype, int64_t n,
                                 float *out, int64_t capacity, int64_t *ends,
                                 uint8_t *spans_gap, const te_norm *norm, te_counts *counts,
                                 const float *frame_threshold, int64_t *frames_above_out,
                                 te_tracker *tracker) {
    if (!w || w->magic != TE_MAGIC) return TE_ESTATE;
    if (tracker && (!tracker_ok(tracker) || tracker->taxels != w->taxels)) return TE_EINVAL;
    if (n < 0 || (n > 0 && !frames)) return TE_EINVAL;
    const size_t isz = dtype_size(dtype);
    if (!isz) return TE_EDTYPE;
    const int64_t need = te_windower_count(w, n);
    if (need > capacity) return TE_ESIZE;
    if (need > 0 && (!out || !ends || !spans_gap)) return TE_EINVAL;
    if (norm && (check_norm(norm, w->taxels) != TE_OK || !counts)) return TE_EINVAL;
    if (need > 0 && frame_threshold && !frames_above_out) return TE_EINVAL;

    const int64_t L = w->length, S = w->stride, T = w->taxels;
    const size_t wbytes = (size_t)L * (size_t)T * sizeof(float);
    const char *src = (const char *)frames;
    int64_t m = 0;
    /* Frames go in runs that end at the ring's wrap, at the next window and (tracked)
     * at the tracker's next block: one conversion and one copy into the ring's second
     * half per run instead of per frame. */
    for (int64_t i = 0; i < n;) {
        const int64_t c = w->count;
        const int64_t next = c < L ? L : L + ((c - L) / S + 1) * S; /* next window end */
        int64_t r = n - i;
        r = r < L - w->head ? r : L - w->head;
        r = r < next - c ? r : next - c;
        if (tracker) r = r < tracker->block - tracker->filled ? r : tracker->block - tracker->filled;
        float *slot = w->ring + w->head * T;
        const char *s = src + (size_t)i * (size_t)T * isz;
        if (tracker)
            tracker_run(tracker, s, dtype, r, slot);
        else
            to_float(s, dtype, r * T, slot);
        memcpy(slot + L * T, slot, (size_t)(r * T) * sizeof(float));
        w->head = w->head + r == L ? 0 : w->head + r;
        w->count += r;
        i += r;
        const int64_t e = w->count;
        if (e == next) {
            const float *win = w->ring + w->head * T; /* oldest first, contiguous */
            float *dst = out + m * L * T;
            if (norm)
                norm_window(norm, win, L, dst, counts);
            else
                memcpy(dst, win, wbytes);
            if (frame_threshold) frames_above_out[m] = frames_above(dst, L, T, *frame_threshold);
            ends[m] = e;
            spans_gap[m] = w->last_gap > e - L;
            m++;
        }
    }
    return m;
}

/* -------------------------------- normalizer --------------------------------- */

int te_normalize(const te_norm *norm, const void *x, int32_t dtype, int64_t windows,
                 int64_t length, float *out, te_counts *counts) {
    if (check_norm(norm, norm ? norm->taxels : 0) != TE_OK || !counts) return TE_EINVAL;
    if (windows < 0 || length < 1 || (windows > 0 && (!x || !out))) return TE_EINVAL;
    if (length > TE_MAX_WINDOW / norm->taxels) return TE_EINVAL;
    const size_t isz = dtype_size(dtype);
    if (!isz) return TE_EDTYPE;
    const int64_t per = length * norm->taxels;
    const char *src = (const char *)x;
    for (int64_t k = 0; k < windows; k++) {
        float *dst = out + k * per;
        if (dtype == TE_F32) {
            norm_window(norm, (const float *)src + k * per, length, dst, counts);
        } else {
            /* Raw integers: widen into the output window, then normalize in place. */
            to_float(src + (size_t)(k * per) * isz, dtype, per, dst);
            norm_window(norm, dst, length, dst, counts);
        }
    }
    return TE_OK;
}

/* ----------------------------- running statistics ---------------------------- */

#define TE_WELFORD(T_, src_)                                                         \
    do {                                                                            \
        const T_ *s = (const T_ *)(src_);                                           \
        for (int64_t i = 0; i < nframes; i++) {                                     \
            for (int64_t t = 0; t < taxels; t++) {                                  \
                const double v = (double)s[i * taxels + t];                         \
                if (!TE_FINITE(v)) {                                                \
                    bad++;                                                          \
                    continue;                                                       \
                }                                                                   \
                if (n[t] == 0) {                                                    \
                    shift[t] = v;                                                   \
                    mean[t] = 0.0;                                                  \
                    m2[t] = 0.0;                                                    \
                }                                                                   \
                const double u = v - shift[t];                                      \
                const double d = u - mean[t];                                       \
                n[t] += 1;                                                          \
                mean[t] += d / (double)n[t];                                        \
                m2[t] += d * (u - mean[t]);                                         \
            }                                                                       \
        }                                                                           \
    } while (0)

int te_stats_update(int64_t taxels, int64_t *n, double *shift, double *mean, double *m2,
                    const void *frames, int32_t dtype, int64_t nframes, int64_t *nonfinite) {
    if (taxels < 1 || nframes < 0 || !n || !shift || !mean || !m2 || !nonfinite)
        return TE_EINVAL;
    if (nframes > 0 && !frames) return TE_EINVAL;
    int64_t bad = 0;
    switch (dtype) {
    case TE_U8: TE_WELFORD(uint8_t, frames); break;
    case TE_U16: TE_WELFORD(uint16_t, frames); break;
    case TE_F32: TE_WELFORD(float, frames); break;
    case TE_F64: TE_WELFORD(double, frames); break;
    default: return TE_EDTYPE;
    }
    *nonfinite += bad;
    return TE_OK;
}

/* Chan et al.'s parallel combine, block after block: merging k summaries costs
 * O(k * taxels), which is how 1e9 frames are accounted for in milliseconds. */
int te_stats_merge(int64_t taxels, int64_t *n, double *shift, double *mean, double *m2,
                   const int64_t *nb, const double *meanb, const double *m2b, int64_t blocks) {
    if (taxels < 1 || blocks < 0 || !n || !shift || !mean || !m2) return TE_EINVAL;
    if (blocks > 0 && (!nb || !meanb || !m2b)) return TE_EINVAL;
    for (int64_t j = 0; j < blocks * taxels; j++) /* refuse before touching the state */
        if (nb[j] < 0) return TE_EINVAL;
    for (int64_t k = 0; k < blocks; k++) {
        for (int64_t t = 0; t < taxels; t++) {
            const int64_t j = k * taxels + t;
            const int64_t na = n[t], b = nb[j];
            if (b == 0) continue;
            if (na == 0) {
                n[t] = b;
                shift[t] = meanb[j];
                mean[t] = 0.0;
                m2[t] = m2b[j];
                continue;
            }
            const double nt = (double)na + (double)b;
            const double d = (meanb[j] - shift[t]) - mean[t];
            mean[t] += d * ((double)b / nt);
            m2[t] += m2b[j] + d * d * ((double)na * (double)b / nt);
            n[t] = na + b;
        }
    }
    return TE_OK;
}
