"""Opening bags, damaged ones included: what a recording cut short still holds.

:class:`BagReader` is the one way the project opens a bag. A healthy bag goes through
``rosbags.highlevel.AnyReader``. A rosbag2 whose storage file is damaged falls back to reading
the records up to the damage:

* **mcap** with a missing or invalid footer (a robot that lost power): the records are streamed
  from the start with the ``mcap`` package's :class:`~mcap.stream_reader.StreamReader` up to the
  cut. Inside the chunk that the cut splits, every complete record is kept when the chunk is
  uncompressed (rosbag2's default); a compressed split chunk is lost.
* **sqlite3** whose file is shorter than its header says, or that SQLite calls malformed: a
  temporary copy, padded to the header's size so that SQLite accepts the schema, is read in
  row order until the first page SQLite cannot read.

Recovered messages are deserialized with rosbags' ``Stores.ROS2_JAZZY`` typestore
(``deserialize_cdr``), so downstream code sees the same message objects as from a healthy bag.
:attr:`BagReader.recovery` says what was damaged and what was read (messages, time span);
:func:`bag_report` is what ``rolls bag-check`` prints.
"""
from __future__ import annotations

import io
import shutil
import sqlite3
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

from ..errors import RollsError

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
CHUNK_OPCODE = 0x06


@dataclass(frozen=True)
class StreamConnection:
    """A topic of a recovered bag (the fields of a rosbags ``Connection`` that the project reads).
    ``msgcount``: messages recovered on it."""

    id: int
    topic: str
    msgtype: str
    msgcount: int = 0


class _ExactReader:
    """A file whose short reads raise ``EndOfFile``: a record cut by the end of the file is not
    read as a shorter record (mcap's reader takes whatever bytes a read returns)."""

    def __init__(self, fh: io.BufferedReader):
        self.fh = fh

    def read(self, n: int) -> bytes:
        from mcap.exceptions import EndOfFile

        data = self.fh.read(n)
        if len(data) < n:
            raise EndOfFile()
        return data


def _complete_records(data: bytes) -> bytes:
    """The prefix of ``data`` (a run of mcap records: opcode u8, length u64, body) that holds only
    whole records."""
    pos = 0
    while pos + 9 <= len(data):
        end = pos + 9 + struct.unpack_from("<Q", data, pos + 1)[0]
        if end > len(data):
            break
        pos = end
    return data[:pos]


def _split_chunk_records(tail: bytes) -> tuple[bytes, str]:
    """The whole records inside an mcap chunk that the end of the file cuts (``tail`` starts at the
    chunk's opcode), and the chunk's compression. A compressed chunk gives no records."""
    head = 9 + 8 + 8 + 8 + 4  # opcode, length, start / end time, uncompressed size, crc
    if len(tail) < head + 4 or tail[0] != CHUNK_OPCODE:
        return b"", ""
    (n,) = struct.unpack_from("<I", tail, head)
    compression = tail[head + 4:head + 4 + n].decode("utf-8", "replace")
    start = head + 4 + n + 8  # + the records' byte count
    if compression or len(tail) <= start:
        return b"", compression
    return _complete_records(tail[start:]), compression


def _mcap_records(path: Path, state: dict) -> Iterator[Any]:
    """Schema, Channel and Message records of an mcap file in file order, up to the first damage.
    ``state`` gets ``damage`` (None for a complete file) and ``cut_at`` (bytes read intact)."""
    from mcap.exceptions import EndOfFile, McapError
    from mcap.records import Chunk, Footer
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = path.stat().st_size
    state.update(damage=None, cut_at=size)
    with open(path, "rb") as fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            state.update(damage="not an mcap file (no mcap magic at its start)", cut_at=0)
            return
        reader = StreamReader(_ExactReader(fh), skip_magic=True, emit_chunks=True)
        end = fh.tell()  # end of the last whole record
        footer = False
        try:
            for record in reader.records:
                records = breakup_chunk(record) if isinstance(record, Chunk) else [record]
                end = fh.tell()
                footer |= isinstance(record, Footer)
                yield from records
            return
        except (McapError, struct.error, ValueError, UnicodeDecodeError) as exc:
            if footer:  # only the closing magic is off: every record is there
                state.update(damage=f"invalid end magic ({type(exc).__name__})", cut_at=end)
                return
            why = "the file ends inside a record" if isinstance(exc, EndOfFile) else f"{type(exc).__name__}: {exc}"
        fh.seek(end)
        tail = fh.read()
    records, compression = _split_chunk_records(tail)
    if records:
        split = f"; {len(records):,} bytes of whole records kept from the chunk it splits"
    elif compression:
        split = f"; the {compression}-compressed chunk it splits is lost"
    else:
        split = ""
    state.update(damage=f"no valid footer ({why}): whole records end at byte {end:,} of {size:,}{split}",
                 cut_at=end)
    try:
        yield from StreamReader(io.BytesIO(records), skip_magic=True).records
    except McapError:  # the end of the kept records
        pass


