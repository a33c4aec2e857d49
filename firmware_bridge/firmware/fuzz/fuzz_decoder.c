/* libFuzzer target: the streaming frame decoder on arbitrary bytes.
 *
 * Besides "no crash, no sanitizer report" it checks what must hold for every input: each decoded frame
 * re-encodes, and the re-encoding decodes to the same message; counters add up; an encoded frame
 * never exceeds FW_MAX_WIRE_FRAME.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "fw_proto.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static fw_decoder_t dec, dec2;

static void must(int cond)
{
    if (!cond) abort();
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    fw_decoder_init(&dec);
    uint32_t results = 0;
    for (size_t i = 0; i < size; i++) {
        fw_msg_t m;
        fw_error_t err = FW_ERR_NONE;
        fw_dec_result_t r = fw_decoder_push(&dec, data[i], &m, &err);
        if (r == FW_DEC_ERROR) {
            must(err != FW_ERR_NONE);
            results++;
        }
        if (r != FW_DEC_FRAME) continue;
        results++;
        uint8_t wire[FW_MAX_WIRE_FRAME + 8];
        size_t w = fw_encode_frame(&m, m.seq, wire, sizeof wire);
        must(w > 0 && w <= FW_MAX_WIRE_FRAME);
        must(wire[w - 1] == 0 && memchr(wire, 0, w - 1) == NULL);
        fw_decoder_init(&dec2);
        fw_msg_t back;
        int frames = 0;
        for (size_t k = 0; k < w; k++) {
            fw_error_t e2;
            fw_dec_result_t r2 = fw_decoder_push(&dec2, wire[k], &back, &e2);
            must(r2 != FW_DEC_ERROR);
            frames += r2 == FW_DEC_FRAME;
        }
        must(frames == 1 && back.type == m.type && back.seq == m.seq);
        uint8_t p1[FW_MAX_PAYLOAD], p2[FW_MAX_PAYLOAD];
        int n1 = fw_pack_payload(&m, p1), n2 = fw_pack_payload(&back, p2);
        must(n1 >= 0 && n1 == n2 && memcmp(p1, p2, (size_t)n1) == 0);
    }
    const fw_decoder_stats_t *s = &dec.stats;
    must(s->bytes == size);
    must(s->frames + s->crc_errors + s->other_errors + s->overruns == results);
    return 0;
}
