/* The host build's extras (libmagrehab_fw.so, loaded by drivers/firmware_core.py through ctypes).
 *
 * Only thin helpers around the core: sizes so the Python side can check its struct mirrors, bulk RX/TX,
 * and one flat status record, so Python never needs fw_state_t's layout.
 */
#include <stddef.h>
#include <stdint.h>

#include "../core/fw_core.h"

typedef struct {
  uint64_t now_us;
  uint64_t last_command_us;
  uint32_t ticks;
  uint32_t sample_seq;
  uint32_t command_seq;
  fw_real_t target_mps;
  fw_real_t setpoint_mps;
  fw_real_t max_speed_mps;
  uint16_t flags;
  uint16_t command_timeout_ms;
  uint8_t enabled, end_stop_latched, timeout_stop, laser_seq;
  fw_counters_t counters;
} fwh_status_t;

/* What one fwh_tick() returns besides the count of bytes waiting: written into the caller's record. */
typedef struct {
  uint64_t now_us;
  fw_real_t velocity_mps;
  uint8_t drive_enable;
  uint8_t _pad[7];
} fwh_tick_out_t;

size_t fwh_sizeof(int which) {
  switch (which) {
    case 0: return sizeof(fw_state_t);
    case 1: return sizeof(fw_config_t);
    case 2: return sizeof(fw_inputs_t);
    case 3: return sizeof(fw_outputs_t);
    case 4: return sizeof(fwh_status_t);
    case 5: return sizeof(fwh_tick_out_t);
    default: return 0;
  }
}

void fwh_rx(fw_state_t *st, const uint8_t *data, size_t n) {
  for (size_t i = 0; i < n; i++) fw_rx_byte(st, data[i]);
}

size_t fwh_tx_read(fw_state_t *st, uint8_t *buf, size_t cap) {
  size_t n = 0;
  while (n < cap && fw_tx_pop(st, &buf[n])) n++;
  return n;
}

void fwh_status(const fw_state_t *st, fwh_status_t *out) {
  out->now_us = st->now_us;
  out->last_command_us = st->last_command_us;
  out->ticks = st->ticks;
  out->sample_seq = st->sample_seq;
  out->command_seq = st->command_seq;
  out->target_mps = st->target_mps;
  out->setpoint_mps = st->setpoint_mps;
  out->max_speed_mps = st->cfg.max_speed_mps;
  out->flags = fw_flags(st);
  out->command_timeout_ms = st->cfg.command_timeout_ms;
  out->enabled = st->enabled;
  out->end_stop_latched = st->end_stop_latched;
  out->timeout_stop = st->timeout_stop;
  out->laser_seq = st->laser_seq;
  out->counters = st->counters;
}

/* One tick with scalar inputs (no struct to fill from Python); returns the TX bytes waiting (0: skip a read). */
int fwh_tick(fw_state_t *st, int32_t encoder_counts, uint8_t interrupters, uint16_t laser_range_mm,
             uint8_t laser_status, uint8_t laser_new, float motor_force_n, fwh_tick_out_t *res) {
  fw_inputs_t in = {0};
  fw_outputs_t out;
  in.encoder_counts = encoder_counts;
  in.interrupters = interrupters;
  in.laser_range_mm = laser_range_mm;
  in.laser_status = laser_status;
  in.laser_new = laser_new;
  in.motor_force_n = motor_force_n;
  fw_tick(st, &in, &out);
  res->now_us = st->now_us;
  res->velocity_mps = out.velocity_mps;
  res->drive_enable = out.drive_enable;
  return (int)fw_tx_pending(st);
}

/* The split tick (fw_core.h): the set-point for this tick's plant step... */
void fwh_drive(fw_state_t *st, fwh_tick_out_t *res) {
  fw_outputs_t out;
  fw_tick_drive(st, &out);
  res->now_us = st->now_us;
  res->velocity_mps = out.velocity_mps;
  res->drive_enable = out.drive_enable;
}

/* ...then the readings of the stepped plant; returns the TX bytes waiting. */
int fwh_sense(fw_state_t *st, int32_t encoder_counts, uint8_t interrupters, uint16_t laser_range_mm,
              uint8_t laser_status, uint8_t laser_new, float motor_force_n, fwh_tick_out_t *res) {
  fw_inputs_t in = {0};
  in.encoder_counts = encoder_counts;
  in.interrupters = interrupters;
  in.laser_range_mm = laser_range_mm;
  in.laser_status = laser_status;
  in.laser_new = laser_new;
  in.motor_force_n = motor_force_n;
  fw_tick_sense(st, &in);
  res->now_us = st->now_us;
  res->velocity_mps = st->setpoint_mps;
  return (int)fw_tx_pending(st);
}

/* A COMMAND without its frame; returns the TX bytes waiting. */
int fwh_command(fw_state_t *st, uint32_t seq, double velocity_mps, uint8_t enable) {
  fw_command(st, seq, (fw_real_t)velocity_mps, enable);
  return (int)fw_tx_pending(st);
}
