/*
 * tactedge C preprocessing core. Semantics are defined by, and tested against,
 * the numpy twin in tactedge/_preprocess_ref.py; keep the two in step.
 *
 * Non-finite policy (both modes): NaN -> 0, +Inf -> +clip, -Inf -> -clip, and
 * every such input value is counted. Arithmetic order is chosen to match the
 * numpy reference operation for operation (float32 for fixed mode, float64 for
 * z-score), which is why -ffp-contract=off is part of the build.
 */
#include "tactedge_core.h"

#include <math.h>
#include <stddef.h>
#include <string.h>

#define TE_MAGIC 0x54454357 /* "TECW": set by init, checked by every call */

int te_version(void) { return TE_VERSION; }

const char *te_version_string(void) { return "tactedge-core 1.0.0"; }

/* x - x is 0 exactly for finite x and NaN for +-Inf/NaN; unlike isfinite() it
 * vectorizes under plain -O3 without -ffast-math. */
#define TE_FINITE(v) ((v) - (v) == 0)

/* ---- one window, fixed mode: y = clip((x - offset) * inv_scale), float32 ---- */
static void norm_fixed(const te_norm *p, const float *x, int64_t length, float *out,
                       te_counts *c) {
    const int64_t T = p->taxels;
    const float *off = p->offset, *inv = p->inv_scale;
    const float hi = p->clip, lo = -p->clip;
    /* NaN never compares >=, so a disabled check needs no branch in the loop. */
    const float amax = p->check_saturation ? p->adc_max : NAN;
    int64_t nonfinite = 0, saturated = 0;
    for (int64_t i = 0; i < length; i++) {
        const float *xr = x + i * T;
        float *o = out + i * T;
        for (int64_t t = 0; t < T; t++) {
            const float v = xr[t];
            const int fin = TE_FINITE(v);
            nonfinite += !fin;
            saturated += fin & (v >= amax);
            float y = (v - off[t]) * inv[t];
            y = y > hi ? hi : y;
            y = y < lo ? lo : y;
            o[t] = y == y ? y : 0.0f; /* NaN in -> NaN here -> 0 */
        }
    }
    c->nonfinite += nonfinite;
    c->saturated += saturated;
}

/* ---- one window, z-score per taxel over the window, float64 statistics ----
 * Shifted two-pass: the first finite value K of each taxel is subtracted before
 * summing, so a constant taxel gives exactly mean = K, variance 0 and output 0,
 * and a large offset with a tiny signal (1e7 + noise) loses no digits. */
static void norm_zscore(const te_norm *p, const float *x, int64_t length, float *out,
                        te_counts *c) {
    const int64_t T = p->taxels;
    double *K = p->scratch, *sum = K + T, *cnt = sum + T, *mean = cnt + T, *inv = mean + T;
    const double hi = p->clip, lo = -(double)p->clip;
    const float amax = p->check_saturation ? p->adc_max : NAN;
    int64_t nonfinite = 0, saturated = 0;

    int64_t missing = T;
    for (int64_t t = 0; t < T; t++) {
        K[t] = NAN;
        sum[t] = 0.0;
        cnt[t] = 0.0;
        mean[t] = 0.0;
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
            nonfinite += !fin;
            saturated += fin & (v >= amax);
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
        inv[t] = sd > 0.0 ? 1.0 / sd : 0.0; /* zero variance -> output 0, defined */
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
    c->nonfinite += nonfinite;
    c->saturated += saturated;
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
    if (p->mode != TE_FIXED && p->mode != TE_ZSCORE) return TE_EINVAL;
    if (p->mode == TE_ZSCORE && !p->scratch) return TE_EINVAL;
    if (!(p->clip > 0.0f) || !TE_FINITE(p->clip)) return TE_EINVAL;
    return TE_OK;
}

/* Convert `n` frames of `T` taxels from raw units into float32 (exact for u8/u16). */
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
    case TE_F64: {
        const double *s = (const double *)src;
        for (int64_t i = 0; i < count; i++) dst[i] = (float)s[i];
        return TE_OK;
    }
    default:
        return TE_EDTYPE;
    }
}

static size_t dtype_size(int32_t dtype) {
    switch (dtype) {
    case TE_U8: return 1;
    case TE_U16: return 2;
    case TE_F32: return 4;
    case TE_F64: return 8;
    default: return 0;
    }
}

/* ---------------------------------- windower ---------------------------------- */

int te_windower_init(te_windower *w, int64_t length, int64_t stride, int64_t taxels,
                     float *ring) {
    if (!w || !ring || length < 1 || stride < 1 || taxels < 1) return TE_EINVAL;
    if (length > INT64_MAX / 2 / taxels) return TE_EINVAL;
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
    if (!w || w->magic != TE_MAGIC) return TE_ESTATE;
    if (n < 0 || (n > 0 && !frames)) return TE_EINVAL;
    const size_t isz = dtype_size(dtype);
    if (!isz) return TE_EDTYPE;
    const int64_t need = te_windower_count(w, n);
    if (need > capacity) return TE_ESIZE;
    if (need > 0 && (!out || !ends || !spans_gap)) return TE_EINVAL;
    if (norm && (check_norm(norm, w->taxels) != TE_OK || !counts)) return TE_EINVAL;

    const int64_t L = w->length, S = w->stride, T = w->taxels;
    const size_t wbytes = (size_t)L * (size_t)T * sizeof(float);
    const char *src = (const char *)frames;
    int64_t m = 0;
    for (int64_t i = 0; i < n; i++) {
        float *slot = w->ring + w->head * T;
        to_float(src + (size_t)i * (size_t)T * isz, dtype, T, slot);
        memcpy(slot + L * T, slot, (size_t)T * sizeof(float));
        w->head = w->head + 1 == L ? 0 : w->head + 1;
        w->count++;
        const int64_t e = w->count;
        if (e >= L && (e - L) % S == 0) {
            const float *win = w->ring + w->head * T; /* oldest first, contiguous */
            float *dst = out + m * L * T;
            if (norm)
                norm_window(norm, win, L, dst, counts);
            else
                memcpy(dst, win, wbytes);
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
    for (int64_t k = 0; k < blocks; k++) {
        for (int64_t t = 0; t < taxels; t++) {
            const int64_t j = k * taxels + t;
            const int64_t na = n[t], b = nb[j];
            if (b < 0) return TE_EINVAL;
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
