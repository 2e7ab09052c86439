/* The firmware's portable core (fw_core.h): protocol handling, reflexes, slew and sample schedule.
 *
 * The behaviour is docs/protocol.md §7; where a choice was needed the safer one is taken and said there:
 * both stops latch until RESET, rejected COMMANDs are not heartbeats, the timeout is armed only while the
 * motor is enabled, RESET answers HELLO then RESET_DONE, and a still-blocked end stop refuses (clamps to 0)
 * motion towards itself without latching again.
 */
#include "fw_core.h"

#include <string.h>

#if defined(__GNUC__)
#define FW_COMPILER_BARRIER() __asm__ __volatile__("" ::: "memory")
#else
#define FW_COMPILER_BARRIER() ((void)0) /* other compilers: check they keep stores before a volatile store */
#endif

static uint8_t is_finite_f32(float v) {
  uint32_t bits;
  memcpy(&bits, &v, sizeof bits);
  return ((bits >> 23) & 0xFFu) != 0xFFu;
}

static fw_real_t abs_r(fw_real_t v) { return v < 0 ? -v : v; }

void fw_default_config(fw_config_t *cfg) {
  memset(cfg, 0, sizeof *cfg);
  cfg->tick_rate_hz = FW_TICK_RATE_HZ;
  cfg->sample_rate_hz = FW_SAMPLE_RATE_HZ;
  cfg->command_timeout_ms = FW_COMMAND_TIMEOUT_MS;
  cfg->max_speed_mps = FW_MAX_SPEED_MPS;
  cfg->max_accel_mps2 = FW_MAX_ACCEL_MPS2;
  cfg->counts_per_rev = FW_COUNTS_PER_REV;
}

/* ---- TX ring ------------------------------------------------------------------------------------- */

uint16_t fw_tx_pending(const fw_state_t *st) { return (uint8_t)(st->tx_head - st->tx_tail); }

uint8_t fw_tx_pop(fw_state_t *st, uint8_t *b) {
  uint8_t tail = st->tx_tail;
  if (tail == st->tx_head) return 0;
  *b = st->tx[tail];
  st->tx_tail = (uint8_t)(tail + 1);
  return 1;
}

/* Frame a packet (CRC appended here) into the ring; a frame that does not fit is dropped whole. */
static void send_packet(fw_state_t *st, uint8_t *pkt, uint8_t len_without_crc) {
  uint8_t frame[FW_PACKET_MAX + 2];
  fw_put_u16(pkt + len_without_crc, fw_crc16(pkt, len_without_crc));
  size_t n = fw_cobs_encode(pkt, (size_t)len_without_crc + 2u, frame);
  frame[n++] = 0x00;
  uint8_t free_bytes = (uint8_t)(255u - (uint8_t)(st->tx_head - st->tx_tail));
  if (n > free_bytes) {
    st->counters.tx_frames_dropped++;
    return;
  }
  uint8_t head = st->tx_head;
  for (size_t i = 0; i < n; i++) st->tx[(uint8_t)(head + i)] = frame[i];
  FW_COMPILER_BARRIER(); /* the bytes are in memory before the index that publishes them */
  st->tx_head = (uint8_t)(head + n); /* the ISR never sees half a frame */
}

static void header(uint8_t *pkt, uint8_t type, uint64_t time_us) {
  pkt[0] = type;
  pkt[1] = FW_PROTOCOL_VERSION;
  fw_put_u64(pkt + 2, time_us);
}

static void send_event(fw_state_t *st, uint8_t code, int32_t arg0, int32_t arg1) {
  uint8_t pkt[FW_LEN_EVENT];
  header(pkt, FW_TYPE_EVENT, st->now_us);
  pkt[10] = code;
  fw_put_u32(pkt + 11, (uint32_t)arg0);
  fw_put_u32(pkt + 15, (uint32_t)arg1);
  send_packet(st, pkt, FW_LEN_EVENT - 2);
}

static void send_hello(fw_state_t *st) {
  uint8_t pkt[FW_LEN_HELLO];
  header(pkt, FW_TYPE_HELLO, st->now_us);
  pkt[10] = FW_PROTOCOL_VERSION;
  pkt[11] = FW_VERSION_MAJOR;
  pkt[12] = FW_VERSION_MINOR;
  pkt[13] = FW_VERSION_PATCH;
  fw_put_u16(pkt + 14, st->cfg.sample_rate_hz);
  fw_put_u16(pkt + 16, st->cfg.command_timeout_ms);
  fw_put_u32(pkt + 18, st->cfg.counts_per_rev);
  send_packet(st, pkt, FW_LEN_HELLO - 2);
}

