/* Arduino Mega 2560 + two dual H-bridge boards (one per pair of syringes): pins and sensor constants.
 * UNTESTED ON HARDWARE -- check every pin against your wiring before the first power-up. */
#ifndef BOARD_H
#define BOARD_H

#define BOARD_CHANNELS 4
#define BOARD_ADC_BITS 10
#define BOARD_BAUD 1000000UL /* 16 MHz / (8 * (1 + 1)) with U2X: exact */

/* Pressure sensor MPX5100DP-class (0..100 kPa, Vout = Vs * (0.009 * P + 0.04)): counts 0 and 1023. */
#define BOARD_SENSOR_MIN_PA (-4444L)
#define BOARD_SENSOR_MAX_PA 106667L

/* Per channel: PWM (Timer3/Timer4 pins, not Timer0 which runs millis), two direction inputs (INA/INB of
 * a VNH5019-type half of a dual H-bridge), its EN/DIAG fault line (open drain, low = fault), pressure
 * sensor, plunger potentiometer, and the two end switches. The switches are normally closed to GND with
 * the internal pull-up: a pressed switch *or a broken wire* reads HIGH = closed end, so a cut cable
 * stops the motor instead of letting it run into the end. */
static const uint8_t PIN_PWM[BOARD_CHANNELS] = {2, 3, 5, 6};
static const uint8_t PIN_INA[BOARD_CHANNELS] = {22, 24, 26, 28};
static const uint8_t PIN_INB[BOARD_CHANNELS] = {23, 25, 27, 29};
static const uint8_t PIN_DIAG[BOARD_CHANNELS] = {30, 31, 32, 33};
static const uint8_t PIN_PRESSURE[BOARD_CHANNELS] = {A0, A1, A2, A3};
static const uint8_t PIN_POSITION[BOARD_CHANNELS] = {A8, A9, A10, A11};
static const uint8_t PIN_END_RETRACTED[BOARD_CHANNELS] = {34, 36, 38, 40};
static const uint8_t PIN_END_EXTENDED[BOARD_CHANNELS] = {35, 37, 39, 41};

#endif
