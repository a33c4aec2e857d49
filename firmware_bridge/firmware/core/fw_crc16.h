/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, xorout 0): the frame check of PROTOCOL.md. */
#ifndef FW_CRC16_H
#define FW_CRC16_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FW_CRC16_INIT 0xFFFFu

/* Continue a CRC over `len` bytes; start with FW_CRC16_INIT. The bitwise loop: no table, ~40 bytes of code. */
uint16_t fw_crc16_update(uint16_t crc, const uint8_t *data, size_t len);

/* CRC of one buffer ("123456789" gives 0x29B1). */
uint16_t fw_crc16(const uint8_t *data, size_t len);

#ifdef __cplusplus
}
#endif

#endif
