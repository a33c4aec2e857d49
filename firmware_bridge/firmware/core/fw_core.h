/* The firmware of PROTOCOL.md over the HAL: command dispatcher, motor watchdog, emergency stop,
 * limit switches, sensor-report scheduler. One static instance; call fw_core_poll() from the main loop.
 */
#ifndef FW_CORE_H
#define FW_CORE_H

#include <stdbool.h>
#include <stdint.h>

#include "fw_proto.h"

#ifdef __cplusplus
extern "C" {
#endif

#define FW_VERSION_MAJOR 0
#define FW_VERSION_MINOR 1
#define FW_VERSION_PATCH 0

/* Channels this build can drive (the board's n_channels must not exceed it). */
#ifndef FW_CORE_MAX_CHANNELS
#define FW_CORE_MAX_CHANNELS 16
#endif

/* Outgoing bytes queued while the UART is busy; a frame that does not fit is dropped (counted). */
#ifndef FW_TX_BUFFER
#define FW_TX_BUFFER 512u
#endif

#define FW_DEFAULT_WATCHDOG_MS 250u
#define FW_DEFAULT_REPORT_PERIOD_US 10000u
#define FW_WATCHDOG_MS_MIN 10u
#define FW_WATCHDOG_MS_MAX 10000u
#define FW_REPORT_PERIOD_US_MIN 1000ul
#define FW_REPORT_PERIOD_US_MAX 1000000ul
/* RX_ERRORS fault: raised by a dropped frame after this long without one (so once per burst). */
#define FW_RX_ERROR_QUIET_US 1000000ul

/* What the board is; reported in INFO. */
typedef struct {
    uint8_t n_channels;       /* 1 .. FW_CORE_MAX_CHANNELS */
    uint8_t adc_bits;         /* 1 .. 16 */
    int32_t sensor_min_pa;    /* pressure at ADC count 0 (informative; the host calibrates) */
    int32_t sensor_max_pa;    /* pressure at the top count */
} fw_board_t;

typedef struct {
    fw_board_t board;
    fw_decoder_t rx;
    fw_msg_t msg;                        /* scratch: the frame being handled (static, not on the stack) */
    uint8_t frame[FW_WIRE_CAP(8u + 6u * FW_CORE_MAX_CHANNELS)]; /* scratch: one outgoing frame */
    uint8_t tx[FW_TX_BUFFER];            /* ring of outgoing bytes */
    uint16_t tx_head, tx_len, tx_seq;
    uint32_t tx_dropped_frames;

    int16_t duty[FW_CORE_MAX_CHANNELS];     /* as commanded by the host */
    int16_t applied[FW_CORE_MAX_CHANNELS];  /* as given to the HAL (limits, driver faults) */
    uint8_t limits[FW_CORE_MAX_CHANNELS];
    uint8_t sensor_fault[FW_CORE_MAX_CHANNELS];

    uint32_t now_us;
    uint16_t watchdog_ms;
    uint32_t report_period_us;
    uint32_t last_feed_us, next_report_us, last_rx_error_us;
    bool configured, estop, watchdog_armed, watchdog_tripped, rx_error_burst;
    uint16_t rx_errors;                  /* frames dropped (saturates at 65535), in every report */
    uint32_t commands, reports;
} fw_core_t;

/* Power-up: motors off, not configured, default watchdog and report period. False if the board does
 * not fit this build (n_channels 0 or above FW_CORE_MAX_CHANNELS, adc_bits outside 1..16). */
bool fw_core_init(fw_core_t *c, const fw_board_t *board);

/* One main-loop step: read the UART, handle frames, run the watchdog, enforce the limit switches,
 * drive the motors, send a report when one is due, flush the UART. */
void fw_core_poll(fw_core_t *c);

/* Handle one received byte (fw_core_poll calls it for every byte the HAL delivers). */
void fw_core_receive(fw_core_t *c, uint8_t byte);

/* Status bits of the next SENSOR_REPORT. */
uint8_t fw_core_status(const fw_core_t *c);

#ifdef __cplusplus
}
#endif

#endif
