/* Encoder, photo-interrupters, motor force, the ClearPath drive and the 1 kHz tick (pins in config.h). */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "board.h"

/* ---- encoder: A = D2 (PE4/INT4), B = D3 (PE5/INT5), any edge of either: quadrature x4 ------------- */

static volatile int32_t counts = FW_ENCODER_BOOT_COUNTS;
static volatile uint8_t ab_prev;
/* [prev AB << 2 | AB] → step; 0 for no change and for an impossible double step (a missed edge) */
static const int8_t QUAD[16] = {0, 1, -1, 0, -1, 0, 0, 1, 1, 0, 0, -1, 0, -1, 1, 0};

static uint8_t ab_now(void) { return (uint8_t)((PINE >> PE4) & 0x03u); } /* bit1 = B (PE5), bit0 = A (PE4) */

static void encoder_edge(void) {
  uint8_t ab = ab_now();
  counts += QUAD[(uint8_t)(ab_prev << 2) | ab];
  ab_prev = ab;
}

ISR(INT4_vect) { encoder_edge(); }
ISR(INT5_vect) { encoder_edge(); }

void encoder_init(void) {
  DDRE &= (uint8_t)~(_BV(PE4) | _BV(PE5));
  PORTE |= _BV(PE4) | _BV(PE5);
  ab_prev = ab_now();
  EICRB = (EICRB & 0xF0u) | _BV(ISC40) | _BV(ISC50); /* any logical change */
  EIFR = _BV(INTF4) | _BV(INTF5);
  EIMSK |= _BV(INT4) | _BV(INT5);
}

int32_t encoder_read(void) {
  int32_t c;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { c = counts; }
  return c;
}

/* ---- photo-interrupters: A8..A12 (PK0..PK4, PCINT16..20) ------------------------------------------ */

static volatile uint8_t seen_blocked;

static uint8_t blocked_now(void) {
  uint8_t pins = PINK & FW_INTERRUPTER_MASK;
  return FW_INTERRUPTER_ACTIVE_LOW ? (uint8_t)(~pins & FW_INTERRUPTER_MASK) : pins;
}

ISR(PCINT2_vect) { seen_blocked |= blocked_now(); } /* a flag shorter than a tick is still seen */

void interrupters_init(void) {
  DDRK &= (uint8_t)~FW_INTERRUPTER_MASK;
  PORTK |= FW_INTERRUPTER_MASK; /* pull-ups for open-collector sensors */
  PCMSK2 = FW_INTERRUPTER_MASK;
  PCICR |= _BV(PCIE2);
}

uint8_t interrupters_read(void) {
  uint8_t m;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    m = (uint8_t)(seen_blocked | blocked_now());
    seen_blocked = 0;
  }
  return m;
}

/* ---- motor force: A0 (ADC0), one conversion per tick (104 µs at 125 kHz ADC clock) ---------------- */

void force_init(void) {
  ADMUX = _BV(REFS0);                                         /* AVcc reference, ADC0 */
  ADCSRA = _BV(ADEN) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0) | _BV(ADSC); /* /128 */
}

float force_read(void) {
  static float last_n;
  if (!(ADCSRA & _BV(ADSC))) {
    last_n = (float)((int16_t)ADC - FW_FORCE_ADC_OFFSET) * FW_FORCE_N_PER_ADC;
    ADCSRA |= _BV(ADSC);
  }
  return last_n;
}

/* ---- ClearPath: step D6 (PH3/OC4A), direction D7 (PH4), enable D8 (PH5) ---------------------------- */

void motor_init(void) {
  PORTH &= (uint8_t)~(_BV(PH3) | _BV(PH4) | _BV(PH5));
  DDRH |= _BV(PH3) | _BV(PH4) | _BV(PH5);
#if FW_MOTOR_MODE == FW_MOTOR_PWM_VELOCITY
  ICR4 = (uint16_t)(F_CPU / 8UL / 2000UL - 1UL); /* 2 kHz fast PWM, mode 14 (TOP = ICR4) */
  OCR4A = ICR4 / 2u;
  TCCR4A = _BV(COM4A1) | _BV(WGM41);
  TCCR4B = _BV(WGM43) | _BV(WGM42) | _BV(CS41);
#endif
}

#if FW_MOTOR_MODE == FW_MOTOR_STEP_DIR
/* Step frequency by Timer4 CTC toggling OC4A: f = F_CPU / (2 N (OCR4A + 1)), with the smallest prescaler N
 * that fits 16 bits (one float division per tick). Below 0.5 steps/s the motor stands still. */
static const uint8_t PRESCALE_SHIFT[] = {0, 3, 6, 8, 10};
static const uint8_t PRESCALE_BITS[] = {1, 2, 3, 4, 5};

void motor_set(float velocity_mps, uint8_t enable) {
  if (enable) PORTH |= _BV(PH5); else PORTH &= (uint8_t)~_BV(PH5);
  float v = velocity_mps < 0.0f ? -velocity_mps : velocity_mps;
  float steps_per_s = v * ((float)FW_STEPS_PER_REV / FW_TRAVEL_PER_REV_M);
  if (!enable || steps_per_s < 0.5f) {
    TCCR4A = 0; /* OC4A disconnected: no more steps */
    TCCR4B = 0;
    return;
  }
  if (velocity_mps < 0.0f) PORTH &= (uint8_t)~_BV(PH4); else PORTH |= _BV(PH4);
  uint32_t half_period_clk = (uint32_t)((float)(F_CPU / 2UL) / steps_per_s); /* timer clocks at N = 1 */
  for (uint8_t i = 0; i < 5; i++) {
    uint32_t top = half_period_clk >> PRESCALE_SHIFT[i];
    if (top <= 65536UL) {
      uint16_t ocr = top < 2UL ? 1u : (uint16_t)(top - 1UL);
      OCR4A = ocr;
      if (TCNT4 > ocr) TCNT4 = 0; /* else the counter would run to 0xFFFF first */
      TCCR4A = _BV(COM4A0);      /* toggle OC4A on compare */
      TCCR4B = _BV(WGM42) | PRESCALE_BITS[i];
      return;
    }
  }
  TCCR4A = 0;
  TCCR4B = 0;
}
#else
void motor_set(float velocity_mps, uint8_t enable) {
  if (enable) PORTH |= _BV(PH5); else PORTH &= (uint8_t)~_BV(PH5);
  float duty = 0.5f + 0.5f * velocity_mps / FW_PWM_FULL_SCALE_MPS;
  if (!enable) duty = 0.5f;
  duty = duty < 0.0f ? 0.0f : (duty > 1.0f ? 1.0f : duty);
  OCR4A = (uint16_t)(duty * (float)ICR4);
}
#endif

/* ---- the tick: Timer1 CTC, /8 --------------------------------------------------------------------- */

static volatile uint8_t ticks_due;

ISR(TIMER1_COMPA_vect) {
  if (ticks_due < 255u) ticks_due++;
}

void tick_init(void) {
  OCR1A = (uint16_t)(F_CPU / 8UL / FW_TICK_RATE_HZ - 1UL);
  TCCR1A = 0;
  TCCR1B = _BV(WGM12) | _BV(CS11);
  TIMSK1 = _BV(OCIE1A);
}

uint8_t tick_take(void) {
  uint8_t due;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    due = ticks_due;
    if (due) ticks_due--;
  }
  return due != 0;
}
