/* The ATmega2560 board layer (Arduino Mega 2560, plain avr-libc): one init and one read per peripheral. */
#ifndef MAGREHAB_BOARD_H
#define MAGREHAB_BOARD_H

#include <stdint.h>

#include "../core/fw_core.h"

void uart_init(fw_state_t *st); /* UART0 at FW_BAUD; TX drains the core's ring from its ISR */
int16_t uart_getc(void);        /* next received byte, or -1 */
void uart_kick(void);           /* start sending if the core queued bytes */

void encoder_init(void);
int32_t encoder_read(void);

void interrupters_init(void);
uint8_t interrupters_read(void); /* blocked now, or at any time since the last read (pin-change latched) */

void force_init(void);
float force_read(void); /* N, from the drive's analog torque output; starts the next conversion */

void motor_init(void);
void motor_set(float velocity_mps, uint8_t enable);

void laser_init(void);                 /* blocking, at boot only */
void laser_poll(fw_inputs_t *in);      /* non-blocking: fills laser_* (laser_new = 1 on a new reading) */

void tick_init(void);                  /* Timer1 CTC at FW_TICK_RATE_HZ */
uint8_t tick_take(void);               /* 1 if a tick is due (and consumes it) */

#endif
