/* Message layouts, frame encoder and streaming decoder of protocol v1. */
#include "fw_proto.h"

#include "fw_cobs.h"
#include "fw_crc16.h"

/* -- little-endian helpers ------------------------------------------------------------------------ */

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8)); }

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Two's complement reinterpretation without implementation-defined conversions. */
static int16_t to_i16(uint16_t v) { return v < 0x8000u ? (int16_t)v : (int16_t)(-(int32_t)(0x10000ul - v)); }

static int32_t to_i32(uint32_t v)
{
    return v < 0x80000000ul ? (int32_t)v : (int32_t)(-(int32_t)(0xFFFFFFFFul - v) - 1);
}

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static void put_i16(uint8_t *p, int16_t v) { put_u16(p, (uint16_t)v); }
static void put_i32(uint8_t *p, int32_t v) { put_u32(p, (uint32_t)v); }

/* -- names ---------------------------------------------------------------------------------------- */

const char *fw_error_name(fw_error_t err)
{
    switch (err) {
    case FW_ERR_NONE: return "none";
    case FW_ERR_COBS: return "cobs";
    case FW_ERR_SHORT: return "short";
    case FW_ERR_CRC: return "crc";
    case FW_ERR_VERSION: return "version";
    case FW_ERR_LENGTH: return "length";
    case FW_ERR_TYPE: return "type";
    case FW_ERR_PAYLOAD: return "payload";
    case FW_ERR_OVERRUN: return "overrun";
    }
    return "?";
}

const char *fw_msg_type_name(uint8_t type)
{
    switch (type) {
    case FW_MSG_HELLO: return "HELLO";
    case FW_MSG_INFO: return "INFO";
    case FW_MSG_CONFIG: return "CONFIG";
    case FW_MSG_ACK: return "ACK";
    case FW_MSG_MOTOR_COMMAND: return "MOTOR_COMMAND";
    case FW_MSG_HEARTBEAT: return "HEARTBEAT";
    case FW_MSG_SENSOR_REPORT: return "SENSOR_REPORT";
    case FW_MSG_FAULT: return "FAULT";
    case FW_MSG_ESTOP: return "ESTOP";
    default: return 0;
    }
}

/* -- payloads ------------------------------------------------------------------------------------- */

#define REPORT_HEAD 8u
#define REPORT_CHANNEL 6u

static fw_error_t unpack_payload(uint8_t type, const uint8_t *p, size_t len, fw_msg_t *m)
{
    switch (type) {
    case FW_MSG_HELLO:
        if (len != 2) return FW_ERR_PAYLOAD;
        m->u.hello.protocol = get_u16(p);
        return FW_ERR_NONE;
    case FW_MSG_INFO: {
        fw_info_t *i = &m->u.info;
        if (len != 20) return FW_ERR_PAYLOAD;
        i->protocol = p[0];
        i->fw_major = p[1];
        i->fw_minor = p[2];
        i->fw_patch = p[3];
        i->n_channels = p[4];
        i->adc_bits = p[5];
        i->watchdog_ms = get_u16(p + 6);
        i->sensor_min_pa = to_i32(get_u32(p + 8));
        i->sensor_max_pa = to_i32(get_u32(p + 12));
        i->report_period_us = get_u32(p + 16);
        if (i->n_channels > FW_PROTO_MAX_CHANNELS || i->adc_bits < 1 || i->adc_bits > 16) return FW_ERR_PAYLOAD;
        return FW_ERR_NONE;
    }
    case FW_MSG_CONFIG:
        if (len != 8) return FW_ERR_PAYLOAD;
        m->u.config.watchdog_ms = get_u16(p);
        m->u.config.report_period_us = get_u32(p + 4);
        return FW_ERR_NONE;
    case FW_MSG_ACK:
        if (len != 4) return FW_ERR_PAYLOAD;
        m->u.ack.acked_seq = get_u16(p);
        m->u.ack.acked_type = p[2];
        m->u.ack.status = p[3];
        return FW_ERR_NONE;
    case FW_MSG_MOTOR_COMMAND: {
        if (len < 2) return FW_ERR_PAYLOAD;
        uint8_t n = p[0];
        if (n > FW_PROTO_MAX_CHANNELS || len != 2u + 2u * (size_t)n) return FW_ERR_PAYLOAD;
        m->u.motor.n = n;
        for (uint8_t c = 0; c < n; c++) {
            int16_t q = to_i16(get_u16(p + 2 + 2u * c));
            if (q == FW_DUTY_INVALID) return FW_ERR_PAYLOAD;
            if (c < FW_MSG_MAX_CHANNELS) m->u.motor.duty_q15[c] = q;
        }
        return FW_ERR_NONE;
    }
    case FW_MSG_HEARTBEAT:
        if (len != 4) return FW_ERR_PAYLOAD;
        m->u.heartbeat.host_ms = get_u32(p);
        return FW_ERR_NONE;
    case FW_MSG_SENSOR_REPORT: {
        fw_sensor_report_t *r = &m->u.report;
        if (len < REPORT_HEAD) return FW_ERR_PAYLOAD;
        r->mcu_time_us = get_u32(p);
        r->n = p[4];
        r->status = p[5];
        r->rx_crc_errors = get_u16(p + 6);
        if (r->n > FW_PROTO_MAX_CHANNELS || len != REPORT_HEAD + REPORT_CHANNEL * (size_t)r->n) return FW_ERR_PAYLOAD;
        for (uint8_t c = 0; c < r->n && c < FW_MSG_MAX_CHANNELS; c++) {
            const uint8_t *q = p + REPORT_HEAD + REPORT_CHANNEL * c;
            r->ch[c].adc = get_u16(q);
            r->ch[c].position = get_u16(q + 2);
            r->ch[c].limits = q[4];
            r->ch[c].faults = q[5];
        }
        return FW_ERR_NONE;
    }
    case FW_MSG_FAULT:
        if (len != 8) return FW_ERR_PAYLOAD;
        m->u.fault.mcu_time_us = get_u32(p);
        m->u.fault.code = p[4];
        m->u.fault.channel = p[5];
        m->u.fault.detail = get_u16(p + 6);
        return FW_ERR_NONE;
    case FW_MSG_ESTOP:
        if (len != 1 || p[0] > 1) return FW_ERR_PAYLOAD;
        m->u.estop.action = p[0];
        return FW_ERR_NONE;
    default:
        return FW_ERR_TYPE;
    }
}

