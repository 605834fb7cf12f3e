// selfcam gimbal firmware: two steppers (pan, tilt) on an Arduino Uno R3 with a
// CNC Shield V3 and DRV8825 drivers, driven by a line protocol over USB serial.
// The protocol is documented in firmware/README.md; the host side is
// rig/gimbals/sketch.py.
//
// Motion is acceleration-limited (trapezoidal speed profile) and computed here
// step by step with D. Austin's recurrence ("Generate stepper-motor speed
// profiles in real time", 2005), so the sketch builds with the Arduino core
// alone (no AccelStepper).  Each axis moves independently to its own target.
//
// Builds with arduino-cli / the Arduino IDE as is, and with avr-gcc directly
// (firmware/Makefile), which is why every function is defined before use.

#include <Arduino.h>
#include <avr/eeprom.h>
#include <avr/sleep.h>
#include <errno.h>
#include <stddef.h>
#include <math.h>
#include <stdlib.h>

#define FIRMWARE_NAME "selfcam-gimbal"
#define FIRMWARE_VERSION "1.0"

// CNC Shield V3: X = pan, Y = tilt; EN is shared and active low.
const uint8_t PAN_STEP_PIN = 2;
const uint8_t TILT_STEP_PIN = 3;
const uint8_t PAN_DIR_PIN = 5;
const uint8_t TILT_DIR_PIN = 6;
const uint8_t ENABLE_PIN = 8;
// The shield's CoolEn pin (A3): a lab wires a relay for its lamp to it.  Low
// (lamp off) at power-up, so every reset switches the lamp off.
const uint8_t LAMP_PIN = A3;

const long HARD_LIMIT_STEPS = 100000;  // no soft limit may exceed this
const long MIN_SPEED = 1, MAX_SPEED = 4000;        // steps/s
const long MIN_ACCEL = 1, MAX_ACCEL = 100000;      // steps/s^2
const long DEFAULT_SPEED = 800;
const long DEFAULT_ACCEL = 1600;
// Longest command line.  With the host waiting for each reply before it sends
// the next line, at most one line is in flight: it fits the Uno's 64-byte
// receive buffer.
const uint8_t MAX_LINE = 48;

// The position is kept in EEPROM so that the DTR reset that comes with every
// opening of the port does not lose it.  Each finished move appends a record
// (sequence number, position, state "still") to a ring of 64 slots; before a
// move starts, the state byte of the newest record is changed to "moving".  A
// reset in mid-move is so recognised, and the position is then counted from
// where the motors stand at power-on.  The ring spreads the wear: a move costs
// about one record, so each cell sees one write per ~32 moves, and the
// 100,000-write endurance of the ATmega328P's EEPROM lasts ~3 million moves.
struct SavedPosition {
  uint32_t seq;
  int32_t pan;
  int32_t tilt;
  uint8_t check;  // over seq, pan and tilt
  uint8_t state;
};
const uint8_t SLOT_SIZE = 16;
const uint8_t SLOT_COUNT = 64;  // 64 x 16 bytes: the whole 1 KiB EEPROM
const uint32_t EMPTY_SEQ = 0xFFFFFFFF;  // erased EEPROM
const uint8_t STATE_STILL = 0x5A;
const uint8_t STATE_MOVING = 0xA5;

struct Axis {
  uint8_t stepPin;
  uint8_t dirPin;
  long position;   // steps
  long target;     // steps
  long lowLimit;   // soft limits, steps
  long highLimit;
  long speed;      // steps/s
  long accel;      // steps/s^2
  float firstInterval;   // us, the first step from rest
  float minInterval;     // us, at top speed
  float interval;        // us until the next step; 0 = at rest
  long ramp;       // Austin's n: > 0 speeding up or cruising, < 0 slowing down
  int8_t dir;      // +1 or -1
  unsigned long lastStepUs;
};

Axis pan;
Axis tilt;
bool moving = false;          // a move is in progress (until its position is saved)
bool positionRestored = false;
uint32_t newestSeq = EMPTY_SEQ;  // the newest position record, EMPTY_SEQ if none

char line[MAX_LINE + 1];
uint8_t lineLength = 0;
bool lineTooLong = false;

// ---- motion ----------------------------------------------------------------

void configureAxis(Axis &a, long speed, long accel) {
  a.speed = speed;
  a.accel = accel;
  // Austin's c0 with his 0.676 correction for the first step.
  a.firstInterval = 0.676 * sqrt(2.0 / accel) * 1e6;
  a.minInterval = 1e6 / speed;
  if (a.firstInterval < a.minInterval) a.firstInterval = a.minInterval;
}

