/*
 * tactile_frame.h — tactedge skin wire protocol, version 1. Header-only, C99, no allocation.
 *
 * firmware_protocol/PROTOCOL.md is normative; this header implements it for firmware
 * authors and is tested on the host against firmware_protocol/vectors/ (the same golden
 * vectors the Python decoder is tested against).
 *
 *   uint16_t adc[32];                       // 2 frames x 16 taxels, raw ADC counts
 *   tf_header h = { .flags = 0, .format = TF_U8, .frame_count = 2, .taxels = 16,
 *                   .boot_id = boot_id, .period_us = 1333, .seq = seq, .t_us = now_us };
 *   uint8_t report[TF_HID_REPORT_BYTES] = {0};
 *   size_t n = tf_pack_report(report, sizeof report, &h, adc);   // 0 on error
 *
 * Define TF_NO_CRC_TABLE to supply your own tf_crc32_update (e.g. a hardware CRC unit
 * configured as CRC-32/ISO-HDLC) and save the 1 KiB table.
 */
#ifndef TACTILE_FRAME_H
#define TACTILE_FRAME_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define TF_PROTOCOL_VERSION 1u
#define TF_TEST_VID 0x1209u /* pid.codes open VID; ship with your own VID:PID */
#define TF_TEST_PID 0x0001u /* pid.codes test PID */
#define TF_REPORT_FRAMES 0x01u
#define TF_REPORT_INFO 0x02u
#define TF_REPORT_COMMAND 0x03u
#define TF_REPORT_STATUS 0x04u
#define TF_HEADER_SIZE 20u
#define TF_CRC_SIZE 4u
#define TF_OVERHEAD (TF_HEADER_SIZE + TF_CRC_SIZE)
#define TF_HID_REPORT_BYTES 64u
#define TF_MAX_REPORT_BYTES 16384u
#define TF_SYNC0 0xA5u
#define TF_SYNC1 0x5Au
#define TF_BULK_PREFIX 6u /* sync (2), length (2), length ^ 0xFFFF (2) */

enum tf_format { TF_U8 = 0, TF_U12 = 1, TF_U16 = 2 };

enum tf_flag {
    TF_FLAG_OVERRUN = 0x01,   /* frames were dropped on the device before this report */
    TF_FLAG_SATURATED = 0x02, /* a sample in this report is at the ADC maximum */
    TF_FLAG_BOOT = 0x04,      /* first report since power-up or reset */
    TF_FLAG_TARED = 0x08      /* the device applied a tare to these samples */
};

enum tf_command { TF_CMD_START = 1, TF_CMD_STOP = 2, TF_CMD_SET_RATE = 3, TF_CMD_TARE = 4 };

typedef enum { TF_OK = 0, TF_MALFORMED = 1, TF_BAD_CRC = 2, TF_TOO_SMALL = 3 } tf_verdict;

typedef struct {
    uint8_t flags;
    uint8_t format;      /* enum tf_format */
    uint8_t frame_count; /* 1..255 */
    uint16_t taxels;     /* samples per frame, row-major */
    uint16_t boot_id;    /* random, 1..65535 (0 is malformed), fixed from power-up to reset */
    uint16_t period_us;  /* frame period in µs, 1..65535 (0 is malformed) */
    uint32_t seq;        /* sequence number of the first frame; +1 per frame, 0 at boot */
    uint32_t t_us;       /* device time of the first frame, µs since boot, wraps */
} tf_header;

