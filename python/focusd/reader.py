"""Python reader of focusd's focal stacks over iceoryx2 shared memory (PyPI `iceoryx2==0.10.0`).

Why it exists: Python consumers (notebooks, prototypes, OpenCV experiments) get the same
focal stacks as the Rust consumers, zero-copy, as numpy arrays that point straight into the
daemon's shared memory. It mirrors the Rust consumer library's subscriber: it waits on the
`{prefix}/stack/ready` event instead of spinning, validates every header before it touches
the payload (malformed messages and checksum failures are skipped and counted), counts
sequence gaps, regressions and jumps per publisher with the Rust subscriber's rules, retries a
wait interrupted by a signal (SIGSTOP/SIGCONT, a debugger), and keeps working across a daemon
restart.

Library::

    reader = StackReader("focusd")            # root: $FOCUSD_IPC_ROOT when set
    stack = reader.next(timeout_s=1.0)        # None on timeout
    if stack is not None:
        stack.slices                          # numpy uint8 [N, H, W, C] view into shared memory
        stack.header.sequence                 # ctypes StackHeader in shared memory
        del stack                             # release the sample (also when the views die)

A received stack holds one iceoryx2 sample; the daemon lets each subscriber borrow only a few
(`publish.subscriber-borrowed`, default 2), so drop stacks (and their arrays) promptly.

CLI::

    python3 -m focusd.reader --prefix P [--count N] [--timeout S] [--root DIR] --json

prints one JSON line per stack.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import time

import numpy as np

from . import shm

import iceoryx2 as iox

ENV_IPC_ROOT = "FOCUSD_IPC_ROOT"


class ReaderError(RuntimeError):
    """The stack service could not be used; the message says what to do."""


class Terminated(Exception):
    """SIGTERM/SIGINT arrived while waiting."""


class ReceivedStack:
    """One validated stack. Every view below keeps the iceoryx2 sample alive.

    `payload` (uint8, the whole payload), `slices`, `depth` and `ground_truth` are numpy
    views into shared memory; `header` is the ctypes `StackHeader` in shared memory. The
    sample goes back to the daemon when this object and every array taken from it are gone.
    """

    def __init__(self, sample, header: shm.StackHeader, payload: np.ndarray, missed_before: int,
                 received_nanos: int) -> None:
        self._sample = sample
        self.header = header
        self.payload = payload
        self.slices, self.depth, self.ground_truth = shm.stack_arrays(header, payload)
        self.missed_before = missed_before
        self.received_nanos = received_nanos

    @property
    def sequence(self) -> int:
        return int(self.header.sequence)

    def slice_meta(self) -> list:
        """Per-slice metadata (ctypes `SliceMeta`) of the `slice_count` slices."""
        return list(self.header.slice_meta[: self.header.slice_count])

    def crc32(self) -> int:
        """CRC-32 of the whole payload, computed here (compare with `header.payload_crc32`)."""
        return shm.crc32(self.payload)

    def is_zero_copy(self) -> bool:
        """Whether every array is a view of the sample's shared-memory payload (no copy)."""
        base = self.payload.__array_interface__["data"][0]
        ok = base == self._sample.payload().as_ptr() and not self.payload.flags.owndata
        for a in (self.slices, self.depth, self.ground_truth):
            if a is not None:
                ok = ok and not a.flags.owndata and np.shares_memory(a, self.payload)
        return bool(ok)


