/* fw-codec: the C decoder on stdin, for differential tests against the Python codec.
 *
 * Each input line is a hex chunk fed to one long-lived decoder ("reset" starts a new one). For every
 * result it prints "FRAME <wire hex re-encoded by C> <TYPE> <fields>", "ERROR kind=<kind>" or "OVERRUN",
 * then "END" after each line.
 */
#include <stdio.h>
#include <string.h>

#include "fw_proto.h"
#include "fw_text.h"

static char line[1 << 20];
static unsigned char bytes[1 << 19];
static char text[8192], hex[2 * FW_MAX_WIRE_FRAME + 8];

int main(void)
{
    static fw_decoder_t d;
    fw_decoder_init(&d);
    while (fgets(line, sizeof line, stdin)) {
        size_t len = strcspn(line, "\r\n");
        line[len] = 0;
        if (strcmp(line, "reset") == 0) {
            fw_decoder_init(&d);
            printf("END\n");
            continue;
        }
        long n = fw_text_unhex(line, len, bytes, sizeof bytes);
        if (n < 0) {
            printf("BADHEX\nEND\n");
            continue;
        }
        for (long i = 0; i < n; i++) {
            fw_msg_t m;
            fw_error_t err;
            fw_dec_result_t r = fw_decoder_push(&d, bytes[i], &m, &err);
            if (r == FW_DEC_FRAME) {
                unsigned char wire[FW_MAX_WIRE_FRAME + 8];
                size_t w = fw_encode_frame(&m, m.seq, wire, sizeof wire);
                fw_text_hex(wire, w, hex);
                fw_text_fields(&m, text, sizeof text);
                printf("FRAME %s %s %s\n", hex, fw_msg_type_name(m.type), text);
            } else if (r == FW_DEC_ERROR) {
                if (err == FW_ERR_OVERRUN) printf("OVERRUN\n");
                else printf("ERROR kind=%s\n", fw_error_name(err));
            }
        }
        printf("END\n");
        fflush(stdout);
    }
    return 0;
}