#ifndef TF_NO_CRC_TABLE
static const uint32_t tf_crc_table[256] = {
    0x00000000u, 0x77073096u, 0xEE0E612Cu, 0x990951BAu, 0x076DC419u, 0x706AF48Fu,
    0xE963A535u, 0x9E6495A3u, 0x0EDB8832u, 0x79DCB8A4u, 0xE0D5E91Eu, 0x97D2D988u,
    0x09B64C2Bu, 0x7EB17CBDu, 0xE7B82D07u, 0x90BF1D91u, 0x1DB71064u, 0x6AB020F2u,
    0xF3B97148u, 0x84BE41DEu, 0x1ADAD47Du, 0x6DDDE4EBu, 0xF4D4B551u, 0x83D385C7u,
    0x136C9856u, 0x646BA8C0u, 0xFD62F97Au, 0x8A65C9ECu, 0x14015C4Fu, 0x63066CD9u,
    0xFA0F3D63u, 0x8D080DF5u, 0x3B6E20C8u, 0x4C69105Eu, 0xD56041E4u, 0xA2677172u,
    0x3C03E4D1u, 0x4B04D447u, 0xD20D85FDu, 0xA50AB56Bu, 0x35B5A8FAu, 0x42B2986Cu,
    0xDBBBC9D6u, 0xACBCF940u, 0x32D86CE3u, 0x45DF5C75u, 0xDCD60DCFu, 0xABD13D59u,
    0x26D930ACu, 0x51DE003Au, 0xC8D75180u, 0xBFD06116u, 0x21B4F4B5u, 0x56B3C423u,
    0xCFBA9599u, 0xB8BDA50Fu, 0x2802B89Eu, 0x5F058808u, 0xC60CD9B2u, 0xB10BE924u,
    0x2F6F7C87u, 0x58684C11u, 0xC1611DABu, 0xB6662D3Du, 0x76DC4190u, 0x01DB7106u,
    0x98D220BCu, 0xEFD5102Au, 0x71B18589u, 0x06B6B51Fu, 0x9FBFE4A5u, 0xE8B8D433u,
    0x7807C9A2u, 0x0F00F934u, 0x9609A88Eu, 0xE10E9818u, 0x7F6A0DBBu, 0x086D3D2Du,
    0x91646C97u, 0xE6635C01u, 0x6B6B51F4u, 0x1C6C6162u, 0x856530D8u, 0xF262004Eu,
    0x6C0695EDu, 0x1B01A57Bu, 0x8208F4C1u, 0xF50FC457u, 0x65B0D9C6u, 0x12B7E950u,
    0x8BBEB8EAu, 0xFCB9887Cu, 0x62DD1DDFu, 0x15DA2D49u, 0x8CD37CF3u, 0xFBD44C65u,
    0x4DB26158u, 0x3AB551CEu, 0xA3BC0074u, 0xD4BB30E2u, 0x4ADFA541u, 0x3DD895D7u,
    0xA4D1C46Du, 0xD3D6F4FBu, 0x4369E96Au, 0x346ED9FCu, 0xAD678846u, 0xDA60B8D0u,
    0x44042D73u, 0x33031DE5u, 0xAA0A4C5Fu, 0xDD0D7CC9u, 0x5005713Cu, 0x270241AAu,
    0xBE0B1010u, 0xC90C2086u, 0x5768B525u, 0x206F85B3u, 0xB966D409u, 0xCE61E49Fu,
    0x5EDEF90Eu, 0x29D9C998u, 0xB0D09822u, 0xC7D7A8B4u, 0x59B33D17u, 0x2EB40D81u,
    0xB7BD5C3Bu, 0xC0BA6CADu, 0xEDB88320u, 0x9ABFB3B6u, 0x03B6E20Cu, 0x74B1D29Au,
    0xEAD54739u, 0x9DD277AFu, 0x04DB2615u, 0x73DC1683u, 0xE3630B12u, 0x94643B84u,
    0x0D6D6A3Eu, 0x7A6A5AA8u, 0xE40ECF0Bu, 0x9309FF9Du, 0x0A00AE27u, 0x7D079EB1u,
    0xF00F9344u, 0x8708A3D2u, 0x1E01F268u, 0x6906C2FEu, 0xF762575Du, 0x806567CBu,
    0x196C3671u, 0x6E6B06E7u, 0xFED41B76u, 0x89D32BE0u, 0x10DA7A5Au, 0x67DD4ACCu,
    0xF9B9DF6Fu, 0x8EBEEFF9u, 0x17B7BE43u, 0x60B08ED5u, 0xD6D6A3E8u, 0xA1D1937Eu,
    0x38D8C2C4u, 0x4FDFF252u, 0xD1BB67F1u, 0xA6BC5767u, 0x3FB506DDu, 0x48B2364Bu,
    0xD80D2BDAu, 0xAF0A1B4Cu, 0x36034AF6u, 0x41047A60u, 0xDF60EFC3u, 0xA867DF55u,
    0x316E8EEFu, 0x4669BE79u, 0xCB61B38Cu, 0xBC66831Au, 0x256FD2A0u, 0x5268E236u,
    0xCC0C7795u, 0xBB0B4703u, 0x220216B9u, 0x5505262Fu, 0xC5BA3BBEu, 0xB2BD0B28u,
    0x2BB45A92u, 0x5CB36A04u, 0xC2D7FFA7u, 0xB5D0CF31u, 0x2CD99E8Bu, 0x5BDEAE1Du,
    0x9B64C2B0u, 0xEC63F226u, 0x756AA39Cu, 0x026D930Au, 0x9C0906A9u, 0xEB0E363Fu,
    0x72076785u, 0x05005713u, 0x95BF4A82u, 0xE2B87A14u, 0x7BB12BAEu, 0x0CB61B38u,
    0x92D28E9Bu, 0xE5D5BE0Du, 0x7CDCEFB7u, 0x0BDBDF21u, 0x86D3D2D4u, 0xF1D4E242u,
    0x68DDB3F8u, 0x1FDA836Eu, 0x81BE16CDu, 0xF6B9265Bu, 0x6FB077E1u, 0x18B74777u,
    0x88085AE6u, 0xFF0F6A70u, 0x66063BCAu, 0x11010B5Cu, 0x8F659EFFu, 0xF862AE69u,
    0x616BFFD3u, 0x166CCF45u, 0xA00AE278u, 0xD70DD2EEu, 0x4E048354u, 0x3903B3C2u,
    0xA7672661u, 0xD06016F7u, 0x4969474Du, 0x3E6E77DBu, 0xAED16A4Au, 0xD9D65ADCu,
    0x40DF0B66u, 0x37D83BF0u, 0xA9BCAE53u, 0xDEBB9EC5u, 0x47B2CF7Fu, 0x30B5FFE9u,
    0xBDBDF21Cu, 0xCABAC28Au, 0x53B39330u, 0x24B4A3A6u, 0xBAD03605u, 0xCDD70693u,
    0x54DE5729u, 0x23D967BFu, 0xB3667A2Eu, 0xC4614AB8u, 0x5D681B02u, 0x2A6F2B94u,
    0xB40BBE37u, 0xC30C8EA1u, 0x5A05DF1Bu, 0x2D02EF8Du
};

