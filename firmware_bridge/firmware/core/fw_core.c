/* The firmware core: dispatcher, watchdog, estop, limit switches, report scheduler (no floating point). */
#include "fw_core.h"

#include <string.h>

#include "fw_hal.h"

_Static_assert(FW_CORE_MAX_CHANNELS <= FW_MSG_MAX_CHANNELS, "a MOTOR_COMMAND must hold every channel");
_Static_assert(FW_TX_BUFFER >= FW_WIRE_CAP(8u + 6u * FW_CORE_MAX_CHANNELS), "the UART ring must hold a report");

#define RX_CHUNK 32u
#define RX_CHUNKS_PER_POLL 8u /* at most 256 bytes per poll, so a flood cannot starve the watchdog */

/* sensor_fault[] states: a FAULT SENSOR goes out once when a reading reaches a rail */
enum { SENSOR_OK = 0, SENSOR_REPORTED, SENSOR_PENDING_LOW, SENSOR_PENDING_HIGH };

/* `t` is at or before `now` on the wrapping microsecond clock. */
static bool reached(uint32_t now, uint32_t t) { return (uint32_t)(now - t) < 0x80000000ul; }

/* -- output --------------------------------------------------------------------------------------- */

static void tx_push(fw_core_t *c, const uint8_t *data, size_t len)
{
    if (len > (size_t)(FW_TX_BUFFER - c->tx_len)) {
        c->tx_dropped_frames++; /* whole frames only: a torn frame would cost the next one too */
        return;
    }
    for (size_t i = 0; i < len; i++) {
        c->tx[(c->tx_head + c->tx_len) % FW_TX_BUFFER] = data[i];
        c->tx_len++;
    }
}

static void tx_flush(fw_core_t *c)
{
    while (c->tx_len > 0) {
        size_t run = FW_TX_BUFFER - c->tx_head; /* contiguous bytes up to the end of the ring */
        if (run > c->tx_len) run = c->tx_len;
        size_t n = fw_hal_serial_write(&c->tx[c->tx_head], run);
        if (n > run) n = run;
        c->tx_head = (uint16_t)((c->tx_head + n) % FW_TX_BUFFER);
        c->tx_len = (uint16_t)(c->tx_len - n);
        if (n < run) return; /* the UART is full: the rest waits for the next poll */
    }
}

/* Encode c->msg (filled by the caller) and queue it. Every frame takes a sequence number, also a dropped
 * one, so the host sees the loss as a gap. */
static void send(fw_core_t *c)
{
    size_t n = fw_encode_frame(&c->msg, c->tx_seq, c->frame, sizeof c->frame);
    c->tx_seq++;
    if (n == 0) {
        c->tx_dropped_frames++;
        return;
    }
    tx_push(c, c->frame, n);
}

static void send_ack(fw_core_t *c, uint16_t seq, uint8_t type, uint8_t status)
{
    c->msg.type = FW_MSG_ACK;
    c->msg.u.ack.acked_seq = seq;
    c->msg.u.ack.acked_type = type;
    c->msg.u.ack.status = status;
    send(c);
}

static void send_fault(fw_core_t *c, uint8_t code, uint8_t channel, uint16_t detail)
{
    c->msg.type = FW_MSG_FAULT;
    c->msg.u.fault.mcu_time_us = c->now_us;
    c->msg.u.fault.code = code;
    c->msg.u.fault.channel = channel;
    c->msg.u.fault.detail = detail;
    send(c);
}

static void send_info(fw_core_t *c)
{
    fw_info_t *i = &c->msg.u.info;
    c->msg.type = FW_MSG_INFO;
    i->protocol = FW_PROTOCOL_VERSION;
    i->fw_major = FW_VERSION_MAJOR;
    i->fw_minor = FW_VERSION_MINOR;
    i->fw_patch = FW_VERSION_PATCH;
    i->n_channels = c->board.n_channels;
    i->adc_bits = c->board.adc_bits;
    i->watchdog_ms = c->watchdog_ms;
    i->sensor_min_pa = c->board.sensor_min_pa;
    i->sensor_max_pa = c->board.sensor_max_pa;
    i->report_period_us = c->report_period_us;
    send(c);
}

/* -- state ---------------------------------------------------------------------------------------- */

static void stop_motors(fw_core_t *c)
{
    for (uint8_t ch = 0; ch < c->board.n_channels; ch++) c->duty[ch] = 0;
}

static void feed_watchdog(fw_core_t *c)
{
    c->watchdog_armed = true;
    c->watchdog_tripped = false;
    c->last_feed_us = c->now_us;
}

