/* mannequin-fw-host: the firmware core on a simulated syringe rig, serving protocol v1 on a pty.
 *
 *   mannequin-fw-host [--link PATH] [--channels N] [--time-scale X] [--seed N] [--noise-kpa X]
 *                     [--physics-dt-us N]
 *
 * Prints "mannequin-fw-host: ready, pty /dev/pts/N, link PATH, ..." once serving. SIGUSR1 prints one
 * "state n=... " line with the simulated truth (time, duties, pressures, positions, flags); SIGUSR2
 * squeezes chamber 0 to 27 kPa (an over-pressure test); SIGINT/SIGTERM exit 0 and remove the link.
 */
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <limits.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "fw_core.h"
#include "hal_host.h"

static volatile sig_atomic_t stop_requested, state_requested, squeeze_requested;
static fw_core_t core;

static void on_stop(int sig) { (void)sig; stop_requested = 1; }
static void on_state(int sig) { (void)sig; state_requested = 1; }
static void on_squeeze(int sig) { (void)sig; squeeze_requested = 1; }

static double mono_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int open_pty(char *slave_path, size_t cap, int *slave_fd)
{
    int master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) != 0 || unlockpt(master) != 0) {
        perror("mannequin-fw-host: posix_openpt");
        return -1;
    }
    const char *name = ptsname(master);
    if (!name || strlen(name) >= cap) {
        perror("mannequin-fw-host: ptsname");
        return -1;
    }
    strcpy(slave_path, name);
    /* keep one slave descriptor open: the master then never sees EIO while no bridge is attached */
    int slave = open(slave_path, O_RDWR | O_NOCTTY);
    if (slave < 0) {
        perror("mannequin-fw-host: open slave");
        return -1;
    }
    struct termios t;
    if (tcgetattr(slave, &t) == 0) {
        cfmakeraw(&t); /* no echo, no line discipline: bytes pass unchanged */
        tcsetattr(slave, TCSANOW, &t);
    }
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    *slave_fd = slave;
    return master;
}

static int make_link(const char *link, const char *target)
{
    char tmp[PATH_MAX];
    if (snprintf(tmp, sizeof tmp, "%s.%ld.tmp", link, (long)getpid()) >= (int)sizeof tmp) return -1;
    unlink(tmp);
    if (symlink(target, tmp) != 0 || rename(tmp, link) != 0) { /* atomic: never a half-made link */
        perror("mannequin-fw-host: symlink");
        unlink(tmp);
        return -1;
    }
    return 0;
}

static void print_state(int n)
{
    const sim_t *s = &host_hal.sim;
    printf("state n=%d t_us=%llu estop=%d watchdog=%d configured=%d commands=%lu rx_errors=%u duty=", n,
           (unsigned long long)host_hal.time_us, core.estop, core.watchdog_tripped, core.configured,
           (unsigned long)core.commands, core.rx_errors);
    for (int ch = 0; ch < s->k; ch++) printf(ch ? ",%d" : "%d", core.applied[ch]);
    printf(" kpa=");
    for (int ch = 0; ch < s->k; ch++) printf(ch ? ",%.3f" : "%.3f", s->pressure_kpa[ch]);
    printf(" pos=");
    for (int ch = 0; ch < s->k; ch++) printf(ch ? ",%.5f" : "%.5f", s->position[ch]);
    printf("\n");
    fflush(stdout);
}

static void usage(void)
{
    fprintf(stderr, "usage: mannequin-fw-host [--link PATH] [--channels N] [--time-scale X] [--seed N]"
                    " [--noise-kpa X] [--physics-dt-us N]\n");
}

