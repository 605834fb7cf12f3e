"""GRBL 1.1's real-time status report (the answer to ``?``), parsed."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class GrblStatus:
    """One real-time status report, e.g. ``<Idle|MPos:1.000,2.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>``."""

    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    substate: int | None
    mpos: tuple[float, ...] | None
    wpos: tuple[float, ...] | None
    wco: tuple[float, ...] | None
    planner_free: int | None  # Bf: available planner blocks ($10 bit 1)
    rx_free: int | None  # Bf: available RX buffer bytes
    fields: dict[str, str] = field(default_factory=dict)

    def work_position(self, wco: tuple[float, ...] | None) -> tuple[float, ...]:
        """WPos = MPos - WCO (GRBL sends one of the two, and WCO only now and then)."""
        if self.wpos is not None:
            return self.wpos
        offset = self.wco or wco or (0.0,) * len(self.mpos)
        return tuple(m - o for m, o in zip(self.mpos, offset))


def _axes(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def parse_status(line: str) -> GrblStatus:
    """Parse a GRBL 1.1 status report; ValueError if ``line`` is not one."""
    if not (line.startswith("<") and line.endswith(">")):
        raise ValueError(f"not a GRBL 1.1 status report: {line!r}")
    state_text, *parts = line[1:-1].split("|")
    state, _, sub = state_text.partition(":")
    fields = dict(part.partition(":")[::2] for part in parts)
    if "MPos" not in fields and "WPos" not in fields:
        raise ValueError(f"status report without MPos or WPos: {line!r}")
    buffers = _axes(fields["Bf"]) if "Bf" in fields else (None, None)
    return GrblStatus(
        state=state,
        substate=int(sub) if sub else None,
        mpos=_axes(fields["MPos"]) if "MPos" in fields else None,
        wpos=_axes(fields["WPos"]) if "WPos" in fields else None,
        wco=_axes(fields["WCO"]) if "WCO" in fields else None,
        planner_free=None if buffers[0] is None else int(buffers[0]),
        rx_free=None if buffers[1] is None else int(buffers[1]),
        fields=fields,
    )
