/* magrehab firmware for the Arduino Mega 2560: the portable core (../core) on the board layer (this folder).
 *
 * The main loop feeds received bytes to the core and runs one fw_tick() per 1 kHz timer tick with the
 * sensors read at that tick; the UART's ISR sends whatever the core queued. D13 (PB7) is high during a
 * tick, so a scope (or the simavr harness, firmware/sim) can measure its duration.
 */
#include <avr/io.h>
#include <avr/interrupt.h>

#include "board.h"

static fw_state_t st;

int main(void) {
  DDRB |= _BV(PB7);
  fw_config_t cfg;
  fw_default_config(&cfg);
  fw_init(&st, &cfg); /* queues HELLO */
  uart_init(&st);
  encoder_init();
  interrupters_init();
  force_init();
  motor_init();
  sei();
  laser_init(); /* needs interrupts (TWI) */
  tick_init();
  uart_kick();
  fw_inputs_t in = {0};
  fw_outputs_t out;
  for (;;) {
    int16_t c;
    while ((c = uart_getc()) >= 0) fw_rx_byte(&st, (uint8_t)c);
    if (tick_take()) {
      PORTB |= _BV(PB7);
      in.encoder_counts = encoder_read();
      in.interrupters = interrupters_read();
      in.motor_force_n = force_read();
      laser_poll(&in);
      fw_tick(&st, &in, &out);
      motor_set(out.velocity_mps, out.drive_enable);
      PORTB &= (uint8_t)~_BV(PB7);
    }
    uart_kick();
  }
}
