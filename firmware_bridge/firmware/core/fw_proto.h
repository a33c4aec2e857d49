/* Serial protocol v1 (firmware_bridge/PROTOCOL.md): message layouts, frame encoder and streaming decoder.
 *
 * Integer fields only, fixed little-endian layouts, no dynamic allocation, no floating point. Every
 * message type is decoded and encoded (the MCU only needs half of them, the tests need all of them to
 * check the shared vectors byte for byte).
 */
#ifndef FW_PROTO_H
#define FW_PROTO_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FW_PROTOCOL_VERSION 1u
#define FW_HEADER_SIZE 6u
#define FW_CRC_SIZE 2u
#define FW_MAX_PAYLOAD 400u
#define FW_MAX_RAW_FRAME (FW_HEADER_SIZE + FW_MAX_PAYLOAD + FW_CRC_SIZE) /* 408 */
#define FW_MAX_WIRE_FRAME (FW_MAX_RAW_FRAME + FW_MAX_RAW_FRAME / 254u + 2u) /* 411 */
#define FW_RX_BUFFER 512u           /* bytes kept while looking for a delimiter; more is an overrun */
#define FW_PROTO_MAX_CHANNELS 64u   /* the protocol's limit on n */
#define FW_DUTY_INVALID (-32768)

/* How many channels a decoded message stores. A frame with more (up to 64) is still checked in full
 * and keeps its `n`; only the first FW_MSG_MAX_CHANNELS values are stored. A small MCU may lower it. */
#ifndef FW_MSG_MAX_CHANNELS
#define FW_MSG_MAX_CHANNELS FW_PROTO_MAX_CHANNELS
#endif

/* Wire bytes (with delimiter) needed to encode a payload of `n` bytes; also enough room for the
 * in-place encoding fw_encode_frame does. */
#define FW_WIRE_CAP(n) ((n) + FW_HEADER_SIZE + FW_CRC_SIZE + 4u)

typedef enum {
    FW_MSG_HELLO = 0x01,
    FW_MSG_INFO = 0x02,
    FW_MSG_CONFIG = 0x03,
    FW_MSG_ACK = 0x04,
    FW_MSG_MOTOR_COMMAND = 0x10,
    FW_MSG_HEARTBEAT = 0x11,
    FW_MSG_SENSOR_REPORT = 0x20,
    FW_MSG_FAULT = 0x21,
    FW_MSG_ESTOP = 0x30
} fw_msg_type_t;

/* SENSOR_REPORT status bits, per-channel limit and fault bits, FAULT codes, ACK status. */
#define FW_STATUS_WATCHDOG_TRIPPED 0x01u
#define FW_STATUS_ESTOP_LATCHED 0x02u
#define FW_STATUS_CONFIGURED 0x04u
#define FW_LIMIT_RETRACTED 0x01u
#define FW_LIMIT_EXTENDED 0x02u
#define FW_CH_FAULT_SENSOR 0x01u
#define FW_CH_FAULT_MOTOR 0x02u
#define FW_FAULT_WATCHDOG 1u
#define FW_FAULT_ESTOP 2u
#define FW_FAULT_LIMIT 3u
#define FW_FAULT_SENSOR 4u
#define FW_FAULT_RX_ERRORS 5u
#define FW_FAULT_NO_CHANNEL 0xFFu
#define FW_ACK_OK 0u
#define FW_ACK_BAD_LENGTH 1u
#define FW_ACK_BAD_VALUE 2u
#define FW_ACK_ESTOPPED 3u
#define FW_ACK_UNKNOWN_TYPE 4u

typedef struct { uint16_t protocol; } fw_hello_t;

typedef struct {
    uint8_t protocol, fw_major, fw_minor, fw_patch, n_channels, adc_bits;
    uint16_t watchdog_ms;
    int32_t sensor_min_pa, sensor_max_pa;
    uint32_t report_period_us;
} fw_info_t;

typedef struct { uint16_t watchdog_ms; uint32_t report_period_us; } fw_config_t; /* reserved u16 = 0 */

typedef struct { uint16_t acked_seq; uint8_t acked_type, status; } fw_ack_t;

