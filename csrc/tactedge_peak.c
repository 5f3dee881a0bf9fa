/* tactedge peak microbenchmark; see tactedge_peak.h for what and why. */
#define _GNU_SOURCE /* syscall() for the AMX permission request */
#include "tactedge_peak.h"

#include <stddef.h>
#include <string.h>

#if (defined(__x86_64__) || defined(__i386__)) && (defined(__GNUC__) || defined(__clang__))
#define TE_PEAK_X86 1
#include <cpuid.h>
#include <immintrin.h>
#if defined(__linux__)
#include <sys/syscall.h>
#include <unistd.h>
#endif
#else
#define TE_PEAK_X86 0
#endif

/* Independent accumulators per kernel: more than latency x issue ports of any
 * current core (FMA / VPDPBUSD: 4-5 cycles on 2 ports), so the chains never stall.
 * They are spelled out as twelve named variables (EACH): an array of vectors
 * indexed in a loop is kept on the stack by gcc, and the store-load chain through
 * memory, not the execution units, would then be what is measured. */
#define CHAINS 12
#define EACH(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9) X(10) X(11)
/* The three-instruction int8 sequence carries only a 1-cycle add from one
 * iteration to the next; six chains keep its temporaries in 16 registers (AVX2). */
#define CHAINS3 6
#define EACH3(X) X(0) X(1) X(2) X(3) X(4) X(5)
/* An empty asm that "changes" v: the compiler may neither merge chains that start
 * equal nor hoist an operand's products out of the loop (no instruction is emitted). */
#define OPAQUE(v) __asm__("" : "+v"(v))

int te_peak_version(void) { return TE_PEAK_VERSION; }

/* ---------------------------------------------------------------- portable */

/* Sixteen named accumulators (an array would be kept in memory across iterations);
 * the multiplier is read from a volatile each iteration so that the products cannot
 * be hoisted out of the loop. gcc's vectorizer packs the chains where it can. */
#define EACH16(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) \
    X(8) X(9) X(10) X(11) X(12) X(13) X(14) X(15)

static uint64_t fp32_portable(uint64_t iters, int64_t *sink) {
    volatile float vx = 1.0000001f;
#define DECL(j) float c##j = (float)(j), b##j = 1e-9f * (float)((j) + 1);
    EACH16(DECL)
#undef DECL
    for (uint64_t i = 0; i < iters; i++) {
        float x = vx;
#define STEP(j) c##j += x * b##j;
        EACH16(STEP)
#undef STEP
    }
    float s = 0.0f;
#define FOLD(j) s += c##j;
    EACH16(FOLD)
#undef FOLD
    *sink = (int64_t)s;
    return iters * 16u;
}

/* A 64-element int8 dot product per iteration into one int32 sum (the reduction
 * gcc vectorizes); the volatile byte mixed into one operand keeps it in the loop. */
static uint64_t int8_portable(uint64_t iters, int64_t *sink) {
    volatile int8_t vx = 1;
    int8_t a[64], b[64];
    for (int j = 0; j < 64; j++) {
        a[j] = (int8_t)(j - 32);
        b[j] = (int8_t)(3 - j % 7);
    }
    int32_t s = 0;
    for (uint64_t i = 0; i < iters; i++) {
        int8_t x = vx;
        for (int j = 0; j < 64; j++) s += (int32_t)(int8_t)(a[j] ^ x) * (int32_t)b[j];
    }
    *sink = s;
    return iters * 64u;
}

#if TE_PEAK_X86

/* ---------------------------------------------------------------- CPU detection */

enum { F_AVX2 = 1, F_FMA = 2, F_AVX512F = 4, F_AVX512BW = 8, F_AVX512VNNI = 16,
       F_AVXVNNI = 32, F_AMXINT8 = 64, F_OS_AVX = 128, F_OS_AVX512 = 256, F_OS_AMX = 512 };

__attribute__((target("xsave")))
static uint64_t xcr0(void) { return (uint64_t)_xgetbv(0); }

