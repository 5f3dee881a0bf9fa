/*
 * tactedge C preprocessing core: windowing, normalization, baseline tracking, running
 * statistics.
 *
 * C99, libc/libm only. The core never allocates: every buffer (ring, output,
 * scratch, accumulators) is owned by the Python wrapper (tactedge/preprocess/__init__.py)
 * and handed in by pointer, so lifetimes are numpy's and a failed call leaves
 * nothing behind. Functions return TE_OK (0) or a negative te_status; counting
 * functions return a count (>= 0) or a negative te_status.
 *
 * The block between the cffi markers is read verbatim by csrc/build_core.py as
 * the cffi cdef, so it must stay within what cffi parses (no expressions in
 * #define, no other preprocessor lines).
 */
#ifndef TACTEDGE_CORE_H
#define TACTEDGE_CORE_H

#include <stdint.h>

/* cffi:begin */
/* Bumped whenever the C semantics or these declarations change; the wrapper
 * refuses a compiled core whose version it does not expect (a stale build). */
#define TE_VERSION 10200

enum te_status {
    TE_OK = 0,
    TE_EINVAL = -1,   /* a size or parameter out of range */
    TE_EDTYPE = -2,   /* unknown input dtype code */
    TE_ESIZE = -3,    /* the output buffer is smaller than the call needs */
    TE_ESTATE = -4    /* a state struct that was never initialised */
};

enum te_dtype { TE_U8 = 1, TE_U16 = 2, TE_F32 = 3, TE_F64 = 4 };

#define TE_TRACKER_MAX_BLOCK 32768

enum te_mode { TE_FIXED = 1, TE_ZSCORE = 2 };

/* Normalization parameters. offset and inv_scale are tiled: `period` values (a
 * multiple of taxels, e.g. 256), entry j for taxel j % taxels, so the hot loops run
 * over long contiguous runs instead of one short row at a time. inv_scale is
 * 1/scale rounded to float32, computed once by the wrapper so the C path and the
 * numpy reference multiply by the very same number.
 * scratch: 4 * period + 5 * taxels doubles (z-score per-window statistics). */
typedef struct {
    int32_t mode;
    int32_t check_saturation;  /* 0: adc_max disabled */
    int64_t taxels;
    int64_t period;
    const float *offset;
    const float *inv_scale;
    float clip;
    float adc_max;
    double *scratch;
} te_norm;

typedef struct {
    int64_t nonfinite;   /* NaN/Inf input values met (and replaced) */
    int64_t saturated;   /* finite input values >= adc_max */
} te_counts;

/* Ring of the last `length` frames, stored twice (2 * length * taxels floats)
 * so that every window is one contiguous [length, taxels] block. */
typedef struct {
    int64_t length;
    int64_t stride;
    int64_t taxels;
    int64_t count;      /* frames pushed since init/reset */
    int64_t head;       /* ring slot of the oldest of the last `length` frames */
    int64_t last_gap;   /* index of the first frame after the latest gap; 0: none */
    float *ring;
    int32_t magic;
} te_windower;

/* Per-taxel no-contact baseline tracker (semantics: tactedge/preprocess/baseline_reference.py).
 * Every array is [taxels], owned by the wrapper: reference, offset and inv_scale are
 * read; baseline, iacc / acc (the block's running sums of integer and of float32
 * frames) and drift (float32(baseline - reference), what each frame has removed) are
 * the state. A block holds at most TE_TRACKER_MAX_BLOCK frames (iacc cannot wrap). */
typedef struct {
    int64_t taxels;
    int64_t block;          /* frames per update */
    int64_t hold_max;       /* blocks frozen after a contact block */
    int64_t acquire_max;    /* after a reset, this many no-contact blocks set the baseline
                               to their running mean (no rate bound): the start-up calibration */
    double inv_block;       /* 1 / block: m = block sum * inv_block */
    double alpha;           /* slow average: b += clamp((m - b) * alpha, +-step) */
    double step;
    double band;            /* m - b above it: the taxel is pressed, not updated */
    double threshold;       /* the contact gate's frame_threshold (normalized units) */
    const double *reference;
    const double *offset;
    const double *inv_scale;
    double *baseline;
    int32_t *iacc;
    double *acc;
    double *work;           /* [taxels] scratch of the block update */
    float *drift;
    int64_t filled;         /* frames in the current block */
    int64_t hold;           /* blocks of hold left */
    int64_t acquired;       /* start-up calibration blocks taken since the reset */
    int32_t last_contact;   /* the last completed block was in contact */
    int32_t magic;
    int64_t blocks, updates, contact_blocks, hold_blocks, band_skips;
} te_tracker;