// Steps needed to come to rest from the current speed.
long stepsToStop(const Axis &a) {
  if (a.interval == 0) return 0;
  float v = 1e6 / a.interval;
  return (long)(v * v / (2.0 * a.accel));
}

void startFromRest(Axis &a, long togo) {
  a.dir = togo > 0 ? 1 : -1;
  digitalWrite(a.dirPin, a.dir > 0 ? HIGH : LOW);
  a.ramp = 1;
  a.interval = a.firstInterval;
  a.lastStepUs = micros();
}

// Choose the interval to the next step: speed up while the target is far,
// slow down once the stopping distance reaches it (or the target now lies
// behind us), stop on arrival.
void planNextStep(Axis &a) {
  long togo = a.target - a.position;
  if (a.interval == 0) {
    if (togo != 0) startFromRest(a, togo);
    return;
  }
  long stopping = stepsToStop(a);
  long distance = labs(togo);
  bool targetAhead = (togo > 0 && a.dir > 0) || (togo < 0 && a.dir < 0);
  if (distance == 0 && stopping <= 1) {
    a.interval = 0;
    a.ramp = 0;
    return;
  }
  if (a.ramp > 0 && (!targetAhead || stopping >= distance)) {
    a.ramp = -stopping;
  } else if (a.ramp < 0 && targetAhead && stopping < distance) {
    a.ramp = -a.ramp;
  }
  if (a.ramp == 0) {  // slowed down to rest short of (or past) the target
    a.interval = 0;
    planNextStep(a);
    return;
  }
  a.interval -= 2.0 * a.interval / (4.0 * a.ramp + 1.0);
  if (a.interval < a.minInterval) a.interval = a.minInterval;
  a.ramp++;
}

void pulse(const Axis &a) {
  digitalWrite(a.stepPin, HIGH);
  delayMicroseconds(2);  // DRV8825: STEP high for at least 1.9 us
  digitalWrite(a.stepPin, LOW);
}

// Step the axis if its time has come; true while it is still moving.
bool runAxis(Axis &a, unsigned long now) {
  if (a.interval == 0) return false;
  unsigned long due = (unsigned long)a.interval;
  unsigned long late = now - a.lastStepUs;
  if (late < due) return true;
  // Count the next interval from this pulse, never from when it was due or
  // from when this loop read the clock: a late step is not made up by a
  // short one, so the speed limit holds.  Interrupts are held off so that no
  // serial or timer interrupt falls between the time stamp and the pulse
  // (one there made the following interval short by its length, ~17 us).
  noInterrupts();
  a.lastStepUs = micros();
  pulse(a);
  interrupts();
  a.position += a.dir;
  planNextStep(a);
  return a.interval != 0;
}

void stopAxis(Axis &a) {
  a.target = a.interval == 0 ? a.position : a.position + a.dir * stepsToStop(a);
}

bool axisAtRest(const Axis &a) { return a.interval == 0 && a.target == a.position; }

// ---- position memory -------------------------------------------------------

uint8_t *slotAddress(uint32_t seq) { return (uint8_t *)(uint16_t)((seq % SLOT_COUNT) * SLOT_SIZE); }

uint8_t positionCheck(const SavedPosition &p) {
  const uint8_t *bytes = (const uint8_t *)&p;
  uint8_t sum = 0xA7;
  for (uint8_t i = 0; i < offsetof(SavedPosition, check); i++) sum = (uint8_t)(sum * 31 + bytes[i]);
  return sum;
}

void savePosition() {
  uint32_t seq = newestSeq == EMPTY_SEQ ? 0 : newestSeq + 1;
  SavedPosition p = {seq, pan.position, tilt.position, 0, STATE_STILL};
  p.check = positionCheck(p);
  eeprom_update_block(&p, slotAddress(seq), sizeof p);
  newestSeq = seq;
}

void markMoving() {
  if (newestSeq != EMPTY_SEQ)
    eeprom_update_byte(slotAddress(newestSeq) + offsetof(SavedPosition, state), STATE_MOVING);
}

void restorePosition() {
  SavedPosition newest = {EMPTY_SEQ, 0, 0, 0, 0};
  for (uint8_t slot = 0; slot < SLOT_COUNT; slot++) {
    SavedPosition p;
    eeprom_read_block(&p, slotAddress(slot), sizeof p);
    bool valid = p.seq != EMPTY_SEQ && p.check == positionCheck(p);
    if (valid && (newest.seq == EMPTY_SEQ || p.seq > newest.seq)) newest = p;
  }
  newestSeq = newest.seq;
  positionRestored = newest.seq != EMPTY_SEQ && newest.state == STATE_STILL;
  pan.position = pan.target = positionRestored ? newest.pan : 0;
  tilt.position = tilt.target = positionRestored ? newest.tilt : 0;
}

