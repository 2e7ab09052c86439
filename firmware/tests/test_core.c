/* Host unit tests of the portable core: the shared vectors (../test_vectors.txt), then the reflexes.
 *
 * Built and run by `make -C firmware test` (host gcc); tests/test_firmware_c.py runs that from pytest.
 * Usage: test_core <path to test_vectors.txt>. Prints one line per failure and a summary; exit 1 on any.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/fw_core.h"

static int failures, checks;

#define CHECK(cond, ...)                                   \
  do {                                                     \
    checks++;                                              \
    if (!(cond)) {                                         \
      failures++;                                          \
      printf("FAIL %s:%d: ", __FILE__, __LINE__);          \
      printf(__VA_ARGS__);                                 \
      printf("\n");                                        \
    }                                                      \
  } while (0)

/* ---- vectors ------------------------------------------------------------------------------------- */

typedef struct {
  const char *name;
  uint8_t offset;
  char kind; /* b u8, h u16, I u32, i i32, Q u64, f f32 */
} field_t;

static const field_t SAMPLE_F[] = {{"device_time_us", 2, 'Q'}, {"seq", 10, 'I'}, {"encoder_counts", 14, 'i'},
                                   {"laser_range_mm", 18, 'h'}, {"laser_status", 20, 'b'}, {"laser_seq", 21, 'b'},
                                   {"interrupters", 22, 'b'}, {"motor_force_n", 23, 'f'}, {"flags", 27, 'h'},
                                   {"command_seq", 29, 'I'}, {0, 0, 0}};
static const field_t EVENT_F[] = {{"device_time_us", 2, 'Q'}, {"code", 10, 'b'}, {"arg0", 11, 'i'},
                                  {"arg1", 15, 'i'}, {0, 0, 0}};
static const field_t HELLO_F[] = {{"device_time_us", 2, 'Q'}, {"protocol_version", 10, 'b'},
                                  {"firmware_major", 11, 'b'}, {"firmware_minor", 12, 'b'},
                                  {"firmware_patch", 13, 'b'}, {"sample_rate_hz", 14, 'h'},
                                  {"command_timeout_ms", 16, 'h'}, {"counts_per_rev", 18, 'I'}, {0, 0, 0}};
static const field_t COMMAND_F[] = {{"seq", 2, 'I'}, {"velocity_mps", 6, 'f'}, {"enable", 10, 'b'}, {0, 0, 0}};
static const field_t RESET_F[] = {{"seq", 2, 'I'}, {0, 0, 0}};

static const field_t *fields_of(uint8_t type, uint8_t *len) {
  switch (type) {
    case FW_TYPE_SAMPLE: *len = FW_LEN_SAMPLE; return SAMPLE_F;
    case FW_TYPE_EVENT: *len = FW_LEN_EVENT; return EVENT_F;
    case FW_TYPE_HELLO: *len = FW_LEN_HELLO; return HELLO_F;
    case FW_TYPE_COMMAND: *len = FW_LEN_COMMAND; return COMMAND_F;
    case FW_TYPE_RESET: *len = FW_LEN_RESET; return RESET_F;
    default: return NULL;
  }
}

static size_t parse_hex(const char *s, uint8_t *out, size_t cap) {
  size_t n = 0;
  if (strcmp(s, "-") == 0) return 0;
  while (s[0] && s[1] && n < cap) {
    unsigned v;
    sscanf(s, "%2x", &v);
    out[n++] = (uint8_t)v;
    s += 2;
  }
  return n;
}

static uint64_t get_u64(const uint8_t *p) { return (uint64_t)fw_get_u32(p) | ((uint64_t)fw_get_u32(p + 4) << 32); }

