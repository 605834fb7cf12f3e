"""A GRBL 1.1 controller on a pseudo-terminal, for tests and for trying the rig
without hardware.

``GrblEmulator`` opens a pty and serves its master end from a thread; a host
opens ``emulator.port`` with pyserial exactly as it would open ``/dev/ttyACM0``.
What it does as GRBL 1.1h documents (gnea/grbl doc/markdown, source 1.1h):

* the banner ``Grbl 1.1h ['$' for help]`` after a reset, and
  ``[MSG:'$H'|'$X' to unlock]`` when it comes up locked (homing enabled);
* a DTR reset when the host opens the port: the pty is in packet mode and
  pyserial's ``open()`` flushes its input, which the master sees as a
  TIOCPKT_FLUSHREAD packet; the board then "boots" (``boot_delay``) and prints
  the banner. (So a host that flushes its input mid-session resets the board
  too; this project's driver never does.) ``reset_on_open=False`` plays an
  adapter without DTR;
* ``ok`` / ``error:N`` per line; lines filtered as GRBL does (spaces and
  comments dropped, upper-cased, 80-character line buffer: error:11); ``\\r`` and
  ``\\n`` each end a line;
* the real-time commands ``?`` (status report with MPos/WPos by ``$10``, Bf,
  FS, WCO and Ov at GRBL's refresh counts), ``!`` feed hold (Hold:1 while
  decelerating, Hold:0 once stopped), ``~`` resume and Ctrl-X soft reset
  (ALARM:3 if in motion; position kept; G92 and modal state cleared);
* a 128-byte RX buffer that GRBL drains only while it is not blocked (planner
  full at 15 blocks, dwell, buffer sync); bytes beyond it are dropped;
* motion in real time divided by ``speedup``: each block a trapezoid limited
  by F, ``$110-$112`` and ``$120-$122`` along the path (blocks start and end at
  rest: GRBL's junction blending is not modelled), positions in whole steps;
* soft limits (``$20``, machine space ``[-$13x, 0]``, ALARM:2), hard limits
  (``$21``, ALARM:1 when the head reaches a switch) with the critical lock that
  answers nothing but a reset, and homing (``$H``, ALARM:9 without switches);
* every alarm as report.c and protocol.c print it: ``ALARM:N``, then GRBL sits
  in report_alarm_message's delay (``alarm_delay``, 500 ms on the board) and
  answers nothing; a hard or soft limit then clears any reset that came in the
  meantime ("Disable any existing reset") and prints ``[MSG:Reset to
  continue]``, and only a reset after that gets it out; the other alarms
  (ALARM:3 after a reset in motion, a failed homing cycle) end in the reset
  that raised them;
* a reset that aborts a line still in execution (a soft-limited move, a move
  waiting for planner room, a dwell, ``$H``) lets that line finish with a
  leftover ``ok`` before the banner, and the reset empties the RX buffer;
* now and then a ``?`` that goes unanswered (``status_loss_every``: GRBL's
  serial interrupt is off while it writes EEPROM, and a USB link can drop a
  byte);
* a power cycle forgets position and G92 but keeps the EEPROM ($ settings,
  G54-G59); a soft reset keeps the position.

G-code subset: G0 G1 G4 G10 L2/L20 G17-G19 G20 G21 G53 G54-G59 G80 G90 G91 G92
G92.1 G94, M5 M8 M9 (the flood coolant output, which a lab wires to its lamp:
set after a buffer sync, off after every reset and alarm as in mc_reset()),
words F L N P X Y Z. Other G-codes (arcs, probing, G28...)
answer error:20 where a real GRBL would run them; ``$C``, ``$J=``, ``$N``,
``$SLP``, ``$RST`` answer error:3; overrides are ignored.

Run ``python -m rig.sim.grbl --link /tmp/grbl`` to serve one until
Ctrl-C, then point the site's gimbal port at ``/tmp/grbl``.

The package in layers, each standing on the one below: ``planner`` (blocks,
motion, holds, homing travel), ``machine`` (settings and EEPROM, resets,
alarms, the line executor, status reports; ``gcode`` parses its lines) and
``transport`` (the pty, the host's open and close, unplug and plug-in).
"""

from rig.sim.grbl.transport import GrblEmulator

__all__ = ["GrblEmulator"]