def default_root() -> str:
    """The root a focusd process uses when none is configured: $XDG_RUNTIME_DIR/focusd, else
    /tmp/focusd-<uid> (as `focusd_node::ipc::root_dir`)."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isabs(xdg) and os.path.isdir(xdg):
        return os.path.join(xdg, "focusd")
    return f"/tmp/focusd-{os.geteuid()}"


def shm_prefix(root: str) -> str:
    """The prefix of the deployment's files in /dev/shm: "fd", FNV-1a (32 bit) of the root path
    without a trailing "/" in 8 hex digits, "_" (as `focusd_node::ipc::shm_prefix`)."""
    h = 0x811C9DC5
    for b in root.rstrip("/").encode():
        h = ((h ^ b) * 0x01000193) & 0xFFFFFFFF
    return f"fd{h:08x}_"


def check_root(root: str) -> None:
    """Refuses a root another user could tamper with, as `focusd_node::ipc::check_root`: it
    must be a directory, not writable by others, owned by this user (or, for root, by
    anyone when its parent is not world-writable)."""
    import stat

    st = os.lstat(root)
    if not stat.S_ISDIR(st.st_mode):
        raise ReaderError(f"iceoryx2 root {root} is not a directory; set {ENV_IPC_ROOT} to the daemon's "
                          "publish.ipc-root, or remove the file")
    if st.st_mode & 0o002:
        raise ReaderError(f"iceoryx2 root {root} is writable by every user, so another user could "
                          f"replace the daemon's services; chmod o-w {root}")
    euid = os.geteuid()
    if not os.access(root, os.W_OK | os.X_OK):
        raise ReaderError(f"iceoryx2 root {root} belongs to uid {st.st_uid} and you (uid {euid}) cannot "
                          "write it; run as the daemon's user or as root, or use a root of your own")
    if st.st_uid != euid:
        parent = os.lstat(os.path.dirname(root.rstrip("/")) or "/")
        if euid != 0 or parent.st_mode & 0o002:
            raise ReaderError(f"iceoryx2 root {root} belongs to uid {st.st_uid}, not to this user "
                              f"(uid {euid}); run as the daemon's user or use a root of your own")


def shm_free_bytes() -> int | None:
    """Bytes free in /dev/shm (None when it cannot be asked)."""
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def node_counter_files(root: str) -> list[str]:
    """iceoryx2's node counter(s) of the deployment at `root` in /dev/shm."""
    prefix = shm_prefix(root)
    try:
        names = os.listdir("/dev/shm")
    except OSError:
        return []
    return [os.path.join("/dev/shm", n) for n in names
            if n.startswith(prefix) and n.endswith(".global_mgmt")]


def tighten_node_counter(root: str) -> None:
    """iceoryx2 creates its node counter readable and writable by every user; make ours the
    owner's only (as `focusd_node::ipc` does after creating a node)."""
    for path in node_counter_files(root):
        try:
            st = os.lstat(path)
            if st.st_uid == os.geteuid() and st.st_mode & 0o077:
                os.chmod(path, 0o600)
        except OSError:
            pass


def ipc_config(root: str | None):
    """iceoryx2 config of the deployment whose root directory is `root` (default:
    $FOCUSD_IPC_ROOT, else the user's default root)."""
    root = root if root is not None else os.environ.get(ENV_IPC_ROOT) or default_root()
    if not os.path.isabs(root):
        raise ReaderError(
            f"iceoryx2 root directory {root!r} is not an absolute path; "
            f"pass the daemon's publish.ipc-root (or set {ENV_IPC_ROOT}) as an absolute directory"
        )
    try:
        os.makedirs(root, mode=0o700, exist_ok=True)
    except FileExistsError:
        pass
    except OSError as e:
        raise ReaderError(f"cannot create iceoryx2 root directory {root}: {e.strerror}; "
                          f"set {ENV_IPC_ROOT} to the daemon's publish.ipc-root") from None
    check_root(root)
    config = iox.config.default()
    # The daemon sets the same path with a trailing slash; iceoryx2 joins names onto it.
    config.global_cfg.root_path = iox.Path.new(root.rstrip("/") + "/")
    config.global_cfg.prefix = iox.FileName.new(shm_prefix(root))
    return config


NODE_SHM_BYTES = 4 << 20
"""Room a node needs in /dev/shm before it is created (as `focusd_node::ipc::NODE_SHM_BYTES`):
iceoryx2 writes its segments right away, and a write into a full /dev/shm is a SIGBUS."""

CONNECT_SHM_BYTES = 1 << 20
"""Room a subscriber needs in /dev/shm to connect (as `focusd_node::ipc::CONNECT_SHM_BYTES`)."""

MAX_GAP = 1 << 20
"""The largest forward jump of the sequence counted as missed stacks (as the Rust subscriber's
`MAX_GAP`); larger ones are counted as `sequence_jumps`."""

_U64 = (1 << 64) - 1


def _sat_add(a: int, b: int) -> int:
    return min(_U64, a + b)


