"""MCAP writing and reading shared by the logger, reports, replay and tests.

Writing (:class:`RunWriter`): one channel per Zenoh key (the topic), message encoding ``json``, its
schema the message's JSON Schema (encoding ``jsonschema``) named after the versioned message name
(``rig.MocapFrame.v1``), byte for byte the file committed under ``rigcore/schemas/``; Foxglove and
``rerun mcap`` open such files. Chunks are small (64 KiB at most; no message indexes) and :meth:`RunWriter.flush`
closes the chunk in progress, so a killed writer loses at most what came after its last flush
(docs/facts.md §4). The summary and indexes are written by :meth:`RunWriter.finish` only; after a failed write
(a full disk) :meth:`RunWriter.abandon` cuts the file back to where its last flush ended, so it reads as
a file cut there.

Reading (:func:`read_messages`) goes front to back with the non-seeking reader, so it reads a
complete file and one cut short by a crash alike; afterwards :attr:`MessageStream.end` says whether
the file was complete and, if not, where it ended. :func:`read_metadata` and :func:`read_attachments`
use the summary of a complete file and scan a cut one.

Decompression is bounded (:class:`DecompressionLimits`, shared with the report's reader): a chunk may
say, or decompress to, a gigabyte of zeros in a few kilobytes of zstd. A chunk over the bound per
chunk, one that decompresses to more than its header says, and one that would take the file's
decompressed bytes past a multiple of its size are refused, naming the chunk's byte, before anything
is allocated for them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Iterable, Iterator, Literal, Mapping, NamedTuple

import msgspec
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.data_stream import RecordBuilder
from mcap.records import Attachment, Channel, Chunk, ChunkIndex, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

from . import msgs
from .config import ConfigError
from .schemas import schema_bytes

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
"""Begins and ends every MCAP file; a file without it at the end was not finished."""
PROFILE = "rig"
"""MCAP header profile of the rig's recordings."""
LIBRARY = "trailer-rig"

Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class _RawRecord(NamedTuple):
    """A record already encoded: what :class:`PackedChunkIndexes` hands back to the writer's ``finish``."""

    data: bytes

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


