"""Framing and telegrams of the LEGO NXT direct-command protocol, as spoken over Bluetooth (RFCOMM).

Pure: bytes in, bytes or values out, no I/O and no clock, so the link, the emulator and the tests
share one implementation (STYLE.md: the transport is a URL, the framing codec is separate).

**Framing.** Over Bluetooth every telegram is preceded by its length as 2 bytes little-endian; a
telegram is 2 to 64 bytes. Byte 0 is the type (``0x00`` direct command with reply, ``0x80`` direct
without reply, ``0x01``/``0x81`` system, ``0x02`` reply), byte 1 the opcode; a reply's byte 2 is the
status (``0x00`` success, ``0x40`` empty mailbox, ``0xBE`` unknown opcode, ``0xEC`` no active
program, ...).

**Telegrams used by the rig** (layouts after type and opcode; little-endian):

=================  ======  ===========================================  ============================================
command            opcode  request body                                 reply body (after status)
=================  ======  ===========================================  ============================================
StartProgram       0x00    file name, 20 bytes NUL-padded               --
StopProgram        0x01    --                                           --
MessageWrite       0x09    inbox (0-9), size incl. NUL, message, NUL    --
GetBatteryLevel    0x0B    --                                           u16 battery [mV]
KeepAlive          0x0D    --                                           u32 sleep time limit [ms]
GetCurrentProgram  0x11    --                                           file name, 20 bytes NUL-padded
MessageRead        0x13    remote inbox (0-19), local inbox, remove     local inbox, size incl. NUL, 59-byte field
=================  ======  ===========================================  ============================================

A :class:`Deframer` turns a byte stream, in chunks of any size, into telegrams. It never raises:
bytes that cannot start a frame are skipped and counted (``garbage_bytes``), a header announcing
more than 64 bytes is counted (``oversize``), a complete frame whose content is not a plausible
telegram is counted (``invalid``) and rescanned from its second byte. The transport calls :meth:`Deframer.idle` when no byte has arrived for an inter-frame
gap: a frame still incomplete then will never complete (``short_reads``); its first byte is dropped
and the rest rescanned, byte by byte, so that a valid frame behind a length prefix read from noise is
still delivered. That is the guarantee: noise followed by a quiet gap never costs a later valid frame.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field

MAX_TELEGRAM = 64
"""Largest telegram over Bluetooth [bytes], type and opcode included."""
MIN_TELEGRAM = 2
"""Smallest telegram: type and opcode [bytes]."""
LENGTH_PREFIX = 2
"""Bytes of the little-endian length before each telegram."""
MAX_MESSAGE = 58
"""Largest mailbox message without its NUL [bytes] (MessageWrite: 64 - type, opcode, inbox, size, NUL)."""
READ_FIELD = 59
"""Size of the message field of a MessageRead reply [bytes] (message, NUL, zero padding)."""
FILENAME_FIELD = 20
"""Size of a file-name field [bytes] (15.3 name, NUL-padded)."""
INBOXES = 10
"""Inboxes a PC may write (0-9); the program's response mailboxes are 10-19."""
MAILBOXES = 20


class TelegramType(enum.IntEnum):
    """Byte 0 of a telegram."""

    DIRECT = 0x00
    SYSTEM = 0x01
    REPLY = 0x02
    DIRECT_NO_REPLY = 0x80
    SYSTEM_NO_REPLY = 0x81


class Opcode(enum.IntEnum):
    """Byte 1: the direct commands the rig and its emulator know."""

    START_PROGRAM = 0x00
    STOP_PROGRAM = 0x01
    PLAY_TONE = 0x03
    GET_OUTPUT_STATE = 0x06
    MESSAGE_WRITE = 0x09
    GET_BATTERY_LEVEL = 0x0B
    KEEP_ALIVE = 0x0D
    GET_CURRENT_PROGRAM_NAME = 0x11
    MESSAGE_READ = 0x13


class Status(enum.IntEnum):
    """Byte 2 of a reply (the brick's error codes the rig meets)."""

    SUCCESS = 0x00
    PENDING = 0x20
    EMPTY_MAILBOX = 0x40
    REQUEST_FAILED = 0xBD
    UNKNOWN_OPCODE = 0xBE
    INSANE_PACKET = 0xBF
    OUT_OF_RANGE = 0xC0
    NO_PROGRAM = 0xEC
    ILLEGAL_SIZE = 0xED
    ILLEGAL_MAILBOX = 0xEE
    BAD_ARGUMENTS = 0xFF


_TYPES = frozenset(int(t) for t in TelegramType)