// ---- replies ---------------------------------------------------------------

void replyOk() { Serial.println(F("ok")); }

void replyError(uint8_t code, const __FlashStringHelper *text) {
  Serial.print(F("err "));
  Serial.print(code);
  Serial.print(' ');
  Serial.println(text);
}

void replyOutOfRange(const char *axis, long value, long low, long high) {
  Serial.print(F("err 3 "));
  Serial.print(axis);
  Serial.print(' ');
  Serial.print(value);
  Serial.print(F(" outside "));
  Serial.print(low);
  Serial.print(F(".."));
  Serial.println(high);
}

void printPair(long a, long b) {
  Serial.print(a);
  Serial.print(' ');
  Serial.print(b);
}

void printBanner() {
  Serial.print(F(FIRMWARE_NAME " " FIRMWARE_VERSION " position="));
  Serial.println(positionRestored ? F("restored") : F("power-on"));
}

// ---- commands ----------------------------------------------------------------

// Parse exactly `count` decimal integers separated by spaces, nothing else.
bool parseIntegers(const char *text, long *values, uint8_t count) {
  const char *p = text;
  for (uint8_t i = 0; i < count; i++) {
    if (*p != ' ') return false;
    while (*p == ' ') p++;
    char *end;
    errno = 0;
    values[i] = strtol(p, &end, 10);
    if (end == p || errno == ERANGE) return false;
    p = end;
  }
  while (*p == ' ') p++;
  return *p == '\0';
}

bool inRange(const char *axis, long value, long low, long high) {
  if (value >= low && value <= high) return true;
  replyOutOfRange(axis, value, low, high);
  return false;
}

bool refuseWhileMoving() {
  if (!moving) return false;
  replyError(4, F("busy: wait for done or send X"));
  return true;
}

void commandMove(const char *args) {
  long v[2];
  if (!parseIntegers(args, v, 2)) {
    replyError(2, F("expected 'M <pan> <tilt>' in whole steps"));
    return;
  }
  if (!inRange("pan", v[0], pan.lowLimit, pan.highLimit) ||
      !inRange("tilt", v[1], tilt.lowLimit, tilt.highLimit))
    return;
  pan.target = v[0];
  tilt.target = v[1];
  if (!moving && !(axisAtRest(pan) && axisAtRest(tilt))) {
    markMoving();
    moving = true;
  }
  if (pan.interval == 0) planNextStep(pan);
  if (tilt.interval == 0) planNextStep(tilt);
  replyOk();
}

void commandPosition() {
  Serial.print(F("ok "));
  printPair(pan.position, tilt.position);
  Serial.println();
}

void commandStatus() {
  Serial.print(moving ? F("ok busy ") : F("ok done "));
  printPair(pan.position, tilt.position);
  Serial.println();
}

void commandStop() {
  stopAxis(pan);
  stopAxis(tilt);
  replyOk();
}

// V <pan> <tilt> (steps/s) or A <pan> <tilt> (steps/s^2)
void commandRates(const char *args, bool isSpeed) {
  long v[2];
  if (!parseIntegers(args, v, 2)) {
    replyError(2, isSpeed ? F("expected 'V <pan> <tilt>' in steps/s")
                          : F("expected 'A <pan> <tilt>' in steps/s^2"));
    return;
  }
  long low = isSpeed ? MIN_SPEED : MIN_ACCEL;
  long high = isSpeed ? MAX_SPEED : MAX_ACCEL;
  if (!inRange("pan", v[0], low, high) || !inRange("tilt", v[1], low, high)) return;
  if (refuseWhileMoving()) return;
  configureAxis(pan, isSpeed ? v[0] : pan.speed, isSpeed ? pan.accel : v[0]);
  configureAxis(tilt, isSpeed ? v[1] : tilt.speed, isSpeed ? tilt.accel : v[1]);
  replyOk();
}

void commandLimits(const char *args) {
  long v[4];
  if (!parseIntegers(args, v, 4) || v[0] > v[1] || v[2] > v[3]) {
    replyError(2, F("expected 'L <pan_min> <pan_max> <tilt_min> <tilt_max>', min <= max"));
    return;
  }
  for (uint8_t i = 0; i < 4; i++)
    if (!inRange(i < 2 ? "pan" : "tilt", v[i], -HARD_LIMIT_STEPS, HARD_LIMIT_STEPS)) return;
  if (refuseWhileMoving()) return;
  pan.lowLimit = v[0];
  pan.highLimit = v[1];
  tilt.lowLimit = v[2];
  tilt.highLimit = v[3];
  replyOk();
}

