/* The simulated platform's world, stepped in C beside the core (host build only; never on the board).
 *
 * The same computation as drivers/sim/firmware.py's tick_frames() with plant.py, patient.py and sensors.py,
 * written out operation for operation in the same order, so the same bits: the hand's force, the core's
 * drive half, the servo and RK4 step of the stick-slip plant (estimation/dynamics.py StickSlipDynamics), the
 * rail and Karnopp limits, the sensors' readings and the core's sense half. sw_run() repeats that tick until
 * the core has bytes to send (one Python call per SAMPLE instead of two C calls and the physics per tick).
 * Python owns the parameters, the random numbers (numpy blocks handed in) and the spasm and laser-block
 * lists; tests/unit/test_sim_world.py holds this file to the Python reference, bit for bit.
 *
 * Build with the libm functions Python's math module calls (no pow(x, 2) -> x*x, no contraction into FMA):
 * firmware_core.py passes -fno-builtin-pow -ffp-contract=off.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#include "../core/fw_core.h"

#define SW_COMPONENTS_MAX 8
#define SW_INTERRUPTERS 5
#define SW_LASER_SEQ_MODULO 256
#define SW_PI 3.14159265358979323846 /* math.pi */

enum { SW_RAN_OUT = 0, SW_TX_WAITING = 1, SW_NEED_NOISE = 2 };

typedef struct {
  double at_s, force_n, duration_s;
} sw_spasm_t;

typedef struct {
  double from_s, until_s;
} sw_block_t;

/* Every field 8 bytes wide: no padding for the ctypes mirror (drivers/sim/world_core.py) to get wrong. */
typedef struct {
  /* ---- parameters ---- */
  double rate_hz, dt_s;
  double kp, ki, force_limit_n, rail_length_m, stick_band_mps;
  double gain, a, d, dp, fp, tail;                  /* the coupling force, eqs. 1-2 and the continuation */
  double fk, dfs, vs, kv, fs, visc1, m1, m2;        /* friction (eq. 3), masses */
  double vol_w[SW_COMPONENTS_MAX], vol_ph[SW_COMPONENTS_MAX], vol_a[SW_COMPONENTS_MAX];
  int64_t n_components;
  double arm_damping, spasm_stiffness, spasm_damping, spasm_settle_s, spasm_relax_s;
  double m_per_count, laser_period_s, laser_position_m, laser_noise_mm, outlier_p, outlier_spread_mm,
      max_range_mm, force_period_s, force_fraction, force_floor_n, half_width_m;
  int64_t laser_invalid_range_mm, laser_valid, laser_phase_fail, laser_signal_fail;  /* VL53L0X codes */
  double interrupter_m[SW_INTERRUPTERS];
  int64_t prune_period_ticks;
  /* ---- state, read back into the Python objects after every sw_run(), in this order (one struct.unpack) ---- */
  double x1, v1, x2, v2, integral, motor_force_n, time_s, hand_force_n, force_reading_n;
  double next_laser_s, next_force_s, posture_m, tense_until_s;
  int64_t ticks;
  uint64_t now_us;
  int64_t stop;              /* why sw_run() returned: SW_RAN_OUT, SW_TX_WAITING, SW_NEED_NOISE */
  int64_t tx_len;            /* bytes taken from the core's TX ring into tx (SW_TX_WAITING) */
  int64_t truth_laser_blocked; /* the laser blocked at the core's device time then (firmware.py Truth) */
  int64_t has_posture, laser_range_mm, laser_status, laser_count;
  /* ---- the rest ---- */
  int64_t pending_laser, pending_force; /* SW_NEED_NOISE: the draws of the tick not yet run */
  /* ---- buffers owned by Python ---- */
  uint8_t *tx;
  int64_t tx_cap;
  const double *normal, *uniform;
  int64_t normal_n, normal_i, uniform_n, uniform_i;
  sw_spasm_t *spasms;
  sw_block_t *blocks;
  int64_t n_spasms, n_blocks;
} sw_world_t;

size_t sw_sizeof(void) { return sizeof(sw_world_t); }

/* coupling_force_fn */
static double coupling_force(const sw_world_t *w, double offset) {
  double ad = fabs(offset);
  if (ad <= w->dp) return w->gain * (1.0 - 1.5 * offset * offset * w->a) * atan(offset / w->d);
  double u = (ad - w->dp) / w->tail;
  double f = w->fp / pow(1.0 + u * u, 2.0);
  return offset > 0 ? f : -f;
}

/* StickSlipDynamics.step's top_accel */
static double top_accel(const sw_world_t *w, double applied, double v2) {
  double fr;
  if (-w->stick_band_mps < v2 && v2 < w->stick_band_mps) {
    if (-w->fs <= applied && applied <= w->fs) return 0.0;
    fr = applied > 0 ? w->fs : -w->fs;
  } else if (v2 == 0.0) {
    fr = 0.0;
  } else {
    double r = fabs(v2) / w->vs;
    double c = w->fk + w->dfs * exp(-r * r);
    fr = (v2 > 0 ? c : -c) + w->kv * v2;
  }
  return (applied - fr) / w->m2;
}

