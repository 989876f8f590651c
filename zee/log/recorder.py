"""The recorder service: Zenoh samples and liveliness of the key space, queued, into a :class:`LogWriter`."""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import threading
import time
import zlib
from collections import defaultdict, deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import zenoh

from schemas.messages import ErrorCode
from schemas.recorder import Empty, RecorderStatus, RecordRequest
from zee import bus
from zee.keys import CATALOG, MODEL
from zee.log.files import default_file_name, free_path
from zee.log.writer import LogWriter, WriterOptions

log = logging.getLogger("zee.recorder")


_SAMPLE, _LATCHED, _LIVELINESS = 0, 1, 2
DEFAULT_QUEUE = 1 << 17  # samples between Zenoh and the writer: about 1 s at 100 000 msg/s
DEFAULT_QUEUE_BYTES = 64 << 20  # memory of the samples between Zenoh and the writer: payloads + bookkeeping
QUEUE_ITEM_BYTES = 600  # bookkeeping of one queued sample besides its payload (measured: ~550 B, zenoh 1.10)
# How long stop() keeps writing what is queued, then how long it waits for the file to be finished: a signal ends
# the process within 2 s whatever the state (what is still queued is dropped and counted).
DRAIN_S = 0.6
FINISH_S = 0.4
_MSGPACK = bus.MSGPACK
_JSON = bus.JSON


def _source_ns(sample: zenoh.Sample) -> int | None:
    ts = sample.timestamp
    return ts.get_time_as_ntp64().as_nanos() if ts is not None else None


