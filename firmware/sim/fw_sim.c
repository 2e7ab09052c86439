/* Firmware in the loop: the AVR build (build/magrehab.elf) under simavr, its UART0 on a pseudo-terminal,
 * and a kinematic plant fed through simavr's IRQs.
 *
 *   fw_sim <elf> [--start-m X] [--duration-s S] [--fast] [--link PATH]
 *
 * Prints "fw_sim: device /dev/pts/N" as its first line, then runs (paced to the wall clock unless --fast)
 * until SIGINT/SIGTERM or S seconds of simulated time, and prints one JSON line with the cycles the
 * firmware spent per control tick (D13 high to low), the simulated time and the plant's position.
 *
 * The plant: the slider follows the ClearPath's step pulses exactly (OC4A rising edges; direction D7,
 * enable D8), at FW_TRAVEL_PER_REV_M / FW_STEPS_PER_REV per step. Its position drives the encoder's
 * quadrature pins (one edge per 25 µs at most, so every edge gets its interrupt), the five
 * photo-interrupters (active low, blocked within the flag's half width) and a VL53L0X register model on
 * TWI address 0x29 (a new range every 30 ms, the top magnet taken to follow the slider). The drive's force
 * output on A0 is held at 0 N. No coupling, no patient: those stay in the Python simulator.
 */
#define _DEFAULT_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <pty.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_adc.h>
#include <avr_ioport.h>
#include <avr_timer.h>
#include <avr_twi.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>
#include <sim_time.h>

#include "../config.h"

#define M_PER_STEP ((double)FW_TRAVEL_PER_REV_M / (double)FW_STEPS_PER_REV)
#define M_PER_COUNT ((double)FW_TRAVEL_PER_REV_M / (double)FW_COUNTS_PER_REV)
#define HALF_WIDTH_M 0.003
#define LASER_POSITION_M (-0.05)
#define LASER_PERIOD_US 30000u
#define ENCODER_EDGE_US 25u
#define PACE_US 1000u
#define POLL_US 20u

static const double INTERRUPTERS_M[5] = {0.02, 0.185, 0.35, 0.515, 0.68};

static avr_t *avr;
static volatile sig_atomic_t stop;
static int master_fd = -1;
static uint8_t uart_xon = 1;
static avr_irq_t *uart_in, *enc_a, *enc_b, *intr_pins[5], *twi_in;
static long steps;                  /* slider position in steps from the start */
static long counts_emitted, counts_target;
static double start_m = 0.35;
static uint8_t dir_high, quad_phase, intr_levels = 0xFF;
static avr_cycle_count_t tick_start, tick_max, tick_sum, tick_n;
static struct timespec wall0;
/* VL53L0X model */
static uint8_t vl_reg[256], vl_ptr, vl_selected, vl_index;

static void on_signal(int sig) { (void)sig; stop = 1; }

static double position_m(void) { return start_m + (double)counts_emitted * M_PER_COUNT; }

/* ---- UART0 <-> pty ------------------------------------------------------------------------------- */

static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  uint8_t b = (uint8_t)value;
  if (write(master_fd, &b, 1) < 0 && errno != EAGAIN) { /* nobody reads: the byte is lost, like a cable */ }
}
static void uart_xon_hook(avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; uart_xon = 1; }
static void uart_xoff_hook(avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; uart_xon = 0; }

static avr_cycle_count_t poll_pty(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)param;
  uint8_t b;
  while (uart_xon && read(master_fd, &b, 1) == 1) avr_raise_irq(uart_in, b);
  return when + avr_usec_to_cycles(a, POLL_US);
}

/* ---- plant --------------------------------------------------------------------------------------- */

static void update_interrupters(void) {
  double x = position_m();
  for (int i = 0; i < 5; i++) {
    uint8_t blocked = fabs(x - INTERRUPTERS_M[i]) < HALF_WIDTH_M;
    uint8_t level = FW_INTERRUPTER_ACTIVE_LOW ? !blocked : blocked;
    if (((intr_levels >> i) & 1u) != level) {
      avr_raise_irq(intr_pins[i], level);
      intr_levels = (uint8_t)((intr_levels & ~(1u << i)) | (level << i));
    }
  }
}

/* One quadrature edge towards the target count: A leads B going up (00 → 01 → 11 → 10). */
static avr_cycle_count_t encoder_timer(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)param;
  static const uint8_t GRAY[4] = {0, 1, 3, 2}; /* bit0 = A, bit1 = B */
  if (counts_emitted != counts_target) {
    int d = counts_target > counts_emitted ? 1 : -1;
    quad_phase = (uint8_t)((quad_phase + d) & 3u);
    counts_emitted += d;
    avr_raise_irq(enc_a, GRAY[quad_phase] & 1u);
    avr_raise_irq(enc_b, (GRAY[quad_phase] >> 1) & 1u);
    update_interrupters();
  }
  return when + avr_usec_to_cycles(a, ENCODER_EDGE_US);
}