class Sequence:
    """Sequence bookkeeping of one stream, free of I/O, with the Rust subscriber's rules: a
    refused message (malformed, bad checksum) is no missed stack; a sequence going backwards
    is a regression and a forward jump above MAX_GAP a jump, neither counted as missed; every
    counter saturates at 2^64-1."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.refused_since = 0

    def refused(self) -> None:
        self.refused_since = _sat_add(self.refused_since, 1)

    def valid(self, seq: int, new_publisher: bool, counters: dict) -> int:
        """Records a valid message; returns the stacks missed just before it and updates
        `counters` (keys missed, received, sequence_regressions, sequence_jumps)."""
        refused, self.refused_since = self.refused_since, 0
        missed = 0
        if self.last is not None and not new_publisher:
            if seq <= self.last:
                counters["sequence_regressions"] = _sat_add(counters["sequence_regressions"], 1)
            else:
                gap = seq - self.last - 1
                if gap > MAX_GAP:
                    counters["sequence_jumps"] = _sat_add(counters["sequence_jumps"], 1)
                else:
                    missed = max(0, gap - refused)
        counters["missed"] = _sat_add(counters["missed"], missed)
        counters["received"] = _sat_add(counters["received"], 1)
        self.last = seq
        return missed


class _RateLimit:
    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self.next_at = 0.0
        self.suppressed = 0

    def allow(self) -> int | None:
        """None when suppressed, else how many were suppressed since the last allowed."""
        now = time.monotonic()
        if now < self.next_at:
            self.suppressed += 1
            return None
        self.next_at = now + self.every_s
        n, self.suppressed = self.suppressed, 0
        return n


def _open_problem(service: str, e: Exception) -> str:
    kind = e.args[0] if e.args else repr(e)
    if kind == "DoesNotExist":
        return f"{service} does not exist: is focusd running on this prefix and iceoryx2 root?"
    if kind in ("IncompatibleTypes", "IncompatibleMessagingPattern", "IncompatibleAttributes"):
        return (f"{service} exists but carries something else than focusd stacks ({kind}): another "
                "program uses this prefix; give focusd another publish.prefix")
    if kind == "InsufficientPermissions":
        return (f"{service} belongs to another user: run as the user focusd runs as "
                "(sudo -u focusd ...) or as root")
    if kind == "ExceedsMaxNumberOfNodes":
        return f"{service} admits no more processes: stop one of its readers"
    return f"{service}: {kind}"


class StackReader:
    """Subscribes to `{prefix}/stack` and waits on `{prefix}/stack/ready`.

    If the daemon is not running yet, `next` keeps trying to open the service; if it dies and
    restarts, the reader keeps receiving from the new one and counts a publisher restart.
    """

    def __init__(self, prefix: str, root: str | None = None, buffer: int = 2,
                 node_name: str = "focusd-py-reader") -> None:
        self.prefix = prefix.rstrip("/")
        self.buffer = max(1, buffer)
        self.received = 0
        self.missed = 0
        self.malformed = 0
        self.checksum_mismatches = 0
        self.sequence_regressions = 0
        self.sequence_jumps = 0
        self.publisher_restarts = 0
        self.connects = 0
        self.interrupted_waits = 0
        self.last_error: str | None = None
        self._sequence = Sequence()
        self._origin = None
        self._malformed_log = _RateLimit(5.0)
        self._port = None
        config = ipc_config(root)
        self.root = root if root is not None else os.environ.get(ENV_IPC_ROOT) or default_root()
        prefix = shm_prefix(self.root)
        free = shm_free_bytes()
        if free is not None and free < NODE_SHM_BYTES:
            raise ReaderError(
                f"/dev/shm has {free >> 20} MiB free but a reader needs {NODE_SHM_BYTES >> 20} MiB; "
                f"free it (stale focusd files start with {prefix}) or enlarge it (mount -o "
                "remount,size=1G /dev/shm; in a container docker run --shm-size=1g)"
            )
        try:
            self._node = (
                iox.NodeBuilder.new()
                .name(iox.NodeName.new(node_name))
                .config(config)
                .signal_handling_mode(iox.SignalHandlingMode.HandleTerminationRequests)
                .create(iox.ServiceType.Ipc)
            )
        except iox.NodeCreationFailure as e:
            raise ReaderError(
                f"cannot create an iceoryx2 node ({e.args[0] if e.args else e!r}): /dev/shm may be "
                f"full (df -h /dev/shm), or /dev/shm/{prefix}*global_mgmt belongs to another user "
                "or is half-written; start focusd (it names the file to remove) or remove it"
            ) from None
        tighten_node_counter(self.root)

    @property
    def stack_service(self) -> str:
        return f"{self.prefix}/stack"

    @property
    def ready_service(self) -> str:
        return f"{self.prefix}/stack/ready"

    def _connect(self) -> bool:
        # iceoryx2 writes a connection segment into /dev/shm while connecting: on a full one
        # that write is a SIGBUS, so wait for room instead (as the Rust subscriber does).
        free = shm_free_bytes()
        if free is not None and free < CONNECT_SHM_BYTES:
            self.last_error = f"/dev/shm has only {free} bytes free, too little to connect; free some of it"
            return False
        try:
            service = (
                self._node.service_builder(iox.ServiceName.new(self.stack_service))
                .publish_subscribe(iox.Slice[ctypes.c_uint8])
                .user_header(shm.StackHeader)
                .open()
            )
        except iox.PublishSubscribeOpenError as e:
            self.last_error = _open_problem(self.stack_service, e)
            return False
        limit = service.static_config.subscriber_max_buffer_size
        try:
            subscriber = service.subscriber_builder().buffer_size(min(self.buffer, limit)).create()
        except iox.SubscriberCreateError as e:
            self.last_error = (
                f"cannot subscribe to {self.stack_service} ({e.args[0] if e.args else e!r}): it "
                "admits no more subscribers (publish.max-subscribers of the daemon); stop one of "
                "its readers or raise the key"
            )
            return False
        try:
            listener = (
                self._node.service_builder(iox.ServiceName.new(self.ready_service))
                .event()
                .open_or_create()
                .listener_builder()
                .create()
            )
        except (iox.EventOpenOrCreateError, iox.ListenerCreateError) as e:
            self.last_error = (
                f"cannot listen on {self.ready_service} ({e.args[0] if e.args else e!r}); "
                "it admits no more listeners or is not an event service: stop one of its readers"
            )
            return False
        self._port = (service, subscriber, listener)
        self.connects += 1
        return True

    def _check_terminated(self) -> None:
        try:
            self._node.wait(iox.Duration.from_millis(0))
        except iox.NodeWaitFailure as e:
            raise Terminated(str(e)) from None

    def next(self, timeout_s: float = 1.0) -> ReceivedStack | None:
        """The next valid stack, or None when none arrived within `timeout_s`.

        Raises `Terminated` on SIGTERM/SIGINT, `ReaderError` when iceoryx2 refuses to hand out
        a sample (for instance: too many stacks still held).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            self._check_terminated()
            if self._port is None and not self._connect():
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                time.sleep(min(0.1, left))
                continue
            stack = self._try_receive()
            if stack is not None:
                return stack
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                self._port[2].timed_wait(iox.Duration.from_secs_f64(min(left, 0.5)))
            except iox.ListenerWaitError:
                # A signal interrupted the wait (SIGSTOP/SIGCONT, a debugger, SIGWINCH): only
                # SIGTERM/SIGINT end the stream, and _check_terminated tells them apart.
                self.interrupted_waits += 1

    def _try_receive(self) -> ReceivedStack | None:
        subscriber = self._port[1]
        while True:
            try:
                sample = subscriber.receive()
            except iox.ReceiveError as e:
                raise ReaderError(
                    f"cannot receive from {self.stack_service}: {e!r}; drop received stacks "
                    "(and their arrays) sooner, the daemon lets each subscriber hold only "
                    "publish.subscriber-borrowed stacks"
                ) from None
            if sample is None:
                return None
            received_nanos = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
            # The header and payload stay valid as long as `sample` lives; the ctypes objects
            # carry a reference to it (as_memory_view() alone would not keep it alive).
            header = shm.StackHeader.from_address(sample.user_header_ptr)
            header._iox2_sample = sample
            payload_slice = sample.payload()
            payload_len = payload_slice.len()
            try:
                shm.validate_stack(header, payload_len, payload_slice.as_ptr())
            except shm.StackError as e:
                self.malformed = _sat_add(self.malformed, 1)
                self._sequence.refused()
                self._refuse(f"dropped a malformed stack message: {e}", self.malformed)
                sample.delete()
                continue
            raw = (ctypes.c_uint8 * payload_len).from_address(payload_slice.as_ptr())
            raw._iox2_sample = sample
            payload = np.frombuffer(raw, dtype=np.uint8)
            payload.flags.writeable = False
            seq = int(header.sequence)
            if header.flags & shm.FLAG_CHECKSUM:
                crc = shm.crc32(payload)
                if crc != header.payload_crc32:
                    self.checksum_mismatches = _sat_add(self.checksum_mismatches, 1)
                    self._sequence.refused()
                    self._refuse(
                        f"dropped stack {seq}: its payload CRC-32 is {crc:08x} but its header says "
                        f"{int(header.payload_crc32):08x} (the payload changed after it was sent)",
                        self.checksum_mismatches,
                    )
                    del payload, raw
                    sample.delete()
                    continue
            origin = sample.header.publisher_id.value
            new_publisher = self._origin is not None and self._origin != origin
            if new_publisher:
                self.publisher_restarts = _sat_add(self.publisher_restarts, 1)
            self._origin = origin
            c = {"missed": self.missed, "received": self.received,
                 "sequence_regressions": self.sequence_regressions, "sequence_jumps": self.sequence_jumps}
            missed_before = self._sequence.valid(seq, new_publisher, c)
            self.missed, self.received = c["missed"], c["received"]
            self.sequence_regressions, self.sequence_jumps = c["sequence_regressions"], c["sequence_jumps"]
            return ReceivedStack(sample, header, payload, missed_before, received_nanos)

    def _refuse(self, message: str, total: int) -> None:
        self.last_error = message
        suppressed = self._malformed_log.allow()
        if suppressed is not None:
            more = f", {suppressed} more not shown" if suppressed else ""
            print(f"focusd.reader: {message} (total {total}{more})", file=sys.stderr)

    def counters(self) -> dict:
        return {
            "received": self.received,
            "missed": self.missed,
            "publisher_restarts": self.publisher_restarts,
            "malformed": self.malformed,
            "checksum_mismatches": self.checksum_mismatches,
            "sequence_regressions": self.sequence_regressions,
            "sequence_jumps": self.sequence_jumps,
            "connects": self.connects,
            "interrupted_waits": self.interrupted_waits,
        }


