"""MCAP writing and reading for every gslog file (sessions and runs): ROS 2 profile, ros2msg, CDR.

Writer (``McapWriter``)
    with McapWriter(path, {"gslog.session": {...}}, schemas={name: ros2msg_text}) as w:
        w.write(topic, schema_name, log_time_ns, msg_dict)
- profile ``ros2``, schemas ``ros2msg`` (any definition text, custom ones with arrays included),
  messages CDR-encoded by mcap_ros2; one channel per topic, zstd chunks (``compression="none"``
  or ``"lz4"`` on request).
- Standard schemas from ``gslog.messages.SCHEMAS`` are known without registering them; others are
  registered with ``register_schema(name, text)`` (or the ``schemas`` argument) before use.
- Message dicts may hold numpy arrays: uint8 arrays become ``uint8[]`` bytes, others lists.
- The open chunk is closed and flushed to the OS at least once per ``flush_interval_s`` of wall
  time (default 0.5 s, by a background thread even while nothing is written), so a SIGKILLed
  file keeps every message written more than a second before the kill. ``flush_interval_s=None``
  turns this off (chunk boundaries then depend only on sizes).
- ``compact_level=N``: once finished, the file is rewritten with its messages in size-bound chunks
  (``chunk_size``) compressed at zstd level N (``compact``): the twice-a-second chunks a live
  recording needs compress worse and index at about 20 bytes per topic each. A file that cannot be
  rewritten (a full disk) is kept as written.
- The file is written under a temporary name beside ``path`` (``NAME.<random>.partial``,
  :mod:`gslog.outputs`) and renamed to ``path`` when finished, so ``path`` keeps its old content
  until then; a SIGKILLed writer leaves the ``.partial`` file, readable and recoverable.
  A failed write (a full disk, no permission) is an InputError naming ``path``, nothing left behind.
- Context manager: a normal exit or KeyboardInterrupt finishes a valid file (summary, footer).
  A Ctrl-C that arrives while a message or chunk is being written waits until that write is
  complete (a torn chunk would lose every message in it), then raises KeyboardInterrupt.
  On any other exception the partial file is removed, unless ``keep_on_error=True`` (the run recorder
  keeps what it recorded), in which case the file is finished too.
- Metadata records: the constructor's ``metadata`` (name -> {str: str}) and ``add_metadata``.
- Channels carry what rosbag2 writes: ``offered_qos_profiles`` (YAML; reliable, volatile, or
  transient-local for ``/tf_static``) and ``topic_type_hash`` (RIHS01 of the schema, by rosbags).

Reader (``McapReader``)
    with McapReader(path) as r: r.metadata, r.topic_counts(), r.messages(topics=...)
- ``messages()`` yields ``(topic, log_time_ns, msg)`` in log-time order (ties in file order);
  ``msg`` is mcap_ros2's decoded object (attribute access: ``msg.header.stamp.sec``, ``msg.data``).
- A truncated file (a killed writer: no summary or footer, maybe a partial last record) is read
  from the start, keeping every complete chunk before the first cut or damaged record;
  ``r.truncated`` is then True. Chunks are re-read from disk as messages are iterated (in memory
  all at once only when chunk time ranges overlap: a finished run's last chunk does, as it holds
  what the run writes at the end, but a finished file is scanned only when its index is damaged).
- ``recover(src, dst)`` rewrites a truncated (or any) file into a valid one (``gslog recover``).
"""
from __future__ import annotations

import io
import os
import signal
import struct
import threading
import zlib
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC
from mcap.writer import CompressionType
from mcap.writer import Writer as _RawWriter
from mcap_ros2.decoder import DecoderFactory

from gslog.errors import InputError
from gslog import cdr
from gslog.library_internals import finalize_chunk, zstd_level
from gslog.messages import SCHEMAS as STANDARD_SCHEMAS
from gslog.outputs import check_outputs, commit, partial_path, write_error, writes_in_place

