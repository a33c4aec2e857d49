/* COBS encoder and decoder (see fw_cobs.h for the in-place rules). */
#include "fw_cobs.h"

size_t fw_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    if (cap < FW_COBS_MAX_ENCODED(len)) {
        return 0;
    }
    size_t code_idx = 0;
    size_t o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < len; i++) {
        uint8_t b = in[i]; /* read before any write of this step (in-place encoding relies on it) */
        if (b == 0) {
            out[code_idx] = code;
            code_idx = o++;
            code = 1;
        } else {
            out[o++] = b;
            code++;
            /* a full block of 254 starts a new one only if more input follows (as the Python package) */
            if (code == 0xFF && i + 1 < len) {
                out[code_idx] = code;
                code_idx = o++;
                code = 1;
            }
        }
    }
    out[code_idx] = code;
    return o;
}

bool fw_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t *out_len)
{
    size_t i = 0;
    size_t o = 0;
    while (i < len) {
        uint8_t code = in[i++];
        if (code == 0) {
            return false;
        }
        size_t end = i + (size_t)code - 1u;
        if (end > len) {
            return false; /* the block runs past the end of the frame */
        }
        while (i < end) {
            uint8_t b = in[i++];
            if (b == 0) {
                return false;
            }
            out[o++] = b;
        }
        if (i < len && code < 0xFF) {
            out[o++] = 0;
        }
    }
    *out_len = o;
    return true;
}