uint8_t fw_core_status(const fw_core_t *c)
{
    return (uint8_t)((c->watchdog_tripped ? FW_STATUS_WATCHDOG_TRIPPED : 0u)
                     | (c->estop ? FW_STATUS_ESTOP_LATCHED : 0u) | (c->configured ? FW_STATUS_CONFIGURED : 0u));
}

bool fw_core_init(fw_core_t *c, const fw_board_t *board)
{
    memset(c, 0, sizeof *c);
    if (board->n_channels == 0 || board->n_channels > FW_CORE_MAX_CHANNELS || board->adc_bits < 1
        || board->adc_bits > 16) {
        return false;
    }
    c->board = *board;
    fw_decoder_init(&c->rx);
    c->watchdog_ms = FW_DEFAULT_WATCHDOG_MS;
    c->report_period_us = FW_DEFAULT_REPORT_PERIOD_US;
    c->now_us = fw_hal_micros();
    c->next_report_us = c->now_us; /* reports flow from power-up */
    for (uint8_t ch = 0; ch < c->board.n_channels; ch++) fw_hal_motor_set(ch, 0);
    return true;
}

/* -- the dispatcher ------------------------------------------------------------------------------- */

static void handle(fw_core_t *c)
{
    fw_msg_t *m = &c->msg;
    uint16_t seq = m->seq;
    switch (m->type) {
    case FW_MSG_HELLO:
        send_info(c);
        break;
    case FW_MSG_CONFIG: {
        uint16_t wd = m->u.config.watchdog_ms;
        uint32_t period = m->u.config.report_period_us;
        if (wd < FW_WATCHDOG_MS_MIN || wd > FW_WATCHDOG_MS_MAX || period < FW_REPORT_PERIOD_US_MIN
            || period > FW_REPORT_PERIOD_US_MAX) {
            send_ack(c, seq, FW_MSG_CONFIG, FW_ACK_BAD_VALUE);
            break;
        }
        c->watchdog_ms = wd;
        c->report_period_us = period;
        if (!reached(c->now_us + period, c->next_report_us)) c->next_report_us = c->now_us + period;
        c->configured = true;
        send_ack(c, seq, FW_MSG_CONFIG, FW_ACK_OK);
        break;
    }
    case FW_MSG_MOTOR_COMMAND:
        if (m->u.motor.n != c->board.n_channels) {
            send_ack(c, seq, FW_MSG_MOTOR_COMMAND, FW_ACK_BAD_LENGTH);
            break;
        }
        feed_watchdog(c); /* the host is alive, even while the stop is latched */
        if (c->estop) {
            send_ack(c, seq, FW_MSG_MOTOR_COMMAND, FW_ACK_ESTOPPED);
            break;
        }
        for (uint8_t ch = 0; ch < c->board.n_channels; ch++) c->duty[ch] = m->u.motor.duty_q15[ch];
        c->commands++;
        break;
    case FW_MSG_HEARTBEAT:
        feed_watchdog(c);
        break;
    case FW_MSG_ESTOP: {
        bool engage = m->u.estop.action != 0;
        if (engage && !c->estop) {
            stop_motors(c);
            send_fault(c, FW_FAULT_ESTOP, FW_FAULT_NO_CHANNEL, 1);
        } else if (!engage && c->estop) {
            send_fault(c, FW_FAULT_ESTOP, FW_FAULT_NO_CHANNEL, 0); /* reset; the motors stay stopped */
        }
        c->estop = engage;
        send_ack(c, seq, FW_MSG_ESTOP, FW_ACK_OK);
        break;
    }
    default: /* a valid frame of a type the MCU sends but never receives (INFO, ACK, ...) */
        send_ack(c, seq, m->type, FW_ACK_UNKNOWN_TYPE);
        break;
    }
}

static void count_rx_error(fw_core_t *c)
{
    if (c->rx_errors < 0xFFFFu) c->rx_errors++;
    if (!c->rx_error_burst) {
        c->rx_error_burst = true;
        send_fault(c, FW_FAULT_RX_ERRORS, FW_FAULT_NO_CHANNEL, c->rx_errors);
    }
    c->last_rx_error_us = c->now_us;
}

void fw_core_receive(fw_core_t *c, uint8_t byte)
{
    fw_error_t err = FW_ERR_NONE;
    switch (fw_decoder_push(&c->rx, byte, &c->msg, &err)) {
    case FW_DEC_FRAME: handle(c); break;
    case FW_DEC_ERROR: count_rx_error(c); break;
    case FW_DEC_PENDING: break;
    }
}

/* -- periodic work -------------------------------------------------------------------------------- */