PROFILE = "ros2"
LATCHED_TOPICS = ("/tf_static",)  # offered transient-local, as tf2's static broadcaster does
_INFINITE = "\n    sec: 9223372036\n    nsec: 854775807"  # RMW_DURATION_INFINITE as rosbag2 writes it
_QOS = ("- history: unknown\n  depth: 0\n  reliability: reliable\n  durability: {durability}\n"
        f"  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n  liveliness: automatic\n"
        f"  liveliness_lease_duration:{_INFINITE}\n  avoid_ros_namespace_conventions: false")


@lru_cache(maxsize=None)
def type_hash(name: str, text: str) -> str:
    """The RIHS01 type-description hash of ros2msg ``text`` defining ``name`` (what ROS 2 Iron+ and
    rosbag2 put in ``topic_type_hash``), computed by rosbags' public typestore."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(text, name))
    return store.hash_rihs01(name)


def channel_metadata(topic: str, schema_name: str, text: str) -> dict[str, str]:
    """rosbag2's channel metadata: the offered QoS profile and the type hash."""
    durability = "transient_local" if topic in LATCHED_TOPICS else "volatile"
    return {"offered_qos_profiles": _QOS.format(durability=durability), "topic_type_hash": type_hash(schema_name, text)}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _library() -> str:
    from importlib.metadata import version

    from gslog import __version__

    return f"gslog/{__version__} rosbags/{version('rosbags')}"