static unsigned features(void) {
    static unsigned cached = 0, done = 0;
    if (done) return cached;
    unsigned a, b, c, d, f = 0;
    if (__get_cpuid(1, &a, &b, &c, &d)) {
        if (c & (1u << 12)) f |= F_FMA;
        if ((c & (1u << 27)) && (c & (1u << 28))) { /* OSXSAVE and AVX */
            uint64_t x = xcr0();
            if ((x & 0x6) == 0x6) f |= F_OS_AVX;
            if ((x & 0xE6) == 0xE6) f |= F_OS_AVX512;
            if ((x & 0x60000) == 0x60000) f |= F_OS_AMX;
        }
    }
    if (__get_cpuid_max(0, NULL) >= 7) {
        __cpuid_count(7, 0, a, b, c, d);
        if (b & (1u << 5)) f |= F_AVX2;
        if (b & (1u << 16)) f |= F_AVX512F;
        if (b & (1u << 30)) f |= F_AVX512BW;
        if (c & (1u << 11)) f |= F_AVX512VNNI;
        if ((d & (1u << 24)) && (d & (1u << 25))) f |= F_AMXINT8; /* AMX-TILE, AMX-INT8 */
        unsigned sub = a;
        if (sub >= 1) {
            __cpuid_count(7, 1, a, b, c, d);
            if (a & (1u << 4)) f |= F_AVXVNNI;
        }
    }
    cached = f;
    done = 1;
    return f;
}

/* Linux hands the AMX tile data state to a process only on request. */
static int amx_granted(void) {
#if defined(__linux__) && defined(SYS_arch_prctl)
    static int state = -1;
    if (state < 0) state = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */,
                                   18 /* XFEATURE_XTILEDATA */) == 0;
    return state;
#else
    return 0;
#endif
}

static int has(unsigned want) { return (features() & want) == want; }

/* ---------------------------------------------------------------- fp32 */

__attribute__((target("avx2,fma")))
static uint64_t fp32_avx2(uint64_t iters, int64_t *sink) {
    __m256 a, b, one;
    a = _mm256_set1_ps(1.0000001f); b = _mm256_set1_ps(1e-9f); one = a;
    __m256 zero = _mm256_set1_ps(0.5f);
#define DECL(j) __m256 c##j = zero; OPAQUE(c##j);
    EACH(DECL)
#undef DECL
    for (uint64_t i = 0; i < iters; i++) {
#define STEP(j) OPAQUE(a); c##j = _mm256_fmadd_ps(a, b, c##j);
        EACH(STEP)
#undef STEP
    }
    __m256 s = zero;
#define FOLD(j) s = _mm256_add_ps(s, c##j);
    EACH(FOLD)
#undef FOLD
    (void)one;
    *sink = (int64_t)_mm256_cvtss_f32(s);
    return iters * CHAINS * 8u;
}

__attribute__((target("avx512f")))
static uint64_t fp32_avx512(uint64_t iters, int64_t *sink) {
    __m512 a, b, one;
    a = _mm512_set1_ps(1.0000001f); b = _mm512_set1_ps(1e-9f); one = a;
    __m512 zero = _mm512_set1_ps(0.5f);
#define DECL(j) __m512 c##j = zero; OPAQUE(c##j);
    EACH(DECL)
#undef DECL
    for (uint64_t i = 0; i < iters; i++) {
#define STEP(j) OPAQUE(a); c##j = _mm512_fmadd_ps(a, b, c##j);
        EACH(STEP)
#undef STEP
    }
    __m512 s = zero;
#define FOLD(j) s = _mm512_add_ps(s, c##j);
    EACH(FOLD)
#undef FOLD
    (void)one;
    *sink = (int64_t)_mm512_reduce_add_ps(s);
    return iters * CHAINS * 16u;
}

/* ---------------------------------------------------------------- int8 */

/* Without VNNI an int8 dot product is three instructions (what MLAS runs on AVX2):
 * u8 x s8 pairs -> s16 (VPMADDUBSW), s16 pairs -> s32 (VPMADDWD by ones), add. */
