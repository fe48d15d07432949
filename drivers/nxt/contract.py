"""The rig's mailbox contract with the on-brick program (``brick/rig.nxc``), defined once.

The host writes ASCII messages to the brick's inboxes with MessageWrite and reads the program's
telemetry from response mailbox 10 with MessageRead. ASCII because the brick program reads a
mailbox as a string, and a NUL inside binary data would end it; a tag letter, then signed decimal
integers separated by single spaces, each an exact integer scaling of a physical value:

========  =====  =========  ================================================================
message   inbox  direction  fields after the tag (units; range)
========  =====  =========  ================================================================
``R``     0      to brick   seq; alpha_e [mrad]; beta3e [mrad]; beta2e [mrad];
                            L_beta3 [1e-3]; L_beta2 [1e-3]; v [mm/s]
                            -- brick inner loop: the brick runs (11) at 100 Hz on its sensors
``S``     1      to brick   seq; alpha [mrad]; v [mm/s] -- host inner loop: steer to alpha
``C``     2      to brick   seq; watchdog [ms] -- configuration, sent on connect and restart
``T``     10     to host    seq; cmd_seq; beta3 [mrad]; beta2 [mrad]; alpha [mrad]; v [mm/s];
                            battery [mV]; flags; boot -- one per message the program receives
========  =====  =========  ================================================================

``seq`` counts 0..99999 and wraps. ``cmd_seq`` is the seq of the last R or S message the program
applied (-1 before the first). ``boot`` is a number the program draws at start (0..9999): a change
tells the host the program restarted. ``flags``: bit 0 watchdog (motors stopped: no message for the
watchdog time), bit 1 brick loop (the last set-point was R), bit 2 sensor error (an angle sensor
did not answer), bit 3 steering saturated at its limit. Every message fits the 58 bytes of a
MessageWrite (checked at import).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .codec import MAX_MESSAGE

INBOX_REF = 0
"""Inbox of ``R`` messages (references and gains for the brick's inner loop)."""
INBOX_STEER = 1
"""Inbox of ``S`` messages (steering angle from the host's inner loop)."""
INBOX_CONFIG = 2
"""Inbox of ``C`` messages (configuration)."""
OUTBOX_TELEMETRY = 10
"""Response mailbox of ``T`` messages (NXC ``SendResponseString(0, ...)`` writes mailbox 10)."""
SEQ_MODULO = 100_000
"""Sequence numbers count modulo this."""

FLAG_WATCHDOG = 1
FLAG_BRICK_LOOP = 2
FLAG_SENSOR_ERROR = 4
FLAG_SATURATED = 8


class ContractError(ValueError):
    """A message does not follow the contract; the text names the message and the field."""


@dataclass(frozen=True)
class Field:
    """One integer field of a message: ``wire = round(value * scale)`` within ``[lo, hi]``."""

    name: str
    unit: str
    scale: float
    lo: int
    hi: int
    doc: str

    def width(self) -> int:
        """Longest decimal text of the field [characters]."""
        return max(len(str(self.lo)), len(str(self.hi)))


_SEQ = Field("seq", "1", 1.0, 0, SEQ_MODULO - 1, "message sequence number, wraps at 100000")
_MRAD = 1000.0
_MMPS = 1000.0


@dataclass(frozen=True)
class MessageSpec:
    """A message kind: tag letter, mailbox, fields."""

    tag: str
    mailbox: int
    fields: tuple[Field, ...]
    doc: str

    @property
    def max_length(self) -> int:
        """Longest encoded message [bytes], without the NUL."""
        return len(self.tag) + sum(1 + f.width() for f in self.fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)


REF = MessageSpec("R", INBOX_REF, (
    _SEQ,
    Field("alpha_e", "mrad", _MRAD, -1571, 1571, "scheduled steering alpha_e of (11)"),
    Field("beta3e", "mrad", _MRAD, -1571, 1571, "equilibrium trailer angle beta3e (6)"),
    Field("beta2e", "mrad", _MRAD, -1571, 1571, "equilibrium dolly angle beta2e (7)"),
    Field("L_beta3", "1e-3", 1000.0, -99999, 99999, "gain L(alpha_e) on beta3 - beta3e"),
    Field("L_beta2", "1e-3", 1000.0, -99999, 99999, "gain L(alpha_e) on beta2 - beta2e"),
    Field("v", "mm/s", _MMPS, -2000, 2000, "truck rear-axle speed, negative reversing"),
), "brick inner loop: the program applies (11) at 100 Hz with these references and gains")

STEER = MessageSpec("S", INBOX_STEER, (
    _SEQ,
    Field("alpha", "mrad", _MRAD, -1571, 1571, "steering angle to apply"),
    Field("v", "mm/s", _MMPS, -2000, 2000, "truck rear-axle speed, negative reversing"),
), "host inner loop: the program steers to alpha directly")

CONFIG = MessageSpec("C", INBOX_CONFIG, (
    _SEQ,
    Field("watchdog", "ms", 1.0, 20, 60000, "stop the motors when no message arrived for this long"),
), "configuration of the program; sent on connect and after a restart")

TELEMETRY = MessageSpec("T", OUTBOX_TELEMETRY, (
    _SEQ,
    Field("cmd_seq", "1", 1.0, -1, SEQ_MODULO - 1, "seq of the last R or S applied, -1 before the first"),
    Field("beta3", "mrad", _MRAD, -3142, 3142, "measured trailer angle beta3"),
    Field("beta2", "mrad", _MRAD, -3142, 3142, "measured dolly angle beta2"),
    Field("alpha", "mrad", _MRAD, -1571, 1571, "steering angle the program commands"),
    Field("v", "mm/s", _MMPS, -2000, 2000, "speed the program commands (0 when stopped)"),
    Field("battery", "mV", 1.0, 0, 9999, "battery voltage"),
    Field("flags", "1", 1.0, 0, 15, "bit 0 watchdog, 1 brick loop, 2 sensor error, 3 saturated"),
    Field("boot", "1", 1.0, 0, 9999, "drawn at program start; a change means a restart"),
), "telemetry: one per message the program receives, and one when the watchdog trips")

MESSAGES: tuple[MessageSpec, ...] = (REF, STEER, CONFIG, TELEMETRY)
BY_TAG = {m.tag: m for m in MESSAGES}

for _m in MESSAGES:
    if _m.max_length > MAX_MESSAGE:
        raise ContractError(f"message {_m.tag}: up to {_m.max_length} bytes, a mailbox holds {MAX_MESSAGE}")


def to_wire(spec: MessageSpec, f: Field, value: float) -> int:
    """Scale and round one value; :class:`ContractError` naming the field if not finite or out of range."""
    if not math.isfinite(value):
        raise ContractError(f"{spec.tag}.{f.name}: {value} is not finite")
    wire = int(round(value * f.scale))
    if not f.lo <= wire <= f.hi:
        raise ContractError(f"{spec.tag}.{f.name}: {value} [{f.unit}/{f.scale:g}] -> {wire} outside [{f.lo}, {f.hi}]")
    return wire


def encode(spec: MessageSpec, **values: float) -> bytes:
    """ASCII message of ``spec`` from physical values (radians, metres per second, milliseconds...).

    Field names as in the spec; angles in rad and speeds in m/s are scaled to mrad and mm/s here.
    """
    missing = [f.name for f in spec.fields if f.name not in values]
    extra = sorted(set(values) - set(spec.names))
    if missing or extra:
        raise ContractError(f"{spec.tag}: missing fields {missing}, unknown fields {extra}")
    parts = [spec.tag] + [str(to_wire(spec, f, values[f.name])) for f in spec.fields]
    return " ".join(parts).encode("ascii")


def decode_wire(data: bytes) -> tuple[MessageSpec, tuple[int, ...]]:
    """Tag and integer fields of a message, checked against the contract."""
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ContractError(f"message byte {exc.start} = {data[exc.start]:#04x}: not ASCII") from None
    parts = text.split(" ")
    spec = BY_TAG.get(parts[0])
    if spec is None:
        raise ContractError(f"message tag {parts[0][:8]!r}: unknown; known: {', '.join(BY_TAG)}")
    if len(parts) - 1 != len(spec.fields):
        raise ContractError(f"{spec.tag}: {len(parts) - 1} fields, expected {len(spec.fields)} ({', '.join(spec.names)})")
    wire = []
    for f, p in zip(spec.fields, parts[1:]):
        try:
            v = int(p, 10)
        except ValueError:
            raise ContractError(f"{spec.tag}.{f.name}: {p[:12]!r} is not a decimal integer") from None
        if not f.lo <= v <= f.hi:
            raise ContractError(f"{spec.tag}.{f.name}: {v} outside [{f.lo}, {f.hi}]")
        wire.append(v)
    return spec, tuple(wire)


def values(spec: MessageSpec, wire: tuple[int, ...]) -> dict[str, float]:
    """Physical values (rad, m/s, ms, mV; integers as floats) of a message's integer fields: each
    divided by its scale, as rig.nxc divides."""
    return {f.name: w / f.scale for f, w in zip(spec.fields, wire)}


def decode(data: bytes) -> tuple[MessageSpec, dict[str, float]]:
    """Tag and physical values (:func:`values`) of a message."""
    spec, wire = decode_wire(data)
    return spec, values(spec, wire)


def seq_after(a: int, b: int) -> int:
    """How many steps ``b`` is after ``a`` modulo :data:`SEQ_MODULO`, in (-modulo/2, modulo/2]."""
    d = (b - a) % SEQ_MODULO
    return d - SEQ_MODULO if d > SEQ_MODULO // 2 else d


def markdown_table() -> str:
    """The contract as a Markdown table (docs/drivers.md is checked against it by a test)."""
    rows = ["| message | mailbox | field | unit | scale | range | meaning |", "|---|---|---|---|---|---|---|"]
    for m in MESSAGES:
        for i, f in enumerate(m.fields):
            head = (f"`{m.tag}`", str(m.mailbox)) if i == 0 else ("", "")
            rows.append(f"| {head[0]} | {head[1]} | `{f.name}` | {f.unit} | {f.scale:g} | {f.lo}..{f.hi} | {f.doc} |")
    return "\n".join(rows)
