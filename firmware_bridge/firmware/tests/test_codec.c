/* CRC, COBS, message layouts and the streaming decoder, including every line of the shared vectors. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fw_cobs.h"
#include "fw_crc16.h"
#include "fw_proto.h"
#include "fw_text.h"
#include "tests.h"
#include "unit.h"

const char *vectors_path = "../test_vectors.txt";
int vectors_checked, vectors_frames, vectors_errors;

static uint32_t rng_state = 12345u;
static uint32_t rnd(void) /* xorshift32: deterministic */
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 17;
    rng_state ^= rng_state << 5;
    return rng_state;
}

/* -- CRC ------------------------------------------------------------------------------------------ */

static void test_crc_check_value(void)
{
    CHECK_EQ(fw_crc16((const uint8_t *)"123456789", 9), 0x29B1);
    CHECK_EQ(fw_crc16((const uint8_t *)"", 0), 0xFFFF);
    uint8_t data[300];
    for (size_t i = 0; i < sizeof data; i++) data[i] = (uint8_t)rnd();
    uint16_t split = fw_crc16_update(fw_crc16_update(FW_CRC16_INIT, data, 100), data + 100, 200);
    CHECK_EQ(split, fw_crc16(data, sizeof data));
}

/* -- COBS ----------------------------------------------------------------------------------------- */

static int cobs_case(const uint8_t *in, size_t n, const uint8_t *want, size_t want_n)
{
    uint8_t out[600], back[600];
    size_t w = fw_cobs_encode(in, n, out, sizeof out);
    size_t b = 0;
    int ok = w == want_n && memcmp(out, want, w) == 0 && fw_cobs_decode(out, w, back, &b) && b == n
             && memcmp(back, in, n) == 0;
    return ok;
}