int main(int argc, char **argv)
{
    const char *link = NULL;
    int channels = 4;
    double time_scale = 1.0;
    unsigned long long seed = 0;
    long step_us = 2000;
    sim_params_t params = sim_default_params();
    static const struct option opts[] = {
        {"link", required_argument, 0, 'l'}, {"channels", required_argument, 0, 'c'},
        {"time-scale", required_argument, 0, 't'}, {"seed", required_argument, 0, 's'},
        {"noise-kpa", required_argument, 0, 'n'}, {"physics-dt-us", required_argument, 0, 'd'},
        {"help", no_argument, 0, 'h'}, {0, 0, 0, 0}};
    int o;
    while ((o = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        switch (o) {
        case 'l': link = optarg; break;
        case 'c': channels = atoi(optarg); break;
        case 't': time_scale = atof(optarg); break;
        case 's': seed = strtoull(optarg, NULL, 10); break;
        case 'n': params.noise_kpa = atof(optarg); break;
        case 'd': step_us = atol(optarg); break;
        case 'h': usage(); return 0;
        default: usage(); return 2;
        }
    }
    if (channels < 1 || channels > FW_CORE_MAX_CHANNELS || !(time_scale > 0 && time_scale <= 100)
        || step_us < 100 || step_us > 10000 || !(params.noise_kpa >= 0)) {
        fprintf(stderr, "mannequin-fw-host: need 1 <= channels <= %d, 0 < time-scale <= 100, "
                        "100 <= physics-dt-us <= 10000, noise-kpa >= 0\n", FW_CORE_MAX_CHANNELS);
        return 2;
    }

    char slave_path[256];
    int slave_fd = -1;
    int master = open_pty(slave_path, sizeof slave_path, &slave_fd);
    if (master < 0) return 1;
    if (link && make_link(link, slave_path) != 0) return 1;

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sigemptyset(&sa.sa_mask);
    sa.sa_handler = on_stop;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    sa.sa_handler = on_state;
    sigaction(SIGUSR1, &sa, NULL);
    sa.sa_handler = on_squeeze;
    sigaction(SIGUSR2, &sa, NULL);

    sim_init(&host_hal.sim, channels, &params, seed);
    host_hal.serial_fd = master;
    host_hal.time_us = 0;
    double top = (double)((1u << params.adc_bits) - 1u);
    fw_board_t board = {
        .n_channels = (uint8_t)channels, .adc_bits = (uint8_t)params.adc_bits,
        .sensor_min_pa = (int32_t)lround((0.0 - params.offset_counts) * params.kpa_per_count * 1000.0),
        .sensor_max_pa = (int32_t)lround((top - params.offset_counts) * params.kpa_per_count * 1000.0)};
    if (!fw_core_init(&core, &board)) {
        fprintf(stderr, "mannequin-fw-host: the core refused the board\n");
        return 1;
    }
    printf("mannequin-fw-host: ready, pty %s, link %s, %d channels, firmware %d.%d.%d, time scale %g\n", slave_path,
           link ? link : "-", channels, FW_VERSION_MAJOR, FW_VERSION_MINOR, FW_VERSION_PATCH, time_scale);
    fflush(stdout);

    double wall0 = mono_s();
    int states = 0;
    while (!stop_requested) {
        /* sleep until input arrives or the next physics step is due */
        double due_s = wall0 + (double)(host_hal.time_us + (uint64_t)step_us) * 1e-6 / time_scale;
        double wait_s = due_s - mono_s();
        struct pollfd pfd = {.fd = master, .events = POLLIN};
        struct timespec ts = {0, 0};
        if (wait_s > 0) {
            ts.tv_sec = (time_t)wait_s;
            ts.tv_nsec = (long)((wait_s - (double)ts.tv_sec) * 1e9);
        }
        if (ppoll(&pfd, 1, &ts, NULL) < 0 && errno != EINTR) {
            perror("mannequin-fw-host: ppoll");
            break;
        }
        uint64_t target_us = (uint64_t)((mono_s() - wall0) * time_scale * 1e6);
        if (target_us > host_hal.time_us + 1000000u) {
            host_hal.time_us = target_us - 1000000u; /* starved of CPU for long: skip ahead, do not spiral */
        }
        if (host_hal.time_us + (uint64_t)step_us > target_us) {
            fw_core_poll(&core); /* woken by input: answer at the current time */
        }
        while (host_hal.time_us + (uint64_t)step_us <= target_us) {
            sim_step(&host_hal.sim, (double)step_us * 1e-6);
            host_hal.time_us += (uint64_t)step_us;
            fw_core_poll(&core);
        }
        if (squeeze_requested) {
            squeeze_requested = 0;
            sim_set_pressure(&host_hal.sim, 0, 27.0);
        }
        if (state_requested) {
            state_requested = 0;
            print_state(++states);
        }
    }
    if (link) {
        char target[256];
        ssize_t n = readlink(link, target, sizeof target - 1);
        if (n > 0) {
            target[n] = 0;
            if (strcmp(target, slave_path) == 0) unlink(link); /* only our own link */
        }
    }
    close(slave_fd);
    close(master);
    printf("mannequin-fw-host: stopped at t=%.3f s, %llu bytes in, %llu out, %llu dropped\n",
           (double)host_hal.time_us * 1e-6, (unsigned long long)host_hal.bytes_in,
           (unsigned long long)host_hal.bytes_out, (unsigned long long)host_hal.bytes_dropped);
    return 0;
}