typedef struct {
    uint8_t n;                                /* as received (0..64) */
    int16_t duty_q15[FW_MSG_MAX_CHANNELS];    /* Q15, ±32767; first min(n, FW_MSG_MAX_CHANNELS) stored */
} fw_motor_command_t;

typedef struct { uint32_t host_ms; } fw_heartbeat_t;

typedef struct { uint16_t adc, position; uint8_t limits, faults; } fw_channel_report_t;

typedef struct {
    uint32_t mcu_time_us;
    uint8_t n, status;
    uint16_t rx_crc_errors;
    fw_channel_report_t ch[FW_MSG_MAX_CHANNELS];
} fw_sensor_report_t;

typedef struct { uint32_t mcu_time_us; uint8_t code, channel; uint16_t detail; } fw_fault_t;

typedef struct { uint8_t action; } fw_estop_t; /* 1 engage, 0 reset */

/* One decoded (or to-be-encoded) message. */
typedef struct {
    uint8_t type; /* fw_msg_type_t */
    uint16_t seq;
    union {
        fw_hello_t hello;
        fw_info_t info;
        fw_config_t config;
        fw_ack_t ack;
        fw_motor_command_t motor;
        fw_heartbeat_t heartbeat;
        fw_sensor_report_t report;
        fw_fault_t fault;
        fw_estop_t estop;
    } u;
} fw_msg_t;

/* Why a frame was dropped; the order is the receiver's order of checks (PROTOCOL.md). */
typedef enum {
    FW_ERR_NONE = 0,
    FW_ERR_COBS,
    FW_ERR_SHORT,
    FW_ERR_CRC,
    FW_ERR_VERSION,
    FW_ERR_LENGTH,
    FW_ERR_TYPE,
    FW_ERR_PAYLOAD,
    FW_ERR_OVERRUN
} fw_error_t;

/* Lower-case name of an error kind as the Python codec spells it ("crc", "payload", ...). */
const char *fw_error_name(fw_error_t err);

/* Upper-case message name ("HELLO", ...), or NULL for an unknown type. */
const char *fw_msg_type_name(uint8_t type);

/* Check and parse one COBS-decoded frame (header + payload + CRC). */
fw_error_t fw_decode_raw(const uint8_t *raw, size_t len, fw_msg_t *out);

/* Payload of `m` into `out` (at least FW_MAX_PAYLOAD bytes). Returns its length, or -1 when the
 * message cannot be encoded (n > 64 or > FW_MSG_MAX_CHANNELS, duty -32768, estop action not 0/1,
 * unknown type) -- the same refusals as the Python encoder. */
int fw_pack_payload(const fw_msg_t *m, uint8_t *out);

/* Wire bytes of `m` numbered `seq` (COBS + the 0x00 delimiter) into `out`. Returns the length, or 0
 * when the message is invalid or `cap` < FW_WIRE_CAP(payload length). No scratch buffer: the raw frame
 * is built inside `out` and COBS-encoded in place. */
size_t fw_encode_frame(const fw_msg_t *m, uint16_t seq, uint8_t *out, size_t cap);

typedef struct {
    uint32_t frames, bytes, crc_errors, other_errors, overruns, seq_gaps;
} fw_decoder_stats_t;

typedef enum { FW_DEC_PENDING = 0, FW_DEC_FRAME, FW_DEC_ERROR } fw_dec_result_t;

/* Streaming receiver: bytes in, at most one frame or error out per byte. */
typedef struct {
    uint8_t buf[FW_RX_BUFFER];
    uint16_t len;
    bool discarding;   /* after an overrun: drop everything up to the next 0x00 */
    bool have_seq;
    uint16_t last_seq;
    fw_decoder_stats_t stats;
} fw_decoder_t;

void fw_decoder_init(fw_decoder_t *d);

/* Forget partial input and the sequence history (counters are kept). */
void fw_decoder_reset(fw_decoder_t *d);

/* Push one byte. FW_DEC_FRAME: `*out` holds a checked message. FW_DEC_ERROR: `*err` says why a frame
 * was dropped (an overrun is reported once, when it starts). Two 0x00 in a row are idle, not an error. */
fw_dec_result_t fw_decoder_push(fw_decoder_t *d, uint8_t byte, fw_msg_t *out, fw_error_t *err);

#ifdef __cplusplus
}
#endif

#endif