/* One field=value against the decoded packet. */
static void check_field(const char *vec, const uint8_t *pkt, const field_t *fs, const char *kv) {
  const char *eq = strchr(kv, '=');
  if (!eq) return;
  size_t klen = (size_t)(eq - kv);
  const char *val = eq + 1;
  if (klen == 4 && strncmp(kv, "type", 4) == 0) {
    CHECK(pkt[0] == (uint8_t)strtoul(val, NULL, 0), "%s: type", vec);
    return;
  }
  for (const field_t *f = fs; f->name; f++) {
    if (strlen(f->name) != klen || strncmp(f->name, kv, klen) != 0) continue;
    const uint8_t *p = pkt + f->offset;
    switch (f->kind) {
      case 'b': CHECK(p[0] == strtoul(val, NULL, 10), "%s: %s", vec, f->name); break;
      case 'h': CHECK(fw_get_u16(p) == strtoul(val, NULL, 10), "%s: %s", vec, f->name); break;
      case 'I': CHECK(fw_get_u32(p) == strtoul(val, NULL, 10), "%s: %s", vec, f->name); break;
      case 'i': CHECK((int32_t)fw_get_u32(p) == (int32_t)strtol(val, NULL, 10), "%s: %s", vec, f->name); break;
      case 'Q': CHECK(get_u64(p) == strtoull(val, NULL, 10), "%s: %s", vec, f->name); break;
      case 'f': CHECK(fw_get_f32(p) == (float)strtod(val, NULL), "%s: %s", vec, f->name); break;
    }
    return;
  }
  CHECK(0, "%s: unknown field %.*s", vec, (int)klen, kv);
}

static void run_frame(char *name, char *expect, char *hex, char *rest) {
  uint8_t frame[128], pkt[64];
  size_t n = parse_hex(hex, frame, sizeof frame);
  CHECK(n > 0 && frame[n - 1] == 0x00, "%s: a frame ends with 0x00", name);
  int len = fw_cobs_decode(frame, n - 1, pkt, sizeof pkt);
  if (strcmp(expect, "ok") == 0) {
    CHECK(len >= 4, "%s: COBS", name);
    if (len < 4) return;
    CHECK(fw_crc16(pkt, (size_t)len - 2) == fw_get_u16(pkt + len - 2), "%s: CRC", name);
    uint8_t want_len = 0;
    const field_t *fs = fields_of(pkt[0], &want_len);
    CHECK(fs && len == want_len, "%s: length %d for type 0x%02x", name, len, pkt[0]);
    if (!fs) return;
    uint8_t again[64];
    size_t m = fw_cobs_encode(pkt, (size_t)len, again);
    CHECK(m == n - 1 && memcmp(again, frame, m) == 0, "%s: re-encoding gives the same frame", name);
    for (char *kv = strtok(rest, " \n"); kv; kv = strtok(NULL, " \n")) check_field(name, pkt, fs, kv);
  }
  /* Host → device frames (and every rejected one) also go through the core's receiver. */
  if (strcmp(expect, "ok") != 0 || (pkt[0] & 0x80)) {
    static fw_state_t st;
    fw_config_t cfg;
    fw_default_config(&cfg);
    fw_init(&st, &cfg);
    for (size_t i = 0; i < n; i++) fw_rx_byte(&st, frame[i]);
    fw_counters_t c = st.counters;
    if (strcmp(expect, "ok") == 0) CHECK(c.frames_ok == 1, "%s: accepted", name);
    if (strcmp(expect, "crc") == 0) CHECK(c.crc_errors == 1 && c.frames_ok == 0, "%s: a CRC error", name);
    if (strcmp(expect, "bad") == 0) CHECK(c.bad_frames == 1 && c.frames_ok == 0, "%s: a bad frame", name);
  }
}

static void run_exchange(char *name, char *rx_hex, char *ticks_s, char *tx_hex) {
  static uint8_t rx[256], want[8192], got[8192];
  size_t nrx = parse_hex(rx_hex, rx, sizeof rx), nwant = parse_hex(tx_hex, want, sizeof want), ngot = 0;
  static fw_state_t st;
  fw_config_t cfg;
  fw_default_config(&cfg);
  fw_init(&st, &cfg);
  uint8_t b;
  while (fw_tx_pop(&st, &b)) {} /* the boot HELLO */
  for (size_t i = 0; i < nrx; i++) fw_rx_byte(&st, rx[i]);
  while (ngot < sizeof got && fw_tx_pop(&st, &got[ngot])) ngot++;
  long ticks = strtol(ticks_s, NULL, 10);
  fw_inputs_t in;
  memset(&in, 0, sizeof in);
  fw_outputs_t out;
  for (long t = 0; t < ticks; t++) {
    fw_tick(&st, &in, &out);
    while (ngot < sizeof got && fw_tx_pop(&st, &got[ngot])) ngot++;
  }
  size_t diff = 0;
  while (diff < ngot && diff < nwant && got[diff] == want[diff]) diff++;
  CHECK(ngot == nwant && diff == nwant, "%s: tx differs at byte %zu (got %zu bytes, want %zu)", name, diff, ngot,
        nwant);
}