class Recorder:
    """Records ``<base>/**`` samples and ``<base>/**/alive/**`` liveliness to MCAP while started.

    ``output`` is a directory (files named by start time) or a ``.mcap`` file for the first
    recording (later ones go next to it, named by start time). The queryables
    ``<base>/@recorder/start|stop|status`` exist for the recorder's whole life.

    Memory is bounded: at most ``queue_size`` samples and ``queue_bytes`` bytes (payloads plus
    :data:`QUEUE_ITEM_BYTES` each) wait for the writer (beyond, samples are dropped and counted in
    ``dropped``), chunks are cut at
    ``options.chunk_size`` and reset even when their write fails, and at most ``options.max_keys``
    keys are recorded. A failed write (a full disk, a vanished directory) ends the recording by
    itself: the subscriptions are undeclared, the file is left readable up to its last complete
    chunk, and :meth:`status` says why in ``stopped_reason``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        output: str | Path,
        *,
        space: bus.KeySpace | None = None,
        options: WriterOptions | None = None,
        queue_size: int = DEFAULT_QUEUE,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        keys: Sequence[str] | None = None,
    ) -> None:
        if queue_size < 1 or queue_bytes < 1:
            raise ValueError("queue_size and queue_bytes must be at least 1")
        self.session = session
        self.space = space or bus.KeySpace.from_env()
        self.options = options or WriterOptions()
        self.queue_size = queue_size
        self.queue_bytes = queue_bytes
        self.keys = list(keys) if keys else [self.space.all]
        output = Path(output)
        self._first_name: str | None
        if output.suffix == ".mcap":
            self.directory, self._first_name = output.parent, output.name
        else:
            self.directory, self._first_name = output, None
        self._lock = threading.RLock()
        self._queue: deque[tuple[int, zenoh.Sample, int, int]] = deque()  # (tag, sample, receive ns, queued bytes)
        self._queued_bytes = 0
        self._accepting = False  # False once a recording ends: a callback already running when it did drops its sample
        self.dropped = 0
        # Taken by every callback for a few statements: bytes accounting, and receive stamps in queue order (so a
        # log's times never go backwards, whichever Zenoh thread delivered a sample).
        self._queue_lock = threading.Lock()
        self._subs_lock = threading.Lock()  # the subscriptions are undeclared by stop() or by a failing writer
        self._declared: list[Any] = []
        self._keys = bus.KeyCache(session)  # every key recorded, declared by the writer thread
        self._writer: LogWriter | None = None
        self._last: LogWriter | None = None
        self._thread: threading.Thread | None = None
        self._draining = threading.Event()
        self._drain_until = math.inf  # monotonic time after which stop() drops what is still queued
        self._started_ns: int | None = None
        self.queue_max = 0
        self.errors = 0
        self.last_error: str | None = None
        self.stopped_reason: str | None = None
        self.deletes = 0
        self._warn = bus.LogThrottle(log)
        self._recent: dict[str, deque[str]] = defaultdict(lambda: deque(maxlen=16))
        self._queryables = [
            bus.declare_rpc(session, self.space.recorder("start"), RecordRequest, self._rpc_start),
            bus.declare_rpc(session, self.space.recorder("stop"), Empty, lambda _r, _q: self.stop()),
            bus.declare_rpc(session, self.space.recorder("status"), Empty, lambda _r, _q: self.status()),
        ]

    # ------------------------------------------------------------------ Zenoh callbacks: enqueue only

    def _enqueue(self, tag: int) -> Callable[[zenoh.Sample], None]:
        queue = self._queue
        limit, byte_limit = self.queue_size, self.queue_bytes
        lock = self._queue_lock
        now = time.time_ns

        def callback(sample: zenoh.Sample) -> None:
            # Runs on a Zenoh thread: stamp, enqueue, return. Never blocks on the writer, never raises.
            size = len(sample.payload) + QUEUE_ITEM_BYTES
            with lock:
                if len(queue) >= limit or self._queued_bytes + size > byte_limit or not self._accepting:
                    self.dropped += 1
                    return
                self._queued_bytes += size
                queue.append((tag, sample, now(), size))

        return callback

    def _discard_queue(self, *, accepting: bool) -> None:
        """Drop what is queued (counted in ``dropped``); from now on, take samples or not. Undeclaring a subscriber
        does not wait for its callbacks that are running: without ``accepting`` False, one could queue a sample
        after this, which no writer would take."""
        with self._queue_lock:
            self.dropped += len(self._queue)
            self._queue.clear()
            self._queued_bytes = 0
            self._accepting = accepting

    def _undeclare_subscribers(self) -> None:
        with self._subs_lock:
            declared, self._declared = self._declared, []
        for item in declared:
            try:
                item.undeclare()
            except Exception:
                log.exception("undeclare failed")

    # ------------------------------------------------------------------ control

    @property
    def recording(self) -> bool:
        return self._writer is not None and self.stopped_reason is None

    def _rpc_start(self, request: RecordRequest, _query: zenoh.Query) -> RecorderStatus:
        try:
            return self.start(request.name)
        except FileExistsError as e:
            raise bus.RpcError(ErrorCode.EXISTS, str(e)) from None

    def start(self, name: str | None = None) -> RecorderStatus:
        """Start a new recording (``name``: file stem in the recorder's directory). Idempotent
        while recording with no name; a name while recording raises :class:`bus.RpcError` ``exists``."""
        with self._lock:
            if self._writer is not None and self.stopped_reason is not None:
                self.stop()  # the last recording ended by itself (a write failed): this is a fresh one
            if self._writer is not None:
                if name is None:
                    return self.status()
                raise bus.RpcError(ErrorCode.EXISTS, f"already recording to {self._writer.path}")
            if name is not None:
                path = self.directory / f"{bus.validate_chunk(name, 'log name')}.mcap"
                if path.exists():
                    raise FileExistsError(f"{path} exists")
            elif self._first_name is not None:
                path, self._first_name = free_path(self.directory / self._first_name), None
            else:
                path = free_path(self.directory / default_file_name())
            self._writer = LogWriter(path, space=self.space, options=self.options)
            self._discard_queue(accepting=True)
            self.dropped = 0
            self.queue_max = 0
            self.stopped_reason = None
            self._draining.clear()
            self._drain_until = math.inf
            self._started_ns = time.time_ns()
            self._thread = threading.Thread(target=self._drain, args=(self._writer,), name="zee-recorder-writer",
                                            daemon=True)
            self._thread.start()
            try:
                self._subscribe()
            except Exception:
                self.stop()  # no half-started recording: finish the (empty) file, end the thread
                raise
            log.info("recording %s to %s", ", ".join(self.keys), path)
            return self.status()

    def _subscribe(self) -> None:
        session = self.session
        declared: list[Any] = [session.declare_subscriber(k, self._enqueue(_SAMPLE)) for k in self.keys]
        # Cached (latched) publishers: their history reaches a recorder that starts late.
        for suffix in (MODEL, CATALOG):
            key = self.space.all_hands(suffix)
            if any(zenoh.KeyExpr(k).intersects(key) for k in self.keys):
                declared.append(bus.declare_latched_subscriber(session, key, self._enqueue(_LATCHED)))
        declared.append(
            session.liveliness().declare_subscriber(self.space.any_alive, self._enqueue(_LIVELINESS), history=True)
        )
        with self._subs_lock:
            self._declared = declared

    def stop(self, drain_s: float = DRAIN_S) -> RecorderStatus:
        """Stop recording: undeclare, write what is queued (for at most ``drain_s``: the rest is dropped and
        counted), finish the file. Idempotent. Returns within about ``drain_s`` plus the time to finish the file."""
        with self._lock:
            writer = self._writer
            if writer is None:
                return self.status()
            t0 = time.monotonic()
            self._undeclare_subscribers()
            self._drain_until = time.monotonic() + drain_s
            self._draining.set()
            if self._thread is not None:
                self._thread.join(drain_s + FINISH_S)
                if self._thread.is_alive():  # a write that takes too long (a stuck disk, a slow level): give up on it
                    self.errors += 1
                    self.last_error = f"the writer did not finish {writer.path} within {drain_s + FINISH_S:g} s"
                    log.error("%s; leaving it unfinished (readable up to its last complete chunk)", self.last_error)
                self._thread = None
            self._discard_queue(accepting=False)
            self._keys.close()
            self._last, self._writer = writer, None
            log.info("stopped in %.2f s; %d messages in %s", time.monotonic() - t0, writer.messages,
                     ", ".join(str(p) for p in writer.files))
            return self.status()

    def status(self) -> RecorderStatus:
        with self._lock:
            writer = self._writer or self._last
            if writer is None:
                return RecorderStatus(recording=False)
            return RecorderStatus(
                recording=self.recording,
                path=str(writer.path),
                files=[str(p) for p in writer.files],
                started_ns=self._started_ns,
                messages=writer.messages,
                garbage=writer.garbage,
                dropped=self.dropped + writer.dropped_keys,
                lost=writer.lost,
                queue=len(self._queue),
                queue_max=self.queue_max,
                bytes=writer.bytes,
                channels=writer.channels,
                errors=self.errors,
                last_error=self.last_error,
                stopped_reason=self.stopped_reason,
                queue_bytes=self._queued_bytes,
                pruned=[str(p) for p in writer.pruned],
            )

    def close(self) -> None:
        """Stop and undeclare the queryables."""
        self.stop()
        for q in self._queryables:
            q.undeclare()
        self._queryables = []

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread

    def _drain(self, writer: LogWriter) -> None:
        queue = self._queue
        pop = queue.popleft
        batch_limit = 512  # bounded batches keep tick() (flush, rotation) on time under load
        failed: OSError | None = None
        try:
            while failed is None:
                n = len(queue)
                if n == 0:
                    if self._draining.is_set():
                        break
                    failed = self._tick(writer)
                    time.sleep(0.002)  # idle poll: a wake-up per sample would cost the callback a lock
                    continue
                if self._draining.is_set() and time.monotonic() > self._drain_until:
                    break  # stop() drops the rest: stopping is bounded in time
                if n > self.queue_max:
                    self.queue_max = n
                size = 0
                for i in range(min(n, batch_limit)):
                    if i & 31 == 31:
                        # Hand the GIL over: a Zenoh thread waiting for it (to deliver the next sample)
                        # would otherwise wait out the 5 ms switch interval, and a socket that is not
                        # read makes DROP publishers drop what they send us.
                        time.sleep(0)
                        if self._draining.is_set() and time.monotonic() > self._drain_until:
                            break
                    try:
                        tag, sample, recv_ns, nbytes = pop()
                    except IndexError:  # stop() gave up waiting and dropped the queue: this thread is done
                        return
                    size += nbytes
                    try:
                        self._handle(writer, tag, sample, recv_ns)
                    except OSError as e:
                        failed = e
                        break
                    except Exception as e:
                        self.errors += 1
                        self.last_error = f"{type(e).__name__}: {e}"
                        self._warn(logging.ERROR, "recording a sample failed: %r", e)
                with self._queue_lock:
                    self._queued_bytes -= size
                if failed is None:
                    failed = self._tick(writer)
        finally:
            if failed is not None:
                self._fail(writer, failed)
            else:
                try:
                    writer.close()
                except Exception as e:
                    self.errors += 1
                    self.last_error = f"finishing {writer.path}: {e}"
                    log.exception("finishing %s failed", writer.path)

    def _fail(self, writer: LogWriter, error: OSError) -> None:
        """A write failed: the file cannot be trusted past its last complete chunk. Stop recording, say why."""
        what = "disk full" if error.errno == errno.ENOSPC else (error.strerror or type(error).__name__)
        self.errors += 1
        self.last_error = f"writing {writer.path}: {type(error).__name__}: {error}"
        self.stopped_reason = (f"{what} writing {writer.path}: recording stopped; the file is readable up to its last "
                               "complete chunk")
        log.error("%s", self.stopped_reason)
        self._undeclare_subscribers()
        self._discard_queue(accepting=False)
        writer.abandon()

    def _tick(self, writer: LogWriter) -> OSError | None:
        try:
            writer.tick()
        except OSError as e:  # a full disk, a vanished directory
            return e
        except Exception as e:
            self.errors += 1
            self.last_error = f"writing {writer.path}: {type(e).__name__}: {e}"
            self._warn(logging.ERROR, "writing %s failed: %r", writer.path, e)
        return None

    def _handle(self, writer: LogWriter, tag: int, sample: zenoh.Sample, recv_ns: int) -> None:
        key = str(sample.key_expr)
        if tag == _SAMPLE:
            self._keys.see(key)  # the next samples on it are routed from Zenoh's cache
        if tag == _LIVELINESS:
            writer.write_liveliness(key, sample.kind == zenoh.SampleKind.PUT, recv_ns)
            return
        if sample.kind != zenoh.SampleKind.PUT:
            self.deletes += 1  # nothing in zee deletes keys; a DELETE has no payload to keep
            return
        route = writer.routes.get(key) or writer.route(key)
        if route is None:
            writer.dropped_keys += 1
            return
        data = sample.payload.to_bytes()
        encoding = sample.encoding
        fmt: bus.WireFormat
        if encoding == _MSGPACK:
            fmt = "msgpack"
        elif encoding == _JSON:
            fmt = "json"
        else:
            fmt = bus.wire_format(encoding, data)
        if route.latched or tag == _LATCHED:
            # Latched keys arrive through both subscriptions: keep one copy per publication.
            ts = sample.timestamp
            # Without timestamping on the publisher, identical bytes are the best identity left.
            stamp = str(ts) if ts is not None else f"payload:{zlib.crc32(data)}"
            seen = self._recent[key]
            if stamp in seen:
                return
            seen.append(stamp)
            writer.write_routed(route, data, fmt, recv_ns, _source_ns(sample))
            return
        writer.write_routed(route, data, fmt, recv_ns, None if route.has_stamp else _source_ns(sample))


@contextlib.contextmanager
def recording(
    session: zenoh.Session, output: str | Path, **kwargs: Any
) -> Iterator[Recorder]:
    """A started :class:`Recorder` for the duration of a ``with`` block (stopped and closed after)."""
    recorder = Recorder(session, output, **kwargs)
    try:
        recorder.start()
        yield recorder
    finally:
        recorder.close()