static void run_watchdog(fw_core_t *c)
{
    if (c->watchdog_armed && !c->watchdog_tripped
        && (uint32_t)(c->now_us - c->last_feed_us) > (uint32_t)c->watchdog_ms * 1000ul) {
        c->watchdog_tripped = true;
        stop_motors(c);
        send_fault(c, FW_FAULT_WATCHDOG, FW_FAULT_NO_CHANNEL, c->watchdog_ms);
    }
    if (c->rx_error_burst && (uint32_t)(c->now_us - c->last_rx_error_us) > FW_RX_ERROR_QUIET_US) {
        c->rx_error_burst = false;
    }
}

/* Limit switches and driver faults gate what reaches the H-bridges; the commanded duty is kept, so a
 * motor resumes as soon as its switch opens. */
static void drive_motors(fw_core_t *c)
{
    for (uint8_t ch = 0; ch < c->board.n_channels; ch++) {
        uint8_t lim = (uint8_t)(fw_hal_limits_read(ch) & (FW_LIMIT_RETRACTED | FW_LIMIT_EXTENDED));
        uint8_t closed_now = (uint8_t)(lim & (uint8_t)~c->limits[ch]);
        c->limits[ch] = lim;
        if (closed_now) send_fault(c, FW_FAULT_LIMIT, ch, lim);
        int16_t d = c->duty[ch];
        if (((lim & FW_LIMIT_RETRACTED) && d < 0) || ((lim & FW_LIMIT_EXTENDED) && d > 0)
            || fw_hal_motor_fault(ch)) {
            d = 0;
        }
        if (d != c->applied[ch]) {
            fw_hal_motor_set(ch, d);
            c->applied[ch] = d;
        }
    }
}

static void send_report(fw_core_t *c)
{
    fw_sensor_report_t *r = &c->msg.u.report;
    uint16_t top = (uint16_t)((1ul << c->board.adc_bits) - 1u);
    c->msg.type = FW_MSG_SENSOR_REPORT;
    r->mcu_time_us = c->now_us;
    r->n = c->board.n_channels;
    r->status = fw_core_status(c);
    r->rx_crc_errors = c->rx_errors;
    for (uint8_t ch = 0; ch < c->board.n_channels; ch++) {
        uint16_t adc = fw_hal_adc_read(ch);
        uint8_t rail = (adc == 0 || adc >= top) ? FW_CH_FAULT_SENSOR : 0u;
        if (rail && c->sensor_fault[ch] == SENSOR_OK) {
            /* the report and the FAULT share c->msg: the FAULT goes out right after the report */
            c->sensor_fault[ch] = adc == 0 ? SENSOR_PENDING_LOW : SENSOR_PENDING_HIGH;
        } else if (!rail) {
            c->sensor_fault[ch] = SENSOR_OK;
        }
        r->ch[ch].adc = adc;
        r->ch[ch].position = fw_hal_position_read(ch);
        r->ch[ch].limits = c->limits[ch];
        r->ch[ch].faults = (uint8_t)(rail | (fw_hal_motor_fault(ch) ? FW_CH_FAULT_MOTOR : 0u));
    }
    send(c);
    c->reports++;
    for (uint8_t ch = 0; ch < c->board.n_channels; ch++) {
        if (c->sensor_fault[ch] == SENSOR_PENDING_LOW || c->sensor_fault[ch] == SENSOR_PENDING_HIGH) {
            uint16_t stuck = c->sensor_fault[ch] == SENSOR_PENDING_LOW ? 0u : top;
            c->sensor_fault[ch] = SENSOR_REPORTED;
            send_fault(c, FW_FAULT_SENSOR, ch, stuck); /* detail: the rail it sticks to, in counts */
        }
    }
}

void fw_core_poll(fw_core_t *c)
{
    uint8_t chunk[RX_CHUNK];
    c->now_us = fw_hal_micros();
    for (uint8_t k = 0; k < RX_CHUNKS_PER_POLL; k++) {
        size_t n = fw_hal_serial_read(chunk, sizeof chunk);
        if (n > sizeof chunk) n = sizeof chunk;
        for (size_t i = 0; i < n; i++) fw_core_receive(c, chunk[i]);
        if (n < sizeof chunk) break;
    }
    run_watchdog(c);
    drive_motors(c);
    if (reached(c->now_us, c->next_report_us)) {
        send_report(c);
        c->next_report_us += c->report_period_us;
        if (reached(c->now_us, c->next_report_us)) c->next_report_us = c->now_us + c->report_period_us; /* no burst */
    }
    tx_flush(c);
}