/* Payload bytes a message packs to (its n as given), or -1 for an unknown type. */
static int payload_size(const fw_msg_t *m)
{
    switch (m->type) {
    case FW_MSG_HELLO: return 2;
    case FW_MSG_INFO: return 20;
    case FW_MSG_CONFIG: return 8;
    case FW_MSG_ACK: return 4;
    case FW_MSG_MOTOR_COMMAND: return 2 + 2 * (int)m->u.motor.n;
    case FW_MSG_HEARTBEAT: return 4;
    case FW_MSG_SENSOR_REPORT: return (int)(REPORT_HEAD + REPORT_CHANNEL * m->u.report.n);
    case FW_MSG_FAULT: return 8;
    case FW_MSG_ESTOP: return 1;
    default: return -1;
    }
}

int fw_pack_payload(const fw_msg_t *m, uint8_t *out)
{
    switch (m->type) {
    case FW_MSG_HELLO:
        put_u16(out, m->u.hello.protocol);
        return 2;
    case FW_MSG_INFO: {
        const fw_info_t *i = &m->u.info;
        if (i->n_channels > FW_PROTO_MAX_CHANNELS) return -1;
        out[0] = i->protocol;
        out[1] = i->fw_major;
        out[2] = i->fw_minor;
        out[3] = i->fw_patch;
        out[4] = i->n_channels;
        out[5] = i->adc_bits;
        put_u16(out + 6, i->watchdog_ms);
        put_i32(out + 8, i->sensor_min_pa);
        put_i32(out + 12, i->sensor_max_pa);
        put_u32(out + 16, i->report_period_us);
        return 20;
    }
    case FW_MSG_CONFIG:
        put_u16(out, m->u.config.watchdog_ms);
        put_u16(out + 2, 0);
        put_u32(out + 4, m->u.config.report_period_us);
        return 8;
    case FW_MSG_ACK:
        put_u16(out, m->u.ack.acked_seq);
        out[2] = m->u.ack.acked_type;
        out[3] = m->u.ack.status;
        return 4;
    case FW_MSG_MOTOR_COMMAND: {
        const fw_motor_command_t *c = &m->u.motor;
        if (c->n > FW_PROTO_MAX_CHANNELS || c->n > FW_MSG_MAX_CHANNELS) return -1;
        out[0] = c->n;
        out[1] = 0;
        for (uint8_t k = 0; k < c->n; k++) {
            if (c->duty_q15[k] == FW_DUTY_INVALID) return -1;
            put_i16(out + 2 + 2u * k, c->duty_q15[k]);
        }
        return 2 + 2 * (int)c->n;
    }
    case FW_MSG_HEARTBEAT:
        put_u32(out, m->u.heartbeat.host_ms);
        return 4;
    case FW_MSG_SENSOR_REPORT: {
        const fw_sensor_report_t *r = &m->u.report;
        if (r->n > FW_PROTO_MAX_CHANNELS || r->n > FW_MSG_MAX_CHANNELS) return -1;
        put_u32(out, r->mcu_time_us);
        out[4] = r->n;
        out[5] = r->status;
        put_u16(out + 6, r->rx_crc_errors);
        for (uint8_t k = 0; k < r->n; k++) {
            uint8_t *q = out + REPORT_HEAD + REPORT_CHANNEL * k;
            put_u16(q, r->ch[k].adc);
            put_u16(q + 2, r->ch[k].position);
            q[4] = r->ch[k].limits;
            q[5] = r->ch[k].faults;
        }
        return (int)(REPORT_HEAD + REPORT_CHANNEL * r->n);
    }
    case FW_MSG_FAULT:
        put_u32(out, m->u.fault.mcu_time_us);
        out[4] = m->u.fault.code;
        out[5] = m->u.fault.channel;
        put_u16(out + 6, m->u.fault.detail);
        return 8;
    case FW_MSG_ESTOP:
        if (m->u.estop.action > 1) return -1;
        out[0] = m->u.estop.action;
        return 1;
    default:
        return -1;
    }
}

