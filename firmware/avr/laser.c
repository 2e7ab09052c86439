/* VL53L0X over TWI (SDA D20, SCL D21, 400 kHz): a minimal driver in continuous back-to-back mode.
 *
 * Limits (docs/firmware.md): it performs only the steps needed to range (I2C mode, the stop variable,
 * interrupt on new sample, continuous start). It does not load ST's tuning settings, SPAD map or reference
 * calibration, so range accuracy and maximum range are below the datasheet's; port ST's API (or Pololu's
 * library) for calibrated ranges. A sensor that does not answer at boot reports status 5 (hardware fail)
 * forever. The TWI engine is interrupt-driven, so polling costs a tick only a few dozen cycles.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/twi.h>

#include "board.h"

#define VL_ADDR 0x29u
#define REG_SYSRANGE_START 0x00u
#define REG_INTERRUPT_CONFIG_GPIO 0x0Au
#define REG_INTERRUPT_CLEAR 0x0Bu
#define REG_RESULT_INTERRUPT_STATUS 0x13u
#define REG_RESULT_RANGE_STATUS 0x14u
#define REG_I2C_MODE 0x88u
#define REG_MODEL_ID 0xC0u
#define MODEL_ID 0xEEu
#define POLL_EVERY_TICKS 5u /* 200 Hz status polls for a ~33 Hz sensor */
#define STATUS_HW_FAIL 5u
#define TWI_TIMEOUT_LOOPS 60000u

/* One transaction: write wlen bytes (register first), then, if rlen, repeated start and read rlen. */
static volatile uint8_t tw_buf[12], tw_wlen, tw_rlen, tw_idx, tw_busy, tw_err, tw_reading;

ISR(TWI_vect) {
  switch (TW_STATUS) {
    case TW_START:
    case TW_REP_START:
      TWDR = (uint8_t)((VL_ADDR << 1) | (tw_reading ? 1u : 0u));
      TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWIE);
      return;
    case TW_MT_SLA_ACK:
    case TW_MT_DATA_ACK:
      if (tw_idx < tw_wlen) {
        TWDR = tw_buf[tw_idx++];
        TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWIE);
      } else if (tw_rlen) {
        tw_reading = 1;
        tw_idx = 0;
        TWCR = _BV(TWINT) | _BV(TWSTA) | _BV(TWEN) | _BV(TWIE);
      } else {
        TWCR = _BV(TWINT) | _BV(TWSTO) | _BV(TWEN);
        tw_busy = 0;
      }
      return;
    case TW_MR_SLA_ACK:
      TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWIE) | (tw_rlen > 1 ? _BV(TWEA) : 0);
      return;
    case TW_MR_DATA_ACK:
      tw_buf[tw_idx++] = TWDR;
      TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWIE) | (tw_idx + 1u < tw_rlen ? _BV(TWEA) : 0);
      return;
    case TW_MR_DATA_NACK:
      tw_buf[tw_idx++] = TWDR;
      TWCR = _BV(TWINT) | _BV(TWSTO) | _BV(TWEN);
      tw_busy = 0;
      return;
    default: /* NACK of the address or data, arbitration lost, bus error */
      tw_err = 1;
      TWCR = _BV(TWINT) | _BV(TWSTO) | _BV(TWEN);
      tw_busy = 0;
      return;
  }
}

static void tw_start(const uint8_t *w, uint8_t wlen, uint8_t rlen) {
  for (uint8_t i = 0; i < wlen; i++) tw_buf[i] = w[i];
  tw_wlen = wlen;
  tw_rlen = rlen;
  tw_idx = 0;
  tw_err = 0;
  tw_reading = 0;
  tw_busy = 1;
  TWCR = _BV(TWINT) | _BV(TWSTA) | _BV(TWEN) | _BV(TWIE);
}

/* Boot-time helpers: wait (bounded) for the transaction. */
static uint8_t tw_wait(void) {
  for (uint16_t i = 0; tw_busy && i < TWI_TIMEOUT_LOOPS; i++) {}
  if (tw_busy) {
    TWCR = _BV(TWINT) | _BV(TWSTO) | _BV(TWEN);
    tw_busy = 0;
    tw_err = 1;
  }
  return !tw_err;
}

static uint8_t wr(uint8_t reg, uint8_t v) {
  uint8_t b[2] = {reg, v};
  tw_start(b, 2, 0);
  return tw_wait();
}

static uint8_t rd(uint8_t reg, uint8_t *v) {
  tw_start(&reg, 1, 1);
  if (!tw_wait()) return 0;
  *v = tw_buf[0];
  return 1;
}

static uint8_t present;
static uint16_t range_mm = 8190u;
static uint8_t status = 2u;
static uint8_t phase, poll_ticks;

void laser_init(void) {
  TWSR = 0;
  TWBR = (uint8_t)((F_CPU / 400000UL - 16UL) / 2UL); /* 400 kHz */
  uint8_t id = 0, stop_variable = 0;
  present = rd(REG_MODEL_ID, &id) && id == MODEL_ID;
  present = present && wr(REG_I2C_MODE, 0x00);
  present = present && wr(0x80, 0x01) && wr(0xFF, 0x01) && wr(0x00, 0x00) && rd(0x91, &stop_variable) &&
            wr(0x00, 0x01) && wr(0xFF, 0x00) && wr(0x80, 0x00);
  present = present && wr(REG_INTERRUPT_CONFIG_GPIO, 0x04) && wr(REG_INTERRUPT_CLEAR, 0x01);
  present = present && wr(0x80, 0x01) && wr(0xFF, 0x01) && wr(0x00, 0x00) && wr(0x91, stop_variable) &&
            wr(0x00, 0x01) && wr(0xFF, 0x00) && wr(0x80, 0x00) && wr(REG_SYSRANGE_START, 0x02);
  if (!present) status = STATUS_HW_FAIL;
}

/* The device's range status (RESULT_RANGE_STATUS bits 6:3) as the API's RangeStatus (docs/protocol.md §5.3). */
static uint8_t range_status(uint8_t device_status) {
  switch (device_status) {
    case 11: return 0;         /* range valid */
    case 4: return 2;          /* signal fail */
    case 8: case 10: return 3; /* min range fail */
    case 6: case 9: return 4;  /* phase fail */
    default: return STATUS_HW_FAIL;
  }
}

void laser_poll(fw_inputs_t *in) {
  in->laser_new = 0;
  if (present && !tw_busy) {
    if (tw_err) phase = 0; /* a failed transaction: start the poll over */
    switch (phase) {
      case 0:
        if (++poll_ticks >= POLL_EVERY_TICKS) {
          uint8_t reg = REG_RESULT_INTERRUPT_STATUS;
          poll_ticks = 0;
          tw_start(&reg, 1, 1);
          phase = 1;
        }
        break;
      case 1:
        if (tw_buf[0] & 0x07u) {
          uint8_t reg = REG_RESULT_RANGE_STATUS;
          tw_start(&reg, 1, 12);
          phase = 2;
        } else {
          phase = 0;
        }
        break;
      case 2: {
        status = range_status((uint8_t)((tw_buf[0] >> 3) & 0x0Fu));
        range_mm = (uint16_t)((uint16_t)tw_buf[10] << 8 | tw_buf[11]);
        if (status != 0) range_mm = 8190u;
        in->laser_new = 1;
        uint8_t clear[2] = {REG_INTERRUPT_CLEAR, 0x01};
        tw_start(clear, 2, 0);
        phase = 0;
        break;
      }
    }
  }
  in->laser_range_mm = range_mm;
  in->laser_status = status;
}
