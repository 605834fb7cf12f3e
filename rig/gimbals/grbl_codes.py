"""What GRBL 1.1's ``error:N`` and ``ALARM:N`` codes mean, and the exceptions
the GRBL driver raises with that meaning (and, for alarms, what to do) in them."""

from __future__ import annotations

from rig.gimbals.base import GimbalError, LimitError

# GRBL 1.1 error codes: (short name, GRBL's description), from gnea/grbl doc/csv/error_codes_en_US.csv.
GRBL_ERRORS: dict[int, tuple[str, str]] = {
    1: ("Expected command letter", "G-code words consist of a letter and a value. Letter was not found."),
    2: ("Bad number format", "Missing the expected G-code word value or numeric value format is not valid."),
    3: ("Invalid statement", "Grbl '$' system command was not recognized or supported."),
    4: ("Value < 0", "Negative value received for an expected positive value."),
    5: ("Setting disabled", "Homing cycle failure. Homing is not enabled via settings."),
    6: ("Value < 3 usec", "Minimum step pulse time must be greater than 3usec."),
    7: ("EEPROM read fail. Using defaults", "An EEPROM read failed. Auto-restoring affected EEPROM to default values."),
    8: ("Not idle", "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation during a job."),
    9: ("G-code lock", "G-code commands are locked out during alarm or jog state."),
    10: ("Homing not enabled", "Soft limits cannot be enabled without homing also enabled."),
    11: ("Line overflow", "Max characters per line exceeded. Received command line was not executed."),
    12: ("Step rate > 30kHz", "Grbl '$' setting value cause the step rate to exceed the maximum supported."),
    13: ("Check Door", "Safety door detected as opened and door state initiated."),
    14: ("Line length exceeded", "Build info or startup line exceeded EEPROM line length limit. Line not stored."),
    15: ("Travel exceeded", "Jog target exceeds machine travel. Jog command has been ignored."),
    16: ("Invalid jog command", "Jog command has no '=' or contains prohibited g-code."),
    17: ("Setting disabled", "Laser mode requires PWM output."),
    20: ("Unsupported command", "Unsupported or invalid g-code command found in block."),
    21: ("Modal group violation", "More than one g-code command from same modal group found in block."),
    22: ("Undefined feed rate", "Feed rate has not yet been set or is undefined."),
    23: ("Invalid gcode ID:23", "G-code command in block requires an integer value."),
    24: ("Invalid gcode ID:24", "More than one g-code command that requires axis words found in block."),
    25: ("Invalid gcode ID:25", "Repeated g-code word found in block."),
    26: (
        "Invalid gcode ID:26",
        "No axis words found in block for g-code command or current modal state which requires them.",
    ),
    27: ("Invalid gcode ID:27", "Line number value is invalid."),
    28: ("Invalid gcode ID:28", "G-code command is missing a required value word."),
    29: ("Invalid gcode ID:29", "G59.x work coordinate systems are not supported."),
    30: ("Invalid gcode ID:30", "G53 only allowed with G0 and G1 motion modes."),
    31: ("Invalid gcode ID:31", "Axis words found in block when no command or current modal state uses them."),
    32: ("Invalid gcode ID:32", "G2 and G3 arcs require at least one in-plane axis word."),
    33: ("Invalid gcode ID:33", "Motion command target is invalid."),
    34: ("Invalid gcode ID:34", "Arc radius value is invalid."),
    35: ("Invalid gcode ID:35", "G2 and G3 arcs require at least one in-plane offset word."),
    36: ("Invalid gcode ID:36", "Unused value words found in block."),
    37: ("Invalid gcode ID:37", "G43.1 dynamic tool length offset is not assigned to configured tool length axis."),
    38: ("Invalid gcode ID:38", "Tool number greater than max supported value."),
}

# GRBL 1.1 alarm codes, from gnea/grbl doc/csv/alarm_codes_en_US.csv.
GRBL_ALARMS: dict[int, tuple[str, str]] = {
    1: (
        "Hard limit",
        "Hard limit has been triggered. Machine position is likely lost due to sudden halt. "
        "Re-homing is highly recommended.",
    ),
    2: (
        "Soft limit",
        "Soft limit alarm. G-code motion target exceeds machine travel. Machine position "
        "retained. Alarm may be safely unlocked.",
    ),
    3: (
        "Abort during cycle",
        "Reset while in motion. Machine position is likely lost due to sudden halt. Re-homing is highly recommended.",
    ),
    4: (
        "Probe fail",
        "Probe fail. Probe is not in the expected initial state before starting probe cycle "
        "when G38.2 and G38.3 is not triggered and G38.4 and G38.5 is triggered.",
    ),
    5: (
        "Probe fail",
        "Probe fail. Probe did not contact the workpiece within the programmed travel for G38.2 and G38.4.",
    ),
    6: ("Homing fail", "Homing fail. The active homing cycle was reset."),
    7: ("Homing fail", "Homing fail. Safety door was opened during homing cycle."),
    8: (
        "Homing fail",
        "Homing fail. Pull off travel failed to clear limit switch. Try increasing pull-off setting or check wiring.",
    ),
    9: (
        "Homing fail",
        "Homing fail. Could not find limit switch within search distances. Try increasing max "
        "travel, decreasing pull-off distance, or check wiring.",
    ),
}

HOMING_FAILURES = frozenset({6, 7, 8, 9})  # homing again would fail again: stay locked, tell the user
POSITION_LOST = frozenset({1, 3})  # GRBL's words: "Re-homing is highly recommended"


# What a gimbal user should do about an alarm, beyond GRBL's own words.
ALARM_ADVICE: dict[int, str] = {
    1: "a limit switch closed during a move: check that nothing blocks the head and the switch wiring",
    2: "GRBL's own travel limits ($130/$131, machine coordinates) refused a target inside the site's soft "
    "limits: make the two agree (docs/grbl.md)",
    3: "the board was reset while moving; the position may be off by a few steps",
    8: "raise $27 (homing pull-off) or check the limit switch wiring",
    9: "check that the limit switches are wired and that $130/$131 cover the whole travel",
}


class GrblError(GimbalError):
    """GRBL refused a line with ``error:N``."""

    def __init__(self, code: int, line: str):
        self.code, self.line = code, line
        name, meaning = GRBL_ERRORS.get(code, ("unknown error", "not in GRBL 1.1's error table"))
        self.name, self.meaning = name, meaning
        super().__init__(f"GRBL answered error:{code} ({name}: {meaning}) to {line!r}")


class GrblAlarm(GimbalError):
    """GRBL reported ``ALARM:N``: it stopped and locked out motion."""

    def __init__(self, code: int, context: str = ""):
        self.code = code
        name, meaning = GRBL_ALARMS.get(code, ("unknown alarm", "not in GRBL 1.1's alarm table"))
        self.name, self.meaning = name, meaning
        advice = ALARM_ADVICE.get(code)
        super().__init__(
            f"GRBL ALARM:{code} ({name}: {meaning})"
            + (f" {context}" if context else "")
            + (f"; what to do: {advice}" if advice else "")
        )


class GrblSoftLimit(GrblAlarm, LimitError):
    """ALARM:2: GRBL's own travel limits refused a target the site allows. The
    same target would be refused again, so it is a limit error, not a fault to retry."""
