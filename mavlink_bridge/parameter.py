"""The parameter microservice: PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET -> PARAM_VALUE.

Every parameter is a MAV_PARAM_TYPE_REAL32 (so no int encoding question arises). A set takes
effect only while disarmed; while armed, or for a bad value, it is refused with a STATUSTEXT and
the current value is sent back (the protocol's way to say "not changed").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

if TYPE_CHECKING:
    from mavlink_bridge.link import Link
    from mavlink_bridge.node import Autopilot


@dataclass
class Param:
    name: str  # at most 16 characters
    value: float
    lo: float
    hi: float
    integer: bool = False
    doc: str = ""
    check: Callable[[float], str | None] | None = None  # reason to refuse a value, or None


class ParameterService:
    def __init__(self, ap: Autopilot, params: list[Param]) -> None:
        self.ap = ap
        self.params = {p.name: p for p in params}
        self.order = [p.name for p in params]

    def get(self, name: str) -> float:
        return self.params[name].value

    def set(self, name: str, value: float) -> str | None:
        """Set ``name`` (checks included); the reason when refused, else None."""
        p = self.params.get(name)
        if p is None:
            return f"unknown parameter {name}"
        if self.ap.navigator.armed:
            return f"{name} not changed: disarm first (parameters take effect while disarmed)"
        if not math.isfinite(value) or not p.lo <= value <= p.hi:
            return f"{name} = {value:g} is outside [{p.lo:g}, {p.hi:g}]"
        if p.integer and value != int(value):
            return f"{name} must be a whole number, got {value:g}"
        if p.check is not None:
            reason = p.check(value)
            if reason is not None:
                return f"{name} = {value:g} refused: {reason}"
        p.value = float(int(value)) if p.integer else float(value)
        self.ap.param_changed(name)
        return None

    def _value_msg(self, name: str):
        p = self.params[name]
        return self.ap.mav.param_value_encode(name.encode(), p.value, mavlink.MAV_PARAM_TYPE_REAL32,
                                              len(self.order), self.order.index(name))

    def handle(self, link: Link, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for name in self.order:
                link.send(self._value_msg(name))
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id
            if msg.param_index >= 0:
                if msg.param_index < len(self.order):
                    link.send(self._value_msg(self.order[msg.param_index]))
            elif name in self.params:
                link.send(self._value_msg(name))
        elif kind == "PARAM_SET":
            name = msg.param_id
            if name not in self.params:
                self.ap.statustext(mavlink.MAV_SEVERITY_WARNING, f"Unknown parameter {name}")
                return
            reason = self.set(name, float(msg.param_value))
            if reason is not None:
                self.ap.statustext(mavlink.MAV_SEVERITY_ERROR, reason)
            self.ap.broadcast(self._value_msg(name))
