/* The hardware behind the firmware core: every pin, timer and UART access goes through these calls.
 *
 * One implementation is linked per target: hal/mega2560 (Arduino Mega 2560 + dual H-bridges),
 * hal/host (a simulated syringe rig on a pty), tests/hal_fake.c (scripted, for the unit tests).
 * All calls are non-blocking and are made from the main loop only (no interrupts in the core).
 */
#ifndef FW_HAL_H
#define FW_HAL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Free-running microsecond clock; wraps at 2^32 (the core only ever uses differences). */
uint32_t fw_hal_micros(void);

/* Raw pressure-sensor counts of channel `ch` (0 .. 2^adc_bits - 1). */
uint16_t fw_hal_adc_read(uint8_t ch);

/* Plunger position of channel `ch`: 0 = fully retracted, 65535 = fully pushed in. */
uint16_t fw_hal_position_read(uint8_t ch);

/* Limit switches of channel `ch`: FW_LIMIT_RETRACTED | FW_LIMIT_EXTENDED bits, set while closed. */
uint8_t fw_hal_limits_read(uint8_t ch);

/* Non-zero while the H-bridge of channel `ch` reports a fault (over-current, over-temperature). */
uint8_t fw_hal_motor_fault(uint8_t ch);

/* Drive channel `ch`: |duty_q15| / 32767 of full PWM, sign = direction (positive pushes the plunger in,
 * raising pressure), 0 = stopped. The core never passes -32768. */
void fw_hal_motor_set(uint8_t ch, int16_t duty_q15);

/* Up to `cap` received bytes into `buf`; returns how many (0 when none are waiting). */
size_t fw_hal_serial_read(uint8_t *buf, size_t cap);

/* Offer `len` bytes to the UART; returns how many it took (the rest is offered again later). */
size_t fw_hal_serial_write(const uint8_t *buf, size_t len);

#ifdef __cplusplus
}
#endif

#endif