static void test_cobs_reference_examples(void)
{
    /* the examples of the COBS paper / Wikipedia, checked against the Python package (see README) */
    static const uint8_t e1[] = {0x00}, w1[] = {0x01, 0x01};
    static const uint8_t e2[] = {0x00, 0x00}, w2[] = {0x01, 0x01, 0x01};
    static const uint8_t e3[] = {0x00, 0x11, 0x00}, w3[] = {0x01, 0x02, 0x11, 0x01};
    static const uint8_t e4[] = {0x11, 0x22, 0x00, 0x33}, w4[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    static const uint8_t e5[] = {0x11, 0x22, 0x33, 0x44}, w5[] = {0x05, 0x11, 0x22, 0x33, 0x44};
    static const uint8_t e6[] = {0x11, 0x00, 0x00, 0x00}, w6[] = {0x02, 0x11, 0x01, 0x01, 0x01};
    static const uint8_t w0[] = {0x01};
    CHECK(cobs_case(e1, 0, w0, 1));
    CHECK(cobs_case(e1, sizeof e1, w1, sizeof w1));
    CHECK(cobs_case(e2, sizeof e2, w2, sizeof w2));
    CHECK(cobs_case(e3, sizeof e3, w3, sizeof w3));
    CHECK(cobs_case(e4, sizeof e4, w4, sizeof w4));
    CHECK(cobs_case(e5, sizeof e5, w5, sizeof w5));
    CHECK(cobs_case(e6, sizeof e6, w6, sizeof w6));
    uint8_t in[300], want[310];
    /* 01..FE (254 bytes) -> FF 01..FE: a full last block gets no extra code byte */
    for (int i = 0; i < 254; i++) in[i] = (uint8_t)(i + 1);
    want[0] = 0xFF;
    memcpy(want + 1, in, 254);
    CHECK(cobs_case(in, 254, want, 255));
    /* 00..FE (255 bytes) -> 01 FF 01..FE */
    for (int i = 0; i < 255; i++) in[i] = (uint8_t)i;
    want[0] = 0x01;
    want[1] = 0xFF;
    memcpy(want + 2, in + 1, 254);
    CHECK(cobs_case(in, 255, want, 256));
    /* 01..FF (255 bytes) -> FF 01..FE 02 FF */
    for (int i = 0; i < 255; i++) in[i] = (uint8_t)(i + 1);
    want[0] = 0xFF;
    memcpy(want + 1, in, 254);
    want[255] = 0x02;
    want[256] = 0xFF;
    CHECK(cobs_case(in, 255, want, 257));
    /* 02..FF 00 (255 bytes) -> FF 02..FF 01 01 */
    for (int i = 0; i < 254; i++) in[i] = (uint8_t)(i + 2);
    in[254] = 0;
    want[0] = 0xFF;
    memcpy(want + 1, in, 254);
    want[255] = 0x01;
    want[256] = 0x01;
    CHECK(cobs_case(in, 255, want, 257));
}

static void test_cobs_round_trip_and_in_place(void)
{
    uint8_t in[520], out[540], buf[540], back[540];
    for (int trial = 0; trial < 3000; trial++) {
        size_t n = rnd() % 509; /* in-place encoding is specified for inputs < 508 + 1 */
        unsigned zero_per_256 = rnd() % 4 == 0 ? 0 : rnd() % 64;
        for (size_t i = 0; i < n; i++) in[i] = (rnd() & 255) < zero_per_256 ? 0 : (uint8_t)(1 + rnd() % 255);
        size_t w = fw_cobs_encode(in, n, out, sizeof out);
        CHECK(w >= n + 1 && w <= FW_COBS_MAX_ENCODED(n));
        CHECK(memchr(out, 0, w) == NULL);
        memcpy(buf + FW_COBS_INPLACE_OFFSET, in, n);
        size_t w2 = fw_cobs_encode(buf + FW_COBS_INPLACE_OFFSET, n, buf, sizeof buf);
        CHECK_EQ(w2, w);
        CHECK(memcmp(buf, out, w) == 0);
        size_t b = 0;
        CHECK(fw_cobs_decode(out, w, back, &b));
        CHECK_EQ(b, n);
        CHECK(memcmp(back, in, n) == 0);
        CHECK(fw_cobs_decode(out, w, out, &b)); /* in place */
        CHECK(b == n && memcmp(out, in, n) == 0);
        if (ut_test_failed) return;
    }
}

static void test_cobs_rejects_malformed_input(void)
{
    static const uint8_t past_end[] = {0x05, 0x01}, zero_code[] = {0x00}, zero_inside[] = {0x03, 0x01, 0x00};
    uint8_t out[8];
    size_t n;
    CHECK(!fw_cobs_decode(past_end, sizeof past_end, out, &n));
    CHECK(!fw_cobs_decode(zero_code, sizeof zero_code, out, &n));
    CHECK(!fw_cobs_decode(zero_inside, sizeof zero_inside, out, &n));
    CHECK(fw_cobs_decode(out, 0, out, &n) && n == 0);
    uint8_t small[4];
    static const uint8_t five[] = {1, 2, 3, 4, 5};
    CHECK_EQ(fw_cobs_encode(five, 5, small, sizeof small), 0);
}

/* -- the shared vectors --------------------------------------------------------------------------- */

/* One vector line: NAME HEX TYPE fields...; returns 1 when it was a vector (not a comment). */
static int check_vector(char *line, int lineno)
{
    size_t len = strlen(line);
    while (len && (line[len - 1] == '\n' || line[len - 1] == '\r')) line[--len] = 0;
    if (len == 0 || line[0] == '#') return 0;
    char *name = line, *hex = strchr(name, ' ');
    if (!hex) { ut_fail(__FILE__, lineno, "vector line without HEX"); return 0; }
    *hex++ = 0;
    char *type = strchr(hex, ' ');
    if (!type) { ut_fail(__FILE__, lineno, "vector line without TYPE"); return 0; }
    *type++ = 0;
    char *fields = strchr(type, ' ');
    if (fields) *fields++ = 0; else fields = type + strlen(type);
    uint8_t wire[FW_MAX_WIRE_FRAME + 8];
    long n = fw_text_unhex(hex, strlen(hex), wire, sizeof wire);
    if (n <= 0) { ut_fail(__FILE__, lineno, "vector HEX does not parse"); return 0; }

    /* decode: fed one byte at a time, exactly one result, at the final delimiter */
    fw_decoder_t d;
    fw_decoder_init(&d);
    fw_msg_t m;
    fw_error_t err = FW_ERR_NONE;
    int results = 0, frames = 0;
    for (long i = 0; i < n; i++) {
        fw_dec_result_t r = fw_decoder_push(&d, wire[i], &m, &err);
        if (r != FW_DEC_PENDING) {
            results++;
            frames += r == FW_DEC_FRAME;
            if (i != n - 1) ut_fail(__FILE__, lineno, "result before the delimiter");
        }
    }
    static char where[9000];
    snprintf(where, sizeof where, "vector %s: one result", name);
    if (results != 1) { ut_fail(__FILE__, lineno, where); return 1; }
    if (strcmp(type, "ERROR") == 0) {
        char want[64];
        snprintf(want, sizeof want, "kind=%s", fw_error_name(err));
        snprintf(where, sizeof where, "vector %s: ERROR %s, C says %s", name, fields, want);
        if (frames != 0 || strcmp(fields, want) != 0) ut_fail(__FILE__, lineno, where);
        CHECK_EQ(d.stats.frames, 0);
        CHECK_EQ(d.stats.crc_errors + d.stats.other_errors, 1);
        vectors_errors++;
        return 1;
    }
    snprintf(where, sizeof where, "vector %s: expected a %s frame", name, type);
    if (frames != 1 || strcmp(fw_msg_type_name(m.type), type) != 0) { ut_fail(__FILE__, lineno, where); return 1; }
    char text[2048];
    CHECK(fw_text_fields(&m, text, sizeof text) > 0);
    if (strcmp(text, fields) != 0) {
        fprintf(stderr, "  vector %s fields\n   file: %s\n   C:    %s\n", name, fields, text);
        ut_fail(__FILE__, lineno, "decoded fields differ from the vector");
    }
    uint8_t again[FW_MAX_WIRE_FRAME + 8];
    size_t w = fw_encode_frame(&m, m.seq, again, sizeof again);
    snprintf(where, sizeof where, "vector %s: re-encoding gives different bytes", name);
    if (w != (size_t)n || memcmp(again, wire, w) != 0) ut_fail(__FILE__, lineno, where);
    vectors_frames++;
    return 1;
}

static void test_shared_vectors(void)
{
    FILE *f = fopen(vectors_path, "r");
    if (!f) {
        ut_fail(__FILE__, __LINE__, "cannot open the test vectors file");
        return;
    }
    char line[4096];
    int lineno = 0;
    vectors_checked = vectors_frames = vectors_errors = 0;
    while (fgets(line, sizeof line, f)) vectors_checked += check_vector(line, ++lineno);
    fclose(f);
    CHECK(vectors_checked >= 20);
    CHECK(vectors_frames > 0 && vectors_errors > 0);
    printf("vectors: %d checked (%d frames, %d errors) from %s\n", vectors_checked, vectors_frames,
           vectors_errors, vectors_path);
}

static void test_vectors_in_one_stream(void)
{
    /* all vectors back to back through one decoder: one result per vector, in order */
    FILE *f = fopen(vectors_path, "r");
    if (!f) { ut_fail(__FILE__, __LINE__, "cannot open the test vectors file"); return; }
    static uint8_t stream[32768];
    static char kinds[64][16];
    size_t len = 0;
    int count = 0;
    char line[4096];
    while (fgets(line, sizeof line, f) && count < 64) {
        if (line[0] == '#' || line[0] == '\n') continue;
        char *hex = strchr(line, ' ') + 1, *type = strchr(hex, ' ');
        *type++ = 0;
        *strchr(type, ' ') = 0;
        long n = fw_text_unhex(hex, strlen(hex), stream + len, sizeof stream - len);
        CHECK(n > 0);
        len += (size_t)n;
        snprintf(kinds[count++], sizeof kinds[0], "%s", type);
    }
    fclose(f);
    fw_decoder_t d;
    fw_decoder_init(&d);
    fw_msg_t m;
    fw_error_t err;
    int k = 0;
    for (size_t i = 0; i < len; i++) {
        fw_dec_result_t r = fw_decoder_push(&d, stream[i], &m, &err);
        if (r == FW_DEC_PENDING) continue;
        const char *got = r == FW_DEC_FRAME ? fw_msg_type_name(m.type) : "ERROR";
        CHECK(k < count && strcmp(got, kinds[k]) == 0);
        k++;
    }
    CHECK_EQ(k, count);
    CHECK_EQ(d.stats.frames + d.stats.crc_errors + d.stats.other_errors, (unsigned)count);
}

/* -- layouts and the decoder ---------------------------------------------------------------------- */

static void test_encoder_refuses_what_python_refuses(void)
{
    uint8_t out[FW_MAX_WIRE_FRAME];
    fw_msg_t m;
    memset(&m, 0, sizeof m);
    m.type = FW_MSG_MOTOR_COMMAND;
    m.u.motor.n = 2;
    m.u.motor.duty_q15[0] = 100;
    m.u.motor.duty_q15[1] = -32768;
    CHECK_EQ(fw_encode_frame(&m, 0, out, sizeof out), 0);
    m.u.motor.duty_q15[1] = -32767;
    CHECK(fw_encode_frame(&m, 0, out, sizeof out) > 0);
    CHECK_EQ(fw_encode_frame(&m, 0, out, 10), 0); /* no room */
    m.u.motor.n = 65;
    CHECK_EQ(fw_encode_frame(&m, 0, out, sizeof out), 0);
    m.type = FW_MSG_ESTOP;
    m.u.estop.action = 2;
    CHECK_EQ(fw_encode_frame(&m, 0, out, sizeof out), 0);
    m.type = 0x7F;
    CHECK_EQ(fw_encode_frame(&m, 0, out, sizeof out), 0);
    m.type = FW_MSG_INFO;
    m.u.info.n_channels = 65;
    CHECK_EQ(fw_encode_frame(&m, 0, out, sizeof out), 0);
}

static void test_largest_report_round_trips(void)
{
    fw_msg_t m, back;
    memset(&m, 0, sizeof m);
    m.type = FW_MSG_SENSOR_REPORT;
    m.u.report.n = 64;
    m.u.report.mcu_time_us = 0xFFFFFFFFu;
    for (int i = 0; i < 64; i++) {
        m.u.report.ch[i] = (fw_channel_report_t){(uint16_t)rnd(), (uint16_t)rnd(), (uint8_t)(rnd() & 3), 0};
    }
    uint8_t wire[FW_MAX_WIRE_FRAME];
    size_t w = fw_encode_frame(&m, 65535, wire, sizeof wire);
    CHECK(w > 8 + 392 && w <= FW_MAX_WIRE_FRAME);
    fw_decoder_t d;
    fw_decoder_init(&d);
    fw_error_t err;
    int got = 0;
    for (size_t i = 0; i < w; i++) got += fw_decoder_push(&d, wire[i], &back, &err) == FW_DEC_FRAME;
    CHECK_EQ(got, 1);
    CHECK_EQ(back.seq, 65535);
    CHECK(memcmp(&back.u.report.ch, &m.u.report.ch, sizeof m.u.report.ch) == 0);
}

static void test_decoder_overrun_and_resync(void)
{
    fw_decoder_t d;
    fw_decoder_init(&d);
    fw_msg_t m;
    fw_error_t err = FW_ERR_NONE;
    int errors = 0, frames = 0;
    for (int i = 0; i < 512; i++) errors += fw_decoder_push(&d, 0x01, &m, &err) == FW_DEC_ERROR;
    CHECK_EQ(errors, 0); /* 512 bytes still fit */
    CHECK_EQ(fw_decoder_push(&d, 0x01, &m, &err), FW_DEC_ERROR); /* the 513th is an overrun */
    CHECK_EQ(err, FW_ERR_OVERRUN);
    for (int i = 0; i < 2000; i++) errors += fw_decoder_push(&d, 0x42, &m, &err) != FW_DEC_PENDING;
    CHECK_EQ(errors, 0); /* reported once, then silently discarded */
    CHECK_EQ(fw_decoder_push(&d, 0x00, &m, &err), FW_DEC_PENDING); /* the delimiter resynchronises */
    fw_msg_t hb = {.type = FW_MSG_HEARTBEAT, .seq = 7, .u.heartbeat.host_ms = 99};
    uint8_t wire[32];
    size_t w = fw_encode_frame(&hb, 7, wire, sizeof wire);
    for (size_t i = 0; i < w; i++) frames += fw_decoder_push(&d, wire[i], &m, &err) == FW_DEC_FRAME;
    CHECK_EQ(frames, 1);
    CHECK_EQ(m.u.heartbeat.host_ms, 99);
    CHECK_EQ(d.stats.overruns, 1);
    /* a chunk of exactly 512 bytes is decoded (and fails on its content, not as an overrun) */
    for (int i = 0; i < 512; i++) (void)fw_decoder_push(&d, 0x01, &m, &err);
    CHECK_EQ(fw_decoder_push(&d, 0x00, &m, &err), FW_DEC_ERROR);
    CHECK(err != FW_ERR_OVERRUN);
}

static void test_decoder_idle_and_seq_gaps(void)
{
    fw_decoder_t d;
    fw_decoder_init(&d);
    fw_msg_t m, hb = {.type = FW_MSG_HEARTBEAT};
    fw_error_t err;
    for (int i = 0; i < 10; i++) CHECK_EQ(fw_decoder_push(&d, 0x00, &m, &err), FW_DEC_PENDING);
    static const uint16_t seqs[] = {65533, 65534, 1, 2, 2, 5}; /* wrap with a gap of 2, a repeat, a gap of 2 */
    uint8_t wire[32];
    for (size_t k = 0; k < sizeof seqs / sizeof seqs[0]; k++) {
        size_t w = fw_encode_frame(&hb, seqs[k], wire, sizeof wire);
        for (size_t i = 0; i < w; i++) (void)fw_decoder_push(&d, wire[i], &m, &err);
    }
    CHECK_EQ(d.stats.frames, 6);
    CHECK_EQ(d.stats.seq_gaps, 4);
    CHECK_EQ(d.stats.crc_errors + d.stats.other_errors + d.stats.overruns, 0);
}

static void test_every_single_bit_flip_is_caught(void)
{
    /* a CRC-16 catches every 1-bit error; COBS damage shows up as a cobs/short/length error instead */
    fw_msg_t m = {.type = FW_MSG_CONFIG, .u.config = {250, 10000}}, out;
    uint8_t wire[32];
    size_t w = fw_encode_frame(&m, 3, wire, sizeof wire);
    int missed = 0;
    for (size_t byte = 0; byte + 1 < w; byte++) {
        for (int bit = 0; bit < 8; bit++) {
            uint8_t bad[32];
            memcpy(bad, wire, w);
            bad[byte] ^= (uint8_t)(1u << bit);
            fw_decoder_t d;
            fw_decoder_init(&d);
            fw_error_t err;
            for (size_t i = 0; i < w; i++) missed += fw_decoder_push(&d, bad[i], &out, &err) == FW_DEC_FRAME;
        }
    }
    CHECK_EQ(missed, 0);
}

void run_codec_tests(void)
{
    RUN(test_crc_check_value);
    RUN(test_cobs_reference_examples);
    RUN(test_cobs_round_trip_and_in_place);
    RUN(test_cobs_rejects_malformed_input);
    RUN(test_shared_vectors);
    RUN(test_vectors_in_one_stream);
    RUN(test_encoder_refuses_what_python_refuses);
    RUN(test_largest_report_round_trips);
    RUN(test_decoder_overrun_and_resync);
    RUN(test_decoder_idle_and_seq_gaps);
    RUN(test_every_single_bit_flip_is_caught);
}