/* SimulatedPlant._servo */
static double servo(sw_world_t *w, double setpoint_mps) {
  double err = setpoint_mps - w->v1;
  double integral = w->integral + err * w->dt_s;
  double force = w->kp * err + w->ki * integral;
  if (-w->force_limit_n < force && force < w->force_limit_n) {
    w->integral = integral;
    return force;
  }
  return force > 0 ? w->force_limit_n : -w->force_limit_n;
}

/* SimulatedPlant.step: servo, RK4 (StickSlipDynamics.step), the rail's limits, Karnopp. */
static void plant_step(sw_world_t *w, double setpoint_mps, double hand) {
  double motor = w->motor_force_n = servo(w, setpoint_mps);
  double x1 = w->x1, v1 = w->v1, x2 = w->x2, v2 = w->v2, h = w->dt_s;
  double visc1 = w->visc1, m1 = w->m1;
  double fc = coupling_force(w, x1 - x2);
  double a1 = (motor - fc - visc1 * v1) / m1;
  double a2 = top_accel(w, fc + hand, v2);
  double hh = 0.5 * h;
  double v1b = v1 + hh * a1, v2b = v2 + hh * a2;
  fc = coupling_force(w, (x1 + hh * v1) - (x2 + hh * v2));
  double b1 = (motor - fc - visc1 * v1b) / m1;
  double b2 = top_accel(w, fc + hand, v2b);
  double v1c = v1 + hh * b1, v2c = v2 + hh * b2;
  fc = coupling_force(w, (x1 + hh * v1b) - (x2 + hh * v2b));
  double c1 = (motor - fc - visc1 * v1c) / m1;
  double c2 = top_accel(w, fc + hand, v2c);
  double v1d = v1 + h * c1, v2d = v2 + h * c2;
  fc = coupling_force(w, (x1 + h * v1c) - (x2 + h * v2c));
  double d1 = (motor - fc - visc1 * v1d) / m1;
  double d2 = top_accel(w, fc + hand, v2d);
  double wt = h / 6.0;
  double nx1 = x1 + wt * (v1 + 2 * v1b + 2 * v1c + v1d);
  double nv1 = v1 + wt * (a1 + 2 * b1 + 2 * c1 + d1);
  double nx2 = x2 + wt * (v2 + 2 * v2b + 2 * v2c + v2d);
  double nv2 = v2 + wt * (a2 + 2 * b2 + 2 * c2 + d2);
  double rail = w->rail_length_m;
  if (nx1 < 0.0 || nx1 > rail) {
    nx1 = fmin(fmax(nx1, 0.0), rail);
    nv1 = 0.0;
  }
  if (nx2 < 0.0 || nx2 > rail) {
    nx2 = fmin(fmax(nx2, 0.0), rail);
    nv2 = 0.0;
  }
  double band = w->stick_band_mps;
  if (-band < nv2 && nv2 < band) {
    double applied = coupling_force(w, nx1 - nx2) + hand;
    if (-w->fs <= applied && applied <= w->fs) nv2 = 0.0;
  }
  w->x1 = nx1, w->v1 = nv1, w->x2 = nx2, w->v2 = nv2;
  w->time_s += h;
}

/* PatientModel.hand_force_n */
static double hand_force(sw_world_t *w, double t_s, double x2, double v2) {
  double total = 0.0;
  for (int64_t i = 0; i < w->n_components; i++) total += w->vol_a[i] * sin(w->vol_w[i] * t_s + w->vol_ph[i]);
  double force = total - w->arm_damping * v2;
  for (int64_t i = 0; i < w->n_spasms; i++) {
    const sw_spasm_t *s = &w->spasms[i];
    if (s->at_s > t_s) break;
    if (t_s < s->at_s + s->duration_s) {
      if (!w->has_posture || t_s >= w->tense_until_s) {
        w->posture_m = x2;
        w->has_posture = 1;
      }
      double until = s->at_s + s->duration_s + w->spasm_settle_s;
      if (until > w->tense_until_s) w->tense_until_s = until;  /* max(tense_until, until) */
      force += s->force_n * sin(SW_PI * (t_s - s->at_s) / s->duration_s);
    }
  }
  if (w->has_posture) {
    double relaxed_s = t_s - w->tense_until_s;
    if (relaxed_s < w->spasm_relax_s) {
      double tension = relaxed_s <= 0 ? 1.0 : 0.5 * (1.0 + cos(SW_PI * relaxed_s / w->spasm_relax_s));
      force -= tension * (w->spasm_stiffness * (x2 - w->posture_m) + w->spasm_damping * v2);
    } else {
      w->has_posture = 0;
    }
  }
  return force;
}