class PackedChunkIndexes:
    """The writer's list of chunk indexes, kept as their encoded records in one buffer.

    mcap's ``Writer`` keeps a :class:`ChunkIndex` object per chunk until ``finish`` (an object, nine ints
    and a dict: about 280 bytes, measured by ``tests/test_logger.py``). The logger closes a chunk every
    flush, four a second, so that was 4 MB an hour of the rig. Encoded, a chunk index is 74 bytes (no
    message indexes), and ``finish`` writes the same bytes as before. Only ``append`` and iteration are used
    by the writer (mcap pinned in pyproject.toml; ``tests/test_logger.py`` checks both files equal).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._count = 0

    def append(self, index: ChunkIndex) -> None:
        builder = RecordBuilder()
        index.write(builder)
        self._buf += builder.end()
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[_RawRecord]:
        # each record is its opcode (1 byte), its length (u64) and that many bytes
        start = 0
        while start < len(self._buf):
            end = start + 9 + int.from_bytes(self._buf[start + 1:start + 9], "little")
            yield _RawRecord(bytes(self._buf[start:end]))
            start = end

    @property
    def nbytes(self) -> int:
        """Bytes held for the indexes."""
        return len(self._buf)


class RunWriter:
    """An MCAP recording of rig messages: ``start`` on construction, ``write`` per message, ``finish`` once.

    ``output`` is a path (opened here and closed by :meth:`finish`) or a binary stream (left open).
    ``chunk_size_bytes`` bounds a chunk's uncompressed size [bytes]. Not thread-safe: one writer thread.
    """

    def __init__(self, output: str | os.PathLike | IO[bytes], *, chunk_size_bytes: int = 64 * 1024,
                 compression: Compression = "zstd", profile: str = PROFILE):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression {compression!r}: unknown; valid: {', '.join(_COMPRESSION)}")
        self.path: Path | None = None
        """The file written (None for a stream given by the caller)."""
        if isinstance(output, (str, os.PathLike)):
            self.path = Path(output)
            self._stream: IO[bytes] = open(output, "wb")
            self._owns_stream = True
        else:
            self._stream = output
            self._owns_stream = False
        # no message indexes: the writer keeps every chunk's index in memory until finish(), and with a
        # message index per channel that was 2.6 KB a chunk (46 MB an hour of the rig); readers find the
        # messages through the chunk indexes alone
        self._writer = Writer(self._stream, chunk_size=chunk_size_bytes, compression=_COMPRESSION[compression],
                              index_types=IndexType.ALL & ~IndexType.MESSAGE)
        self.chunk_indexes = PackedChunkIndexes()
        """The chunk indexes so far, packed (the writer's own list would grow about 280 bytes a chunk)."""
        self._writer._Writer__chunk_indices = self.chunk_indexes
        self._writer.start(profile=profile, library=LIBRARY)
        self._schema_ids: dict[type[msgs.Msg], int] = {}
        self._channel_ids: dict[str, int] = {}
        self._unflushed = 0
        self.message_count = 0
        """Messages written so far."""
        self.flushed_count = 0
        """Messages handed to the operating system by the last :meth:`flush` (they survive a kill)."""
        self.flushed_bytes = 0
        """Where the last complete :meth:`flush` ended [bytes]: whole records up to there."""
        self.finished = False

    def channel(self, key: str, cls: type[msgs.Msg]) -> int:
        """The channel id of ``key`` (registered with its schema on first use)."""
        cid = self._channel_ids.get(key)
        if cid is None:
            sid = self._schema_ids.get(cls)
            if sid is None:
                sid = self._writer.register_schema(name=msgs.schema_name(cls), encoding="jsonschema",
                                                   data=schema_bytes(cls))
                self._schema_ids[cls] = sid
            cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=sid)
            self._channel_ids[key] = cid
        return cid

    def write(self, key: str, cls: type[msgs.Msg], data: bytes, log_time_ns: int, publish_time_ns: int,
              seq: int = 0) -> None:
        """Record an encoded message of type ``cls`` on ``key``.

        ``log_time_ns``: when it was received [ns; wall clock]; ``publish_time_ns``: its ``stamp_ns``
        [ns; rig clock]; ``seq``: its sequence number (stored modulo 2**32, as MCAP's field is 32 bit).
        """
        self._writer.add_message(self.channel(key, cls), log_time=log_time_ns, data=data,
                                 publish_time=publish_time_ns, sequence=seq & 0xFFFFFFFF)
        self.message_count += 1
        self._unflushed += 1

    def write_message(self, key: str, msg: msgs.Msg, log_time_ns: int) -> None:
        """Encode and record ``msg`` (publish time = its ``stamp_ns``)."""
        self.write(key, type(msg), msgs.encode(msg), log_time_ns, msg.stamp_ns, msg.seq)

    def add_metadata(self, name: str, data: Mapping[str, object]) -> None:
        """A metadata record; values that are not strings are stored as JSON."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str, *, log_time_ns: int,
                       create_time_ns: int = 0) -> None:
        """Attach a file (``create_time_ns`` 0 when unknown) [ns; wall clock]."""
        self._writer.add_attachment(create_time=create_time_ns, log_time=log_time_ns, name=name,
                                    media_type=media_type, data=data)

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the operating system (no fsync)."""
        if self._unflushed:
            self._writer.flush()
            self._unflushed = 0
            self.flushed_count = self.message_count
        else:
            self._stream.flush()
        self.flushed_bytes = self._stream.tell()

    def finish(self) -> None:
        """Write the summary and indexes, flush, and close a file opened here; idempotent."""
        if self.finished:
            return
        self.finished = True
        try:
            self._writer.finish()
            self._stream.flush()
            self.flushed_count = self.message_count
        finally:
            if self._owns_stream:
                self._stream.close()

    def abandon(self) -> None:
        """After a failed write: close the file without its summary and cut it back to the end of the
        last complete :meth:`flush`, so it reads as a file cut there (a write that failed half-way leaves
        part of a record; the buffered rest would be written after it on close). Idempotent; a stream
        given by the caller is left as it is."""
        if self.finished:
            return
        self.finished = True
        if not self._owns_stream:
            return
        with contextlib.suppress(OSError):
            # closing tries the buffered bytes once more; whatever it manages is cut off below
            self._stream.close()
        with contextlib.suppress(OSError):
            os.truncate(self.path, self.flushed_bytes)

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.finish()


class RecordingError(ValueError):
    """A recording that cannot be read on: the message names the file, the byte and the cause (one line)."""


MIN_DECOMPRESSED_BYTES = 16 * 2**20
"""A file may always decompress to this much, however small it is [bytes] (the bound relative to its
size would refuse a small file of large chunks)."""
_LIMIT_RANGES = {"chunk_bytes": (64 * 2**10, 2**30), "ratio": (2.0, 10_000.0), "total_bytes": (16 * 2**20, 2**40)}