def _sqlite_damage(path: Path) -> str | None:
    """Why the sqlite3 file at ``path`` is damaged, from its 100-byte header; None when its size
    is what the header says."""
    with open(path, "rb") as fh:
        head = fh.read(100)
    if len(head) < 100 or not head.startswith(SQLITE_MAGIC):
        return "not an sqlite3 file (no SQLite header)"
    page = struct.unpack_from(">H", head, 16)[0]
    page = 65536 if page == 1 else page
    pages = struct.unpack_from(">I", head, 28)[0]
    size = path.stat().st_size
    if size < page * pages:
        return f"the file ends at byte {size:,}, its header says {page * pages:,} ({size / (page * pages):.0%} left)"
    return None


class _SqliteRows:
    """Rows of a (possibly damaged) rosbag2 sqlite3 file, read through a padded temporary copy."""

    def __init__(self, path: Path):
        self.path = path
        self.tmpdir = Path(tempfile.mkdtemp(prefix="rolls-recover-"))
        copy = self.tmpdir / path.name
        shutil.copyfile(path, copy)
        with open(path, "rb") as fh:
            head = fh.read(100)
        page = struct.unpack_from(">H", head, 16)[0] if len(head) == 100 else 4096
        pages = struct.unpack_from(">I", head, 28)[0] if len(head) == 100 else 0
        if copy.stat().st_size < page * pages:  # missing pages read as zeros: SQLite accepts the schema
            with open(copy, "r+b") as fh:
                fh.truncate(page * pages)
        self.db = sqlite3.connect(f"file:{copy}?mode=ro", uri=True)

    def topics(self) -> list[tuple[int, str, str]]:
        return self.db.execute("SELECT id, name, type FROM topics ORDER BY id").fetchall()

    def messages(self, state: dict) -> Iterator[tuple[int, int, bytes]]:
        """``(topic id, timestamp ns, data)`` in row order until the first unreadable page or the
        first row with a missing field (a row on a page the truncation zeroed part of):
        ``state["error"]`` then names it."""
        state["error"] = None
        try:
            for row in self.db.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"):
                if None in row:
                    state["error"] = "a row without its " + ", ".join(
                        n for n, v in zip(("topic", "timestamp", "data"), row) if v is None)
                    return
                yield row
        except sqlite3.DatabaseError as exc:
            state["error"] = str(exc)

    def close(self) -> None:
        self.db.close()
        shutil.rmtree(self.tmpdir, ignore_errors=True)


def storage_files(bag: Path) -> tuple[str, list[Path]]:
    """``(storage, files)`` of a rosbag2 directory (listed in its metadata.yaml) or storage file;
    ``("", [])`` for anything else (a ROS 1 bag, a directory without metadata.yaml)."""
    if bag.is_file():
        storage = {".mcap": "mcap", ".db3": "sqlite3"}.get(bag.suffix, "")
        return storage, [bag] if storage else []
    meta = bag / "metadata.yaml"
    if not meta.is_file():
        return "", []
    import yaml

    try:
        info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
        names = [bag / p for p in info.get("relative_file_paths", [])]
        storage = str(info.get("storage_identifier", ""))
    except (yaml.YAMLError, AttributeError, OSError):
        return "", []
    if storage not in ("mcap", "sqlite3"):
        return "", []
    return storage, [p for p in names if p.is_file()]


