"""Random access to the messages of a ROS 1 / ROS 2 (sqlite3, MCAP) bag through ``rosbags``.

A bag is indexed once (:meth:`BagSource.scan`: every message's header stamp on the topics
sgtool reads); a frame's message is then fetched by its receive time, which every storage
(ROS 1 chunk index, sqlite3, MCAP chunk index) looks up without reading the whole bag. Every
failure of the bag itself (truncated, unindexed, not a bag) is a DataError naming the file.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sgtool.data.streams import import_extra
from sgtool.errors import DataError, SgtoolError

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
#: messages of a topic fetched together by :meth:`BagSource.read` (frames read in order)
READ_AHEAD = 8


def magic(path: Path, n: int = 16) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except OSError:
        return b""


def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag``, a ROS 2 ``.mcap`` or ``.db3`` file, or a ROS 2 bag folder
    (metadata.yaml)."""
    path = Path(path)
    if path.is_file():
        head = magic(path)
        sqlite = head.startswith(SQLITE_MAGIC) and path.suffix == ".db3"
        return head.startswith(ROS1_MAGIC) or head.startswith(MCAP_MAGIC) or sqlite
    return (path / "metadata.yaml").is_file() and any(
        p.suffix in (".db3", ".mcap") for p in path.iterdir()
    )


@dataclass(frozen=True)
class MessageRef:
    """Where one message is: its topic, receive time (ns) and rank among same-time messages."""

    topic: str
    logtime_ns: int
    rank: int = 0


@dataclass
class Stamped:
    """One message of a scan: its header stamp (s, the receive time where the stamp is 0)."""

    stamp_s: float
    ref: MessageRef
    msg: Any  # the deserialised message (kept only for small ones: camera info, poses)


class BagSource:
    """An open bag: topics, message types, scans and single-message reads.

    Not thread-safe; pickling drops the open reader (it reopens on the next read).
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._reader = None
        self._open()
        self.topics: dict[str, str] = {c.topic: c.msgtype for c in self._reader.connections}
        self.counts: dict[str, int] = {}
        for c in self._reader.connections:
            self.counts[c.topic] = self.counts.get(c.topic, 0) + int(c.msgcount)
        self._times: dict[str, list[int]] = {}  # topic -> sorted receive times (from scan)
        self._batch: dict[str, dict[tuple[int, int], tuple[str, bytes]]] = {}  # read-ahead

    def _fail(self, exc: BaseException) -> DataError:
        reason = str(exc).strip() or type(exc).__name__
        return DataError(
            f"{self.path} cannot be read as a ROS bag ({reason[:160]}); it may be truncated "
            "(an interrupted recording): re-record it, or reindex it (rosbag reindex)"
        )

    def _open(self) -> None:
        import_extra("rosbags", "ros", "rosbags", self.path)
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        ros1 = self.path.is_file() and magic(self.path).startswith(ROS1_MAGIC)
        store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        try:
            reader = AnyReader([self.path], default_typestore=store)
            reader.open()
        except SgtoolError:
            raise
        except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds for a bad bag
            raise self._fail(exc) from None
        self._reader = reader

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_reader"] = None
        state["_batch"] = {}
        return state

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # nothing to do at interpreter exit
            self.close()

    def _conns(self, topic: str) -> list:
        if self._reader is None:
            self._open()
        return [c for c in self._reader.connections if c.topic == topic]

    def scan(self, topic: str, keep: bool = False) -> list[Stamped]:
        """Every message of ``topic`` in receive order, with its header stamp (the receive
        time when no message of the topic has a stamp)."""
        out: list[Stamped] = []
        times: list[int] = []
        last, rank = None, 0
        try:
            for conn, t_ns, raw in self._reader.messages(connections=self._conns(topic)):
                msg = self._reader.deserialize(raw, conn.msgtype)
                rank = rank + 1 if t_ns == last else 0
                last = t_ns
                header = getattr(msg, "header", None)
                stamp = getattr(header, "stamp", None)
                t = 0.0 if stamp is None else stamp.sec + stamp.nanosec * 1e-9
                out.append(Stamped(t, MessageRef(topic, t_ns, rank), msg if keep else None))
                times.append(t_ns)
        except SgtoolError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._fail(exc) from None
        self._times[topic] = sorted(times)
        if out and all(s.stamp_s == 0.0 for s in out):  # no header stamps: the receive times
            for s in out:
                s.stamp_s = s.ref.logtime_ns * 1e-9
        return out

    def _fetch(self, ref: MessageRef) -> dict[tuple[int, int], tuple[str, bytes]]:
        """Raw messages of ``ref.topic`` from ``ref``'s time to ``READ_AHEAD`` messages on."""
        import bisect

        times = self._times.get(ref.topic)
        stop = ref.logtime_ns + 1
        if times:
            i = bisect.bisect_left(times, ref.logtime_ns)
            stop = times[min(i + READ_AHEAD, len(times)) - 1] + 1
        conns = self._conns(ref.topic)
        out: dict[tuple[int, int], tuple[str, bytes]] = {}
        last, rank = None, 0
        for conn, t_ns, raw in self._reader.messages(
            connections=conns, start=ref.logtime_ns, stop=stop
        ):
            rank = rank + 1 if t_ns == last else 0
            last = t_ns
            out[(t_ns, rank)] = (conn.msgtype, bytes(raw))
        return out

    def first(self, topic: str) -> Any | None:
        """The first message of ``topic`` (deserialised), None when it has none."""
        try:
            for conn, _, raw in self._reader.messages(connections=self._conns(topic)):
                return self._reader.deserialize(raw, conn.msgtype)
        except SgtoolError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._fail(exc) from None
        return None

    def read(self, ref: MessageRef) -> Any:
        """The message at ``ref`` (deserialised).

        Reads ahead: a miss fetches the next ``READ_AHEAD`` messages of the topic in one pass
        (an MCAP or ROS 1 chunk is decompressed once for them, not once per frame), so reading
        frames in order costs one storage query per batch."""
        key = (ref.logtime_ns, ref.rank)
        try:
            batch = self._batch.get(ref.topic, {})
            if key not in batch:
                batch = self._fetch(ref)
                self._batch[ref.topic] = batch
            if key in batch:
                msgtype, raw = batch[key]
                return self._reader.deserialize(raw, msgtype)
        except SgtoolError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise self._fail(exc) from None
        raise DataError(
            f"{self.path}: message of {ref.topic} at {ref.logtime_ns} ns is gone; the bag "
            "changed since it was opened"
        )