@dataclass(frozen=True)
class DecompressionLimits:
    """What the chunks of a recording may decompress to (a zstd "bomb": 1 GiB of zeros is 32 KB).

    The rig's recordings decompress to 2 to 12 times their size (a file of nothing but identical
    commands: 15), in chunks of 64 KiB (mcap's writer: 1 MiB). Each field is range-checked
    (:class:`~rigcore.config.ConfigError` naming it).
    """

    chunk_bytes: int = 64 * 2**20
    """Largest uncompressed chunk [bytes], 64 KiB to 1 GiB."""
    ratio: float = 100.0
    """A file's chunks decompress to at most this many times the file's size (at least
    :data:`MIN_DECOMPRESSED_BYTES`) [1], 2 to 10 000."""
    total_bytes: int = 16 * 2**30
    """... and to at most this many bytes, whatever the file's size [bytes], 16 MiB to 1 TiB (16 GiB:
    35 hours of the rig's recording)."""

    def __post_init__(self):
        for name, (lo, hi) in _LIMIT_RANGES.items():
            v = getattr(self, name)
            kinds = (int, float) if name == "ratio" else (int,)
            if isinstance(v, bool) or not isinstance(v, kinds) or not lo <= v <= hi:  # NaN fails too
                kind = "a number" if name == "ratio" else "an integer"
                raise ConfigError(f"decompression limit {name} = {v!r}: must be {kind} in [{lo:g}, {hi:g}]")

    def total_for(self, file_bytes: int) -> int:
        """The most the chunks of a file of ``file_bytes`` may decompress to [bytes]."""
        return int(min(self.total_bytes, max(MIN_DECOMPRESSED_BYTES, math.floor(self.ratio * max(file_bytes, 0)))))

    def refuse(self, usize: int, inflated: int, budget: int) -> str | None:
        """Why a chunk whose header says ``usize`` bytes uncompressed is not decompressed after ``inflated``
        bytes of the file's ``budget`` (:meth:`total_for`); None if it may be."""
        if not 0 <= usize <= self.chunk_bytes:
            return (f"its header says {usize % 2**64} bytes uncompressed, more than the bound of {self.chunk_bytes} "
                    "bytes per chunk (a decompression bomb, or damage)")
        if inflated + usize > budget:
            return (f"it would take the decompressed bytes of the file to {inflated + usize}, more than their bound of "
                    f"{budget} ({self.ratio:g} times the file's size, at least {MIN_DECOMPRESSED_BYTES}, at most "
                    f"{self.total_bytes}: a decompression bomb, or damage)")
        return None


class InflateError(ValueError):
    """A chunk's records do not decompress to its header's size; the message says how (``does not
    decompress (...)``, ``decompresses to more than the N bytes its header says``)."""


