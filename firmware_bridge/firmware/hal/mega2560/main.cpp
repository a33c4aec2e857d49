/* Firmware entry on the Arduino Mega 2560: set up the pins, then poll the core forever. UNTESTED ON HARDWARE. */
#include <Arduino.h>

#include "board.h"
#include "fw_core.h"

void hal_mega_init(void);

static fw_core_t core;
static const fw_board_t board = {BOARD_CHANNELS, BOARD_ADC_BITS, BOARD_SENSOR_MIN_PA, BOARD_SENSOR_MAX_PA};

void setup()
{
    hal_mega_init();
    if (!fw_core_init(&core, &board)) {
        for (;;) {
            /* a build that cannot drive this board: stay stopped (motors were set to brake above) */
        }
    }
}

void loop() { fw_core_poll(&core); }