uint16_t fw_flags(const fw_state_t *st) {
  uint16_t flags = st->cfg.extra_flags;
  if (st->enabled) flags |= FW_FLAG_MOTOR_ENABLED;
  if (st->end_stop_latched) flags |= FW_FLAG_END_STOP_LATCHED;
  if (st->timeout_stop) flags |= FW_FLAG_TIMEOUT_STOP;
  if (st->clamped || st->limited) flags |= FW_FLAG_COMMAND_CLAMPED;
  return flags;
}

static void send_sample(fw_state_t *st) {
  uint8_t pkt[FW_LEN_SAMPLE];
  header(pkt, FW_TYPE_SAMPLE, st->now_us);
  fw_put_u32(pkt + 10, st->sample_seq++);
  fw_put_u32(pkt + 14, (uint32_t)st->in.encoder_counts);
  fw_put_u16(pkt + 18, st->in.laser_range_mm);
  pkt[20] = st->in.laser_status;
  pkt[21] = st->laser_seq;
  pkt[22] = (uint8_t)(st->in.interrupters & FW_INTERRUPTER_MASK);
  fw_put_f32(pkt + 23, st->in.motor_force_n);
  fw_put_u16(pkt + 27, fw_flags(st));
  fw_put_u32(pkt + 29, st->command_seq);
  send_packet(st, pkt, FW_LEN_SAMPLE - 2);
}

/* ---- init ---------------------------------------------------------------------------------------- */

void fw_init(fw_state_t *st, const fw_config_t *cfg) {
  memset(st, 0, sizeof *st);
  st->cfg = *cfg;
  fw_config_t *c = &st->cfg;
  if (c->tick_rate_hz == 0) c->tick_rate_hz = FW_TICK_RATE_HZ;
  if (c->sample_rate_hz == 0 || c->sample_rate_hz > c->tick_rate_hz) c->sample_rate_hz = c->tick_rate_hz;
  uint32_t timeout_ms = c->command_timeout_ms ? c->command_timeout_ms : FW_COMMAND_TIMEOUT_MS;
  if (timeout_ms > FW_COMMAND_TIMEOUT_MAX_MS) timeout_ms = FW_COMMAND_TIMEOUT_MAX_MS; /* u32: the max may be 65535 */
  c->command_timeout_ms = (uint16_t)timeout_ms;
  /* The compiled limits are ceilings: a configuration can only tighten them (NaN fails every test). */
  /* The ceilings are compared in float: 0.088 (double) is not above the float ceiling 0.088f. */
  if (!(c->max_speed_mps >= 0 && (float)c->max_speed_mps <= FW_MAX_SPEED_MPS)) c->max_speed_mps = FW_MAX_SPEED_MPS;
  if (!(c->max_accel_mps2 > 0 && (float)c->max_accel_mps2 <= FW_MAX_ACCEL_MPS2))
    c->max_accel_mps2 = FW_MAX_ACCEL_MPS2;
  st->us_per_tick = 1000000ul / c->tick_rate_hz;
  st->us_rem_per_tick = 1000000ul % c->tick_rate_hz;
  st->us_rem_acc = c->tick_rate_hz / 2u; /* device time = round(ticks * 1e6 / tick_rate) */
  st->timeout_us = (uint32_t)c->command_timeout_ms * 1000ul;
  st->max_dv_per_tick_mps = c->max_accel_mps2 / (fw_real_t)c->tick_rate_hz;
  st->brake_hold_ticks = (uint16_t)((uint32_t)FW_BRAKE_HOLD_MS * c->tick_rate_hz / 1000u);
  st->in.laser_range_mm = 8190u; /* what the VL53L0X reports before its first valid range */
  st->in.laser_status = 2u;
  send_hello(st);
}

/* ---- receive ------------------------------------------------------------------------------------- */

static void stop_now(fw_state_t *st) {
  st->enabled = 0;
  st->target_mps = 0;
  st->setpoint_mps = 0;
}

