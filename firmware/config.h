/* magrehab firmware configuration: every constant the firmware is built with, in one place.
 *
 * Each value can be overridden on the compiler's command line (-DNAME=value), which is how the host
 * build of the simulator and the tests try other values. Units are in the names. The defaults match
 * config/platform.toml ([firmware], [motor], [drive], [encoder]); the host simulator passes the platform
 * file's values at fw_init(), and the compiled limits below are ceilings it can only tighten.
 */
#ifndef MAGREHAB_FW_CONFIG_H
#define MAGREHAB_FW_CONFIG_H

/* ---- identity ------------------------------------------------------------------------------------ */
#define FW_VERSION_MAJOR 0
#define FW_VERSION_MINOR 2
#define FW_VERSION_PATCH 0

/* ---- arithmetic -------------------------------------------------------------------------------- */
/* fw_real_t: the type of the velocities and limits. float on the AVR (where double is 32-bit anyway);
 * double in the host build, so the simulator's set-points are the same numbers, bit for bit, as the
 * double-precision reference model's (the evaluation figures do not depend on float32 rounding).        */
#ifndef FW_REAL_DOUBLE
#ifdef __AVR__
#define FW_REAL_DOUBLE 0
#else
#define FW_REAL_DOUBLE 1
#endif
#endif
#if FW_REAL_DOUBLE
typedef double fw_real_t;
#else
typedef float fw_real_t;
#endif

/* ---- timing -------------------------------------------------------------------------------------- */
#ifndef FW_TICK_RATE_HZ
#define FW_TICK_RATE_HZ 1000u        /* control tick: reflexes, slew, sample scheduling (Timer1 CTC) */
#endif
#ifndef FW_SAMPLE_RATE_HZ
#define FW_SAMPLE_RATE_HZ 200u       /* SAMPLE rate; 1..FW_TICK_RATE_HZ (protocol: 200 Hz default, up to 1 kHz) */
#endif
#ifndef FW_BAUD
#define FW_BAUD 1000000UL            /* UART0 (USB serial via the Mega's 16U2); 1 Mbaud is exact at 16 MHz (U2X) */
#endif
#ifndef F_CPU
#define F_CPU 16000000UL             /* Arduino Mega 2560 crystal */
#endif

/* ---- reflexes and limits ------------------------------------------------------------------------- */
#ifndef FW_COMMAND_TIMEOUT_MS
#define FW_COMMAND_TIMEOUT_MS 250u   /* heartbeat: no valid COMMAND for this long while enabled → latched stop */
#endif
#ifndef FW_COMMAND_TIMEOUT_MAX_MS
#define FW_COMMAND_TIMEOUT_MAX_MS 65535u /* ceiling on any configured timeout (HELLO's field is a u16) */
#endif
#ifndef FW_MAX_SPEED_MPS
#define FW_MAX_SPEED_MPS 0.088f      /* hard speed clamp of the bottom magnet (60 RPM at 0.088 m/rev) */
#endif
#ifndef FW_MAX_ACCEL_MPS2
#define FW_MAX_ACCEL_MPS2 1.0f       /* set-point slew limit */
#endif
#ifndef FW_CLAMP_TOLERANCE
#define FW_CLAMP_TOLERANCE 1e-6f     /* relative: a set-point equal to the limit rounded to float32 is not "clamped" */
#endif
#ifndef FW_BRAKE_HOLD_MS
#define FW_BRAKE_HOLD_MS 200u        /* drive stays enabled at set-point 0 this long after a stop (braked, not coasting) */
#endif

/* ---- mechanics ----------------------------------------------------------------------------------- */
#ifndef FW_TRAVEL_PER_REV_M
#define FW_TRAVEL_PER_REV_M 0.088f   /* belt travel per motor revolution (calibrate on the platform) */
#endif
#ifndef FW_COUNTS_PER_REV
#define FW_COUNTS_PER_REV 2400ul     /* encoder: 600 PPR, quadrature x4 */
#endif
#ifndef FW_ENCODER_BOOT_COUNTS
#define FW_ENCODER_BOOT_COUNTS 9545l /* counts at power-up: the slider must be at home (0.35 m = 9545 counts) */
#endif

/* ---- motor drive (Teknic ClearPath) -------------------------------------------------------------- */
#define FW_MOTOR_STEP_DIR 1          /* ClearPath-MC/SD "step and direction" input */
#define FW_MOTOR_PWM_VELOCITY 2      /* ClearPath-MC "velocity by PWM" input (50 % duty = 0) */
#ifndef FW_MOTOR_MODE
#define FW_MOTOR_MODE FW_MOTOR_STEP_DIR
#endif
#ifndef FW_STEPS_PER_REV
#define FW_STEPS_PER_REV 800ul       /* ClearPath "input resolution" set in MSP, step/dir mode */
#endif
#ifndef FW_PWM_FULL_SCALE_MPS
#define FW_PWM_FULL_SCALE_MPS 0.088f /* PWM velocity mode: 0 % / 100 % duty = -/+ this speed (set the same in MSP) */
#endif

/* ---- pins (Arduino Mega 2560 names; the AVR port/bit in brackets) -------------------------------- */
/* Encoder A/B: D2 [PE4/INT4], D3 [PE5/INT5], both edges of both channels (x4).                       */
/* Photo-interrupters 0..4: A8..A12 [PK0..PK4], PCINT16..20; low = beam blocked (open collector + pull-up).
 *   0 = low-end end stop, 4 = high-end end stop.                                                       */
/* Laser VL53L0X: SDA D20 [PD1], SCL D21 [PD0], 400 kHz TWI, address 0x29.                             */
/* ClearPath: step D6 [PH3/OC4A, Timer4 toggles it], direction D7 [PH4], enable D8 [PH5];
 *   PWM velocity mode: PWM on D6 [OC4A, Timer4 fast PWM, 2 kHz], enable D8.                           */
/* Motor force: drive's HLFB/torque analog output on A0 [PF0/ADC0].                                     */
#ifndef FW_INTERRUPTER_ACTIVE_LOW
#define FW_INTERRUPTER_ACTIVE_LOW 1
#endif
#ifndef FW_FORCE_N_PER_ADC
#define FW_FORCE_N_PER_ADC (80.0f / 1023.0f) /* A0: 0..5 V = -40..+40 N (drive's torque output scaled in MSP) */
#endif
#ifndef FW_FORCE_ADC_OFFSET
#define FW_FORCE_ADC_OFFSET 511
#endif

/* ---- buffers ------------------------------------------------------------------------------------- */
#define FW_RX_FRAME_MAX 32u          /* longest host → device frame is 14 bytes before its 0x00 */
#define FW_TX_RING_BYTES 256u        /* must be 256: u8 indices wrap by themselves (atomic on AVR) */

#endif