void commandZero() {
  if (refuseWhileMoving()) return;
  pan.position = pan.target = 0;
  tilt.position = tilt.target = 0;
  savePosition();
  positionRestored = true;
  replyOk();
}

// The reply is longer than the 64-byte transmit buffer, so printing it would
// stall the step schedule: answered only at rest.
void commandInfo() {
  if (refuseWhileMoving()) return;
  Serial.print(F("ok " FIRMWARE_NAME " " FIRMWARE_VERSION " speed="));
  Serial.print(pan.speed);
  Serial.print(',');
  Serial.print(tilt.speed);
  Serial.print(F(" accel="));
  Serial.print(pan.accel);
  Serial.print(',');
  Serial.print(tilt.accel);
  Serial.print(F(" limits="));
  const long limits[4] = {pan.lowLimit, pan.highLimit, tilt.lowLimit, tilt.highLimit};
  for (uint8_t i = 0; i < 4; i++) {
    if (i) Serial.print(',');
    Serial.print(limits[i]);
  }
  Serial.print(F(" position="));
  Serial.println(positionRestored ? F("restored") : F("power-on"));
}

// O 1 switches the lamp output on, O 0 off; allowed while moving (one pin write).
void commandLamp(const char *args) {
  long v[1];
  if (!parseIntegers(args, v, 1) || (v[0] != 0 && v[0] != 1)) {
    replyError(2, F("expected 'O 1' (lamp on) or 'O 0' (lamp off)"));
    return;
  }
  digitalWrite(LAMP_PIN, v[0] ? HIGH : LOW);
  replyOk();
}

// Commands without arguments must be just the letter.
bool noArguments(const char *args) {
  if (*args == '\0') return true;
  replyError(2, F("this command takes no arguments"));
  return false;
}

void handleLine(const char *text) {
  const char *args = text + 1;
  switch (text[0]) {
    case 'M': commandMove(args); break;
    case 'P': if (noArguments(args)) commandPosition(); break;
    case 'S': if (noArguments(args)) commandStatus(); break;
    case 'X': if (noArguments(args)) commandStop(); break;
    case 'V': commandRates(args, true); break;
    case 'A': commandRates(args, false); break;
    case 'L': commandLimits(args); break;
    case 'Z': if (noArguments(args)) commandZero(); break;
    case 'I': if (noArguments(args)) commandInfo(); break;
    case 'O': commandLamp(args); break;
    case '\0': replyError(2, F("empty line")); break;
    default: replyError(1, F("unknown command: use M P S X V A L Z I O")); break;
  }
}

// Collect one line without blocking; handle at most one per call so that the
// steppers keep their schedule.
void readSerial() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\r') continue;
    if (c != '\n') {
      if (lineLength < MAX_LINE) line[lineLength++] = c;
      else lineTooLong = true;
      continue;
    }
    line[lineLength] = '\0';
    if (lineTooLong) replyError(5, F("line too long: at most 48 characters"));
    else handleLine(line);
    lineLength = 0;
    lineTooLong = false;
    return;
  }
}

// ---- main ------------------------------------------------------------------

void initAxis(Axis &a, uint8_t stepPin, uint8_t dirPin) {
  a.stepPin = stepPin;
  a.dirPin = dirPin;
  pinMode(stepPin, OUTPUT);
  pinMode(dirPin, OUTPUT);
  a.lowLimit = -HARD_LIMIT_STEPS;
  a.highLimit = HARD_LIMIT_STEPS;
  configureAxis(a, DEFAULT_SPEED, DEFAULT_ACCEL);
}

void setup() {
  initAxis(pan, PAN_STEP_PIN, PAN_DIR_PIN);
  initAxis(tilt, TILT_STEP_PIN, TILT_DIR_PIN);
  pinMode(ENABLE_PIN, OUTPUT);
  digitalWrite(ENABLE_PIN, LOW);  // drivers on: the motors hold the camera
  pinMode(LAMP_PIN, OUTPUT);
  digitalWrite(LAMP_PIN, LOW);
  restorePosition();
  Serial.begin(115200);
  printBanner();
}

void loop() {
  unsigned long now = micros();
  bool panMoving = runAxis(pan, now);
  bool tiltMoving = runAxis(tilt, now);
  if (moving && !panMoving && !tiltMoving) {
    savePosition();
    moving = false;
  }
  readSerial();
  // At rest, sleep until the next interrupt (serial byte, or the 1 kHz
  // millis() tick): a byte that arrives just before sleeping waits at most
  // 1 ms.  Timers and the UART keep running in idle mode; under simavr this
  // lets the simulation skip the idle time instead of running a busy loop.
  if (!moving) {
    set_sleep_mode(SLEEP_MODE_IDLE);
    sleep_mode();
  }
}