static void dir_hook(avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)param; dir_high = (uint8_t)value; }

static void step_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)param;
  if (value && !irq->value) return; /* notify runs before the value is stored: count rising edges only */
  if (!value) return;
  steps += dir_high ? 1 : -1;
  counts_target = lround((double)steps * M_PER_STEP / M_PER_COUNT);
}

/* ---- VL53L0X register model ---------------------------------------------------------------------- */

static void twi_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  avr_twi_msg_irq_t v;
  v.u.v = value;
  if (v.u.twi.msg & TWI_COND_STOP) vl_selected = 0;
  if (v.u.twi.msg & TWI_COND_START) {
    vl_selected = (v.u.twi.addr >> 1) == 0x29;
    vl_index = 0;
    if (vl_selected) avr_raise_irq(twi_in, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
  }
  if (!vl_selected) return;
  if (v.u.twi.msg & TWI_COND_WRITE) {
    avr_raise_irq(twi_in, avr_twi_irq_msg(TWI_COND_ACK, v.u.twi.addr, 1));
    if (vl_index++ == 0) {
      vl_ptr = v.u.twi.data;
    } else {
      if (vl_ptr == 0x0B && (v.u.twi.data & 1u)) vl_reg[0x13] = 0; /* SYSTEM_INTERRUPT_CLEAR */
      else vl_reg[vl_ptr] = v.u.twi.data;
      vl_ptr++;
    }
  }
  if (v.u.twi.msg & TWI_COND_READ) {
    avr_raise_irq(twi_in, avr_twi_irq_msg(TWI_COND_READ, v.u.twi.addr, vl_reg[vl_ptr++]));
  }
}

static avr_cycle_count_t laser_timer(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)param;
  double range_mm = (position_m() - LASER_POSITION_M) * 1000.0;
  uint16_t mm = (uint16_t)lround(range_mm);
  vl_reg[0x14] = 11u << 3; /* device range status 11: range valid */
  vl_reg[0x14 + 10] = (uint8_t)(mm >> 8);
  vl_reg[0x14 + 11] = (uint8_t)mm;
  vl_reg[0x13] = 0x04; /* new sample ready */
  return when + avr_usec_to_cycles(a, LASER_PERIOD_US);
}

/* ---- tick measurement and pacing ----------------------------------------------------------------- */

static void tick_pin_hook(avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq; (void)param;
  if (value) {
    tick_start = avr->cycle;
  } else if (tick_start) {
    avr_cycle_count_t d = avr->cycle - tick_start;
    if (d > tick_max) tick_max = d;
    if (getenv("FW_SIM_TRACE") && d > 6000) fprintf(stderr, "tick %llu: %llu cycles\n", (unsigned long long)tick_n, (unsigned long long)d);
    tick_sum += d;
    tick_n++;
    tick_start = 0;
  }
}

static avr_cycle_count_t pace_timer(avr_t *a, avr_cycle_count_t when, void *param) {
  (void)param;
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  double wall_us = (double)(now.tv_sec - wall0.tv_sec) * 1e6 + (double)(now.tv_nsec - wall0.tv_nsec) / 1e3;
  double sim_us = (double)avr_cycles_to_usec(a, a->cycle);
  if (sim_us > wall_us) usleep((useconds_t)(sim_us - wall_us));
  return when + avr_usec_to_cycles(a, PACE_US);
}

/* ---- main ---------------------------------------------------------------------------------------- */