int te_version(void);
const char *te_version_string(void);

int te_windower_init(te_windower *w, int64_t length, int64_t stride, int64_t taxels, float *ring);
void te_windower_reset(te_windower *w);
void te_windower_mark_gap(te_windower *w);
int64_t te_windower_count(const te_windower *w, int64_t n);
int64_t te_windower_push(te_windower *w, const void *frames, int32_t dtype, int64_t n,
                         float *out, int64_t capacity, int64_t *ends, uint8_t *spans_gap,
                         const te_norm *norm, te_counts *counts);

/* The same push, with the contact gate's per-frame statistic fused into the emit:
 * when frame_threshold is not NULL, frames_above[i] counts the frames of window i
 * whose mean over taxels of the emitted (normalized) values exceeds
 * *frame_threshold. The mean is numpy's x.mean(axis=-1, dtype=float32) operation
 * for operation (see te_frames_above), so the count equals the reference's. */
int64_t te_windower_push_gated(te_windower *w, const void *frames, int32_t dtype, int64_t n,
                               float *out, int64_t capacity, int64_t *ends,
                               uint8_t *spans_gap, const te_norm *norm, te_counts *counts,
                               const float *frame_threshold, int64_t *frames_above);

int te_tracker_init(te_tracker *tr);  /* fields set by the caller; state reset */
void te_tracker_reset(te_tracker *tr);
/* frames [n, taxels] (u8/u16/f32) -> out [n, taxels] float32, the frames minus their drift */
int te_tracker_push(te_tracker *tr, const void *frames, int32_t dtype, int64_t n, float *out);

/* te_windower_push_gated with every frame passed through tracker (NULL: none) on its way
 * into the ring: the windows are of the tracked frames. */
int64_t te_windower_push_tracked(te_windower *w, const void *frames, int32_t dtype, int64_t n,
                                 float *out, int64_t capacity, int64_t *ends,
                                 uint8_t *spans_gap, const te_norm *norm, te_counts *counts,
                                 const float *frame_threshold, int64_t *frames_above,
                                 te_tracker *tracker);

/* For windows x [windows, length, taxels] (float32): out[i] = the number of frames of
 * window i whose taxel mean exceeds threshold. */
int te_frames_above(const float *x, int64_t windows, int64_t length, int64_t taxels,
                    float threshold, int64_t *out);

/* Row-wise softmax in place, z [rows, k] float32, as the numpy reference computes it
 * (z - max, exp, pairwise sum, divide; libm's expf may differ from numpy's exp in the
 * last bit), and argmax[r] = numpy's argmax of row r's probabilities (the first
 * maximum; the first NaN if any). Returns row 0's argmax (0 for no rows) or a
 * negative te_status; argmax may be NULL for a single row. */
int64_t te_softmax(float *z, int64_t rows, int64_t k, int64_t *argmax);

int te_normalize(const te_norm *norm, const void *x, int32_t dtype, int64_t windows,
                 int64_t length, float *out, te_counts *counts);

/* Running statistics per taxel: n finite values, shift (the first finite value,
 * so large offsets cost no digits), mean of (x - shift), m2 = sum of squared
 * deviations. Block means passed to te_stats_merge are absolute. */
int te_stats_update(int64_t taxels, int64_t *n, double *shift, double *mean, double *m2,
                    const void *frames, int32_t dtype, int64_t nframes, int64_t *nonfinite);
int te_stats_merge(int64_t taxels, int64_t *n, double *shift, double *mean, double *m2,
                   const int64_t *nb, const double *meanb, const double *m2b, int64_t blocks);
/* cffi:end */

#endif /* TACTEDGE_CORE_H */
