/*
 * The trigger box firmware in simavr, its UART on a pseudo-terminal and the laser's sync on ICP1.
 *
 *   trigger_box_sim FIRMWARE.elf [--period-us P] [--width-us W] [--ring-us R] [--edges N]
 *                   [--start-now] [--max-wall-s S] [--wrap-sweep-cycles C] [--fast]
 *
 * Prints "pty <path>" on stdout once the serial port is there: the host driver opens that path as
 * it would the board's /dev/ttyACM0. The sync edges (a W us high pulse every P us on PB0) start one
 * period after SIGUSR1, or after start-up with --start-now, and stop after N pulses (0: never);
 * --ring-us adds a 1 us glitch R us after each rise, the ringing the firmware must not count.
 * The edges are scheduled on simulated cycles, so their spacing is exact; simavr paces simulated
 * time to the wall clock while the firmware sleeps, so the host sees them at 10 Hz as on the rig.
 * SIGTERM or SIGINT ends it; so does the parent's death, and --max-wall-s (default 120).
 *
 * --wrap-sweep-cycles C places the edges around the firmware's Timer1 wrap, where a capture and an
 * overflow race: the first edge C cycles before a wrap, then one every three timer periods (the
 * firmware's clk/8: 524288 cycles a period) plus 2 cycles, so the edges walk across the wrap 2
 * cycles at a time (--period-us is then ignored). --fast runs as fast as simavr can, not paced.
 */

#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <pty.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_cycle_timers.h"
#include "sim_elf.h"
#include "sim_time.h"

#define F_CPU_HZ 16000000u
#define POLL_US 200u /* how often the pty is read: 2 bytes' time at 115200 baud */
#define TIMER1_PERIOD_CYCLES (65536u * 8u) /* the firmware runs Timer1 at clk/8 */
#define TCNT1L_ADDR 0x84

static volatile sig_atomic_t start_requested;
static volatile sig_atomic_t stop_requested;

static struct {
    avr_t *avr;
    int master_fd;
    avr_irq_t *uart_in;
    avr_irq_t *icp_pin;
    int xon;
    uint8_t rx[256];
    size_t rx_len, rx_done;
    uint8_t tx[4096];
    size_t tx_len;
    uint64_t tx_dropped;
    avr_cycle_count_t period_cycles, width_cycles, ring_cycles, rise_cycle;
    uint64_t edges_wanted, edges_driven;
    int edges_started;
    int phase;
    avr_cycle_count_t wrap_sweep_cycles;
    struct timespec started;
    double max_wall_s;
} sim;

static void on_signal(int signum)
{
    if (signum == SIGUSR1) {
        start_requested = 1;
    } else {
        stop_requested = 1;
    }
}

static double wall_s(void)
{
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    return (double)(now.tv_sec - sim.started.tv_sec) + 1e-9 * (double)(now.tv_nsec - sim.started.tv_nsec);
}

static void flush_tx(void)
{
    while (sim.tx_len > 0) {
        ssize_t written = write(sim.master_fd, sim.tx, sim.tx_len);
        if (written <= 0) {
            return; /* EAGAIN: nobody reads the port now; try again at the next poll */
        }
        memmove(sim.tx, sim.tx + written, sim.tx_len - (size_t)written);
        sim.tx_len -= (size_t)written;
    }
}

/* A byte the firmware sent: to the pty, as a USB serial bridge would pass it on. */
static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (sim.tx_len == sizeof sim.tx) {
        sim.tx_dropped++;
        return;
    }
    sim.tx[sim.tx_len++] = (uint8_t)value;
    if (value == '\n') {
        flush_tx();
    }
}

static void uart_xon_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    sim.xon = 1;
}

static void uart_xoff_hook(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    sim.xon = 0;
}

/* One pulse: rise (counted), fall after the width; with --ring-us, a 1 us glitch that far after the
 * rise, as a long unterminated cable rings; the next rise one period after the last. */
static avr_cycle_count_t edge_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr;
    (void)param;
    switch (sim.phase) {
    case 0:
        if (sim.edges_wanted != 0 && sim.edges_driven >= sim.edges_wanted) {
            return 0;
        }
        sim.rise_cycle = when;
        sim.edges_driven++;
        avr_raise_irq(sim.icp_pin, 1);
        sim.phase = 1;
        return when + sim.width_cycles;
    case 1:
        avr_raise_irq(sim.icp_pin, 0);
        if (sim.ring_cycles != 0) {
            sim.phase = 2;
            return sim.rise_cycle + sim.ring_cycles;
        }
        sim.phase = 0;
        return sim.rise_cycle + sim.period_cycles;
    case 2:
        avr_raise_irq(sim.icp_pin, 1);
        sim.phase = 3;
        return when + avr_usec_to_cycles(sim.avr, 1);
    default:
        avr_raise_irq(sim.icp_pin, 0);
        sim.phase = 0;
        return sim.rise_cycle + sim.period_cycles;
    }
}