@contextmanager
def sigint_held():
    """Hold a main-thread SIGINT back until the block is done, then raise it as KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


class McapWriter:
    """A ROS 2 MCAP file being written; see the module docstring for the guarantees."""

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: dict[str, dict[str, str]] | None = None,
        *,
        schemas: dict[str, str] | None = None,
        keep_on_error: bool = False,
        flush_interval_s: float | None = 0.5,
        chunk_size: int = 4 * 1024 * 1024,
        compression: str = "zstd",
        compact_level: int | None = None,
    ):
        self.path = Path(path)
        self.keep_on_error = keep_on_error
        self._chunk_size, self._compact_level = chunk_size, compact_level
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}")
        # written under partial_path until finished (gslog.outputs); devices and pipes directly
        self.partial_path = self.path if writes_in_place(self.path) else partial_path(self.path)
        self._lock = threading.RLock()
        self._texts: dict[str, str] = {}
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._pending = False  # messages in the open chunk not yet flushed to the OS
        self._closed = False
        self._write_failed: OSError | None = None  # a failed background flush, raised by the next write
        self.message_count = 0
        self.topic_counts: Counter[str] = Counter()  # counted with the write, so a Ctrl-C cannot split the two
        try:
            self._stream = open(self.partial_path, "wb")
            self._w = _RawWriter(self._stream, chunk_size=chunk_size, compression=_COMPRESSION[compression],
                             enable_data_crcs=True)
            self._w.start(profile=PROFILE, library=_library())
            for name, text in (schemas or {}).items():
                self.register_schema(name, text)
            for name, data in (metadata or {}).items():
                self.add_metadata(name, data)
        except OSError as e:
            self._remove_partial()
            raise write_error(self.path, e) from None
        self._stop = threading.Event()
        self._flusher = None
        if flush_interval_s is not None:
            self._flusher = threading.Thread(
                target=self._flush_loop, args=(flush_interval_s,), name="mcap-flush", daemon=True
            )
            self._flusher.start()

    # --- schemas and channels ---------------------------------------------------------------
    def register_schema(self, name: str, text: str) -> None:
        """Register a ros2msg definition under ``name`` (e.g. "gslog_msgs/msg/MapDelta")."""
        with self._lock:
            if name in self._texts:
                if self._texts[name] != text:
                    raise ValueError(f"schema {name} registered twice with different definitions")
                return
            cdr.codec(name, text)  # a definition that does not parse fails here, not at the first write
            self._schema_ids[name] = self._w.register_schema(name, SchemaEncoding.ROS2, text.encode())
            self._texts[name] = text

    def _channel(self, topic: str, schema_name: str) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema_name:
                raise ValueError(f"topic {topic} has schema {known[1]}, not {schema_name}")
            return known[0]
        if schema_name not in self._texts:
            if schema_name not in STANDARD_SCHEMAS:
                raise ValueError(f"schema {schema_name} is not registered")
            self.register_schema(schema_name, STANDARD_SCHEMAS[schema_name])
        cid = self._w.register_channel(topic, MessageEncoding.CDR, self._schema_ids[schema_name],
                                       channel_metadata(topic, schema_name, self._texts[schema_name]))
        self._channels[topic] = (cid, schema_name)
        return cid

    # --- writing ----------------------------------------------------------------------------
    def write(self, topic: str, schema_name: str, log_time_ns: int, msg: dict,
              publish_time_ns: int | None = None) -> None:
        """Encode ``msg`` (a dict following the schema) to CDR and add it at ``log_time_ns``."""
        with sigint_held(), self._lock:
            self._channel(topic, schema_name)
            data = cdr.encode(schema_name, msg, self._texts[schema_name])
            self._add(topic, schema_name, log_time_ns, data, publish_time_ns)

    def write_encoded(self, topic: str, schema_name: str, log_time_ns: int, data: bytes,
                      publish_time_ns: int | None = None, sequence: int | None = None) -> None:
        """Add an already CDR-encoded message (used by ``recover`` to copy without re-encoding, with
        the ``sequence`` the message had)."""
        with sigint_held(), self._lock:
            self._channel(topic, schema_name)
            self._add(topic, schema_name, log_time_ns, data, publish_time_ns, sequence)

    def _add(self, topic, schema_name, log_time_ns, data, publish_time_ns, sequence=None):
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        if self._write_failed is not None:
            raise self._write_failed
        cid = self._channels[topic][0]
        log_time_ns = int(log_time_ns)
        pub = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        # the MCAP sequence: the message's place in the order written (1, 2, ...), which log-time order loses
        seq = self.message_count + 1 if sequence is None else int(sequence)
        self._w.add_message(channel_id=cid, log_time=log_time_ns, data=data, publish_time=pub, sequence=seq)
        self._pending = True
        self.message_count += 1
        self.topic_counts[topic] += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record; values are converted to str."""
        with sigint_held(), self._lock:
            self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            self._stream.flush()

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the OS."""
        with sigint_held(), self._lock:
            if self._closed:
                return
            if self._pending:
                # mcap's Writer closes chunks only by size; close it now so the data is on disk.
                finalize_chunk(self._w)
                self._pending = False
            self._stream.flush()

    def _flush_loop(self, interval: float) -> None:
        while not self._stop.wait(interval):
            try:
                self.flush()
            except OSError as e:  # a full disk: the writing thread reports it at its next write
                self._write_failed = e
                return

    # --- finishing --------------------------------------------------------------------------
    def close(self) -> None:
        """Finish a valid file (last chunk, summary, footer) and put it in place of ``path``."""
        self._stop_flusher()
        with sigint_held(), self._lock:
            if self._closed:
                return
            try:
                if self._write_failed is not None:
                    raise self._write_failed
                self._w.finish()
                self._stream.close()
            except OSError as e:
                self._closed = True
                self._remove_partial()
                raise write_error(self.path, e) from None
            self._closed = True
            if self.partial_path != self.path:
                commit(self._compacted(), self.path)

    def _compacted(self) -> Path:
        """The finished partial file, rewritten by ``compact`` when asked for and possible."""
        if self._compact_level is None:
            return self.partial_path
        try:
            target = partial_path(self.path)
        except InputError:
            return self.partial_path
        try:
            compact(self.partial_path, target, self._compact_level, self._chunk_size)
        except OSError:
            target.unlink(missing_ok=True)
            return self.partial_path
        self.partial_path.unlink()
        return target

    def discard(self) -> None:
        """Stop writing and remove what was written (``path`` keeps its old content, if any)."""
        self._stop_flusher()
        with self._lock:
            if not self._closed:
                self._closed = True
                self._remove_partial()

    def _remove_partial(self) -> None:
        stream = getattr(self, "_stream", None)
        if stream is not None:
            try:
                stream.close()
            except OSError:  # the unflushed rest of a file being thrown away
                pass
        if self.partial_path != self.path:
            self.partial_path.unlink(missing_ok=True)

    def _stop_flusher(self) -> None:
        self._stop.set()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join()

    def __enter__(self) -> "McapWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and issubclass(exc_type, OSError) \
                and getattr(exc, "filename", None) in (None, str(self.partial_path)):  # not some input's error
            self.discard()
            raise write_error(self.path, exc) from None
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt) or self.keep_on_error:
            self.close()
        else:
            self.discard()


# --- reading --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawMessage:
    """An encoded message with its channel's topic and schema."""

    topic: str
    schema: Schema
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    sequence: int = 0  # MCAP sequence: gslog's writers number messages in the order written (0: not numbered)


