"""Python reader of focusd's focal stacks over iceoryx2 shared memory (PyPI `iceoryx2==0.10.0`).

Why it exists: Python consumers (notebooks, prototypes, OpenCV experiments) get the same
focal stacks as the Rust consumers, zero-copy, as numpy arrays that point straight into the
daemon's shared memory. It mirrors the Rust consumer library's subscriber: it waits on the
`{prefix}/stack/ready` event instead of spinning, validates every header before it touches
the payload (malformed messages are skipped and counted), counts sequence gaps per
publisher, and keeps working across a daemon restart.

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


def ipc_config(root: str | None):
    """iceoryx2 config whose root directory is `root` (default: $FOCUSD_IPC_ROOT, else iceoryx2's)."""
    root = root if root is not None else os.environ.get(ENV_IPC_ROOT)
    config = iox.config.default()
    if root:
        if not os.path.isabs(root):
            raise ReaderError(
                f"iceoryx2 root directory {root!r} is not an absolute path; "
                f"pass the daemon's publish.ipc-root (or set {ENV_IPC_ROOT}) as an absolute directory"
            )
        os.makedirs(root, mode=0o700, exist_ok=True)
        # The daemon sets the same path with a trailing slash; iceoryx2 joins names onto it.
        config.global_cfg.root_path = iox.Path.new(root.rstrip("/") + "/")
    return config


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
        self.publisher_restarts = 0
        self.connects = 0
        self.last_error: str | None = None
        self._last: tuple[int, int] | None = None
        self._port = None
        self._node = (
            iox.NodeBuilder.new()
            .name(iox.NodeName.new(node_name))
            .config(ipc_config(root))
            .signal_handling_mode(iox.SignalHandlingMode.HandleTerminationRequests)
            .create(iox.ServiceType.Ipc)
        )

    @property
    def stack_service(self) -> str:
        return f"{self.prefix}/stack"

    @property
    def ready_service(self) -> str:
        return f"{self.prefix}/stack/ready"

    def _connect(self) -> bool:
        try:
            service = (
                self._node.service_builder(iox.ServiceName.new(self.stack_service))
                .publish_subscribe(iox.Slice[ctypes.c_uint8])
                .user_header(shm.StackHeader)
                .open()
            )
        except iox.PublishSubscribeOpenError as e:
            self.last_error = f"{self.stack_service}: {e!r}"
            return False
        limit = service.static_config.subscriber_max_buffer_size
        subscriber = service.subscriber_builder().buffer_size(min(self.buffer, limit)).create()
        listener = (
            self._node.service_builder(iox.ServiceName.new(self.ready_service))
            .event()
            .open_or_create()
            .listener_builder()
            .create()
        )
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
            except iox.ListenerWaitError as e:
                raise Terminated(str(e)) from None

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
                shm.validate_stack(header, payload_len)
            except shm.StackError as e:
                self.malformed += 1
                self.last_error = f"dropped a malformed stack message: {e}"
                print(f"focusd.reader: {self.last_error} (total {self.malformed})", file=sys.stderr)
                sample.delete()
                continue
            raw = (ctypes.c_uint8 * payload_len).from_address(payload_slice.as_ptr())
            raw._iox2_sample = sample
            payload = np.frombuffer(raw, dtype=np.uint8)
            payload.flags.writeable = False
            origin = sample.header.publisher_id.value
            seq = int(header.sequence)
            missed_before = 0
            if self._last is not None:
                if self._last[0] == origin:
                    missed_before = max(0, seq - (self._last[1] + 1))
                else:
                    self.publisher_restarts += 1
            self.missed += missed_before
            self.received += 1
            self._last = (origin, seq)
            return ReceivedStack(sample, header, payload, missed_before, received_nanos)

    def counters(self) -> dict:
        return {
            "received": self.received,
            "missed": self.missed,
            "publisher_restarts": self.publisher_restarts,
            "malformed": self.malformed,
            "connects": self.connects,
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
    p.add_argument("--root", help=f"iceoryx2 root directory (default: ${ENV_IPC_ROOT}, else iceoryx2's)")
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
