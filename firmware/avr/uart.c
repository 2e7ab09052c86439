/* UART0 (the Mega's USB serial): RX into a small ring by interrupt, TX straight from the core's ring. */
#include <avr/interrupt.h>
#include <avr/io.h>

#include "board.h"

#define RX_RING 64u /* > 4 COMMAND frames: the main loop drains it every pass */

static volatile uint8_t rx_buf[RX_RING];
static volatile uint8_t rx_head, rx_tail;
static fw_state_t *core;

void uart_init(fw_state_t *st) {
  core = st;
  UCSR0A = _BV(U2X0);
  UBRR0 = (uint16_t)(F_CPU / (8UL * FW_BAUD) - 1UL); /* 1 Mbaud: UBRR 1, exact at 16 MHz */
  UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
  UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
}

ISR(USART0_RX_vect) {
  uint8_t b = UDR0;
  uint8_t next = (uint8_t)((rx_head + 1u) % RX_RING);
  if (next != rx_tail) { /* full: the byte is lost; the core's CRC catches the torn frame */
    rx_buf[rx_head] = b;
    rx_head = next;
  }
}

int16_t uart_getc(void) {
  if (rx_tail == rx_head) return -1;
  uint8_t b = rx_buf[rx_tail];
  rx_tail = (uint8_t)((rx_tail + 1u) % RX_RING);
  return b;
}

ISR(USART0_UDRE_vect) { /* fw_tx_pop inlined: a call would make the ISR save every call-clobbered register */
  uint8_t tail = core->tx_tail;
  if (tail != core->tx_head) {
    UDR0 = core->tx[tail];
    core->tx_tail = (uint8_t)(tail + 1u);
  } else {
    UCSR0B &= (uint8_t)~_BV(UDRIE0);
  }
}

void uart_kick(void) {
  if (fw_tx_pending(core)) UCSR0B |= _BV(UDRIE0);
}
