"""Who may steer the simulated vehicle: the signing policy, the configured peer, and the owner of
the offboard setpoint stream. Counts what it refuses by kind.

Rules (also in ``sim-bridge --help``):

* Acting messages are setpoints (SET_ATTITUDE_TARGET, SET_ACTUATOR_CONTROL_TARGET,
  SET_POSITION_TARGET_LOCAL_NED), COMMAND_LONG / COMMAND_INT other than the request-only ones
  (REQUEST_MESSAGE, GET_MESSAGE_INTERVAL, REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION),
  PARAM_SET and mission writes (MISSION_COUNT, MISSION_CLEAR_ALL, ...). Everything else only
  asks for telemetry.
* Signing on: an acting message must carry a good signature. Unsigned HEARTBEAT and
  request-only traffic is let through, so a ground station that does not sign still sees the
  vehicle (its telemetry is signed, which a non-verifying parser simply ignores) but cannot
  command it: its commands are answered DENIED and counted ``unsigned``.
* ``--peer-sysid N [--peer-compid M]``: only that sender may act; others are counted
  ``wrong_peer``. Without it any sender but the vehicle itself may act.
* The offboard owner: the sender of the first accepted setpoint. While the vehicle is in
  OFFBOARD, or the owner's stream is live (its last setpoint less than COM_OF_LOSS_T ago),
  setpoints from any other (system, component) are ignored and counted ``wrong_peer``
  (they do not move lockstep time either). Leaving OFFBOARD with the owner's stream stale (a
  failsafe, or any peer's mode change) frees the stream for the next sender.
"""
from __future__ import annotations

from dataclasses import dataclass

from .mavlink_endpoints import mavlink as M

REFUSED_KINDS = ("unsigned", "bad_signature", "replayed", "wrong_peer")

# Unsigned frames the parser lets through with signing on; acting commands among them are
# refused later, by command id (a COMMAND_LONG may be a request or an order).
UNSIGNED_OK_IDS = frozenset({
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, M.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    M.MAVLINK_MSG_ID_MISSION_REQUEST, M.MAVLINK_MSG_ID_TIMESYNC, M.MAVLINK_MSG_ID_PING,
    M.MAVLINK_MSG_ID_SYSTEM_TIME,
})
REQUEST_ONLY_COMMANDS = frozenset({
    M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    M.MAV_CMD_GET_HOME_POSITION,
})


def unsigned_allowed(msg_id: int) -> bool:
    """The parser-level policy handed to offboard.signing.enable_signing."""
    return msg_id in UNSIGNED_OK_IDS


@dataclass
class OffboardOwner:
    """The (system, component) whose setpoints fly the vehicle, and when (s) it last sent one."""

    src: tuple[int, int]
    last_t_s: float


class TrustGate:
    """Decides whether a decoded message may act on the vehicle; counts refusals."""

    def __init__(self, sysid: int, compid: int, signing: bool, peer_sysid: int | None = None,
                 peer_compid: int | None = None):
        self.own = (sysid, compid)
        self.signing = signing
        self.peer_sysid, self.peer_compid = peer_sysid, peer_compid
        self.owner: OffboardOwner | None = None
        self.unsigned = 0      # unsigned acting frames the parser let through (commands)
        self.wrong_peer = 0

    def may_act(self, msg) -> bool:
        """Signed when signing is on, and from the configured peer (or any non-vehicle sender)."""
        if self.signing and not msg.get_signed():
            self.unsigned += 1
            return False
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == self.own or (self.peer_sysid is not None and src[0] != self.peer_sysid) or \
                (self.peer_compid is not None and src[1] != self.peer_compid):
            self.wrong_peer += 1
            return False
        return True

    def may_steer(self, msg, in_offboard: bool, t_s: float, loss_t_s: float) -> bool:
        """The offboard-owner rule for one setpoint from an already admitted sender; ``t_s`` on
        the clock COM_OF_LOSS_T is measured on."""
        owner = self.owner
        if owner is None or owner.src == (msg.get_srcSystem(), msg.get_srcComponent()):
            return True
        if in_offboard or t_s - owner.last_t_s < loss_t_s:
            self.wrong_peer += 1
            return False
        return True

    def setpoint_accepted(self, msg, t_s: float) -> None:
        """A valid setpoint from ``msg``'s sender was taken: it owns (or keeps) the stream."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.owner is None or self.owner.src != src:
            self.owner = OffboardOwner(src, t_s)
        else:
            self.owner.last_t_s = t_s


def refused_counts(gate: TrustGate, signing_counters) -> dict[str, int]:
    """Refused frames by kind over all endpoints (``signing_counters``: SigningCounters or None
    per endpoint), plus their total and the count of good signatures."""
    out = {"unsigned": gate.unsigned, "bad_signature": 0, "replayed": 0, "wrong_peer": gate.wrong_peer}
    good = 0
    for c in signing_counters:
        if c is None:
            continue
        out["unsigned"] += c.unsigned
        out["bad_signature"] += c.bad_signature
        out["replayed"] += c.replayed
        good += c.good
    out["total"] = sum(out[k] for k in REFUSED_KINDS)
    out["signed_ok"] = good
    return out


def sign_endpoints(endpoints, key: bytes) -> None:
    """Turn signing on for every endpoint (link id = its index), with the unsigned policy above."""
    for i, ep in enumerate(endpoints):
        ep.enable_signing(key, link_id=i, allow_unsigned=unsigned_allowed)