class McapReader:
    """Reads a gslog (or any ROS 2) MCAP file, finished or truncated."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if self.path.is_dir():
            raise InputError(self.path, "is a folder, not an .mcap file")
        if not self.path.is_file():
            raise InputError(self.path, "no such file" if not self.path.exists() else "not a regular file")
        try:
            self._file = open(self.path, "rb")
        except OSError as e:
            raise InputError(self.path, f"cannot read ({e.strerror})") from None
        try:
            self._reader = make_reader(self._file, validate_crcs=True, decoder_factories=[DecoderFactory()])
            header = self._reader.get_header()
        except Exception as e:  # McapError, EOFError, struct.error ...: whatever a short or foreign file gives
            self._file.close()
            why = "cut short" if isinstance(e, (struct.error, EOFError)) or type(e).__name__ == "EndOfFile" \
                else type(e).__name__
            raise InputError(self.path, f"not an MCAP file ({why})") from None
        self.profile = header.profile
        self._summary = None
        try:
            self._summary = self._reader.get_summary()
        except Exception:  # truncated or damaged footer/summary: fall back to a stream scan
            self._summary = None
        if self._summary is not None:
            summary_ok, data_ok = _section_crcs(self.path)
            if not data_ok:
                self._file.close()
                raise InputError(self.path, "damaged file (data section CRC mismatch); "
                                            "`gslog recover` rewrites what is intact")
            if not summary_ok:  # a damaged index: read the data itself, front to back
                self._summary = None
        self.truncated = self._summary is None
        self._scan: _Scan | None = None
        self._decoders = DecoderFactory()

    # scanning a file without a usable summary, from its first byte
    def _scanned(self) -> "_Scan":
        if self._scan is None:
            self._scan = _Scan.read(self.path)
        return self._scan

    def _damaged(self, e: Exception) -> InputError:
        """The one-line error for bytes the mcap library could not make sense of (a bit flip, a bad CRC)."""
        if isinstance(e, InputError):
            return e
        text = str(e).splitlines()[0][:120] if str(e) else ""
        return InputError(self.path, f"damaged file ({type(e).__name__}{': ' + text if text else ''}); "
                                     "`gslog recover` rewrites what is intact")

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a later record of the same name wins)."""
        if self.truncated:
            return {m.name: dict(m.metadata) for m in self._scanned().metadata}
        out = {}
        try:
            for m in self._reader.iter_metadata():
                out[m.name] = dict(m.metadata)
        except Exception as e:
            raise self._damaged(e) from None
        return out

    def topic_counts(self) -> dict[str, int]:
        """Message count per topic."""
        if self.truncated:
            return dict(self._scanned().counts)
        s = self._summary
        counts = Counter()
        try:
            for cid, n in (s.statistics.channel_message_counts if s.statistics else {}).items():
                counts[s.channels[cid].topic] += n
            if not counts and s.statistics is None:
                counts = Counter(ch.topic for _, ch, _ in self._reader.iter_messages())
        except Exception as e:
            raise self._damaged(e) from None
        return dict(counts)

    def topic_schemas(self) -> dict[str, str]:
        """Schema name per topic."""
        if self.truncated:
            return self._scanned().topic_schema()
        s = self._summary
        try:
            return {ch.topic: s.schemas[ch.schema_id].name for ch in s.channels.values()}
        except KeyError as e:
            raise self._damaged(e) from None

    def verify(self) -> None:
        """Read every chunk, checking its CRC: InputError on the first damaged one."""
        for _ in self.raw_messages():
            pass

    def storage(self) -> dict:
        """What ``ros2 bag info`` reports of the storage: chunk compression(s) (None when the index
        is unreadable: a truncated file) and the channels' message encodings."""
        if self.truncated:
            scan = self._scanned()
            return {"compression": None, "message_encodings": sorted({c.message_encoding for c in scan.channels.values()})}
        s = self._summary
        return {"compression": sorted({c.compression or "none" for c in s.chunk_indexes}),
                "message_encodings": sorted({c.message_encoding for c in s.channels.values()})}

    def time_range(self) -> tuple[int, int] | None:
        """(first, last) log time in ns, or None for a file without messages."""
        if self.truncated:
            return self._scanned().time_range
        st = self._summary.statistics
        if st is None or st.message_count == 0:
            return None
        return st.message_start_time, st.message_end_time

    def raw_messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Encoded messages in log-time order (ties in file order)."""
        topics = None if topics is None else set(topics)
        if self.truncated:
            yield from self._scanned().messages(topics)
            return
        try:
            for schema, channel, message in self._reader.iter_messages(
                topics=None if topics is None else list(topics), log_time_order=True
            ):
                yield RawMessage(channel.topic, schema, message.log_time, message.publish_time, message.data,
                                 message.sequence)
        except Exception as e:  # a chunk whose CRC does not match, an index pointing at garbage
            raise self._damaged(e) from None

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """Decoded ``(topic, log_time_ns, msg)`` in log-time order."""
        for m in self.raw_messages(topics):
            try:
                decode = self._decoders.decoder_for(MessageEncoding.CDR, m.schema)
            except Exception as e:  # a schema text that does not parse
                raise InputError(self.path, f"topic {m.topic}: damaged schema {m.schema.name} ({type(e).__name__})") from None
            if decode is None:
                raise InputError(self.path, f"topic {m.topic}: schema {m.schema.name} is not ros2msg/CDR")
            try:
                msg = decode(m.data)
            except Exception as e:
                raise InputError(self.path, f"topic {m.topic}: damaged message at {m.log_time_ns} ns "
                                            f"({type(e).__name__})") from None
            yield m.topic, m.log_time_ns, msg

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "McapReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_FOOTER_SIZE = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_DATA_END_SIZE = 1 + 8 + 4
_crc_checked: dict[tuple, tuple[bool, bool]] = {}  # (path, inode, size, mtime) -> result, once per process


def _section_crcs(path: Path) -> tuple[bool, bool]:
    """(summary CRC matches, data section CRC matches) of a finished file; a CRC of 0 is "not recorded".

    The chunk CRCs cover the messages; these cover the records outside chunks (metadata, schemas,
    the index that says where the chunks are).
    """
    st = path.stat()
    ident = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)
    if ident in _crc_checked:
        return _crc_checked[ident]
    with open(path, "rb") as f:
        size = st.st_size
        footer_at = size - len(MCAP_MAGIC) - _FOOTER_SIZE
        f.seek(footer_at)
        footer = f.read(_FOOTER_SIZE)
        summary_start, _, summary_crc = struct.unpack("<QQI", footer[9:])
        summary_ok = True
        if summary_crc != 0 and 0 < summary_start <= footer_at:
            f.seek(summary_start)
            crc = zlib.crc32(f.read(footer_at - summary_start))
            summary_ok = zlib.crc32(footer[:-4], crc) == summary_crc
        data_end_at = (summary_start if summary_start else footer_at) - _DATA_END_SIZE
        data_ok = True
        if 0 < data_end_at <= footer_at:
            f.seek(data_end_at)
            record = f.read(_DATA_END_SIZE)
            (data_crc,) = struct.unpack("<I", record[9:])
            if record[0] == 0x0F and data_crc != 0:
                f.seek(0)
                crc = 0
                left = data_end_at
                while left > 0:
                    block = f.read(min(left, 1 << 22))
                    if not block:
                        break
                    crc = zlib.crc32(block, crc)
                    left -= len(block)
                data_ok = crc == data_crc
    _crc_checked[ident] = (summary_ok, data_ok)
    return summary_ok, data_ok


def _records(path: Path) -> Iterator[tuple[int, Any, int]]:
    """(offset, record, end offset) of every complete, parseable top-level record, stopping at the first bad one."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(8) != MCAP_MAGIC:
            return
        pos = 8
        while pos + 9 <= size:
            f.seek(pos)
            head = f.read(9)
            opcode, length = struct.unpack("<BQ", head)
            if pos + 9 + length > size:  # the record was cut off
                return
            try:
                record = next(StreamReader(io.BytesIO(head + f.read(length)), skip_magic=True,
                                           emit_chunks=True).records)
            except Exception:  # damaged bytes: the readable file ends here
                return
            yield pos, record, pos + 9 + length
            if isinstance(record, (Footer, DataEnd)):
                return
            pos += 9 + length