def inflate(data: bytes | memoryview, compression: str, usize: int, zstd=None) -> bytes | memoryview:
    """The records of a chunk (``compression`` ``zstd``, ``lz4`` or ``""``) whose header says ``usize`` bytes
    uncompressed: never more than ``usize + 1`` bytes are made, whatever the data says (check ``usize``
    with :meth:`DecompressionLimits.refuse` first). ``zstd``: a ``ZstdDecompressor`` to reuse. Raises
    :class:`InflateError` if the result is not ``usize`` bytes; other codecs ``ValueError``."""
    if compression == "":
        raw = data
    elif compression == "zstd":
        import zstandard

        dctx = zstd if zstd is not None else zstandard.ZstdDecompressor()
        try:
            # a frame that declares its size gets it allocated at once: compare it with the header's first
            declared = zstandard.frame_content_size(data)
            if declared > usize:
                raise InflateError(f"decompresses to more than the {usize} bytes its header says (its zstd frame "
                                   f"declares {declared})")
            if declared not in (-1, usize):
                raise ValueError(f"its zstd frame declares {declared} bytes, its header {usize}")
            raw = dctx.decompress(data, max_output_size=usize)
        except InflateError:
            raise
        except Exception as exc:  # noqa: BLE001 - zstandard raises its own error types
            # a frame without its size that goes on past the header's (a lying header) fails the same way
            # as damage: tell them apart by decompressing one byte more, at most
            bigger = False
            with contextlib.suppress(Exception), dctx.stream_reader(data) as r:
                bigger = len(r.read(usize + 1)) > usize
            if bigger:
                raise InflateError(f"decompresses to more than the {usize} bytes its header says") from None
            raise InflateError(f"does not decompress ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
    elif compression == "lz4":
        import lz4.frame

        try:
            d = lz4.frame.LZ4FrameDecompressor()
            raw = d.decompress(data, max_length=usize + 1)
            eof = d.eof
        except Exception as exc:  # noqa: BLE001 - lz4 raises RuntimeError and its own
            raise InflateError(f"does not decompress ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
        if len(raw) > usize:
            raise InflateError(f"decompresses to more than the {usize} bytes its header says")
        if not eof:
            raise InflateError("does not decompress (ValueError: the lz4 frame ends early)")
    else:
        raise InflateError(f"does not decompress (its compression {compression!r} is not one of zstd, lz4 or none)")
    if len(raw) != usize:
        raise InflateError(f"decompressed to {len(raw)} bytes, its header says {usize}")
    return raw


class Record(NamedTuple):
    """One message read back from a recording."""

    topic: str
    """The Zenoh key it was published on."""
    schema_name: str
    log_time_ns: int
    """When the logger received it [ns; wall clock]."""
    publish_time_ns: int
    """The message's ``stamp_ns`` [ns; rig clock]."""
    message: msgs.Msg


@dataclass(frozen=True)
class ReadEnd:
    """How reading a recording ended."""

    complete: bool
    """The file ended with its footer: :meth:`RunWriter.finish` ran."""
    messages: int
    """Messages read."""
    good_bytes: int
    """Where the last complete record read ended [bytes from the start]."""
    file_bytes: int
    """Size of the file [bytes]."""
    last_log_time_ns: int | None
    """Log time of the last message read [ns]."""
    error: str = ""
    """Why reading stopped early (a cut file: ``EndOfFile``)."""

    def __str__(self) -> str:
        if self.complete:
            return f"complete, {self.messages} messages"
        return (f"cut short: {self.messages} messages, the last complete record ends at byte {self.good_bytes} "
                f"of {self.file_bytes} ({self.error})")


class _ExactReader:
    """A binary file whose short reads raise ``EndOfFile``.

    mcap's parsers unpack whatever a read returns, so a file cut inside a record fails with
    ``struct.error`` or a decompression error depending on where the cut is; this makes every cut an
    ``EndOfFile`` and leaves other errors (real corruption) loud.
    """

    def __init__(self, f: IO[bytes]):
        self._f = f

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and n > 0 and len(data) < n:
            raise EndOfFile()
        return data


class MessageStream:
    """Iterable of :class:`Record` of a recording, front to back; :attr:`end` is set once it is exhausted."""

    def __init__(self, path: str | os.PathLike, topics: Iterable[str] | None = None, skip_unknown: bool = False,
                 limits: DecompressionLimits | None = None):
        self.path = Path(path)
        self.topics = None if topics is None else list(topics)
        self.skip_unknown = skip_unknown
        """Pass over the messages of schemas this code does not know instead of raising."""
        self.limits = limits if limits is not None else DecompressionLimits()
        self.end: ReadEnd | None = None

    def _records(self, f: IO[bytes], size: int) -> Iterator:
        """The records of the file front to back, those of each chunk in its place (decompressed within
        :attr:`limits`: a chunk over them is a :class:`RecordingError` naming its byte)."""
        budget = self.limits.total_for(size)
        inflated = 0
        zstd = None
        for record in StreamReader(_ExactReader(f), emit_chunks=True).records:
            if not isinstance(record, Chunk):
                yield record
                continue
            # the chunk record ends here (its fields, no padding in any writer's chunks)
            at = f.tell() - 9 - 40 - len(record.compression.encode()) - len(record.data)
            usize = record.uncompressed_size
            why = self.limits.refuse(usize, inflated, budget)
            if why is not None:
                raise RecordingError(f"{self.path}: the chunk at byte {at}: {why}")
            if record.compression == "zstd" and zstd is None:
                import zstandard

                zstd = zstandard.ZstdDecompressor()
            try:
                raw = inflate(record.data, record.compression, usize, zstd)
            except InflateError as exc:
                raise RecordingError(f"{self.path}: the chunk at byte {at} {exc}") from None
            inflated += usize
            yield from breakup_chunk(dataclasses.replace(record, compression="", data=bytes(raw)))

    def __iter__(self) -> Iterator[Record]:
        count = 0
        good = 0
        last_t: int | None = None
        error = ""
        decoders: dict[int, tuple[type[msgs.Msg], str] | None] = {}
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        topics = None if self.topics is None else set(self.topics)
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            try:
                for record in self._records(f, size):
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                        continue
                    if isinstance(record, Channel):
                        if record.schema_id != 0 and record.schema_id not in schemas:
                            raise McapError(f"no schema record found with id {record.schema_id}")
                        channels[record.id] = record
                        continue
                    if not isinstance(record, Message):
                        continue
                    message = record
                    channel = channels.get(message.channel_id)
                    if channel is None:
                        raise McapError(f"no channel record found with id {message.channel_id}")
                    if topics is not None and channel.topic not in topics:
                        continue
                    if channel.id in decoders:
                        known = decoders[channel.id]
                    else:
                        schema = schemas[channel.schema_id] if channel.schema_id != 0 else None
                        name = schema.name if schema is not None else ""
                        cls = msgs.BY_SCHEMA.get(name)
                        if cls is None and not self.skip_unknown:
                            raise RecordingError(f"{self.path}: topic {channel.topic}: unknown schema {name!r}; "
                                                 f"known: {', '.join(sorted(msgs.BY_SCHEMA))}")
                        known = decoders[channel.id] = None if cls is None else (cls, name)
                    if known is None:
                        continue
                    cls, name = known
                    good = f.tell()
                    try:
                        decoded = msgs.decode(cls, message.data)
                    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                        raise RecordingError(f"{self.path}: a message of topic {channel.topic} before byte {good} "
                                             f"does not decode as {name}: {exc}") from None
                    count += 1
                    last_t = message.log_time
                    yield Record(channel.topic, name, message.log_time, message.publish_time, decoded)
                good = f.tell()
            except McapError as exc:
                # A killed logger leaves a file that stops inside a record: everything before it is good.
                error = f"{type(exc).__name__}: {exc}".rstrip(": ")
            except RecordingError:
                raise
            except Exception as exc:  # noqa: BLE001 - mcap's parsers raise struct, unicode, zstd and lz4 errors
                raise RecordingError(f"{self.path}: damaged before byte {f.tell()} ({type(exc).__name__}: "
                                     f"{exc})".replace("\n", " ")) from None
        self.end = ReadEnd(complete=not error, messages=count, good_bytes=good, file_bytes=size,
                           last_log_time_ns=last_t, error=error)
        if error:
            log.warning("%s: %s", self.path, self.end)


def read_messages(path: str | os.PathLike, topics: Iterable[str] | None = None,
                  skip_unknown: bool = False, limits: DecompressionLimits | None = None) -> MessageStream:
    """Decoded messages of a recording (complete or cut short), in file order; optionally only ``topics``.

    Iterate the result for :class:`Record` tuples ``(topic, schema_name, log_time_ns, publish_time_ns,
    message)``; then ``.end`` tells whether the file was complete. Raises :class:`RecordingError` (a
    ``ValueError``) naming the file for a schema this code does not know (unless ``skip_unknown``), a
    message that does not decode, a chunk over ``limits`` (default :class:`DecompressionLimits`) or that
    does not decompress to its header's size, or damage that is not a cut.
    """
    return MessageStream(path, topics, skip_unknown, limits)


def is_finished(path: str | os.PathLike) -> bool:
    """The file ends with the MCAP magic, i.e. its writer finished it."""
    with open(path, "rb") as f:
        f.seek(0, io.SEEK_END)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), io.SEEK_END)
        return f.read() == MAGIC