/* CRC-32/ISO-HDLC (zlib): crc = tf_crc32_update(0, p, n) for a whole buffer. */
static inline uint32_t tf_crc32_update(uint32_t crc, const uint8_t *p, size_t n)
{
    crc = ~crc;
    while (n--) crc = tf_crc_table[(crc ^ *p++) & 0xFFu] ^ (crc >> 8);
    return ~crc;
}
#else
uint32_t tf_crc32_update(uint32_t crc, const uint8_t *p, size_t n);
#endif

static inline void tf_put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void tf_put32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static inline uint16_t tf_get16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t tf_get32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Payload bytes for `samples` samples (12-bit: two samples in three bytes). */
static inline size_t tf_payload_size(uint8_t format, size_t samples)
{
    switch (format) {
    case TF_U8: return samples;
    case TF_U12: return (3u * samples + 1u) / 2u;
    case TF_U16: return 2u * samples;
    default: return 0;
    }
}

/* Whole report size, report ID through CRC (HID padding excluded). */
static inline size_t tf_report_size(uint8_t format, size_t frames, size_t taxels)
{
    return TF_OVERHEAD + tf_payload_size(format, frames * taxels);
}

/* The size a frames report header (at r, 20 bytes readable) implies, or 0 if the header is
 * impossible (PROTOCOL.md §9.5): id, version, format, frame count, taxels, boot id, period. */
static inline size_t tf_implied_size(const uint8_t *r)
{
    size_t size;
    if (r[0] != TF_REPORT_FRAMES || r[1] != TF_PROTOCOL_VERSION || r[3] > TF_U16 || r[4] == 0
        || tf_get16(r + 6) == 0 || tf_get16(r + 8) == 0 || tf_get16(r + 10) == 0)
        return 0;
    size = tf_report_size(r[3], r[4], tf_get16(r + 6));
    return size > TF_MAX_REPORT_BYTES ? 0 : size;
}