def _chunk_at(path: Path, offset: int) -> list:
    with open(path, "rb") as f:
        f.seek(offset)
        head = f.read(9)
        _, length = struct.unpack("<BQ", head)
        chunk = next(StreamReader(io.BytesIO(head + f.read(length)), skip_magic=True, emit_chunks=True).records)
    return breakup_chunk(chunk, validate_crc=True)


@dataclass
class _Scan:
    """What a front-to-back read of a file without summary found: every complete chunk before the
    first unparseable or cut-off record. Messages stay on disk; ``counts`` and ``topic_schema`` are
    per topic. A complete chunk whose CRC or compression is damaged is an InputError, or with
    ``skip_damaged`` (``gslog recover``) left out and counted in ``damaged_chunks``."""

    path: Path
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: list[Metadata]
    chunks: list[tuple[int, int, int]]  # (offset, first log time, last log time)
    loose: list[Message]  # messages outside chunks (unchunked files)
    counts: Counter
    time_range: tuple[int, int] | None
    damaged_chunks: int = 0
    end: int = 0  # where the readable records end
    size: int = 0  # the file's size
    complete: bool = False  # the data section ended properly (DataEnd or Footer read)

    @property
    def cut_bytes(self) -> int:
        """Bytes after the last readable record of a file that does not end properly."""
        return 0 if self.complete else self.size - self.end

    @classmethod
    def read(cls, path: Path, skip_damaged: bool = False) -> "_Scan":
        schemas, channels, metadata, chunks, loose, counts = {}, {}, [], [], [], Counter()
        lo = hi = None
        damaged, end, complete = 0, 8, False

        def visit(r):
            nonlocal lo, hi
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message) and r.channel_id in channels:
                counts[channels[r.channel_id].topic] += 1
                lo = r.log_time if lo is None else min(lo, r.log_time)
                hi = r.log_time if hi is None else max(hi, r.log_time)
                return True
            return False

        for offset, record, _end in _records(path):
            complete = isinstance(record, (DataEnd, Footer))
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as e:
                    if not skip_damaged:
                        raise InputError(path, f"damaged chunk at byte {offset} ({type(e).__name__}); "
                                               "`gslog recover` rewrites the file without it") from None
                    damaged += 1
                    continue
                if any([visit(r) for r in inner]):
                    chunks.append((offset, record.message_start_time, record.message_end_time))
            elif isinstance(record, Metadata):
                metadata.append(record)
            elif visit(record):
                loose.append(record)
        rng = None if lo is None else (lo, hi)
        return cls(path, schemas, channels, metadata, chunks, loose, counts, rng, damaged, end, path.stat().st_size,
                   complete)

    def _raw(self, m: Message) -> RawMessage:
        ch = self.channels[m.channel_id]
        return RawMessage(ch.topic, self.schemas[ch.schema_id], m.log_time, m.publish_time, bytes(m.data), m.sequence)

    def topic_schema(self) -> dict[str, str]:
        return {ch.topic: self.schemas[ch.schema_id].name for ch in self.channels.values()
                if ch.topic in self.counts}

    def messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        """Messages in log-time order: chunk by chunk when the chunks' times do not overlap (gslog's
        writers), otherwise all loaded and sorted."""
        def wanted(m):
            return isinstance(m, Message) and m.channel_id in self.channels and (
                topics is None or self.channels[m.channel_id].topic in topics)

        ordered = not self.loose and all(a[2] <= b[1] for a, b in zip(self.chunks, self.chunks[1:]))
        if ordered:
            for offset, _, _ in self.chunks:
                msgs = [m for m in _chunk_at(self.path, offset) if wanted(m)]
                for m in sorted(msgs, key=lambda m: m.log_time):  # stable: ties keep file order
                    yield self._raw(m)
            return
        msgs = [m for offset, _, _ in self.chunks for m in _chunk_at(self.path, offset) if wanted(m)]
        msgs += [m for m in self.loose if wanted(m)]
        for m in sorted(msgs, key=lambda m: m.log_time):
            yield self._raw(m)


