/* libFuzzer target: the whole firmware core (dispatcher, watchdog, estop, limits, reports) on arbitrary
 * host bytes, with the clock and the limit switches also driven by the input.
 *
 * Invariants checked after every poll: while the estop is latched or the watchdog has tripped, every
 * motor output is 0; no motor is driven into a closed limit switch; a duty is never -32768; the core's
 * output always decodes without a single error.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "fw_core.h"
#include "hal_fake.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static fw_core_t core;
static fw_msg_t out[2048];

static void must(int cond)
{
    if (!cond) abort();
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static const fw_board_t board = {4, 12, -12500, 112469};
    fake_reset();
    fake.now_us = size ? (uint32_t)data[0] << 24 : 0; /* start anywhere, wraps included */
    must(fw_core_init(&core, &board));
    /* the input in slices: the first byte of each slice picks time step and switches, the rest is UART */
    size_t i = 1;
    while (i < size) {
        uint8_t ctl = data[i++];
        size_t n = (size_t)(ctl & 0x1F);
        if (n > size - i) n = size - i;
        fake_host_send_bytes(data + i, n);
        i += n;
        fake.now_us += (uint32_t)(ctl >> 5) * 7000u;
        fake.limits[ctl & 3] = (uint8_t)((ctl >> 2) & 3);
        fake.adc[ctl & 3] = (ctl & 0x80) ? 4095 : 410;
        fw_core_poll(&core);
        for (uint8_t ch = 0; ch < 4; ch++) {
            int16_t m = fake.motor[ch];
            must(m != -32768);
            if (core.estop || core.watchdog_tripped) must(m == 0);
            if ((fake.limits[ch] & FW_LIMIT_EXTENDED) && m > 0) abort();
            if ((fake.limits[ch] & FW_LIMIT_RETRACTED) && m < 0) abort();
        }
        int errors = 0;
        (void)fake_take_frames(out, (int)(sizeof out / sizeof out[0]), &errors);
        must(errors == 0);
    }
    return 0;
}
