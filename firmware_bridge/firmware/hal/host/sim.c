/* Syringe pneumatics (see sim.h; the equations are those of simulation/pneumatics.py). */
#include "sim.h"

#include <math.h>

#include "fw_proto.h"

sim_params_t sim_default_params(void)
{
    sim_params_t p = {
        .syringe_ml = 100.0, .stroke_mm = 100.0, .dead_ml = 5.0, .tube_ml = 10.0, .chamber_ml = 100.0,
        .compliance_ml_per_kpa = 1.5, .motor_speed_mm_s = 40.0, .motor_tau_s = 0.05, .stall_kpa = 80.0,
        .leak_tau_s = 300.0, .home_fraction = 0.2, .offset_counts = 409.6, .kpa_per_count = 100.0 / 3276.8,
        .noise_kpa = 0.03, .adc_bits = 12};
    return p;
}

static double rigid_volume(const sim_t *s, double position)
{
    return s->p.dead_ml + s->p.syringe_ml * (1.0 - position) + s->p.tube_ml;
}

static double solve_pressure(const sim_t *s, int ch)
{
    double vr = rigid_volume(s, s->position[ch]) + s->p.chamber_ml;
    double c = s->p.compliance_ml_per_kpa;
    double rigid = s->gas[ch] / vr;
    double pa = rigid;
    if (c > 0) {
        double b = vr - c * SIM_ATM_KPA;
        pa = (-b + sqrt(b * b + 4.0 * c * s->gas[ch])) / (2.0 * c);
    }
    return (pa >= SIM_ATM_KPA ? pa : rigid) - SIM_ATM_KPA;
}

void sim_init(sim_t *s, int k, const sim_params_t *p, uint64_t seed)
{
    s->k = k;
    s->p = *p;
    s->rng = seed * 6364136223846793005ull + 1442695040888963407ull;
    for (int ch = 0; ch < k; ch++) {
        s->position[ch] = p->home_fraction;
        s->speed[ch] = 0.0;
        s->v_ref[ch] = rigid_volume(s, s->position[ch]) + p->chamber_ml;
        s->gas[ch] = SIM_ATM_KPA * s->v_ref[ch];
        s->pressure_kpa[ch] = 0.0;
        s->duty[ch] = 0.0;
    }
}

void sim_step(sim_t *s, double dt_s)
{
    const sim_params_t *p = &s->p;
    double lag = 1.0 - exp(-dt_s / p->motor_tau_s);
    for (int ch = 0; ch < s->k; ch++) {
        double duty = fmax(-1.0, fmin(1.0, s->duty[ch]));
        double load = fmax(0.0, fmin(1.0, 1.0 - fmax(s->pressure_kpa[ch], 0.0) / p->stall_kpa));
        double target = duty * (p->motor_speed_mm_s / p->stroke_mm) * (duty > 0 ? load : 1.0);
        s->speed[ch] += (target - s->speed[ch]) * lag;
        s->position[ch] += s->speed[ch] * dt_s;
        if ((s->position[ch] <= 0.0 && s->speed[ch] < 0) || (s->position[ch] >= 1.0 && s->speed[ch] > 0)) {
            s->speed[ch] = 0.0;
        }
        s->position[ch] = fmax(0.0, fmin(1.0, s->position[ch]));
        s->gas[ch] -= s->pressure_kpa[ch] * s->v_ref[ch] / p->leak_tau_s * dt_s;
        s->pressure_kpa[ch] = solve_pressure(s, ch);
    }
}

static double uniform(sim_t *s) /* splitmix64 → [0, 1) */
{
    uint64_t z = (s->rng += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    z ^= z >> 31;
    return (double)(z >> 11) * (1.0 / 9007199254740992.0);
}

static double gaussian(sim_t *s) /* Box-Muller */
{
    double u1 = uniform(s), u2 = uniform(s);
    return sqrt(-2.0 * log(1.0 - u1)) * cos(2.0 * 3.14159265358979323846 * u2);
}

uint16_t sim_adc(sim_t *s, int ch)
{
    double top = (double)((1u << s->p.adc_bits) - 1u);
    double kpa = s->pressure_kpa[ch] + (s->p.noise_kpa > 0 ? s->p.noise_kpa * gaussian(s) : 0.0);
    double counts = round(s->p.offset_counts + kpa / s->p.kpa_per_count);
    return (uint16_t)fmax(0.0, fmin(top, counts));
}

uint16_t sim_position(const sim_t *s, int ch) { return (uint16_t)lround(s->position[ch] * 65535.0); }

uint8_t sim_limits(const sim_t *s, int ch)
{
    return (uint8_t)((s->position[ch] <= 1e-9 ? FW_LIMIT_RETRACTED : 0u)
                     | (s->position[ch] >= 1.0 - 1e-9 ? FW_LIMIT_EXTENDED : 0u));
}

void sim_set_pressure(sim_t *s, int ch, double pressure_kpa)
{
    double vr = rigid_volume(s, s->position[ch]) + s->p.chamber_ml;
    double v = vr + s->p.compliance_ml_per_kpa * fmax(pressure_kpa, 0.0);
    s->gas[ch] = (pressure_kpa + SIM_ATM_KPA) * v;
    s->pressure_kpa[ch] = solve_pressure(s, ch);
}