def compact(src: str | os.PathLike, dst: str | os.PathLike, level: int = 19,
            chunk_size: int = 4 * 1024 * 1024) -> None:
    """Copy the finished MCAP ``src`` record for record into ``dst`` (a new file): the same schemas,
    channels, metadata, attachments and messages (data, times, sequence) in the same order, in chunks
    closed by size only and compressed at zstd ``level``."""
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        w = _RawWriter(f_out, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
        schemas: dict[int, int] = {0: 0}
        channels: dict[int, int] = {}
        with zstd_level(level):
            for rec in StreamReader(f_in, skip_magic=False).records:
                if isinstance(rec, Header):
                    w.start(profile=rec.profile, library=rec.library)
                elif isinstance(rec, DataEnd):
                    break  # the summary that follows is the writer's to make
                elif isinstance(rec, Schema) and rec.id not in schemas:
                    schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.id not in channels:
                    channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schemas[rec.schema_id],
                                                          dict(rec.metadata))
                elif isinstance(rec, Message):
                    w.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            w.finish()


def recover(src: str | os.PathLike, dst: str | os.PathLike) -> dict:
    """Rewrite ``src`` (truncated, damaged or not) into a valid MCAP ``dst``: every intact message, in order.

    Reads ``src`` front to back, leaving out chunks whose CRC does not match and whatever follows
    the last complete record. Returns ``{"counts": {topic: n}, "kept": n, "damaged_chunks": k,
    "cut_bytes": b}``; InputError (no file written) when no message is intact.
    """
    src, dst = Path(src), Path(dst)
    check_outputs([dst], [src])
    if src.is_dir() or not src.is_file():
        raise InputError(src, "no such file" if not src.exists() else "not a regular file")
    with open(src, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise InputError(src, "not an MCAP file")
    scan = _Scan.read(src, skip_damaged=True)
    kept = sum(scan.counts.values())
    if kept == 0:
        raise InputError(src, f"nothing to recover: no intact message ({scan.damaged_chunks} damaged chunk(s), "
                              f"{scan.cut_bytes} cut-off bytes)")
    with McapWriter(dst, {m.name: dict(m.metadata) for m in scan.metadata}, flush_interval_s=None) as w:
        texts = {}
        for m in scan.messages(None):
            if m.schema.name not in texts:
                texts[m.schema.name] = m.schema.data.decode()
                w.register_schema(m.schema.name, texts[m.schema.name])
            w.write_encoded(m.topic, m.schema.name, m.log_time_ns, m.data, m.publish_time_ns, m.sequence)
    return {"counts": dict(scan.counts), "kept": kept, "damaged_chunks": scan.damaged_chunks,
            "cut_bytes": scan.cut_bytes}