def fourcc(code: int) -> str:
    return int(code).to_bytes(4, "little").decode("ascii", "replace")


def stack_record(s: ReceivedStack) -> dict:
    """The JSON summary of one stack the CLI prints."""
    h = s.header
    metas = s.slice_meta()
    return {
        "sequence": s.sequence,
        "slice_count": int(h.slice_count),
        "width": int(h.width),
        "height": int(h.height),
        "row_stride_bytes": int(h.row_stride_bytes),
        "pixel_format": fourcc(h.pixel_format),
        "flags": int(h.flags),
        "focus_requested": [int(m.focus_requested) for m in metas],
        "focus_readback": [int(m.focus_readback) for m in metas],
        "timestamps_nanos": [int(m.timestamp_nanos) for m in metas],
        "sweep_start_nanos": int(h.sweep_start_nanos),
        "sweep_end_nanos": int(h.sweep_end_nanos),
        "publish_nanos": int(h.publish_nanos),
        "received_nanos": s.received_nanos,
        "payload_bytes": int(s.payload.size),
        "crc32": f"{s.crc32():08x}",
        "payload_crc32": f"{int(h.payload_crc32):08x}",
        "slices_shape": list(s.slices.shape),
        "depth_shape": None if s.depth is None else list(s.depth.shape),
        "ground_truth_shape": None if s.ground_truth is None else list(s.ground_truth.shape),
        "zero_copy": s.is_zero_copy(),
        "missed_before": s.missed_before,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Receive focusd focal stacks over iceoryx2.")
    p.add_argument("--prefix", required=True, help="service prefix of the daemon (publish.prefix)")
    p.add_argument("--root", help=f"iceoryx2 root directory (default: ${ENV_IPC_ROOT}, else $XDG_RUNTIME_DIR/focusd, else /tmp/focusd-UID)")
    p.add_argument("--count", type=int, default=1, help="stacks to receive (0: until SIGTERM)")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for all stacks")
    p.add_argument("--json", action="store_true", help="one JSON line per stack on stdout")
    args = p.parse_args(argv)
    try:
        reader = StackReader(args.prefix, root=args.root)
    except (ReaderError, iox.NodeCreationFailure, iox.ConfigCreationError) as e:
        print(f"focusd.reader: cannot start: {e}", file=sys.stderr)
        return 2
    deadline = time.monotonic() + args.timeout
    got = 0
    try:
        while args.count == 0 or got < args.count:
            left = deadline - time.monotonic()
            if args.count and left <= 0:
                print(
                    f"focusd.reader: only {got} of {args.count} stacks within {args.timeout} s "
                    f"on {reader.stack_service} (last problem: {reader.last_error}); is focusd "
                    f"running with --prefix {args.prefix} and the same iceoryx2 root?",
                    file=sys.stderr,
                )
                return 1
            stack = reader.next(timeout_s=min(left, 1.0) if args.count else 1.0)
            if stack is None:
                continue
            rec = stack_record(stack)
            del stack  # give the sample back before waiting for the next
            got += 1
            if args.json:
                print(json.dumps(rec), flush=True)
            else:
                print(f"stack {rec['sequence']}: {rec['slice_count']} x {rec['width']}x{rec['height']} "
                      f"{rec['pixel_format']} crc32 {rec['crc32']} zero-copy {rec['zero_copy']}", flush=True)
    except Terminated:
        pass
    except ReaderError as e:
        print(f"focusd.reader: {e}", file=sys.stderr)
        return 1
    print(f"focusd.reader: {json.dumps(reader.counters())}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
