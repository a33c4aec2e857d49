/* The scripted HAL. */
#include "hal_fake.h"

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "fw_hal.h"

fake_hal_t fake;
static fw_decoder_t host_rx;

void fake_reset(void)
{
    /* the scalars and per-channel state; the byte buffers need no clearing (cheap for the fuzzer) */
    memset(&fake, 0, offsetof(fake_hal_t, rx));
    fake.rx_len = fake.rx_pos = fake.reads = fake.max_read = fake.tx_len = 0;
    for (int i = 0; i < FAKE_CHANNELS; i++) {
        fake.adc[i] = 410;
        fake.position[i] = 13107;
    }
    fake.tx_accept = SIZE_MAX;
    fw_decoder_init(&host_rx);
}

void fake_host_send_bytes(const uint8_t *data, size_t len)
{
    if (fake.rx_pos == fake.rx_len) fake.rx_pos = fake.rx_len = 0;
    if (len > FAKE_RX - fake.rx_len) len = FAKE_RX - fake.rx_len;
    memcpy(fake.rx + fake.rx_len, data, len);
    fake.rx_len += len;
}

void fake_host_send(const fw_msg_t *m, uint16_t seq)
{
    uint8_t wire[FW_MAX_WIRE_FRAME + 4];
    size_t n = fw_encode_frame(m, seq, wire, sizeof wire);
    fake_host_send_bytes(wire, n);
}

int fake_take_frames(fw_msg_t *out, int max, int *errors)
{
    int n = 0;
    fw_msg_t m;
    fw_error_t err;
    for (size_t i = 0; i < fake.tx_len; i++) {
        fw_dec_result_t r = fw_decoder_push(&host_rx, fake.tx[i], &m, &err);
        if (r == FW_DEC_FRAME && n < max) out[n++] = m;
        if (r == FW_DEC_ERROR && errors) (*errors)++;
    }
    fake.tx_len = 0;
    return n;
}

uint32_t fw_hal_micros(void) { return fake.now_us; }
uint16_t fw_hal_adc_read(uint8_t ch) { return fake.adc[ch]; }
uint16_t fw_hal_position_read(uint8_t ch) { return fake.position[ch]; }
uint8_t fw_hal_limits_read(uint8_t ch) { return fake.limits[ch]; }
uint8_t fw_hal_motor_fault(uint8_t ch) { return fake.motor_fault[ch]; }

void fw_hal_motor_set(uint8_t ch, int16_t duty_q15)
{
    fake.motor[ch] = duty_q15;
    fake.motor_sets++;
}

size_t fw_hal_serial_read(uint8_t *buf, size_t cap)
{
    size_t n = fake.rx_len - fake.rx_pos;
    if (n > cap) n = cap;
    memcpy(buf, fake.rx + fake.rx_pos, n);
    fake.rx_pos += n;
    fake.reads++;
    if (n > fake.max_read) fake.max_read = n;
    return n;
}

size_t fw_hal_serial_write(const uint8_t *buf, size_t len)
{
    size_t n = len < fake.tx_accept ? len : fake.tx_accept;
    if (n > FAKE_TX - fake.tx_len) n = FAKE_TX - fake.tx_len;
    memcpy(fake.tx + fake.tx_len, buf, n);
    fake.tx_len += n;
    return n;
}