static void reject(fw_state_t *st, int32_t reason, uint32_t seq) {
  st->counters.commands_rejected++;
  send_event(st, FW_EVENT_COMMAND_REJECTED, reason, (int32_t)seq);
}

static void handle_command(fw_state_t *st, uint32_t seq, fw_real_t v, uint8_t finite, uint8_t enable) {
  if (!finite) {
    reject(st, FW_REJECT_VELOCITY_NOT_FINITE, seq); /* not a heartbeat: the motor keeps its state */
    return;
  }
  if (enable && (st->end_stop_latched || st->timeout_stop)) {
    reject(st, FW_REJECT_STOP_LATCHED, seq); /* not a heartbeat either (and the motor is stopped) */
    return;
  }
  st->last_command_us = st->now_us;
  st->command_seq = seq;
  if (enable) {
    fw_real_t lim = st->cfg.max_speed_mps;
    st->clamped = abs_r(v) > lim * ((fw_real_t)1 + FW_CLAMP_TOLERANCE);
    st->target_mps = v > lim ? lim : (v < -lim ? -lim : v);
    st->enabled = 1;
  } else {
    st->clamped = 0;
    st->target_mps = 0; /* a controlled stop: the set-point ramps down at the slew limit */
    st->enabled = 0;
  }
}

static void handle_reset(fw_state_t *st, uint32_t seq) {
  st->end_stop_latched = 0;
  st->timeout_stop = 0;
  st->enabled = 0;
  st->target_mps = 0;
  st->clamped = 0;
  st->limited = 0;
  send_hello(st);
  send_event(st, FW_EVENT_RESET_DONE, (int32_t)seq, 0);
}

static void handle_frame(fw_state_t *st) {
  uint8_t pkt[FW_PACKET_MAX];
  int n = fw_cobs_decode(st->rx, st->rx_len, pkt, sizeof pkt);
  if (n < 4) {
    st->counters.bad_frames++;
    return;
  }
  if (fw_crc16(pkt, (size_t)n - 2u) != fw_get_u16(pkt + n - 2)) {
    st->counters.crc_errors++;
    return;
  }
  if (pkt[1] != FW_PROTOCOL_VERSION) {
    st->counters.bad_frames++;
    return;
  }
  if (pkt[0] == FW_TYPE_COMMAND && n == FW_LEN_COMMAND && pkt[10] <= 1u) {
    st->counters.frames_ok++;
    float v = fw_get_f32(pkt + 6);
    handle_command(st, fw_get_u32(pkt + 2), (fw_real_t)v, is_finite_f32(v), pkt[10]);
  } else if (pkt[0] == FW_TYPE_RESET && n == FW_LEN_RESET) {
    st->counters.frames_ok++;
    handle_reset(st, fw_get_u32(pkt + 2));
  } else {
    st->counters.bad_frames++; /* unknown type, wrong length, or enable not 0/1 */
  }
}

void fw_rx_byte(fw_state_t *st, uint8_t b) {
  if (b == 0x00) {
    if (!st->rx_discarding && st->rx_len > 0) handle_frame(st);
    st->rx_len = 0;
    st->rx_discarding = 0;
    return;
  }
  if (st->rx_discarding) return;
  if (st->rx_len >= FW_RX_FRAME_MAX) {
    st->counters.overflows++;
    st->rx_discarding = 1;
    st->rx_len = 0;
    return;
  }
  st->rx[st->rx_len++] = b;
}

/* ---- the tick ------------------------------------------------------------------------------------ */

static void reflexes(fw_state_t *st) {
  if (st->enabled && !st->timeout_stop && st->now_us - st->last_command_us > st->timeout_us) {
    uint64_t since_us = st->now_us - st->last_command_us; /* u32 division: a u64 one costs ~4k AVR cycles */
    uint32_t ms = (since_us > 0xFFFFFFFFu ? 0xFFFFFFFFu : (uint32_t)since_us) / 1000u;
    st->timeout_stop = 1;
    stop_now(st);
    send_event(st, FW_EVENT_TIMEOUT_STOP, (int32_t)ms, (int32_t)st->command_seq);
  }
  if (st->end_stop_latched) return;
  uint8_t mask = st->in.interrupters;
  uint8_t index = 0xFF;
  if (st->setpoint_mps < 0 && (mask & (1u << FW_INTERRUPTER_LOW_END))) index = FW_INTERRUPTER_LOW_END;
  if (st->setpoint_mps > 0 && (mask & (1u << FW_INTERRUPTER_HIGH_END))) index = FW_INTERRUPTER_HIGH_END;
  if (index != 0xFF) {
    st->end_stop_latched = 1;
    stop_now(st);
    send_event(st, FW_EVENT_END_STOP_HIT, (int32_t)index, st->in.encoder_counts);
  }
}