def _scan(path: Path, kind: type) -> Iterator:
    """Records of one kind outside chunks, front to back, up to where a cut file ends."""
    with open(path, "rb") as f:
        try:
            for record in StreamReader(_ExactReader(f), emit_chunks=True).records:
                if isinstance(record, kind):
                    yield record
        except McapError as exc:
            log.warning("%s: cut short (%s); read what precedes the cut", path, type(exc).__name__)


def _records(path: str | os.PathLike, kind: type) -> list:
    path = Path(path)
    if is_finished(path):
        with open(path, "rb") as f:
            reader = SeekingReader(f)
            return list(reader.iter_metadata() if kind is Metadata else reader.iter_attachments())
    return list(_scan(path, kind))


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """Metadata records by name (a later record of the same name wins)."""
    return {m.name: dict(m.metadata) for m in _records(path, Metadata)}


@dataclass(frozen=True)
class AttachmentData:
    """An attached file."""

    name: str
    media_type: str
    data: bytes
    log_time_ns: int
    create_time_ns: int


def read_attachments(path: str | os.PathLike) -> list[AttachmentData]:
    """Attachments in file order."""
    return [AttachmentData(a.name, a.media_type, bytes(a.data), a.log_time, a.create_time)
            for a in _records(path, Attachment)]


@dataclass(frozen=True)
class ChannelSummary:
    """A channel as listed in a finished file's summary."""

    topic: str
    schema_name: str
    message_count: int


def read_summary(path: str | os.PathLike) -> dict[str, ChannelSummary] | None:
    """Channels by topic with their message counts from the summary; ``None`` for an unfinished file."""
    if not is_finished(path):
        return None
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return {ch.topic: ChannelSummary(ch.topic, summary.schemas[ch.schema_id].name, counts.get(cid, 0))
            for cid, ch in summary.channels.items()}