__attribute__((target("avx2")))
static uint64_t int8_avx2(uint64_t iters, int64_t *sink) {
    __m256i a, b, one;
    a = _mm256_set1_epi8(3); b = _mm256_set1_epi8(-2); one = _mm256_set1_epi16(1);
    __m256i zero = _mm256_setzero_si256();
#define DECL(j) __m256i c##j = zero; OPAQUE(c##j);
    EACH3(DECL)
#undef DECL
    for (uint64_t i = 0; i < iters; i++) {
#define STEP(j) OPAQUE(a); c##j = _mm256_add_epi32(c##j, _mm256_madd_epi16(_mm256_maddubs_epi16(a, b), one));
        EACH3(STEP)
#undef STEP
    }
    __m256i s = zero;
#define FOLD(j) s = _mm256_add_epi32(s, c##j);
    EACH3(FOLD)
#undef FOLD
    (void)one;
    *sink = _mm256_extract_epi32(s, 0);
    return iters * CHAINS3 * 32u;
}

__attribute__((target("avx512f,avx512bw")))
static uint64_t int8_avx512bw(uint64_t iters, int64_t *sink) {
    __m512i a, b, one;
    a = _mm512_set1_epi8(3); b = _mm512_set1_epi8(-2); one = _mm512_set1_epi16(1);
    __m512i zero = _mm512_setzero_si512();
#define DECL(j) __m512i c##j = zero; OPAQUE(c##j);
    EACH3(DECL)
#undef DECL
    for (uint64_t i = 0; i < iters; i++) {
#define STEP(j) OPAQUE(a); c##j = _mm512_add_epi32(c##j, _mm512_madd_epi16(_mm512_maddubs_epi16(a, b), one));
        EACH3(STEP)
#undef STEP
    }
    __m512i s = zero;
#define FOLD(j) s = _mm512_add_epi32(s, c##j);
    EACH3(FOLD)
#undef FOLD
    (void)one;
    *sink = _mm512_reduce_add_epi32(s);
    return iters * CHAINS3 * 64u;
}

__attribute__((target("avx2,avxvnni")))
static uint64_t int8_avxvnni(uint64_t iters, int64_t *sink) {
    __m256i a, b, one;
    a = _mm256_set1_epi8(3); b = _mm256_set1_epi8(-2); one = a;
    __m256i zero = _mm256_setzero_si256();
#define DECL(j) __m256i c##j = zero; OPAQUE(c##j);
    EACH(DECL)
#undef DECL
    for (uint64_t i = 0; i < iters; i++) {
#define STEP(j) OPAQUE(a); c##j = _mm256_dpbusd_avx_epi32(c##j, a, b);
        EACH(STEP)
#undef STEP
    }
    __m256i s = zero;
#define FOLD(j) s = _mm256_add_epi32(s, c##j);
    EACH(FOLD)
#undef FOLD
    (void)one;
    *sink = _mm256_extract_epi32(s, 0);
    return iters * CHAINS * 32u;
}

__attribute__((target("avx512f,avx512vnni")))
static uint64_t int8_avx512vnni(uint64_t iters, int64_t *sink) {
    __m512i a, b, one;
    a = _mm512_set1_epi8(3); b = _mm512_set1_epi8(-2); one = a;
    __m512i zero = _mm512_setzero_si512();
#define DECL(j) __m512i c##j = zero; OPAQUE(c##j);
    EACH(DECL)
#undef DECL
    for (uint64_t i = 0; i < iters; i++) {
#define STEP(j) OPAQUE(a); c##j = _mm512_dpbusd_epi32(c##j, a, b);
        EACH(STEP)
#undef STEP
    }
    __m512i s = zero;
#define FOLD(j) s = _mm512_add_epi32(s, c##j);
    EACH(FOLD)
#undef FOLD
    (void)one;
    *sink = _mm512_reduce_add_epi32(s);
    return iters * CHAINS * 64u;
}

/* Four 16x16 int32 accumulator tiles fed by two A and two B tiles (a 2x2 block):
 * four independent TDPBUSD per iteration, 16 x 16 x 64 MACs each. */
typedef struct {
    uint8_t palette, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} te_tilecfg;