# Exact reply lengths (type, opcode, status, body) of successful replies, for plausibility checks.
_REPLY_LENGTH = {
    Opcode.START_PROGRAM: 3,
    Opcode.STOP_PROGRAM: 3,
    Opcode.MESSAGE_WRITE: 3,
    Opcode.GET_BATTERY_LEVEL: 5,
    Opcode.KEEP_ALIVE: 7,
    Opcode.GET_CURRENT_PROGRAM_NAME: 3 + FILENAME_FIELD,
    Opcode.MESSAGE_READ: 3 + 2 + READ_FIELD,
}
# Exact request lengths of the direct commands whose layout is fixed.
_REQUEST_LENGTH = {
    Opcode.START_PROGRAM: 2 + FILENAME_FIELD,
    Opcode.STOP_PROGRAM: 2,
    Opcode.GET_BATTERY_LEVEL: 2,
    Opcode.KEEP_ALIVE: 2,
    Opcode.GET_CURRENT_PROGRAM_NAME: 2,
    Opcode.MESSAGE_READ: 5,
}


class CodecError(ValueError):
    """A telegram cannot be built or parsed; the message names the byte or field."""


def frame(telegram: bytes) -> bytes:
    """Length-prefixed bytes of one telegram, as sent over Bluetooth."""
    n = len(telegram)
    if not MIN_TELEGRAM <= n <= MAX_TELEGRAM:
        raise CodecError(f"telegram length {n}: must be {MIN_TELEGRAM}..{MAX_TELEGRAM} bytes")
    return struct.pack("<H", n) + bytes(telegram)


def plausible(telegram: bytes) -> bool:
    """Whether bytes could be a telegram: known type, and the exact length where the opcode fixes it."""
    n = len(telegram)
    if n < MIN_TELEGRAM or n > MAX_TELEGRAM or telegram[0] not in _TYPES:
        return False
    kind, op = telegram[0], telegram[1]
    if kind == TelegramType.REPLY:
        if n < 3:
            return False
        want = _REPLY_LENGTH.get(op)
        # a failed request may be answered by type, opcode and status alone
        return want is None or n == want or (n == 3 and telegram[2] != Status.SUCCESS)
    if kind in (TelegramType.DIRECT, TelegramType.DIRECT_NO_REPLY):
        if op == Opcode.MESSAGE_WRITE:
            return n >= 5 and telegram[3] == n - 4 and telegram[-1] == 0
        want = _REQUEST_LENGTH.get(op)
        return want is None or n == want
    return True


@dataclass
class DeframerStats:
    """Counters of a :class:`Deframer` (all since creation)."""

    frames: int = 0
    """Telegrams delivered."""
    bytes_in: int = 0
    """Bytes fed."""
    garbage_bytes: int = 0
    """Bytes skipped while resynchronising."""
    oversize: int = 0
    """Headers announcing more than 64 bytes (or fewer than 2)."""
    invalid: int = 0
    """Complete frames whose content was no plausible telegram (rescanned from their second byte)."""
    short_reads: int = 0
    """Times the stream went idle with an incomplete frame pending."""

    @property
    def errors(self) -> int:
        """Everything but delivered frames."""
        return self.garbage_bytes + self.oversize + self.invalid + self.short_reads


