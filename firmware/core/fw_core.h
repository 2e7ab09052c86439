/* The firmware's portable core: the protocol, the reflexes and the sample schedule, with no I/O.
 *
 * The board layer (avr/, or the simulator's Python shell through host/) owns the hardware. It feeds every
 * received byte to fw_rx_byte(), calls fw_tick() once per control tick with the sensors read at that
 * tick, drives the motor with the returned set-point, and sends the bytes of the TX ring. Everything the
 * core sends is decided here, so the same bytes in and the same sensor readings give the same bytes out on
 * the Arduino and in the simulator. No malloc, fixed buffers.
 */
#ifndef MAGREHAB_FW_CORE_H
#define MAGREHAB_FW_CORE_H

#include <stdint.h>

#include "../config.h"
#include "fw_proto.h"

typedef struct {
  uint16_t tick_rate_hz;       /* fw_tick() calls per second */
  uint16_t sample_rate_hz;     /* SAMPLEs per second, 1..tick_rate_hz */
  uint16_t command_timeout_ms; /* heartbeat timeout; clipped to FW_COMMAND_TIMEOUT_MAX_MS */
  uint16_t extra_flags;        /* OR-ed into every SAMPLE's flags (FW_FLAG_SIMULATED in the simulator) */
  fw_real_t max_speed_mps;     /* clipped to FW_MAX_SPEED_MPS */
  fw_real_t max_accel_mps2;    /* clipped to FW_MAX_ACCEL_MPS2 */
  uint32_t counts_per_rev;     /* reported in HELLO */
} fw_config_t;

typedef struct {
  int32_t encoder_counts;      /* quadrature x4, + towards the high end */
  uint16_t laser_range_mm;     /* latest VL53L0X reading (meaningful if laser_status == 0) */
  uint8_t laser_status;        /* its RangeStatus */
  uint8_t laser_new;           /* 1 if that reading is new at this tick (advances laser_seq) */
  uint8_t interrupters;        /* bit i = photo-interrupter i blocked */
  uint8_t _pad[3];
  float motor_force_n;         /* drive's force read-out */
} fw_inputs_t;

typedef struct {
  fw_real_t velocity_mps;      /* set-point for the drive, slewed and clamped; 0 = hold still */
  uint8_t drive_enable;        /* 1 = drive enabled (also during the braked stop after a disable) */
  uint8_t _pad[3];
} fw_outputs_t;

typedef struct {
  uint32_t frames_ok, crc_errors, bad_frames, overflows;
  uint32_t commands_rejected, tx_frames_dropped;
} fw_counters_t;

typedef struct {
  fw_config_t cfg;
  /* clock */
  uint32_t ticks;
  uint64_t now_us;
  uint32_t us_per_tick, us_rem_per_tick, us_rem_acc;
  /* schedule */
  uint32_t sample_acc;
  uint32_t sample_seq;
  /* motion */
  fw_real_t target_mps, setpoint_mps, max_dv_per_tick_mps;
  uint8_t enabled;             /* host asked for enable=1 and no stop is latched */
  uint8_t end_stop_latched, timeout_stop;
  uint8_t clamped;             /* the last COMMAND's velocity was beyond the speed limit */
  uint8_t limited;             /* this tick's set-point was slew-limited or refused towards a blocked end stop */
  uint16_t brake_ticks_left, brake_hold_ticks;
  uint32_t command_seq;
  uint64_t last_command_us;
  uint32_t timeout_us;
  /* last inputs, for SAMPLE */
  fw_inputs_t in;
  uint8_t laser_seq;
  /* receiver */
  uint8_t rx[FW_RX_FRAME_MAX];
  uint8_t rx_len, rx_discarding;
  /* transmitter: single producer (core) / single consumer (UART ISR) ring, u8 indices */
  uint8_t tx[FW_TX_RING_BYTES];
  volatile uint8_t tx_head, tx_tail;
  fw_counters_t counters;
} fw_state_t;

/* The config.h defaults. */
void fw_default_config(fw_config_t *cfg);

/* Boot: clears everything and queues HELLO. */
void fw_init(fw_state_t *st, const fw_config_t *cfg);

/* One received byte; a complete frame is handled at once (replies go to the TX ring, at the current time). */
void fw_rx_byte(fw_state_t *st, uint8_t b);

/* One control tick: advance the clock, run the reflexes on inputs, slew, maybe queue a SAMPLE. */
void fw_tick(fw_state_t *st, const fw_inputs_t *in, fw_outputs_t *out);

#ifndef __AVR__
/* The host build's split tick, for a simulator that steps its plant between the two halves, as the
 * reference model did: fw_tick_drive() slews (the set-point for this tick's step), then the plant steps,
 * then fw_tick_sense() advances the clock, runs the reflexes on the new readings and maybe queues a
 * SAMPLE. fw_tick() is sense-then-drive in one call (the board reads, then drives). */
void fw_tick_drive(fw_state_t *st, fw_outputs_t *out);
void fw_tick_sense(fw_state_t *st, const fw_inputs_t *in);

/* A COMMAND's fields without the frame (the in-process simulator: velocity at host precision). */
void fw_command(fw_state_t *st, uint32_t seq, fw_real_t velocity_mps, uint8_t enable);
#endif

/* TX ring: bytes waiting, and take one (returns 0 if empty). */
uint16_t fw_tx_pending(const fw_state_t *st);
uint8_t fw_tx_pop(fw_state_t *st, uint8_t *b);

/* SAMPLE flags as the next SAMPLE would carry them. */
uint16_t fw_flags(const fw_state_t *st);

#endif
