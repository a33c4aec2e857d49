/* The host HAL: the firmware core's hardware is the simulated rig (sim.h) and its UART a pty master. */
#ifndef HAL_HOST_H
#define HAL_HOST_H

#include <stdint.h>

#include "sim.h"

typedef struct {
    sim_t sim;
    uint64_t time_us;        /* simulated microseconds since power-up (the HAL clock, truncated to 32 bits) */
    int serial_fd;           /* pty master, non-blocking; -1: no UART */
    uint64_t bytes_in, bytes_out, bytes_dropped;
    uint8_t motor_fault[SIM_MAX_CHANNELS];
} host_hal_t;

extern host_hal_t host_hal;

#endif