@dataclass
class Deframer:
    """Incremental deframer: ``feed(chunk) -> [telegram, ...]``; never raises, counts what it skips."""

    stats: DeframerStats = field(default_factory=DeframerStats)
    _buf: bytearray = field(default_factory=bytearray)

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Append bytes; return every telegram completed by them, in stream order."""
        self.stats.bytes_in += len(data)
        self._buf += data
        return self._scan()

    def idle(self) -> list[bytes]:
        """The stream has been quiet for an inter-frame gap: resolve what is pending.

        Nothing more is coming for an incomplete frame, so its first byte is garbage: skip it and
        rescan, until the buffer is empty. Returns the telegrams found in the rest.
        """
        out: list[bytes] = []
        if self._buf:
            self.stats.short_reads += 1
        while self._buf:
            self._skip(1)
            out += self._scan()
        return out

    def _scan(self) -> list[bytes]:
        out: list[bytes] = []
        buf = self._buf
        while len(buf) >= LENGTH_PREFIX + 1:
            n = buf[0] | (buf[1] << 8)
            if n > MAX_TELEGRAM or n < MIN_TELEGRAM:
                self.stats.oversize += 1
                self._skip(1)
                continue
            if buf[2] not in _TYPES:
                self._skip(1)
                continue
            if len(buf) < LENGTH_PREFIX + n:
                break
            telegram = bytes(buf[LENGTH_PREFIX:LENGTH_PREFIX + n])
            if not plausible(telegram):
                self.stats.invalid += 1
                self._skip(1)
                continue
            del buf[:LENGTH_PREFIX + n]
            self.stats.frames += 1
            out.append(telegram)
        return out

    def _skip(self, n: int) -> None:
        self.stats.garbage_bytes += n
        del self._buf[:n]


# --- requests ---------------------------------------------------------------------------------


def _direct(opcode: Opcode, body: bytes = b"", reply: bool = True) -> bytes:
    kind = TelegramType.DIRECT if reply else TelegramType.DIRECT_NO_REPLY
    return bytes((kind, opcode)) + body


def _check_inbox(inbox: int, what: str, limit: int) -> None:
    if not 0 <= inbox < limit:
        raise CodecError(f"{what} {inbox}: must be 0..{limit - 1}")


def _filename(name: str) -> bytes:
    raw = name.encode("ascii")
    if not 1 <= len(raw) <= FILENAME_FIELD - 1 or b"\0" in raw:
        raise CodecError(f"file name {name!r}: 1..{FILENAME_FIELD - 1} ASCII characters without NUL")
    return raw.ljust(FILENAME_FIELD, b"\0")


def message_write(inbox: int, message: bytes, reply: bool = False) -> bytes:
    """MessageWrite (0x09) of ``message`` (<= 58 bytes, NUL appended) to ``inbox`` 0-9.

    Without reply (type 0x80) by default: set-points are fire-and-forget, the next one follows.
    """
    _check_inbox(inbox, "MessageWrite inbox", INBOXES)
    if len(message) > MAX_MESSAGE:
        raise CodecError(f"MessageWrite message: {len(message)} bytes, at most {MAX_MESSAGE}")
    if b"\0" in message:
        raise CodecError(f"MessageWrite message: NUL at byte {message.index(0)}; the brick reads strings")
    return _direct(Opcode.MESSAGE_WRITE, bytes((inbox, len(message) + 1)) + message + b"\0", reply)


def message_read(remote_inbox: int, local_inbox: int = 0, remove: bool = True) -> bytes:
    """MessageRead (0x13) of the oldest message in ``remote_inbox`` 0-19 (10-19: the program's responses)."""
    _check_inbox(remote_inbox, "MessageRead remote inbox", MAILBOXES)
    _check_inbox(local_inbox, "MessageRead local inbox", INBOXES)
    return _direct(Opcode.MESSAGE_READ, bytes((remote_inbox, local_inbox, 1 if remove else 0)))


def keep_alive() -> bytes:
    """KeepAlive (0x0D): resets the brick's sleep timer; the reply carries the sleep time limit."""
    return _direct(Opcode.KEEP_ALIVE)


def get_battery_level() -> bytes:
    """GetBatteryLevel (0x0B); the reply carries the battery voltage [mV]."""
    return _direct(Opcode.GET_BATTERY_LEVEL)


def start_program(name: str) -> bytes:
    """StartProgram (0x00) of the file ``name`` (e.g. ``rig.rxe``)."""
    return _direct(Opcode.START_PROGRAM, _filename(name))


def stop_program() -> bytes:
    """StopProgram (0x01)."""
    return _direct(Opcode.STOP_PROGRAM)


@dataclass(frozen=True)
class Command:
    """A parsed request (brick side)."""

    opcode: int
    reply_required: bool
    system: bool
    body: bytes


def parse_command(telegram: bytes) -> Command:
    """Type and opcode of a request; :class:`CodecError` naming byte 0 if it is a reply or unknown type."""
    if len(telegram) < MIN_TELEGRAM:
        raise CodecError(f"telegram of {len(telegram)} bytes: needs type (byte 0) and opcode (byte 1)")
    kind = telegram[0]
    if kind not in _TYPES or kind == TelegramType.REPLY:
        raise CodecError(f"byte 0 (type) = {kind:#04x}: not a request")
    return Command(telegram[1], not kind & 0x80, bool(kind & 0x01), bytes(telegram[2:]))


@dataclass(frozen=True)
class MessageWriteRequest:
    inbox: int
    message: bytes
    """Without the trailing NUL."""


def parse_message_write(body: bytes) -> MessageWriteRequest:
    """Body of a MessageWrite request; :class:`CodecError` naming the byte (offsets in the telegram)."""
    if len(body) < 3:
        raise CodecError(f"MessageWrite of {len(body) + 2} bytes: needs inbox (byte 2), size (byte 3), NUL")
    inbox, size = body[0], body[1]
    if size < 1 or size > MAX_MESSAGE + 1:
        raise CodecError(f"byte 3 (size) = {size}: must be 1..{MAX_MESSAGE + 1}")
    if len(body) != 2 + size:
        raise CodecError(f"byte 3 (size) = {size}: telegram carries {len(body) - 2} message bytes")
    if body[-1] != 0:
        raise CodecError(f"byte {len(body) + 1} = {body[-1]:#04x}: the message must end with NUL")
    return MessageWriteRequest(inbox, bytes(body[2:-1]))


@dataclass(frozen=True)
class MessageReadRequest:
    remote_inbox: int
    local_inbox: int
    remove: bool


def parse_message_read(body: bytes) -> MessageReadRequest:
    """Body of a MessageRead request."""
    if len(body) != 3:
        raise CodecError(f"MessageRead of {len(body) + 2} bytes: must be 5 (remote inbox, local inbox, remove)")
    return MessageReadRequest(body[0], body[1], body[2] != 0)


def parse_filename(field_bytes: bytes) -> str:
    """A NUL-padded file-name field; :class:`CodecError` naming the byte when it is not ASCII."""
    raw = field_bytes.split(b"\0", 1)[0]
    try:
        return raw.decode("ascii")
    except UnicodeDecodeError as exc:
        raise CodecError(f"file name byte {exc.start}: {raw[exc.start]:#04x} is not ASCII") from None


# --- replies ------------------------------------------------------------------------------------


def reply(opcode: int, status: int, body: bytes = b"") -> bytes:
    """A reply telegram (brick side): type 0x02, opcode, status, body."""
    return bytes((TelegramType.REPLY, opcode, status)) + body


def message_read_body(local_inbox: int, message: bytes | None) -> bytes:
    """The body of a MessageRead reply after its status: local inbox, size (incl. NUL; 0 when there is
    no message, as in every error reply), the 59-byte field zero-padded."""
    if message is None:
        return bytes((local_inbox, 0)) + bytes(READ_FIELD)
    if len(message) > MAX_MESSAGE:
        raise CodecError(f"MessageRead reply message: {len(message)} bytes, at most {MAX_MESSAGE}")
    return bytes((local_inbox, len(message) + 1)) + (message + b"\0").ljust(READ_FIELD, b"\0")


def message_read_reply(status: int, local_inbox: int, message: bytes | None) -> bytes:
    """MessageRead reply telegram (:func:`message_read_body` after the status)."""
    return reply(Opcode.MESSAGE_READ, status, message_read_body(local_inbox, message))


@dataclass(frozen=True)
class Reply:
    """A parsed reply (host side)."""

    opcode: int
    status: int
    body: bytes
    """Bytes after the status."""

    @property
    def ok(self) -> bool:
        return self.status == Status.SUCCESS


def is_reply(telegram: bytes) -> bool:
    return len(telegram) >= 3 and telegram[0] == TelegramType.REPLY


def parse_reply(telegram: bytes) -> Reply:
    """Opcode, status and body of a reply; :class:`CodecError` naming byte 0 when it is none."""
    if len(telegram) < 3:
        raise CodecError(f"reply of {len(telegram)} bytes: needs type, opcode and status (bytes 0-2)")
    if telegram[0] != TelegramType.REPLY:
        raise CodecError(f"byte 0 (type) = {telegram[0]:#04x}: not a reply (0x02)")
    return Reply(telegram[1], telegram[2], bytes(telegram[3:]))


def _body(r: Reply, opcode: Opcode, size: int) -> bytes:
    if r.opcode != opcode:
        raise CodecError(f"byte 1 (opcode) = {r.opcode:#04x}: expected {opcode.name} ({int(opcode):#04x})")
    if len(r.body) < size:
        raise CodecError(f"{opcode.name} reply body of {len(r.body)} bytes (from byte 3): needs {size}")
    return r.body


def battery_mv(r: Reply) -> int:
    """Battery voltage [mV] of a GetBatteryLevel reply (bytes 3-4)."""
    return struct.unpack_from("<H", _body(r, Opcode.GET_BATTERY_LEVEL, 2))[0]


def sleep_limit_ms(r: Reply) -> int:
    """Sleep time limit [ms] of a KeepAlive reply (bytes 3-6)."""
    return struct.unpack_from("<I", _body(r, Opcode.KEEP_ALIVE, 4))[0]


def read_message(r: Reply) -> tuple[int, bytes]:
    """``(local inbox, message without NUL)`` of a successful MessageRead reply."""
    body = _body(r, Opcode.MESSAGE_READ, 2)
    size = body[1]
    if size > READ_FIELD or len(body) < 2 + size:
        raise CodecError(f"byte 4 (size) = {size}: the reply carries {len(body) - 2} field bytes")
    msg = body[2:2 + size]
    return body[0], msg[:-1] if msg.endswith(b"\0") else msg
