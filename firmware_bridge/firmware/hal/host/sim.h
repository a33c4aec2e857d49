/* The simulated rig behind the host HAL: DC-motor-driven syringes, isothermal gas, compliant chambers,
 * a small leak -- the same model as simulation/pneumatics.py, per channel, in double precision (the
 * simulation may use floating point; the firmware core does not). */
#ifndef SIM_H
#define SIM_H

#include <stdint.h>

#define SIM_MAX_CHANNELS 64
#define SIM_ATM_KPA 101.325

typedef struct {
    double syringe_ml, stroke_mm, dead_ml, tube_ml, chamber_ml, compliance_ml_per_kpa;
    double motor_speed_mm_s, motor_tau_s, stall_kpa, leak_tau_s, home_fraction;
    /* sensor: counts = offset + kPa / kpa_per_count + noise, clipped to the ADC range */
    double offset_counts, kpa_per_count, noise_kpa;
    int adc_bits;
} sim_params_t;

typedef struct {
    int k;
    sim_params_t p;
    double position[SIM_MAX_CHANNELS]; /* share of the stroke, 0 retracted .. 1 pushed in */
    double speed[SIM_MAX_CHANNELS];    /* stroke shares per second */
    double gas[SIM_MAX_CHANNELS];      /* kPa·mL of gas */
    double v_ref[SIM_MAX_CHANNELS];
    double pressure_kpa[SIM_MAX_CHANNELS];
    double duty[SIM_MAX_CHANNELS];     /* what the H-bridge applies, -1 .. 1 */
    uint64_t rng;
} sim_t;

/* The emulator's defaults (shared/config.py EmulatorConfig and SensorCalibration). */
sim_params_t sim_default_params(void);

void sim_init(sim_t *s, int k, const sim_params_t *p, uint64_t seed);

/* Advance by dt_s with the current duties. */
void sim_step(sim_t *s, double dt_s);

/* Sensor counts of channel `ch` with noise; plunger position as 0..65535; limit-switch bits. */
uint16_t sim_adc(sim_t *s, int ch);
uint16_t sim_position(const sim_t *s, int ch);
uint8_t sim_limits(const sim_t *s, int ch);

/* Force a chamber to a pressure (a squeeze), as the emulator's inject_overpressure. */
void sim_set_pressure(sim_t *s, int ch, double pressure_kpa);

#endif