int main(int argc, char **argv) {
  const char *elf = NULL, *link = NULL;
  double duration_s = 0.0;
  int fast = 0;
  for (int i = 1; i < argc; i++) {
    if (!strcmp(argv[i], "--start-m") && i + 1 < argc) start_m = atof(argv[++i]);
    else if (!strcmp(argv[i], "--duration-s") && i + 1 < argc) duration_s = atof(argv[++i]);
    else if (!strcmp(argv[i], "--link") && i + 1 < argc) link = argv[++i];
    else if (!strcmp(argv[i], "--fast")) fast = 1;
    else if (argv[i][0] != '-' && !elf) elf = argv[i];
    else {
      fprintf(stderr, "fw_sim: unknown argument %s\n", argv[i]);
      return 2;
    }
  }
  if (!elf) {
    fprintf(stderr, "usage: fw_sim <elf> [--start-m X] [--duration-s S] [--fast] [--link PATH]\n");
    return 2;
  }
  elf_firmware_t f;
  memset(&f, 0, sizeof f);
  if (elf_read_firmware(elf, &f) != 0) {
    fprintf(stderr, "fw_sim: %s: cannot read the ELF\n", elf);
    return 2;
  }
  f.frequency = F_CPU;
  avr = avr_make_mcu_by_name("atmega2560");
  if (!avr) {
    fprintf(stderr, "fw_sim: simavr has no atmega2560 core\n");
    return 2;
  }
  avr_init(avr);
  avr_load_firmware(avr, &f);
  avr->frequency = F_CPU;
  avr->log = 0;

  int slave_fd;
  char name[128];
  if (openpty(&master_fd, &slave_fd, name, NULL, NULL) != 0) {
    fprintf(stderr, "fw_sim: cannot open a pty: %s\n", strerror(errno));
    return 2;
  }
  struct termios t;
  tcgetattr(slave_fd, &t);
  cfmakeraw(&t);
  tcsetattr(slave_fd, TCSANOW, &t);
  tcgetattr(master_fd, &t);
  cfmakeraw(&t);
  tcsetattr(master_fd, TCSANOW, &t);
  fcntl(master_fd, F_SETFL, fcntl(master_fd, F_GETFL) | O_NONBLOCK);
  if (link) {
    unlink(link);
    if (symlink(name, link) != 0) {
      fprintf(stderr, "fw_sim: %s: cannot link the pty there: %s\n", link, strerror(errno));
      return 2;
    }
  }

  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff_hook, NULL);

  enc_a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('E'), 4);
  enc_b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('E'), 5);
  avr_raise_irq(enc_a, 0);
  avr_raise_irq(enc_b, 0);
  for (int i = 0; i < 5; i++) intr_pins[i] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('K'), i);
  intr_levels = 0;
  for (int i = 0; i < 5; i++) intr_levels |= (uint8_t)(1u << i); /* force the first update to drive all */
  intr_levels = (uint8_t)~intr_levels;
  update_interrupters();
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('4'), TIMER_IRQ_OUT_COMP + 0), step_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('H'), 4), dir_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 7), tick_pin_hook, NULL);
  avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0), 2500); /* mV: 0 N */

  static const char *twi_names[2] = {"8>vl53l0x.out", "32<vl53l0x.in"};
  avr_irq_t *vl = avr_alloc_irq(&avr->irq_pool, 0, 2, twi_names);
  avr_irq_register_notify(vl + TWI_IRQ_OUTPUT, twi_hook, NULL);
  twi_in = vl + TWI_IRQ_INPUT;
  avr_connect_irq(vl + TWI_IRQ_INPUT, avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT));
  avr_connect_irq(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), vl + TWI_IRQ_OUTPUT);
  vl_reg[0xC0] = 0xEE; /* IDENTIFICATION_MODEL_ID */

  avr_cycle_timer_register_usec(avr, POLL_US, poll_pty, NULL);
  avr_cycle_timer_register_usec(avr, ENCODER_EDGE_US, encoder_timer, NULL);
  avr_cycle_timer_register_usec(avr, LASER_PERIOD_US, laser_timer, NULL);
  clock_gettime(CLOCK_MONOTONIC, &wall0);
  if (!fast) avr_cycle_timer_register_usec(avr, PACE_US, pace_timer, NULL);

  signal(SIGINT, on_signal);
  signal(SIGTERM, on_signal);
  printf("fw_sim: device %s\n", name);
  fflush(stdout);
  avr_cycle_count_t end = duration_s > 0 ? avr_usec_to_cycles(avr, (uint32_t)(duration_s * 1e6)) : 0;
  int state = cpu_Running;
  while (!stop && state != cpu_Done && state != cpu_Crashed && (!end || avr->cycle < end)) state = avr_run(avr);
  printf("{\"tick_cycles_max\": %llu, \"tick_cycles_mean\": %.1f, \"ticks\": %llu, \"sim_s\": %.3f, "
         "\"position_m\": %.5f, \"steps\": %ld, \"cpu_state\": %d}\n",
         (unsigned long long)tick_max, tick_n ? (double)tick_sum / (double)tick_n : 0.0,
         (unsigned long long)tick_n, (double)avr_cycles_to_usec(avr, avr->cycle) / 1e6, position_m(), steps, state);
  fflush(stdout);
  if (link) unlink(link);
  close(slave_fd);
  return state == cpu_Crashed ? 1 : 0;
}