/* -- frames --------------------------------------------------------------------------------------- */

fw_error_t fw_decode_raw(const uint8_t *raw, size_t len, fw_msg_t *out)
{
    if (len < FW_HEADER_SIZE + FW_CRC_SIZE) return FW_ERR_SHORT;
    size_t body = len - FW_CRC_SIZE;
    if (get_u16(raw + body) != fw_crc16(raw, body)) return FW_ERR_CRC;
    if (raw[0] != FW_PROTOCOL_VERSION) return FW_ERR_VERSION;
    if ((size_t)get_u16(raw + 4) != body - FW_HEADER_SIZE) return FW_ERR_LENGTH;
    if (fw_msg_type_name(raw[1]) == 0) return FW_ERR_TYPE;
    out->type = raw[1];
    out->seq = get_u16(raw + 2);
    return unpack_payload(raw[1], raw + FW_HEADER_SIZE, body - FW_HEADER_SIZE, out);
}

size_t fw_encode_frame(const fw_msg_t *m, uint16_t seq, uint8_t *out, size_t cap)
{
    /* The raw frame goes at out + FW_COBS_INPLACE_OFFSET and is COBS-encoded forward over itself. */
    if (cap < FW_WIRE_CAP(0)) return 0;
    uint8_t *raw = out + FW_COBS_INPLACE_OFFSET;
    uint8_t *payload = raw + FW_HEADER_SIZE;
    int size = payload_size(m);
    if (size < 0 || (size_t)size > FW_MAX_PAYLOAD || cap < FW_WIRE_CAP((size_t)size)) return 0;
    int n = fw_pack_payload(m, payload);
    if (n < 0 || (size_t)n > FW_MAX_PAYLOAD) return 0;
    size_t plen = (size_t)n;
    raw[0] = FW_PROTOCOL_VERSION;
    raw[1] = m->type;
    put_u16(raw + 2, seq);
    put_u16(raw + 4, (uint16_t)plen);
    size_t rlen = FW_HEADER_SIZE + plen;
    put_u16(raw + rlen, fw_crc16(raw, rlen));
    rlen += FW_CRC_SIZE;
    size_t w = fw_cobs_encode(raw, rlen, out, cap - 1u);
    if (w == 0) return 0;
    out[w] = 0x00;
    return w + 1u;
}

/* -- the streaming decoder ------------------------------------------------------------------------ */

void fw_decoder_init(fw_decoder_t *d)
{
    d->len = 0;
    d->discarding = false;
    d->have_seq = false;
    d->last_seq = 0;
    d->stats = (fw_decoder_stats_t){0, 0, 0, 0, 0, 0};
}

void fw_decoder_reset(fw_decoder_t *d)
{
    d->len = 0;
    d->discarding = false;
    d->have_seq = false;
}

static fw_dec_result_t finish(fw_decoder_t *d, fw_msg_t *out, fw_error_t *err)
{
    size_t raw_len = 0;
    fw_error_t e;
    if (!fw_cobs_decode(d->buf, d->len, d->buf, &raw_len)) {
        e = FW_ERR_COBS;
    } else {
        e = fw_decode_raw(d->buf, raw_len, out);
    }
    d->len = 0;
    if (e != FW_ERR_NONE) {
        if (e == FW_ERR_CRC) d->stats.crc_errors++;
        else d->stats.other_errors++;
        *err = e;
        return FW_DEC_ERROR;
    }
    d->stats.frames++;
    if (d->have_seq) {
        uint16_t gap = (uint16_t)(out->seq - d->last_seq - 1u);
        if (gap > 0 && gap < 0x8000u) d->stats.seq_gaps += gap;
    }
    d->have_seq = true;
    d->last_seq = out->seq;
    *err = FW_ERR_NONE;
    return FW_DEC_FRAME;
}

fw_dec_result_t fw_decoder_push(fw_decoder_t *d, uint8_t byte, fw_msg_t *out, fw_error_t *err)
{
    d->stats.bytes++;
    if (byte == 0x00) {
        if (d->discarding) {
            d->discarding = false; /* resynchronised */
            d->len = 0;
            return FW_DEC_PENDING;
        }
        if (d->len == 0) return FW_DEC_PENDING; /* idle line */
        return finish(d, out, err);
    }
    if (d->discarding) return FW_DEC_PENDING;
    if (d->len >= FW_RX_BUFFER) {
        d->len = 0;
        d->discarding = true;
        d->stats.overruns++;
        *err = FW_ERR_OVERRUN;
        return FW_DEC_ERROR;
    }
    d->buf[d->len++] = byte;
    return FW_DEC_PENDING;
}
