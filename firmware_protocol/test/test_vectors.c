/* Host test of tactile_frame.h against the golden vectors.
 *   cc -std=c99 -Wall -Wextra -Werror -pedantic -I firmware_protocol \
 *      firmware_protocol/test/test_vectors.c -o test_vectors && ./test_vectors firmware_protocol/vectors
 *   (optional second argument: fuzz rounds, default 100000; add -fsanitize=address,undefined)
 * Prints one line per vector and exits non-zero on any disagreement.
 *   ./test_vectors --bulk-counts FILE CHUNK
 * reads FILE as one bulk stream fed CHUNK bytes at a time and prints what tf_bulk_scan found
 * and counted: "frames garbage_bytes malformed crc_errors" (the Python test compares it with
 * the Python decoder on random adversarial streams). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tactile_frame.h"

#define MAX_FILE 65536
#define MAX_SAMPLES 16384

static uint8_t data[MAX_FILE];
static uint8_t repacked[MAX_FILE];
static uint16_t samples[MAX_SAMPLES];

static long read_path(const char *path)
{
    FILE *f = fopen(path, "rb");
    long n;
    if (!f) return -1;
    n = (long)fread(data, 1, sizeof data, f);
    fclose(f);
    return n;
}

static long read_file(const char *dir, const char *name)
{
    char path[1024];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    return read_path(path);
}

static const char *verdict_name(tf_verdict v)
{
    switch (v) {
    case TF_OK: return "ok";
    case TF_BAD_CRC: return "crc_error";
    case TF_MALFORMED: return "malformed";
    default: return "too_small";
    }
}

/* PROTOCOL.md §6: SATURATED is set exactly when a sample equals 2^adc_bits - 1. The vectors use
 * the full width of each format, so that is the format's maximum. */
static int saturation_ok(const tf_header *h, const uint16_t *s)
{
    static const uint8_t bits[3] = {8u, 12u, 16u};
    int at_top = tf_saturated(s, (size_t)h->frame_count * h->taxels, bits[h->format]);
    return at_top == ((h->flags & TF_FLAG_SATURATED) != 0);
}

static int check_hid(long len, const char *verdict, unsigned frames, unsigned taxels,
                     unsigned format, unsigned long seq, unsigned long t_us,
                     unsigned long long sum, unsigned flags)
{
    tf_header h;
    tf_verdict v = tf_unpack_report(data, (size_t)len, &h, samples, MAX_SAMPLES);
    size_t i, count, size;
    unsigned long long s = 0;
    if (strcmp(verdict_name(v), verdict) != 0) {
        printf("  verdict %s, expected %s\n", verdict_name(v), verdict);
        return 1;
    }
    if (v != TF_OK) return 0;
    count = (size_t)h.frame_count * h.taxels;
    for (i = 0; i < count; i++) s += samples[i];
    if (h.frame_count != frames || h.taxels != taxels || h.format != format || h.seq != seq
        || h.t_us != t_us || s != sum || h.flags != flags) {
        printf("  decoded n=%u T=%u fmt=%u seq=%lu t=%lu sum=%llu flags=%u\n", h.frame_count,
               h.taxels, h.format, (unsigned long)h.seq, (unsigned long)h.t_us, s, h.flags);
        return 1;
    }
    if (!saturation_ok(&h, samples)) {
        printf("  SATURATED is %s but a sample %s at the maximum\n",
               (h.flags & TF_FLAG_SATURATED) ? "set" : "clear",
               (h.flags & TF_FLAG_SATURATED) ? "is not" : "is");
        return 1;
    }
    size = tf_pack_report(repacked, sizeof repacked, &h, samples);
    if (size == 0 || size > (size_t)len || memcmp(repacked, data, size) != 0) {
        printf("  re-packing gave different bytes\n");
        return 1;
    }
    return 0;
}