__attribute__((target("amx-tile,amx-int8")))
static uint64_t int8_amx(uint64_t iters, int64_t *sink) {
    static int8_t src[16 * 64];
    static int32_t dst[16 * 16];
    te_tilecfg cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.palette = 1;
    for (int t = 0; t < 8; t++) {
        cfg.colsb[t] = 64;
        cfg.rows[t] = 16;
    }
    for (int j = 0; j < 16 * 64; j++) src[j] = (int8_t)(j % 5 - 2);
    _tile_loadconfig(&cfg);
    _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
    _tile_loadd(4, src, 64); _tile_loadd(5, src, 64);
    _tile_loadd(6, src, 64); _tile_loadd(7, src, 64);
    for (uint64_t i = 0; i < iters; i++) {
        _tile_dpbusd(0, 4, 6);
        _tile_dpbusd(1, 4, 7);
        _tile_dpbusd(2, 5, 6);
        _tile_dpbusd(3, 5, 7);
    }
    int64_t s = 0;
    _tile_stored(0, dst, 64); s += dst[0];
    _tile_stored(1, dst, 64); s += dst[1];
    _tile_stored(2, dst, 64); s += dst[2];
    _tile_stored(3, dst, 64); s += dst[3];
    _tile_release();
    *sink = s;
    return iters * 4u * 16384u;
}

#endif /* TE_PEAK_X86 */

int te_peak_supported(int kernel) {
    switch (kernel) {
    case TE_PEAK_FP32_PORTABLE:
    case TE_PEAK_INT8_PORTABLE:
        return 1;
#if TE_PEAK_X86
    case TE_PEAK_FP32_AVX2_FMA: return has(F_AVX2 | F_FMA | F_OS_AVX);
    case TE_PEAK_FP32_AVX512: return has(F_AVX512F | F_OS_AVX512);
    case TE_PEAK_INT8_AVX2: return has(F_AVX2 | F_OS_AVX);
    case TE_PEAK_INT8_AVX512BW: return has(F_AVX512F | F_AVX512BW | F_OS_AVX512);
    case TE_PEAK_INT8_AVXVNNI: return has(F_AVX2 | F_AVXVNNI | F_OS_AVX);
    case TE_PEAK_INT8_AVX512VNNI: return has(F_AVX512F | F_AVX512VNNI | F_OS_AVX512);
    case TE_PEAK_INT8_AMX: return has(F_AMXINT8 | F_OS_AMX) && amx_granted();
#endif
    default:
        return 0;
    }
}

uint64_t te_peak_macs_per_iter(int kernel) {
    switch (kernel) {
    case TE_PEAK_FP32_PORTABLE: return 16;
    case TE_PEAK_INT8_PORTABLE: return 64;
    case TE_PEAK_FP32_AVX2_FMA: return CHAINS * 8u;
    case TE_PEAK_FP32_AVX512: return CHAINS * 16u;
    case TE_PEAK_INT8_AVX2: return CHAINS3 * 32u;
    case TE_PEAK_INT8_AVX512BW: return CHAINS3 * 64u;
    case TE_PEAK_INT8_AVXVNNI: return CHAINS * 32u;
    case TE_PEAK_INT8_AVX512VNNI: return CHAINS * 64u;
    case TE_PEAK_INT8_AMX: return 4u * 16384u;
    default: return 0;
    }
}

uint64_t te_peak_run(int kernel, uint64_t iters, int64_t *sink) {
    *sink = 0;
    if (!te_peak_supported(kernel)) return 0;
    switch (kernel) {
    case TE_PEAK_FP32_PORTABLE: return fp32_portable(iters, sink);
    case TE_PEAK_INT8_PORTABLE: return int8_portable(iters, sink);
#if TE_PEAK_X86
    case TE_PEAK_FP32_AVX2_FMA: return fp32_avx2(iters, sink);
    case TE_PEAK_FP32_AVX512: return fp32_avx512(iters, sink);
    case TE_PEAK_INT8_AVX2: return int8_avx2(iters, sink);
    case TE_PEAK_INT8_AVX512BW: return int8_avx512bw(iters, sink);
    case TE_PEAK_INT8_AVXVNNI: return int8_avxvnni(iters, sink);
    case TE_PEAK_INT8_AVX512VNNI: return int8_avx512vnni(iters, sink);
    case TE_PEAK_INT8_AMX: return int8_amx(iters, sink);
#endif
    default: return 0;
    }
}
