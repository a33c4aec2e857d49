/* A scripted HAL for the unit tests: the test sets the clock, sensors and switches, and reads back
 * motor outputs and the bytes the core sent. */
#ifndef HAL_FAKE_H
#define HAL_FAKE_H

#include <stddef.h>
#include <stdint.h>

#include "fw_proto.h"

#define FAKE_CHANNELS 16
#define FAKE_RX 8192
#define FAKE_TX 65536

typedef struct {
    uint32_t now_us;
    uint16_t adc[FAKE_CHANNELS], position[FAKE_CHANNELS];
    uint8_t limits[FAKE_CHANNELS], motor_fault[FAKE_CHANNELS];
    int16_t motor[FAKE_CHANNELS];
    unsigned motor_sets;
    uint8_t rx[FAKE_RX];
    size_t rx_len, rx_pos;
    size_t reads, max_read;        /* serial_read calls; most bytes one call returned */
    uint8_t tx[FAKE_TX];
    size_t tx_len;
    size_t tx_accept;              /* bytes the UART takes per write call (SIZE_MAX: all) */
} fake_hal_t;

extern fake_hal_t fake;

/* Everything to power-up values: t = 0, sensors at 410 counts, switches open, UART empty. */
void fake_reset(void);

/* The host sends `m` numbered `seq` (encoded with the core's own encoder). */
void fake_host_send(const fw_msg_t *m, uint16_t seq);

/* The host sends raw bytes. */
void fake_host_send_bytes(const uint8_t *data, size_t len);

/* Decode what the core sent since the last call into `out` (at most `max`); returns how many frames,
 * and counts any undecodable chunk in `*errors` (may be NULL). */
int fake_take_frames(fw_msg_t *out, int max, int *errors);

#endif