class RecoveredBag:
    """An ``AnyReader``-like view of the records read from a damaged rosbag2's storage files:
    ``connections``, ``messages(connections=None)`` -> ``(connection, timestamp ns, raw CDR)`` in
    file order, ``deserialize(raw, msgtype)``, ``is2``. Opened by the constructor (one pass that
    counts what is readable); :attr:`recovery` is the report of :meth:`BagReader.recovery`."""

    is2 = True

    def __init__(self, bag: Path, storage: str, files: list[Path], reason: str):
        from rosbags.typesys import Stores, get_typestore

        self.bag, self.storage, self.files = bag, storage, files
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self._sqlite: list[_SqliteRows] = []
        self._schemas: dict[int, str] = {}  # mcap schema id -> message type
        self.connections: list[StreamConnection] = []
        try:
            self._scan(reason)
        except BaseException:
            self.close()
            raise

    def _scan(self, reason: str) -> None:
        topics: dict[int, tuple[str, str]] = {}
        counts: dict[int, int] = {}
        first = last = None
        damage = []
        for f in self.files:
            if self.storage == "sqlite3":
                rows = _SqliteRows(f)
                self._sqlite.append(rows)
                try:
                    file_topics = {i: (name, typ) for i, name, typ in rows.topics()}
                except sqlite3.DatabaseError as exc:
                    damage.append(f"{f.name}: topics unreadable ({exc})")
                    continue
                topics.update(file_topics)
                state: dict = {}
                for cid, t, _ in rows.messages(state):
                    counts[cid] = counts.get(cid, 0) + 1
                    first, last = (t, t) if first is None else (min(first, t), max(last, t))
                short = _sqlite_damage(f)
                if state["error"] or short:
                    damage.append(f"{f.name}: " + "; ".join(
                        s for s in (short, state["error"] and f"SQLite stops at row {sum(counts.values()):,}: "
                                    f"{state['error']}") if s))
            else:
                state = {}
                for record in _mcap_records(f, state):
                    kind = type(record).__name__
                    if kind == "Channel":
                        topics.setdefault(record.id, (record.topic, record.schema_id))
                    elif kind == "Schema":
                        self._schemas[record.id] = record.name
                    elif kind == "Message":
                        counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                        t = record.log_time
                        first, last = (t, t) if first is None else (min(first, t), max(last, t))
                if state["damage"]:
                    damage.append(f"{f.name}: {state['damage']}")
        for cid, (topic, typ) in sorted(topics.items()):
            msgtype = self._schemas.get(typ, "") if self.storage == "mcap" else typ
            self.connections.append(StreamConnection(cid, topic, msgtype, counts.get(cid, 0)))
        total = sum(counts.values())
        if total == 0:
            raise RollsError(f"{self.bag}: unreadable bag: no message could be recovered "
                             f"({'; '.join(damage) or reason})")
        self.recovery = {"storage": self.storage, "damage": "; ".join(damage) or reason, "reason": reason,
                         "messages": total, "start_ns": int(first), "end_ns": int(last)}

    # ---- the AnyReader interface the project uses -------------------------------------------
    def open(self) -> None:
        """Already open (the constructor read the bag once)."""

    def close(self) -> None:
        for rows in self._sqlite:
            rows.close()
        self._sqlite = []

    def messages(self, connections: Iterable[Any] | None = None) -> Iterator[tuple[StreamConnection, int, bytes]]:
        by_id = {c.id: c for c in self.connections}
        wanted = {c.id for c in connections} if connections is not None else set(by_id)
        if self.storage == "sqlite3":
            for rows in self._sqlite:
                for cid, t, data in rows.messages({}):
                    if cid in wanted:
                        yield by_id[cid], int(t), bytes(data)
            return
        for f in self.files:
            for record in _mcap_records(f, {}):
                if type(record).__name__ == "Message" and record.channel_id in wanted:
                    yield by_id[record.channel_id], int(record.log_time), record.data

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        if msgtype not in self.typestore.types:
            raise RollsError(f"{self.bag}: message type {msgtype!r} is not a ROS 2 Jazzy type; cannot decode it")
        return self.typestore.deserialize_cdr(raw, msgtype)


