"""The vehicle's own parameters, read (PARAM_REQUEST_READ -> PARAM_VALUE) and written (PARAM_SET,
confirmed by the PARAM_VALUE it answers with), over a :class:`~offboard.link.transport.Transport`.

Integer parameters come in PARAM_VALUE's float field either bytewise (PX4) or cast to float
(ArduPilot): the caller says which (its flight stack's ``params_bytewise``).
"""
from __future__ import annotations

import threading
import time

from pymavlink.dialects.v20 import common as mavlink

from .param_wire import INT_PARAM_TYPES, decode_param_value, int_to_wire, param_id

RESEND_S = 0.5                                        # s between reads of a parameter not answered yet


class VehicleParams:
    """Parameters the vehicle answered with, as they come (a receive handler on the transport)."""

    def __init__(self, transport, bytewise: bool):
        self.transport = transport
        self.bytewise = bytewise
        self.values: dict[str, float] = {}
        self._cond = threading.Condition()
        transport.handlers.append(self._on_message)

    def _on_message(self, msg) -> None:
        if msg.get_type() == "PARAM_VALUE" and self.transport.from_vehicle(msg):
            with self._cond:
                self.values[param_id(msg.param_id)] = decode_param_value(msg.param_value, msg.param_type, self.bytewise)
                self._cond.notify_all()

    def close(self) -> None:
        if self._on_message in self.transport.handlers:
            self.transport.handlers.remove(self._on_message)

    def read(self, names, timeout_s: float) -> dict[str, float | None]:
        """Each of ``names``' value (None: not answered within ``timeout_s``), asked again every
        RESEND_S while unanswered (a lossy link)."""
        tr = self.transport
        deadline = time.monotonic() + timeout_s
        names = list(names)
        with self._cond:
            for n in names:
                self.values.pop(n, None)
        while True:
            missing = [n for n in names if n not in self.values]
            if not missing or time.monotonic() >= deadline:
                break
            for n in missing:
                tr.send(mavlink.MAVLink_param_request_read_message(
                    tr.target_system or 1, tr.target_component or 1, n.encode("ascii"), -1))
            with self._cond:
                self._cond.wait_for(lambda: all(n in self.values for n in names),
                                    min(RESEND_S, max(0.0, deadline - time.monotonic())))
        return {n: self.values.get(n) for n in names}

    def write(self, name: str, value: float, timeout_s: float, param_type: int = mavlink.MAV_PARAM_TYPE_INT32) -> float | None:
        """PARAM_SET ``name`` = ``value`` (cast for a cast-encoding stack), resent until the vehicle's
        PARAM_VALUE shows it, within ``timeout_s``; returns the value it then has (None: no answer)."""
        tr = self.transport
        wire = int_to_wire(int(value)) if self.bytewise and param_type in INT_PARAM_TYPES else float(value)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self.values.pop(name, None)
        while time.monotonic() < deadline:
            tr.send(mavlink.MAVLink_param_set_message(tr.target_system or 1, tr.target_component or 1,
                                                      name.encode("ascii"), wire, param_type))
            with self._cond:
                if self._cond.wait_for(lambda: self.values.get(name) == float(value),
                                       min(RESEND_S, max(0.0, deadline - time.monotonic()))):
                    break
        return self.values.get(name)