/* Timer1's count now, read through the timer's own register handler as the firmware would. */
static uint16_t timer1_count(avr_t *avr)
{
    avr->io[AVR_DATA_TO_IO(TCNT1L_ADDR)].r.c(avr, TCNT1L_ADDR, avr->io[AVR_DATA_TO_IO(TCNT1L_ADDR)].r.param);
    return (uint16_t)(avr->data[TCNT1L_ADDR] | (avr->data[TCNT1L_ADDR + 1] << 8));
}

/* Cycles from now to the first edge: one period, or C cycles before a wrap a few periods on
 * (to within the 8 cycles of one tick). */
static avr_cycle_count_t first_edge_in(avr_t *avr)
{
    if (sim.wrap_sweep_cycles == 0) {
        return sim.period_cycles;
    }
    avr_cycle_count_t to_wrap = (avr_cycle_count_t)(65536u - timer1_count(avr)) * 8u;
    return to_wrap + 2u * TIMER1_PERIOD_CYCLES - sim.wrap_sweep_cycles;
}

static void no_pacing(avr_t *avr, avr_cycle_count_t how_long)
{
    (void)avr;
    (void)how_long;
}

static avr_cycle_count_t poll_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)param;
    if (sim.rx_done == sim.rx_len) {
        ssize_t got = read(sim.master_fd, sim.rx, sizeof sim.rx);
        if (got > 0) {
            sim.rx_len = (size_t)got;
            sim.rx_done = 0;
        }
    }
    while (sim.xon && sim.rx_done < sim.rx_len) {
        avr_raise_irq(sim.uart_in, sim.rx[sim.rx_done++]); /* the UART model paces them at its baud */
    }
    flush_tx();
    if (start_requested && !sim.edges_started) {
        sim.edges_started = 1;
        avr_cycle_timer_register(avr, first_edge_in(avr), edge_timer, NULL);
    }
    return when + avr_usec_to_cycles(avr, POLL_US);
}

static int open_pty(char *name, size_t name_len)
{
    int master_fd, slave_fd;
    char path[256];
    if (openpty(&master_fd, &slave_fd, path, NULL, NULL) < 0) {
        fprintf(stderr, "trigger_box_sim: cannot open a pty: %s\n", strerror(errno));
        return -1;
    }
    struct termios tio;
    tcgetattr(slave_fd, &tio);
    cfmakeraw(&tio);
    tcsetattr(slave_fd, TCSANOW, &tio);
    /* The slave stays open for the harness's life, so the master never reads a hang-up when the
     * driver closes and reopens the port. */
    fcntl(master_fd, F_SETFL, fcntl(master_fd, F_GETFL) | O_NONBLOCK);
    snprintf(name, name_len, "%s", path);
    return master_fd;
}

static long long number_arg(const char *flag, const char *text)
{
    char *end;
    errno = 0;
    long long value = strtoll(text, &end, 10);
    if (errno != 0 || *end != '\0' || value < 0) {
        fprintf(stderr, "trigger_box_sim: %s needs a non-negative integer, not '%s'\n", flag, text);
        exit(2);
    }
    return value;
}