static int run_vectors(const char *path) {
  FILE *f = fopen(path, "r");
  if (!f) {
    printf("FAIL cannot open %s\n", path);
    return 0;
  }
  static char line[16384];
  int n = 0;
  while (fgets(line, sizeof line, f)) {
    if (line[0] == '#' || line[0] == '\n') continue;
    char *kind = strtok(line, " \n");
    if (!kind) continue;
    n++;
    if (strcmp(kind, "crc") == 0) {
      char *text = strtok(NULL, " \n"), *crc = strtok(NULL, " \n");
      CHECK(fw_crc16((const uint8_t *)text, strlen(text)) == strtoul(crc, NULL, 16), "crc of %s", text);
    } else if (strcmp(kind, "frame") == 0) {
      char *name = strtok(NULL, " \n"), *expect = strtok(NULL, " \n"), *hex = strtok(NULL, " \n");
      char *rest = strtok(NULL, "\n");
      char empty[1] = "";
      run_frame(name, expect, hex, rest ? rest : empty);
    } else if (strcmp(kind, "exchange") == 0) {
      char *name = strtok(NULL, " \n"), *rx = strtok(NULL, " \n"), *ticks = strtok(NULL, " \n");
      char *tx = strtok(NULL, " \n");
      run_exchange(name, rx, ticks, tx);
    } else {
      CHECK(0, "unknown vector kind %s", kind);
    }
  }
  fclose(f);
  return n;
}

/* ---- behaviour ----------------------------------------------------------------------------------- */

typedef struct {
  fw_state_t st;
  fw_inputs_t in;
  fw_outputs_t out;
  uint32_t seq;
  int events[8]; /* count per EVENT code seen */
  uint32_t last_flags;
  int32_t last_event_args[8][2];
} rig_t;

static void drain(rig_t *r) {
  static uint8_t frame[64];
  static size_t n;
  uint8_t b;
  while (fw_tx_pop(&r->st, &b)) {
    if (b != 0) {
      if (n < sizeof frame) frame[n++] = b;
      continue;
    }
    uint8_t pkt[64];
    int len = fw_cobs_decode(frame, n, pkt, sizeof pkt);
    n = 0;
    if (len < 4) continue;
    if (pkt[0] == FW_TYPE_EVENT && pkt[10] < 8) {
      r->events[pkt[10]]++;
      r->last_event_args[pkt[10]][0] = (int32_t)fw_get_u32(pkt + 11);
      r->last_event_args[pkt[10]][1] = (int32_t)fw_get_u32(pkt + 15);
    }
    if (pkt[0] == FW_TYPE_SAMPLE) r->last_flags = fw_get_u16(pkt + 27);
  }
}

static void rig_init(rig_t *r) {
  memset(r, 0, sizeof *r);
  fw_config_t cfg;
  fw_default_config(&cfg);
  fw_init(&r->st, &cfg);
  drain(r);
}

static void send(rig_t *r, uint8_t *pkt, uint8_t len_without_crc) {
  uint8_t frame[64];
  fw_put_u16(pkt + len_without_crc, fw_crc16(pkt, len_without_crc));
  size_t n = fw_cobs_encode(pkt, (size_t)len_without_crc + 2, frame);
  for (size_t i = 0; i < n; i++) fw_rx_byte(&r->st, frame[i]);
  fw_rx_byte(&r->st, 0);
  drain(r);
}

static void command(rig_t *r, float v, uint8_t enable) {
  uint8_t pkt[FW_LEN_COMMAND] = {FW_TYPE_COMMAND, 1};
  fw_put_u32(pkt + 2, ++r->seq);
  fw_put_f32(pkt + 6, v);
  pkt[10] = enable;
  send(r, pkt, FW_LEN_COMMAND - 2);
}

