/* Messages as the text of a test-vector line ("seq=3 acked_seq=2 ..."), for the tests and the codec tool. */
#ifndef FW_TEXT_H
#define FW_TEXT_H

#include <stddef.h>

#include "fw_proto.h"

/* The fields of `m` in the vectors' layout order, as firmware_bridge/vectors.py writes them. Returns
 * the length written, or -1 if `cap` is too small. */
int fw_text_fields(const fw_msg_t *m, char *out, size_t cap);

/* Lower-case hex of `len` bytes; `out` needs 2 * len + 1 bytes. */
void fw_text_hex(const unsigned char *data, size_t len, char *out);

/* Parse hex (even length, no spaces) into `out`; returns the byte count or -1. */
long fw_text_unhex(const char *hex, size_t hex_len, unsigned char *out, size_t cap);

#endif