class BagReader:
    """Opens ``bag`` (rosbag2 directory / storage file, or ROS 1 ``.bag``) like ``AnyReader``
    (``open()`` / ``with``), falling back to :class:`RecoveredBag` for a damaged rosbag2.
    ``recovery``: None for a healthy bag, else ``storage``, ``damage``, ``messages``,
    ``start_ns``, ``end_ns``. Raises :class:`RollsError` for an unreadable bag."""

    def __init__(self, bag: str | Path):
        self.bag = Path(bag)
        self._reader: Any = None
        self.recovery: dict | None = None

    def open(self) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        if not self.bag.exists():
            raise RollsError(f"{self.bag}: no such bag")
        store = Stores.ROS1_NOETIC if self.bag.suffix == ".bag" else Stores.ROS2_JAZZY
        storage, files = storage_files(self.bag)
        short = next((d for d in (_sqlite_damage(f) for f in files) if d), None) if storage == "sqlite3" else None
        if short is None:
            reader = AnyReader([self.bag], default_typestore=get_typestore(store))
            try:
                reader.open()
                self._reader = reader
                return
            except Exception as exc:  # noqa: BLE001 - rosbags raises many types for unreadable bags
                reason = f"{type(exc).__name__}: {exc}"
                if not files:
                    raise RollsError(f"{self.bag}: cannot open bag ({reason})") from exc
        else:
            reason = short
        self._reader = RecoveredBag(self.bag, storage, files, reason)
        self.recovery = self._reader.recovery

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()

    def __enter__(self) -> "BagReader":
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def connections(self) -> list:
        return self._reader.connections

    @property
    def is2(self) -> bool:
        return self._reader.is2

    def messages(self, connections: Iterable[Any] | None = None) -> Iterator[tuple[Any, int, Any]]:
        return self._reader.messages(connections=connections)

    def deserialize(self, raw: Any, msgtype: str) -> Any:
        return self._reader.deserialize(raw, msgtype)


def format_recovery(recovery: dict) -> str:
    """One line (without the bag's name): what was damaged and what was recovered (messages, time span)."""
    span = (recovery["end_ns"] - recovery["start_ns"]) / 1e9
    return (f"damaged {recovery['storage']} bag ({recovery['damage']}); recovered {recovery['messages']:,} "
            f"messages over {span:.3f} s ({recovery['start_ns'] / 1e9:.3f} to {recovery['end_ns'] / 1e9:.3f})")


def bag_report(bag: str | Path) -> dict:
    """What ``rolls bag-check`` reports, without decoding a message: ``status`` (``healthy`` or
    ``recoverable``), ``storage``, ``damage`` (None when healthy), ``messages``, ``start_ns``,
    ``end_ns`` and ``topics`` (name -> ``{"type", "messages"}``). Raises :class:`RollsError`
    for an unreadable bag."""
    bag = Path(bag)
    with BagReader(bag) as reader:
        topics: dict[str, dict] = {}
        for c in reader.connections:
            t = topics.setdefault(c.topic, {"type": c.msgtype, "messages": 0})
            t["messages"] += int(c.msgcount)
        if reader.recovery is None:
            inner = reader._reader
            storage = storage_files(bag)[0] or ("rosbag1" if bag.suffix == ".bag" else "rosbag2")
            messages = sum(t["messages"] for t in topics.values())
            start, end = (int(inner.start_time), int(inner.end_time)) if messages else (0, 0)
            return {"bag": str(bag), "status": "healthy", "storage": storage, "damage": None,
                    "messages": messages, "start_ns": start, "end_ns": end, "topics": topics}
        rec = reader.recovery
        return {"bag": str(bag), "status": "recoverable", "storage": rec["storage"], "damage": rec["damage"],
                "messages": rec["messages"], "start_ns": rec["start_ns"], "end_ns": rec["end_ns"],
                "topics": topics}
