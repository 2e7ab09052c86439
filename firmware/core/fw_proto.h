/* The serial protocol's bytes (docs/protocol.md): CRC-16/CCITT-FALSE, COBS, packet types and layouts. */
#ifndef MAGREHAB_FW_PROTO_H
#define MAGREHAB_FW_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define FW_PROTOCOL_VERSION 1u

#define FW_TYPE_SAMPLE 0x01u
#define FW_TYPE_EVENT 0x02u
#define FW_TYPE_HELLO 0x03u
#define FW_TYPE_COMMAND 0x81u
#define FW_TYPE_RESET 0x82u

#define FW_LEN_SAMPLE 35u
#define FW_LEN_EVENT 21u
#define FW_LEN_HELLO 24u
#define FW_LEN_COMMAND 13u
#define FW_LEN_RESET 8u
#define FW_PACKET_MAX 35u

#define FW_FLAG_MOTOR_ENABLED 0x0001u
#define FW_FLAG_END_STOP_LATCHED 0x0002u
#define FW_FLAG_TIMEOUT_STOP 0x0004u
#define FW_FLAG_COMMAND_CLAMPED 0x0008u
#define FW_FLAG_SIMULATED 0x0010u

#define FW_EVENT_END_STOP_HIT 2u
#define FW_EVENT_TIMEOUT_STOP 3u
#define FW_EVENT_RESET_DONE 4u
#define FW_EVENT_COMMAND_REJECTED 5u

#define FW_REJECT_VELOCITY_NOT_FINITE 1
#define FW_REJECT_STOP_LATCHED 2

#define FW_INTERRUPTER_LOW_END 0u
#define FW_INTERRUPTER_HIGH_END 4u
#define FW_INTERRUPTER_MASK 0x1Fu

uint16_t fw_crc16(const uint8_t *data, size_t len);

/* COBS-encode len (< 254) bytes into out (len + 1 bytes); returns the encoded length, no delimiter. */
size_t fw_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);

/* COBS-decode n bytes (no delimiter) into out (capacity cap); returns the decoded length, or -1 if not
 * valid COBS (a code byte pointing past the end, a 0x00 inside, or more than cap bytes). */
int fw_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* Little-endian field access, independent of the CPU's byte order and alignment. */
void fw_put_u16(uint8_t *p, uint16_t v);
void fw_put_u32(uint8_t *p, uint32_t v);
void fw_put_u64(uint8_t *p, uint64_t v);
void fw_put_f32(uint8_t *p, float v);
uint16_t fw_get_u16(const uint8_t *p);
uint32_t fw_get_u32(const uint8_t *p);
float fw_get_f32(const uint8_t *p);

#endif