static int check_bulk(long len, unsigned frames, unsigned long seq, unsigned long long sum,
                      unsigned long garbage, unsigned long malformed, unsigned long crc_errors)
{
    size_t pos = 0, n;
    const uint8_t *r;
    unsigned got = 0;
    unsigned long first = 0;
    unsigned long long s = 0;
    tf_header h;
    tf_bulk_counts counts;
    memset(&counts, 0, sizeof counts);
    /* feed it in ragged chunks, as a USB stack would, to prove chunk independence */
    size_t avail = 0;
    while (avail < (size_t)len || pos < avail) {
        tf_verdict v;
        avail = avail + 7 > (size_t)len ? (size_t)len : avail + 7;
        while ((v = tf_bulk_scan(data, avail, &pos, &r, &n, &counts)) == TF_OK) {
            size_t i, count;
            tf_unpack_report(r, n, &h, samples, MAX_SAMPLES);
            if (!saturation_ok(&h, samples)) {
                printf("  bulk frame seq %lu: SATURATED disagrees with its samples\n",
                       (unsigned long)h.seq);
                return 1;
            }
            if (got == 0) first = h.seq;
            count = (size_t)h.frame_count * h.taxels;
            for (i = 0; i < count; i++) s += samples[i];
            got += h.frame_count;
            pos += TF_BULK_PREFIX + n;
        }
        if (avail == (size_t)len) break;
    }
    if (got != frames || first != seq || s != sum) {
        printf("  bulk found %u frames (first seq %lu, sum %llu)\n", got, first, s);
        return 1;
    }
    /* PROTOCOL.md §7: what a reader counts is part of the contract */
    if (counts.garbage_bytes != garbage || counts.malformed != malformed
        || counts.crc_errors != crc_errors) {
        printf("  bulk counted garbage %lu malformed %lu crc_errors %lu, expected %lu %lu %lu\n",
               counts.garbage_bytes, counts.malformed, counts.crc_errors, garbage, malformed,
               crc_errors);
        return 1;
    }
    return 0;
}

/* DEVICE_INFO / COMMAND / STATUS: the header must produce and read the Python bytes. */
static int check_features(const char *dir)
{
    static const char serial[16] = "SKIN-0042";
    uint8_t out[TF_INFO_BYTES], status[TF_STATUS_BYTES];
    tf_info info;
    uint8_t command = 0;
    uint32_t argument = 0;
    long len;
    int bad = 0;
    memset(&info, 0, sizeof info);
    info.rows = 4; info.cols = 4; info.rate_mhz = 750000u; info.adc_bits = 8;
    info.frames_per_report = 2; info.state = 1; info.boot_id = 0xBEEF;
    info.fw_major = 1; info.fw_minor = 2; info.fw_patch = 3;
    memcpy(info.serial, serial, sizeof serial);
    tf_pack_info(out, &info);
    len = read_file(dir, "device_info.bin");
    if (len != (long)TF_INFO_BYTES || memcmp(out, data, TF_INFO_BYTES) != 0) {
        printf("FAIL device_info.bin: tf_pack_info gave different bytes\n");
        bad++;
    }
    len = read_file(dir, "command_set_rate.bin");
    if (len < 0 || tf_unpack_command(data, (size_t)len, &command, &argument) != TF_OK
        || command != TF_CMD_SET_RATE || argument != 750000u) {
        printf("FAIL command_set_rate.bin\n");
        bad++;
    }
    data[5] ^= 1u;
    if (tf_unpack_command(data, (size_t)len, &command, &argument) != TF_BAD_CRC) {
        printf("FAIL command_set_rate.bin: corruption not detected\n");
        bad++;
    }
    tf_pack_status(status, TF_CMD_TARE, 0, 7);
    len = read_file(dir, "status_ok.bin");
    if (len != (long)TF_STATUS_BYTES || memcmp(status, data, TF_STATUS_BYTES) != 0) {
        printf("FAIL status_ok.bin: tf_pack_status gave different bytes\n");
        bad++;
    }
    if (!bad) printf("ok   feature reports (device_info, command, status)\n");
    return bad;
}

/* Random and mutated buffers through every reader: under -fsanitize=address,undefined this
 * proves the header never reads out of bounds, whatever arrives. */
static uint32_t rng_state = 2463534242u;
static uint32_t xorshift(void)
{
    rng_state ^= rng_state << 13; rng_state ^= rng_state >> 17; rng_state ^= rng_state << 5;
    return rng_state;
}