static int laser_blocked(const sw_world_t *w, double t_s) {
  for (int64_t i = 0; i < w->n_blocks; i++)
    if (w->blocks[i].from_s <= t_s && t_s < w->blocks[i].until_s) return 1;
  return 0;
}

/* Forget finished spasms and laser blocks (firmware.py PRUNE_PERIOD_TICKS): the order is kept. */
static void prune(sw_world_t *w, double now_s) {
  int64_t k = 0;
  for (int64_t i = 0; i < w->n_spasms; i++)
    if (w->spasms[i].at_s + w->spasms[i].duration_s > now_s) w->spasms[k++] = w->spasms[i];
  w->n_spasms = k;
  k = 0;
  for (int64_t i = 0; i < w->n_blocks; i++)
    if (w->blocks[i].until_s > now_s) w->blocks[k++] = w->blocks[i];
  w->n_blocks = k;
}

/* SensorSuite.laser_reading */
static void laser_reading(sw_world_t *w, double x2, int blocked) {
  w->laser_count = (w->laser_count + 1) % SW_LASER_SEQ_MODULO;
  double gauss = w->normal[w->normal_i++];
  double coin = w->uniform[w->uniform_i++];
  double spread = w->uniform[w->uniform_i++];
  if (blocked) {
    w->laser_range_mm = w->laser_invalid_range_mm, w->laser_status = w->laser_signal_fail;
    return;
  }
  double range_mm = (x2 - w->laser_position_m) * 1000.0 + w->laser_noise_mm * gauss;
  if (coin < w->outlier_p) range_mm += w->outlier_spread_mm * (2.0 * spread - 1.0);
  if (range_mm < 0.0 || range_mm > w->max_range_mm) {
    w->laser_range_mm = w->laser_invalid_range_mm, w->laser_status = w->laser_phase_fail;
  } else {
    w->laser_range_mm = (int64_t)nearbyint(range_mm), w->laser_status = w->laser_valid;  /* round half even */
  }
}

static uint8_t interrupters(const sw_world_t *w, double x1) {
  uint8_t mask = 0;
  for (int i = 0; i < SW_INTERRUPTERS; i++)
    if (fabs(x1 - w->interrupter_m[i]) < w->half_width_m) mask |= (uint8_t)(1u << i);
  return mask;
}

/* Up to max_ticks ticks; stops after the first tick that leaves bytes in the core's TX ring (stop =
 * SW_TX_WAITING; the bytes moved into tx), or before a tick whose draws the noise blocks cannot cover (SW_NEED_NOISE: nothing of that
 * tick done; pending_* say what it will draw). Returns the ticks run. */
int64_t sw_run(sw_world_t *w, fw_state_t *st, int64_t max_ticks) {
  int64_t ran = 0;
  w->stop = SW_RAN_OUT, w->tx_len = 0;
  while (ran < max_ticks) {
    int64_t ticks = w->ticks + 1;
    double now_s = (double)ticks / w->rate_hz;
    int laser_new = now_s >= w->next_laser_s;
    int force_new = now_s >= w->next_force_s;
    if (w->normal_n - w->normal_i < laser_new + force_new || w->uniform_n - w->uniform_i < 2 * laser_new) {
      w->stop = SW_NEED_NOISE, w->pending_laser = laser_new, w->pending_force = force_new;
      return ran;
    }
    double hand = w->hand_force_n = hand_force(w, (double)w->ticks / w->rate_hz, w->x2, w->v2);
    fw_outputs_t out;
    fw_tick_drive(st, &out);
    plant_step(w, (double)out.velocity_mps, hand);
    w->ticks = ticks;
    ran++;
    if (ticks % w->prune_period_ticks == 0) prune(w, now_s);
    if (laser_new) {
      laser_reading(w, w->x2, laser_blocked(w, now_s));
      w->next_laser_s += w->laser_period_s;
    }
    if (force_new) {
      double f = w->motor_force_n;
      w->force_reading_n = f + (w->force_fraction * fabs(f) + w->force_floor_n) * w->normal[w->normal_i++];
      w->next_force_s += w->force_period_s;
    }
    fw_inputs_t in = {0};
    in.encoder_counts = (int32_t)floor(w->x1 / w->m_per_count);
    in.interrupters = interrupters(w, w->x1);
    in.laser_range_mm = (uint16_t)w->laser_range_mm;
    in.laser_status = (uint8_t)w->laser_status;
    in.laser_new = (uint8_t)laser_new;
    in.motor_force_n = (float)w->force_reading_n;
    fw_tick_sense(st, &in);
    w->now_us = st->now_us;
    if (fw_tx_pending(st)) {
      int64_t n = 0;
      while (n < w->tx_cap && fw_tx_pop(st, &w->tx[n])) n++;
      w->tx_len = n;
      w->truth_laser_blocked = laser_blocked(w, (double)w->now_us / 1e6);
      w->stop = SW_TX_WAITING;
      return ran;
    }
  }
  return ran;
}