/* Pack one frames report into out[cap]. samples: frame_count * taxels values, frame after
 * frame. Returns the bytes written (the caller zero-pads to its HID report size), 0 on a bad
 * header (including boot_id 0 or period_us 0) or a too small buffer. Set TF_FLAG_SATURATED
 * in h->flags exactly when a sample equals 2^adc_bits - 1 (tf_saturated). */
static inline size_t tf_pack_report(uint8_t *out, size_t cap, const tf_header *h,
                                    const uint16_t *samples)
{
    size_t count, size, i;
    uint8_t *p;
    if (h->format > TF_U16 || h->frame_count == 0 || h->taxels == 0 || h->boot_id == 0
        || h->period_us == 0)
        return 0;
    count = (size_t)h->frame_count * h->taxels;
    size = tf_report_size(h->format, h->frame_count, h->taxels);
    if (size > cap || size > TF_MAX_REPORT_BYTES) return 0;
    out[0] = TF_REPORT_FRAMES; out[1] = TF_PROTOCOL_VERSION; out[2] = h->flags;
    out[3] = h->format; out[4] = h->frame_count; out[5] = 0;
    tf_put16(out + 6, h->taxels); tf_put16(out + 8, h->boot_id); tf_put16(out + 10, h->period_us);
    tf_put32(out + 12, h->seq); tf_put32(out + 16, h->t_us);
    p = out + TF_HEADER_SIZE;
    if (h->format == TF_U8) {
        for (i = 0; i < count; i++) *p++ = (uint8_t)samples[i];
    } else if (h->format == TF_U16) {
        for (i = 0; i < count; i++, p += 2) tf_put16(p, samples[i]);
    } else {
        for (i = 0; i + 1 < count; i += 2) {
            uint16_t a = samples[i] & 0x0FFFu, b = samples[i + 1] & 0x0FFFu;
            *p++ = (uint8_t)a;
            *p++ = (uint8_t)((a >> 8) | ((b & 0x0Fu) << 4));
            *p++ = (uint8_t)(b >> 4);
        }
        if (count & 1u) {
            uint16_t a = samples[count - 1] & 0x0FFFu;
            *p++ = (uint8_t)a;
            *p++ = (uint8_t)(a >> 8);
        }
    }
    tf_put32(p, tf_crc32_update(0, out, (size_t)(p - out)));
    return size;
}

/* Check and unpack one frames report of len bytes (trailing HID padding allowed).
 * On TF_OK fills *h and, if samples != NULL, up to cap samples (TF_TOO_SMALL if more). */
static inline tf_verdict tf_unpack_report(const uint8_t *in, size_t len, tf_header *h,
                                          uint16_t *samples, size_t cap)
{
    size_t count, size, i;
    const uint8_t *p;
    if (len < TF_OVERHEAD) return TF_MALFORMED;
    size = tf_implied_size(in);
    if (size == 0 || size > len) return TF_MALFORMED;
    if (tf_crc32_update(0, in, size - TF_CRC_SIZE) != tf_get32(in + size - TF_CRC_SIZE))
        return TF_BAD_CRC;
    h->flags = in[2]; h->format = in[3]; h->frame_count = in[4];
    h->taxels = tf_get16(in + 6); h->boot_id = tf_get16(in + 8); h->period_us = tf_get16(in + 10);
    h->seq = tf_get32(in + 12); h->t_us = tf_get32(in + 16);
    if (samples == NULL) return TF_OK;
    count = (size_t)h->frame_count * h->taxels;
    if (count > cap) return TF_TOO_SMALL;
    p = in + TF_HEADER_SIZE;
    if (h->format == TF_U8) {
        for (i = 0; i < count; i++) samples[i] = p[i];
    } else if (h->format == TF_U16) {
        for (i = 0; i < count; i++) samples[i] = tf_get16(p + 2 * i);
    } else {
        for (i = 0; i < count; i++) {
            const uint8_t *q = p + (i / 2u) * 3u;
            samples[i] = (uint16_t)((i & 1u) ? ((unsigned)q[1] >> 4 | (unsigned)q[2] << 4)
                                             : ((unsigned)q[0] | ((unsigned)q[1] & 0x0Fu) << 8));
        }
    }
    return TF_OK;
}

