/* Consistent Overhead Byte Stuffing, byte-compatible with the Python `cobs` package the host uses. */
#ifndef FW_COBS_H
#define FW_COBS_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Largest encoding of `n` bytes (no delimiter): one code byte per started block of 254. */
#define FW_COBS_MAX_ENCODED(n) ((n) + (n) / 254u + 1u)

/* Encoding may run in place when the input sits this many bytes after the output (inputs < 508 bytes):
 * the writer never overtakes the reader. */
#define FW_COBS_INPLACE_OFFSET 3u

/* Encode `len` bytes of `in` into `out` (no trailing 0x00). Returns the encoded length, or 0 when `cap`
 * is too small. `out` may overlap `in` only as `in == out + FW_COBS_INPLACE_OFFSET`. */
size_t fw_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);

/* Decode `len` bytes (one frame without its delimiter) into `out`, which may be `in` itself (the output
 * never overtakes the input). False on a 0x00 inside or a block running past the end; `*out_len` is
 * then undefined. An empty input decodes to an empty output (as the Python package does). */
bool fw_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t *out_len);

#ifdef __cplusplus
}
#endif

#endif
