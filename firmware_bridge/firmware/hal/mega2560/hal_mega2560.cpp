/* The HAL on an Arduino Mega 2560 (Arduino core): pins in board.h. UNTESTED ON HARDWARE. */
#include <Arduino.h>

#include "board.h"
#include "fw_hal.h"
#include "fw_proto.h"

void hal_mega_init(void)
{
    for (uint8_t ch = 0; ch < BOARD_CHANNELS; ch++) {
        pinMode(PIN_INA[ch], OUTPUT);
        pinMode(PIN_INB[ch], OUTPUT);
        digitalWrite(PIN_INA[ch], LOW); /* both low: brake to GND, motor stopped */
        digitalWrite(PIN_INB[ch], LOW);
        analogWrite(PIN_PWM[ch], 0);
        pinMode(PIN_DIAG[ch], INPUT_PULLUP);
        pinMode(PIN_END_RETRACTED[ch], INPUT_PULLUP);
        pinMode(PIN_END_EXTENDED[ch], INPUT_PULLUP);
    }
    Serial.begin(BOARD_BAUD);
}

extern "C" {

uint32_t fw_hal_micros(void) { return micros(); }

uint16_t fw_hal_adc_read(uint8_t ch) { return (uint16_t)analogRead(PIN_PRESSURE[ch]); }

uint16_t fw_hal_position_read(uint8_t ch)
{
    uint16_t v = (uint16_t)analogRead(PIN_POSITION[ch]); /* 10 bits → 0..65535 */
    return (uint16_t)((v << 6) | (v >> 4));
}

uint8_t fw_hal_limits_read(uint8_t ch)
{
    uint8_t bits = 0;
    if (digitalRead(PIN_END_RETRACTED[ch]) == HIGH) bits |= FW_LIMIT_RETRACTED;
    if (digitalRead(PIN_END_EXTENDED[ch]) == HIGH) bits |= FW_LIMIT_EXTENDED;
    return bits;
}

uint8_t fw_hal_motor_fault(uint8_t ch) { return digitalRead(PIN_DIAG[ch]) == LOW ? 1 : 0; }

void fw_hal_motor_set(uint8_t ch, int16_t duty_q15)
{
    uint32_t mag = (uint32_t)(duty_q15 < 0 ? -(int32_t)duty_q15 : duty_q15);
    uint8_t pwm = (uint8_t)((mag * 255u + 16383u) / 32767u);
    if (duty_q15 == 0) {
        analogWrite(PIN_PWM[ch], 0);
        digitalWrite(PIN_INA[ch], LOW);
        digitalWrite(PIN_INB[ch], LOW);
        return;
    }
    analogWrite(PIN_PWM[ch], 0); /* never both directions at once while switching */
    digitalWrite(PIN_INA[ch], duty_q15 > 0 ? HIGH : LOW);
    digitalWrite(PIN_INB[ch], duty_q15 > 0 ? LOW : HIGH);
    analogWrite(PIN_PWM[ch], pwm);
}

size_t fw_hal_serial_read(uint8_t *buf, size_t cap)
{
    size_t n = 0;
    while (n < cap && Serial.available() > 0) buf[n++] = (uint8_t)Serial.read();
    return n;
}

size_t fw_hal_serial_write(const uint8_t *buf, size_t len)
{
    int room = Serial.availableForWrite(); /* never block the main loop on the UART */
    size_t n = room > 0 ? ((size_t)room < len ? (size_t)room : len) : 0;
    return n ? Serial.write(buf, n) : 0;
}

} /* extern "C" */