#define TF_INFO_BYTES 38u
#define TF_COMMAND_BYTES 12u
#define TF_STATUS_BYTES 12u

typedef struct {
    uint8_t rows, cols;
    uint32_t rate_mhz;      /* sample rate in mHz: 750 Hz -> 750000 */
    uint8_t adc_bits;
    uint8_t frames_per_report;
    uint8_t state;          /* bit 0 streaming, bit 1 tared, bit 2 bulk interface present */
    uint16_t boot_id;
    uint8_t fw_major, fw_minor, fw_patch;
    char serial[16];        /* ASCII, NUL-padded (need not be NUL-terminated) */
} tf_info;

/* 1 if any of count samples is at the ADC maximum 2^adc_bits - 1: the SATURATED rule of §6. */
static inline int tf_saturated(const uint16_t *samples, size_t count, uint8_t adc_bits)
{
    size_t i;
    uint32_t top = (uint32_t)((1ul << adc_bits) - 1u);
    for (i = 0; i < count; i++)
        if (samples[i] == top) return 1;
    return 0;
}

/* The smallest sample format that holds adc_bits (PROTOCOL.md §5: it MUST be used). */
static inline uint8_t tf_format_for_bits(uint8_t adc_bits)
{
    return (uint8_t)(adc_bits <= 8u ? TF_U8 : adc_bits <= 12u ? TF_U12 : TF_U16);
}

/* DEVICE_INFO feature report (id 2) into out[TF_INFO_BYTES]. */
static inline void tf_pack_info(uint8_t out[TF_INFO_BYTES], const tf_info *info)
{
    size_t i;
    out[0] = TF_REPORT_INFO; out[1] = TF_PROTOCOL_VERSION; out[2] = info->rows; out[3] = info->cols;
    tf_put32(out + 4, info->rate_mhz);
    out[8] = info->adc_bits; out[9] = tf_format_for_bits(info->adc_bits);
    out[10] = info->frames_per_report; out[11] = info->state;
    tf_put16(out + 12, info->boot_id);
    out[14] = info->fw_major; out[15] = info->fw_minor; out[16] = info->fw_patch; out[17] = 0;
    for (i = 0; i < 16u; i++) out[18 + i] = (uint8_t)info->serial[i];
    tf_put32(out + 34, tf_crc32_update(0, out, 34));
}

/* A COMMAND feature report (id 3) from the host. TF_OK fills *command and *argument. */
static inline tf_verdict tf_unpack_command(const uint8_t *in, size_t len, uint8_t *command,
                                           uint32_t *argument)
{
    if (len < TF_COMMAND_BYTES || in[0] != TF_REPORT_COMMAND || in[1] != TF_PROTOCOL_VERSION)
        return TF_MALFORMED;
    if (tf_crc32_update(0, in, 8) != tf_get32(in + 8)) return TF_BAD_CRC;
    *command = in[2];
    *argument = tf_get32(in + 4);
    return TF_OK;
}

/* STATUS feature report (id 4): result 0 ok, 1 bad CRC, 2 unknown command, 3 out of range. */
static inline void tf_pack_status(uint8_t out[TF_STATUS_BYTES], uint8_t last_command,
                                  uint8_t result, uint32_t overruns)
{
    out[0] = TF_REPORT_STATUS; out[1] = TF_PROTOCOL_VERSION; out[2] = last_command;
    out[3] = result;
    tf_put32(out + 4, overruns);
    tf_put32(out + 8, tf_crc32_update(0, out, 8));
}