static int fuzz(long rounds)
{
    static uint8_t buf[4096];
    static const uint16_t adc[32] = {0};
    tf_header h = {0, TF_U8, 2, 16, 0xBEEF, 1333, 0, 0};
    tf_header zero_boot = {0, TF_U8, 2, 16, 0, 1333, 0, 0};
    tf_header zero_period = {0, TF_U8, 2, 16, 1, 0, 0, 0};
    long r, accepted = 0, unbounded = 0;
    size_t good = tf_pack_report(buf, sizeof buf, &h, adc);
    if (tf_pack_report(buf, sizeof buf, &zero_boot, adc) != 0
        || tf_pack_report(buf, sizeof buf, &zero_period, adc) != 0) {
        printf("FAIL tf_pack_report packs boot_id 0 or period_us 0\n");
        return 1;
    }
    for (r = 0; r < rounds; r++) {
        size_t len = xorshift() % 200u, i, pos = 0, n;
        const uint8_t *rep;
        tf_bulk_counts counts;
        memset(&counts, 0, sizeof counts);
        if (r % 2) {
            for (i = 0; i < len; i++) buf[i] = (uint8_t)xorshift();
        } else {
            h.seq = (uint32_t)r;
            len = tf_pack_report(buf, sizeof buf, &h, adc);
            buf[xorshift() % len] ^= (uint8_t)(1u + xorshift() % 255u);
            if (r % 4 == 0) len = xorshift() % (len + 1u);
        }
        if (tf_unpack_report(buf, len, &h, samples, MAX_SAMPLES) == TF_OK) accepted++;
        while (tf_bulk_scan(buf, len, &pos, &rep, &n, &counts) == TF_OK) pos += TF_BULK_PREFIX + n;
        /* §7: counted frame starts are >= 30 bytes apart, and every byte is seen once */
        if (counts.malformed + counts.crc_errors > (len + 29u) / 30u || counts.garbage_bytes > len)
            unbounded++;
        h.format = TF_U8; h.frame_count = 2; h.taxels = 16;
    }
    printf("%s fuzz: %ld buffers, %ld accepted, %ld over the count bound\n",
           accepted || unbounded ? "FAIL" : "ok  ", rounds, accepted, unbounded);
    return good == 0 || accepted != 0 || unbounded != 0;
}

static int bulk_counts(const char *file, size_t chunk)
{
    size_t pos = 0, n, avail = 0, len;
    const uint8_t *r;
    unsigned long frames = 0;
    tf_bulk_counts counts;
    long got = read_path(file);
    if (got < 0 || chunk == 0) return 2;
    len = (size_t)got;
    memset(&counts, 0, sizeof counts);
    while (avail < len) {
        avail = avail + chunk > len ? len : avail + chunk;
        while (tf_bulk_scan(data, avail, &pos, &r, &n, &counts) == TF_OK) {
            frames++;
            pos += TF_BULK_PREFIX + n;
        }
    }
    printf("%lu %lu %lu %lu\n", frames, counts.garbage_bytes, counts.malformed,
           counts.crc_errors);
    return 0;
}

int main(int argc, char **argv)
{
    const char *dir = argc > 1 ? argv[1] : "firmware_protocol/vectors";
    char path[1024], line[512];
    FILE *index;
    int failures = 0, total = 0;
    static const uint8_t check[] = "123456789";

    if (argc == 4 && strcmp(argv[1], "--bulk-counts") == 0)
        return bulk_counts(argv[2], (size_t)atol(argv[3]));
    if (tf_crc32_update(0, check, 9) != 0xCBF43926u) {
        printf("CRC check value wrong\n");
        return 1;
    }
    snprintf(path, sizeof path, "%s/index.txt", dir);
    index = fopen(path, "r");
    if (!index) {
        printf("cannot open %s\n", path);
        return 2;
    }
    while (fgets(line, sizeof line, index)) {
        char file[256], framing[16], verdict[32];
        unsigned frames, taxels, format, flags;
        unsigned long garbage, malformed, crc_errors;
        unsigned long seq, t_us;
        unsigned long long sum;
        long len;
        int bad;
        if (line[0] == '#') continue;
        if (sscanf(line, "%255s %15s %31s %u %u %u %lu %lu %llu %u %lu %lu %lu", file, framing,
                   verdict, &frames, &taxels, &format, &seq, &t_us, &sum, &flags, &garbage,
                   &malformed, &crc_errors) != 13) continue;
        len = read_file(dir, file);
        if (len < 0) {
            printf("FAIL %s: cannot read\n", file);
            failures++;
            continue;
        }
        bad = strcmp(framing, "bulk") == 0
                  ? check_bulk(len, frames, seq, sum, garbage, malformed, crc_errors)
                  : check_hid(len, verdict, frames, taxels, format, seq, t_us, sum, flags);
        printf("%s %s\n", bad ? "FAIL" : "ok  ", file);
        failures += bad;
        total++;
    }
    fclose(index);
    failures += check_features(dir);
    failures += fuzz(argc > 2 ? atol(argv[2]) : 100000);
    printf("%d vectors, %d failures\n", total, failures);
    return failures != 0 || total == 0;
}
