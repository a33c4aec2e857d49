/* The HAL of the host build: clock, sensors, switches and motors from the simulated rig; UART on a pty. */
#include "hal_host.h"

#include <errno.h>
#include <unistd.h>

#include "fw_hal.h"

host_hal_t host_hal = {.serial_fd = -1};

uint32_t fw_hal_micros(void) { return (uint32_t)(host_hal.time_us & 0xFFFFFFFFu); }

uint16_t fw_hal_adc_read(uint8_t ch) { return sim_adc(&host_hal.sim, ch); }

uint16_t fw_hal_position_read(uint8_t ch) { return sim_position(&host_hal.sim, ch); }

uint8_t fw_hal_limits_read(uint8_t ch) { return sim_limits(&host_hal.sim, ch); }

uint8_t fw_hal_motor_fault(uint8_t ch) { return host_hal.motor_fault[ch]; }

void fw_hal_motor_set(uint8_t ch, int16_t duty_q15) { host_hal.sim.duty[ch] = duty_q15 / 32767.0; }

size_t fw_hal_serial_read(uint8_t *buf, size_t cap)
{
    if (host_hal.serial_fd < 0) return 0;
    ssize_t n = read(host_hal.serial_fd, buf, cap);
    if (n <= 0) return 0; /* EAGAIN: nothing waiting; EIO: nobody on the other end */
    host_hal.bytes_in += (uint64_t)n;
    return (size_t)n;
}

size_t fw_hal_serial_write(const uint8_t *buf, size_t len)
{
    /* A UART with nobody listening loses its bytes: whatever the pty does not take is dropped. */
    ssize_t n = host_hal.serial_fd < 0 ? -1 : write(host_hal.serial_fd, buf, len);
    size_t took = n > 0 ? (size_t)n : 0;
    host_hal.bytes_out += took;
    host_hal.bytes_dropped += len - took;
    return len;
}