static void reset(rig_t *r) {
  uint8_t pkt[FW_LEN_RESET] = {FW_TYPE_RESET, 1};
  fw_put_u32(pkt + 2, ++r->seq);
  send(r, pkt, FW_LEN_RESET - 2);
}

static void ticks(rig_t *r, int n, float heartbeat_v) {
  for (int i = 0; i < n; i++) {
    if (!isnan(heartbeat_v) && r->st.ticks % 20 == 0) command(r, heartbeat_v, 1);
    fw_tick(&r->st, &r->in, &r->out);
    drain(r);
  }
}

static void test_end_stop_latch_and_reset_with_the_stop_blocked(void) {
  rig_t r;
  rig_init(&r);
  ticks(&r, 100, -0.05f);
  CHECK(r.out.velocity_mps < -0.04f, "moving down");
  r.in.interrupters = 1u << FW_INTERRUPTER_LOW_END;
  r.in.encoder_counts = 545;
  ticks(&r, 1, NAN);
  CHECK(r.out.velocity_mps == 0.0f && r.st.end_stop_latched, "stopped at once and latched");
  CHECK(r.events[FW_EVENT_END_STOP_HIT] == 1 && r.last_event_args[FW_EVENT_END_STOP_HIT][0] == 0 &&
            r.last_event_args[FW_EVENT_END_STOP_HIT][1] == 545, "END_STOP_HIT(0, counts)");
  ticks(&r, 100, 0.02f); /* away, but latched: refused */
  CHECK(r.events[FW_EVENT_COMMAND_REJECTED] >= 5 && r.out.velocity_mps == 0.0f, "enable refused while latched");
  CHECK(r.events[FW_EVENT_TIMEOUT_STOP] == 0, "latched and disabled: the timeout is not armed");
  reset(&r);
  CHECK(!r.st.end_stop_latched && r.events[FW_EVENT_RESET_DONE] == 1, "RESET clears the latch");
  ticks(&r, 40, -0.02f); /* towards the still-blocked stop: clamped to 0, no new latch */
  CHECK(r.out.velocity_mps == 0.0f && !r.st.end_stop_latched && r.events[FW_EVENT_END_STOP_HIT] == 1,
        "towards a blocked stop after RESET: refused, not latched");
  CHECK(r.last_flags & FW_FLAG_COMMAND_CLAMPED, "and reported as clamped");
  ticks(&r, 40, 0.02f); /* away: applied */
  CHECK(r.out.velocity_mps > 0.019f, "away from the blocked stop after RESET: applied (%g)", (double)r.out.velocity_mps);
}

static void test_timeout_latches_until_reset(void) {
  rig_t r;
  rig_init(&r);
  ticks(&r, 100, 0.03f);
  ticks(&r, 300, NAN);
  CHECK(r.events[FW_EVENT_TIMEOUT_STOP] == 1 && r.st.timeout_stop && r.out.velocity_mps == 0.0f, "timed out");
  CHECK(r.last_event_args[FW_EVENT_TIMEOUT_STOP][1] == (int32_t)r.st.command_seq, "arg1 = last COMMAND seq");
  ticks(&r, 100, 0.03f);
  CHECK(r.st.timeout_stop && r.out.velocity_mps == 0.0f && (r.last_flags & FW_FLAG_TIMEOUT_STOP),
        "commands alone do not clear a timeout stop");
  command(&r, 0.0f, 0);
  CHECK(r.st.timeout_stop, "a stop command is accepted but does not clear it");
  reset(&r);
  ticks(&r, 100, 0.03f);
  CHECK(!r.st.timeout_stop && r.out.velocity_mps > 0.029f, "RESET, then commands move again");
}

static void test_rejected_commands_are_not_heartbeats(void) {
  rig_t r;
  rig_init(&r);
  command(&r, 0.01f, 1);
  for (int i = 0; i < 300; i++) {
    if (i % 20 == 0) command(&r, NAN, 1);
    fw_tick(&r.st, &r.in, &r.out);
    drain(&r);
  }
  CHECK(r.events[FW_EVENT_COMMAND_REJECTED] == 15 && r.last_event_args[FW_EVENT_COMMAND_REJECTED][0] == 1,
        "NaN rejected with reason 1");
  CHECK(r.events[FW_EVENT_TIMEOUT_STOP] == 1, "NaN commands do not keep the motor alive");
}