int main(int argc, char **argv)
{
    const char *firmware_path = NULL;
    long long period_us = 100000, width_us = 10, ring_us = 0, edges = 0, max_wall_s = 120, wrap_sweep = 0;
    int start_now = 0, fast = 0;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--start-now") == 0) {
            start_now = 1;
        } else if (strcmp(argv[i], "--fast") == 0) {
            fast = 1;
        } else if (i + 1 < argc && strcmp(argv[i], "--wrap-sweep-cycles") == 0) {
            wrap_sweep = number_arg(argv[i], argv[i + 1]);
            i++;
        } else if (i + 1 < argc && strcmp(argv[i], "--period-us") == 0) {
            period_us = number_arg(argv[i], argv[i + 1]);
            i++;
        } else if (i + 1 < argc && strcmp(argv[i], "--width-us") == 0) {
            width_us = number_arg(argv[i], argv[i + 1]);
            i++;
        } else if (i + 1 < argc && strcmp(argv[i], "--ring-us") == 0) {
            ring_us = number_arg(argv[i], argv[i + 1]);
            i++;
        } else if (i + 1 < argc && strcmp(argv[i], "--edges") == 0) {
            edges = number_arg(argv[i], argv[i + 1]);
            i++;
        } else if (i + 1 < argc && strcmp(argv[i], "--max-wall-s") == 0) {
            max_wall_s = number_arg(argv[i], argv[i + 1]);
            i++;
        } else if (argv[i][0] != '-' && firmware_path == NULL) {
            firmware_path = argv[i];
        } else {
            fprintf(stderr, "usage: %s FIRMWARE.elf [--period-us P] [--width-us W] [--ring-us R] [--edges N] "
                            "[--start-now] [--max-wall-s S] [--wrap-sweep-cycles C] [--fast]\n", argv[0]);
            return 2;
        }
    }
    if (firmware_path == NULL || width_us < 1 || period_us <= width_us ||
        (ring_us != 0 && (ring_us <= width_us || ring_us + 1 >= period_us))) {
        fprintf(stderr, "trigger_box_sim: need FIRMWARE.elf, 1 <= width-us < period-us, and a ring-us "
                        "(0: none) between width-us and period-us - 1\n");
        return 2;
    }
    prctl(PR_SET_PDEATHSIG, SIGTERM);
    signal(SIGUSR1, on_signal);
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);

    elf_firmware_t firmware;
    memset(&firmware, 0, sizeof firmware);
    if (elf_read_firmware(firmware_path, &firmware) != 0) {
        fprintf(stderr, "trigger_box_sim: %s: cannot read the firmware\n", firmware_path);
        return 2;
    }
    firmware.frequency = F_CPU_HZ;
    avr_t *avr = avr_make_mcu_by_name("atmega328p");
    if (avr == NULL) {
        fprintf(stderr, "trigger_box_sim: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    avr_load_firmware(avr, &firmware);
    avr->frequency = F_CPU_HZ;
    sim.avr = avr;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP); /* bytes go to the pty only */
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook,
                            NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_hook,
                            NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_hook, NULL);
    sim.uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    sim.icp_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0); /* PB0 = ICP1 */
    avr_raise_irq(sim.icp_pin, 0);

    char pty_name[256];
    sim.master_fd = open_pty(pty_name, sizeof pty_name);
    if (sim.master_fd < 0) {
        return 1;
    }
    sim.period_cycles = avr_usec_to_cycles(avr, (uint32_t)period_us);
    if (wrap_sweep != 0) {
        if (wrap_sweep >= (long long)TIMER1_PERIOD_CYCLES) {
            fprintf(stderr, "trigger_box_sim: --wrap-sweep-cycles must be under one timer period\n");
            return 2;
        }
        sim.wrap_sweep_cycles = (avr_cycle_count_t)wrap_sweep;
        sim.period_cycles = 3u * TIMER1_PERIOD_CYCLES + 2u;
    }
    if (fast) {
        avr->sleep = no_pacing;
    }
    sim.width_cycles = avr_usec_to_cycles(avr, (uint32_t)width_us);
    sim.ring_cycles = avr_usec_to_cycles(avr, (uint32_t)ring_us);
    sim.edges_wanted = (uint64_t)edges;
    sim.max_wall_s = (double)max_wall_s;
    start_requested = start_now;
    clock_gettime(CLOCK_MONOTONIC, &sim.started);
    avr_cycle_timer_register_usec(avr, POLL_US, poll_timer, NULL);

    printf("pty %s\n", pty_name);
    fflush(stdout);

    int state = cpu_Running;
    uint64_t steps = 0;
    while (!stop_requested && state != cpu_Done && state != cpu_Crashed) {
        state = avr_run(avr);
        if ((++steps & 0xFFFFu) == 0 && wall_s() > sim.max_wall_s) {
            fprintf(stderr, "trigger_box_sim: --max-wall-s %.0f reached\n", sim.max_wall_s);
            break;
        }
    }
    fprintf(stderr, "trigger_box_sim: %llu edges driven, %.3f s simulated in %.3f s, %llu bytes dropped, "
                    "cpu state %d\n",
            (unsigned long long)sim.edges_driven, (double)avr->cycle / F_CPU_HZ, wall_s(),
            (unsigned long long)sim.tx_dropped, state);
    avr_terminate(avr);
    return state == cpu_Crashed ? 1 : 0;
}