/* Wrap a report (unpadded) for the bulk endpoint. Returns bytes written, 0 if cap is short. */
static inline size_t tf_bulk_wrap(uint8_t *out, size_t cap, const uint8_t *report, size_t n)
{
    size_t i;
    if (n > TF_MAX_REPORT_BYTES || cap < n + TF_BULK_PREFIX) return 0;
    out[0] = TF_SYNC0; out[1] = TF_SYNC1;
    tf_put16(out + 2, (uint16_t)n); tf_put16(out + 4, (uint16_t)(n ^ 0xFFFFu));
    for (i = 0; i < n; i++) out[TF_BULK_PREFIX + i] = report[i];
    return n + TF_BULK_PREFIX;
}

/* What a bulk reader counts (PROTOCOL.md §7). Zero it before the first call. quiet is an
 * offset into the caller's buffer: a caller that drops k bytes from the front of its buffer
 * subtracts k from it (down to 0). */
typedef struct {
    unsigned long garbage_bytes; /* bytes not part of a valid frame, each once */
    unsigned long malformed;     /* frame starts with an impossible header (one per span) */
    unsigned long crc_errors;    /* frame starts whose CRC failed (one per span) */
    size_t quiet;                /* a rejection starting before buf[quiet] is not counted */
} tf_bulk_counts;

static inline void tf_bulk_reject(tf_bulk_counts *c, unsigned long *what, size_t i, size_t m)
{
    if (c == NULL) return;
    c->garbage_bytes++; /* the sync byte; the bytes after it are counted as the scan passes */
    if (i >= c->quiet) {
        (*what)++;
        c->quiet = i + TF_BULK_PREFIX + m;
    }
}

/* Find the next valid bulk frame in buf[len] at or after *pos, counting into *c (may be NULL).
 * On TF_OK, *pos is the frame's sync and *report / *n its report; continue at
 * *pos + TF_BULK_PREFIX + *n. Returns TF_TOO_SMALL when more bytes are needed (call again
 * from *pos with the same buffer grown), TF_MALFORMED if no sync is left (*pos: where to go
 * on). Invalid frame starts are skipped one byte at a time (resynchronisation). */
static inline tf_verdict tf_bulk_scan(const uint8_t *buf, size_t len, size_t *pos,
                                      const uint8_t **report, size_t *n, tf_bulk_counts *c)
{
    size_t i = *pos, end;
    for (; i + 1 < len; i++) {
        size_t m;
        const uint8_t *r;
        if (buf[i] != TF_SYNC0 || buf[i + 1] != TF_SYNC1) {
            if (c != NULL) c->garbage_bytes++;
            continue;
        }
        *pos = i;
        if (len - i < TF_BULK_PREFIX + TF_HEADER_SIZE) return TF_TOO_SMALL;
        m = tf_get16(buf + i + 2);
        /* the check word is ~length; a length no report has is a false sync, not a frame */
        if (m + tf_get16(buf + i + 4) != 0xFFFFu || m < TF_OVERHEAD || m > TF_MAX_REPORT_BYTES) {
            if (c != NULL) c->garbage_bytes++;
            continue;
        }
        r = buf + i + TF_BULK_PREFIX;
        if (tf_implied_size(r) != m) {
            if (c != NULL) tf_bulk_reject(c, &c->malformed, i, m);
            continue;
        }
        if (len - i < TF_BULK_PREFIX + m) return TF_TOO_SMALL;
        if (tf_crc32_update(0, r, m - TF_CRC_SIZE) != tf_get32(r + m - TF_CRC_SIZE)) {
            if (c != NULL) tf_bulk_reject(c, &c->crc_errors, i, m);
            continue;
        }
        *report = r;
        *n = m;
        if (c != NULL) c->quiet = 0; /* a valid frame ends every span */
        return TF_OK;
    }
    end = (len > 0 && buf[len - 1] == TF_SYNC0) ? len - 1 : len; /* keep a trailing half sync */
    if (c != NULL && end > i) c->garbage_bytes += (unsigned long)(end - i);
    *pos = end > *pos ? end : *pos;
    return TF_MALFORMED;
}

/* tf_bulk_scan without counting. */
static inline tf_verdict tf_bulk_next(const uint8_t *buf, size_t len, size_t *pos,
                                      const uint8_t **report, size_t *n)
{
    return tf_bulk_scan(buf, len, pos, report, n, NULL);
}

#ifdef __cplusplus
}
#endif
#endif /* TACTILE_FRAME_H */