static void test_clamp_and_slew(void) {
  rig_t r;
  rig_init(&r);
  command(&r, 1.0f, 1);
  ticks(&r, 20, NAN);
  CHECK(r.st.target_mps == FW_MAX_SPEED_MPS && fabs(r.out.velocity_mps - 0.02) < 1e-5, "clamp and slew");
  ticks(&r, 200, NAN);
  CHECK(r.out.velocity_mps == FW_MAX_SPEED_MPS && (r.last_flags & FW_FLAG_COMMAND_CLAMPED), "speed clamp flag");
  command(&r, 0.05f, 1);
  ticks(&r, 37, NAN);
  CHECK(r.last_flags & FW_FLAG_COMMAND_CLAMPED, "ramping down: slew-limited, flagged");
  ticks(&r, 3, NAN);
  CHECK(r.out.velocity_mps == 0.05f && !(r.last_flags & FW_FLAG_COMMAND_CLAMPED), "at target: not flagged");
  command(&r, 0.05f, 0);
  ticks(&r, 49, NAN);
  CHECK(r.out.velocity_mps > 0.0f && r.out.drive_enable, "a stop command ramps down");
  ticks(&r, 2, NAN); /* 50 steps of 0.001 leave float rounding: the 51st lands on 0 */
  CHECK(r.out.velocity_mps == 0.0f && r.out.drive_enable, "at rest, braked");
  ticks(&r, FW_BRAKE_HOLD_MS, NAN);
  CHECK(!r.out.drive_enable, "then the drive is released");
}

static void test_resync_after_overflow_and_garbage(void) {
  rig_t r;
  rig_init(&r);
  for (int i = 0; i < 100; i++) fw_rx_byte(&r.st, 0x55);
  fw_rx_byte(&r.st, 0);
  CHECK(r.st.counters.overflows == 1 && r.st.counters.frames_ok == 0, "overflow counted");
  command(&r, 0.01f, 1);
  CHECK(r.st.counters.frames_ok == 1 && r.st.command_seq == r.seq, "next frame accepted");
}

static void test_tx_ring_drops_whole_frames(void) {
  rig_t r;
  rig_init(&r);
  for (int i = 0; i < 20; i++) command(&r, NAN, 1); /* 20 events, not drained */
  r.st.counters.tx_frames_dropped = 0;
  fw_config_t cfg;
  fw_default_config(&cfg);
  fw_init(&r.st, &cfg); /* HELLO pending, never drained */
  for (int i = 0; i < 20; i++) {
    uint8_t pkt[FW_LEN_COMMAND] = {FW_TYPE_COMMAND, 1};
    uint8_t frame[32];
    fw_put_f32(pkt + 6, NAN);
    pkt[10] = 1;
    fw_put_u16(pkt + 11, fw_crc16(pkt, 11));
    size_t n = fw_cobs_encode(pkt, FW_LEN_COMMAND, frame);
    for (size_t k = 0; k < n; k++) fw_rx_byte(&r.st, frame[k]);
    fw_rx_byte(&r.st, 0);
  }
  CHECK(r.st.counters.tx_frames_dropped > 0 && fw_tx_pending(&r.st) <= 255, "full ring: frames dropped");
  uint8_t b, prev = 0;
  uint16_t n = 0;
  while (fw_tx_pop(&r.st, &b)) {
    prev = b;
    n++;
  }
  CHECK(prev == 0 && n > 200, "what is queued ends on a frame boundary");
}

int main(int argc, char **argv) {
  const char *path = argc > 1 ? argv[1] : "test_vectors.txt";
  int n = run_vectors(path);
  CHECK(n >= 20, "at least 20 vectors in %s (found %d)", path, n);
  test_end_stop_latch_and_reset_with_the_stop_blocked();
  test_timeout_latches_until_reset();
  test_rejected_commands_are_not_heartbeats();
  test_clamp_and_slew();
  test_resync_after_overflow_and_garbage();
  test_tx_ring_drops_whole_frames();
  printf("test_core: %d vectors, %d checks, %d failures\n", n, checks, failures);
  return failures ? 1 : 0;
}
