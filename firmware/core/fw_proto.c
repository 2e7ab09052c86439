/* CRC, COBS and little-endian fields: the protocol's byte layer, exactly as docs/protocol.md §1–3. */
#include "fw_proto.h"

#include <string.h>

/* CRC-16/CCITT-FALSE a nibble at a time: 32 bytes of table, ~4x faster than bit by bit on the AVR. */
static const uint16_t CRC_NIBBLE[16] = {0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7,
                                        0x8108, 0x9129, 0xA14A, 0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF};

uint16_t fw_crc16(const uint8_t *data, size_t len) {
  uint16_t crc = 0xFFFFu;
  for (size_t i = 0; i < len; i++) {
    crc = (uint16_t)((crc << 4) ^ CRC_NIBBLE[(uint8_t)((crc >> 12) ^ (data[i] >> 4))]);
    crc = (uint16_t)((crc << 4) ^ CRC_NIBBLE[(uint8_t)((crc >> 12) ^ (data[i] & 0x0Fu))]);
  }
  return crc;
}

size_t fw_cobs_encode(const uint8_t *in, size_t len, uint8_t *out) {
  size_t code_at = 0, o = 1;
  uint8_t code = 1;
  for (size_t i = 0; i < len; i++) {
    if (in[i] == 0) {
      out[code_at] = code;
      code_at = o++;
      code = 1;
    } else {
      out[o++] = in[i];
      code++;
    }
  }
  out[code_at] = code;
  return o;
}

int fw_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap) {
  size_t i = 0, o = 0;
  while (i < n) {
    uint8_t code = in[i++];
    if (code == 0 || i + (size_t)(code - 1) > n) return -1;
    for (uint8_t k = 1; k < code; k++) {
      if (in[i] == 0 || o >= cap) return -1;
      out[o++] = in[i++];
    }
    if (code != 0xFF && i < n) {
      if (o >= cap) return -1;
      out[o++] = 0;
    }
  }
  return (int)o;
}

void fw_put_u16(uint8_t *p, uint16_t v) {
  p[0] = (uint8_t)v;
  p[1] = (uint8_t)(v >> 8);
}

void fw_put_u32(uint8_t *p, uint32_t v) { /* unrolled: a variable shift is a loop on the AVR */
  p[0] = (uint8_t)v;
  p[1] = (uint8_t)(v >> 8);
  p[2] = (uint8_t)(v >> 16);
  p[3] = (uint8_t)(v >> 24);
}

void fw_put_u64(uint8_t *p, uint64_t v) {
  fw_put_u32(p, (uint32_t)v);
  fw_put_u32(p + 4, (uint32_t)(v >> 32));
}

void fw_put_f32(uint8_t *p, float v) {
  uint32_t bits;
  memcpy(&bits, &v, sizeof bits);
  fw_put_u32(p, bits);
}

uint16_t fw_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

uint32_t fw_get_u32(const uint8_t *p) {
  return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

float fw_get_f32(const uint8_t *p) {
  uint32_t bits = fw_get_u32(p);
  float v;
  memcpy(&v, &bits, sizeof v);
  return v;
}
