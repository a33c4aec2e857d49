/* Message fields as vector text. */
#include "fw_text.h"

#include <stdarg.h>
#include <stdio.h>

typedef struct { char *out; size_t cap, len; int overflow; } sink_t;

static void put(sink_t *s, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    int n = vsnprintf(s->out + s->len, s->cap - s->len, fmt, ap);
    va_end(ap);
    if (n < 0 || (size_t)n >= s->cap - s->len) {
        s->overflow = 1;
        return;
    }
    s->len += (size_t)n;
}

static void list_u(sink_t *s, const char *name, const fw_sensor_report_t *r, int which)
{
    put(s, " %s=", name);
    for (unsigned i = 0; i < r->n && i < FW_MSG_MAX_CHANNELS; i++) {
        const fw_channel_report_t *c = &r->ch[i];
        unsigned v = which == 0 ? c->adc : which == 1 ? c->position : which == 2 ? c->limits : c->faults;
        put(s, i ? ",%u" : "%u", v);
    }
}

int fw_text_fields(const fw_msg_t *m, char *out, size_t cap)
{
    sink_t s = {out, cap, 0, 0};
    if (cap == 0) return -1;
    out[0] = 0;
    put(&s, "seq=%u", (unsigned)m->seq);
    switch (m->type) {
    case FW_MSG_HELLO:
        put(&s, " protocol=%u", (unsigned)m->u.hello.protocol);
        break;
    case FW_MSG_INFO: {
        const fw_info_t *i = &m->u.info;
        put(&s, " protocol=%u fw_major=%u fw_minor=%u fw_patch=%u n_channels=%u adc_bits=%u watchdog_ms=%u"
                " sensor_min_pa=%ld sensor_max_pa=%ld report_period_us=%lu",
            i->protocol, i->fw_major, i->fw_minor, i->fw_patch, i->n_channels, i->adc_bits, i->watchdog_ms,
            (long)i->sensor_min_pa, (long)i->sensor_max_pa, (unsigned long)i->report_period_us);
        break;
    }
    case FW_MSG_CONFIG:
        put(&s, " watchdog_ms=%u report_period_us=%lu", m->u.config.watchdog_ms,
            (unsigned long)m->u.config.report_period_us);
        break;
    case FW_MSG_ACK:
        put(&s, " acked_seq=%u acked_type=%u status=%u", m->u.ack.acked_seq, m->u.ack.acked_type, m->u.ack.status);
        break;
    case FW_MSG_MOTOR_COMMAND:
        put(&s, " n=%u duty_q15=", m->u.motor.n);
        for (unsigned i = 0; i < m->u.motor.n && i < FW_MSG_MAX_CHANNELS; i++) {
            put(&s, i ? ",%d" : "%d", m->u.motor.duty_q15[i]);
        }
        break;
    case FW_MSG_HEARTBEAT:
        put(&s, " host_ms=%lu", (unsigned long)m->u.heartbeat.host_ms);
        break;
    case FW_MSG_SENSOR_REPORT: {
        const fw_sensor_report_t *r = &m->u.report;
        put(&s, " mcu_time_us=%lu n=%u status=%u rx_crc_errors=%u", (unsigned long)r->mcu_time_us, r->n, r->status,
            r->rx_crc_errors);
        list_u(&s, "adc", r, 0);
        list_u(&s, "position", r, 1);
        list_u(&s, "limits", r, 2);
        list_u(&s, "faults", r, 3);
        break;
    }
    case FW_MSG_FAULT:
        put(&s, " mcu_time_us=%lu code=%u channel=%u detail=%u", (unsigned long)m->u.fault.mcu_time_us,
            m->u.fault.code, m->u.fault.channel, m->u.fault.detail);
        break;
    case FW_MSG_ESTOP:
        put(&s, " engage=%u", m->u.estop.action);
        break;
    default:
        return -1;
    }
    return s.overflow ? -1 : (int)s.len;
}

void fw_text_hex(const unsigned char *data, size_t len, char *out)
{
    static const char digits[] = "0123456789abcdef";
    for (size_t i = 0; i < len; i++) {
        out[2 * i] = digits[data[i] >> 4];
        out[2 * i + 1] = digits[data[i] & 15];
    }
    out[2 * len] = 0;
}

static int nibble(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

long fw_text_unhex(const char *hex, size_t hex_len, unsigned char *out, size_t cap)
{
    if (hex_len % 2 || hex_len / 2 > cap) return -1;
    for (size_t i = 0; i < hex_len / 2; i++) {
        int hi = nibble(hex[2 * i]), lo = nibble(hex[2 * i + 1]);
        if (hi < 0 || lo < 0) return -1;
        out[i] = (unsigned char)(hi << 4 | lo);
    }
    return (long)(hex_len / 2);
}
