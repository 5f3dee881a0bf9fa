/*
 * tactedge peak microbenchmark: the multiply-accumulate throughput one core sustains.
 *
 * Each kernel runs independent chains of one vector instruction (FMA, VPDPBUSD,
 * VPMADDUBSW + VPMADDWD, AMX TDPBUSD) over operands held in registers, so that
 * nothing but the execution units bounds it: what it measures is the ceiling a
 * real kernel (onnxruntime's MLAS) can approach, never pass. Kernels are compiled
 * with per-function target attributes and chosen at run time from CPUID and the
 * OS's saved-state mask (XCR0), so one portable build runs everywhere; a kernel
 * this CPU or OS cannot run reports 0 MACs and is never executed.
 *
 * The block between the cffi markers is the cffi cdef (csrc/build_peak.py).
 */
#ifndef TACTEDGE_PEAK_H
#define TACTEDGE_PEAK_H

#include <stdint.h>

/* cffi:begin */
/* Bumped whenever a kernel or these declarations change (a stale build is refused). */
#define TE_PEAK_VERSION 10000

enum te_peak_kernel {
    TE_PEAK_FP32_PORTABLE = 0,  /* plain C, 16 independent sums (what -O3 makes of it) */
    TE_PEAK_FP32_AVX2_FMA = 1,  /* VFMADD231PS ymm: 8 MACs */
    TE_PEAK_FP32_AVX512 = 2,    /* VFMADD231PS zmm: 16 MACs */
    TE_PEAK_INT8_PORTABLE = 3,  /* plain C int8 x int8 -> int32 */
    TE_PEAK_INT8_AVX2 = 4,      /* VPMADDUBSW + VPMADDWD + VPADDD ymm: 32 MACs */
    TE_PEAK_INT8_AVX512BW = 5,  /* the same on zmm: 64 MACs */
    TE_PEAK_INT8_AVXVNNI = 6,   /* VPDPBUSD ymm (AVX-VNNI): 32 MACs */
    TE_PEAK_INT8_AVX512VNNI = 7,/* VPDPBUSD zmm (AVX-512 VNNI): 64 MACs */
    TE_PEAK_INT8_AMX = 8,       /* TDPBUSD 16x16x64 tiles (AMX-INT8): 16384 MACs */
    TE_PEAK_KERNELS = 9
};

/* 1 where this CPU and OS can run kernel k (AMX: also once the kernel grants the
 * tile state to this process), else 0. */
int te_peak_supported(int kernel);

/* Runs kernel k for `iters` iterations; returns the MACs done (0: not supported
 * here, nothing run). *sink receives a value computed from the accumulators so
 * that no compiler can drop the work. */
uint64_t te_peak_run(int kernel, uint64_t iters, int64_t *sink);

/* MACs one iteration of kernel k does. */
uint64_t te_peak_macs_per_iter(int kernel);

int te_peak_version(void);
/* cffi:end */

#endif