/* The set-point for the next tick: the target, refused towards a blocked end stop, slewed. */
static uint8_t slew(fw_state_t *st) {
  uint8_t limited = 0;
  fw_real_t target = st->target_mps;
  uint8_t mask = st->in.interrupters;
  if ((target < 0 && (mask & (1u << FW_INTERRUPTER_LOW_END))) ||
      (target > 0 && (mask & (1u << FW_INTERRUPTER_HIGH_END)))) {
    target = 0;
    limited = 1;
  }
  fw_real_t dv = target - st->setpoint_mps, lim = st->max_dv_per_tick_mps;
  if (dv > lim) {
    st->setpoint_mps += lim;
    limited = 1;
  } else if (dv < -lim) {
    st->setpoint_mps -= lim;
    limited = 1;
  } else {
#if FW_REAL_DOUBLE
    st->setpoint_mps += dv; /* the reference model's expression (may differ from target in the last bit) */
#else
    st->setpoint_mps = target;
#endif
  }
  return limited;
}

void fw_tick(fw_state_t *st, const fw_inputs_t *in, fw_outputs_t *out) {
  st->ticks++;
  st->now_us += st->us_per_tick;
  st->us_rem_acc += st->us_rem_per_tick;
  if (st->us_rem_acc >= st->cfg.tick_rate_hz) {
    st->us_rem_acc -= st->cfg.tick_rate_hz;
    st->now_us++;
  }
  st->in = *in;
  if (in->laser_new) st->laser_seq++;
  reflexes(st);
  st->limited = slew(st);
  if (st->enabled || st->setpoint_mps != 0)
    st->brake_ticks_left = st->brake_hold_ticks;
  else if (st->brake_ticks_left > 0)
    st->brake_ticks_left--;
  out->velocity_mps = st->setpoint_mps;
  out->drive_enable = st->enabled || st->setpoint_mps != 0 || st->brake_ticks_left > 0;
  st->sample_acc += st->cfg.sample_rate_hz;
  if (st->sample_acc >= st->cfg.tick_rate_hz) {
    st->sample_acc -= st->cfg.tick_rate_hz;
    send_sample(st);
  }
}

#ifndef __AVR__
/* fw_tick() in two halves (fw_core.h); the same statements, kept apart so the AVR's fw_tick is untouched. */
void fw_tick_drive(fw_state_t *st, fw_outputs_t *out) {
  st->limited = slew(st);
  if (st->enabled || st->setpoint_mps != 0)
    st->brake_ticks_left = st->brake_hold_ticks;
  else if (st->brake_ticks_left > 0)
    st->brake_ticks_left--;
  out->velocity_mps = st->setpoint_mps;
  out->drive_enable = st->enabled || st->setpoint_mps != 0 || st->brake_ticks_left > 0;
}

void fw_tick_sense(fw_state_t *st, const fw_inputs_t *in) {
  st->ticks++;
  st->now_us += st->us_per_tick;
  st->us_rem_acc += st->us_rem_per_tick;
  if (st->us_rem_acc >= st->cfg.tick_rate_hz) {
    st->us_rem_acc -= st->cfg.tick_rate_hz;
    st->now_us++;
  }
  st->in = *in;
  if (in->laser_new) st->laser_seq++;
  reflexes(st);
  st->sample_acc += st->cfg.sample_rate_hz;
  if (st->sample_acc >= st->cfg.tick_rate_hz) {
    st->sample_acc -= st->cfg.tick_rate_hz;
    send_sample(st);
  }
}

void fw_command(fw_state_t *st, uint32_t seq, fw_real_t velocity_mps, uint8_t enable) {
  st->counters.frames_ok++; /* as if framed */
  handle_command(st, seq, velocity_mps, velocity_mps - velocity_mps == 0, enable ? 1u : 0u);
}
#endif
