"""Tests of focusd.reader against a publisher in this process (no daemon needed).

Run: `PYTHONPATH=python python3 -m unittest discover -s python/tests` (from the repository
root), with an interpreter that has `pip install -r python/requirements.txt`.

A Python publisher with the daemon's service types sends crafted stacks under a private
iceoryx2 root, so the reader's validation, gap counting and sample lifetime are checked
without timing assumptions.
"""

from __future__ import annotations

import ctypes
import gc
import os
import signal
import subprocess
import sys
import tempfile
import time
import unittest
import zlib

import numpy as np

from focusd import reader as fr

shm = fr.shm
iox = fr.iox

W, H, N = 8, 6, 3
BORROWED = 2


def payload_layout(ground_truth: bool) -> tuple[int, int]:
    """(slices length, total payload length) with the ground-truth block 64-byte aligned."""
    slices_len = W * 3 * H * N
    if not ground_truth:
        return slices_len, slices_len
    gt_offset = -(-slices_len // shm.PAYLOAD_ALIGNMENT) * shm.PAYLOAD_ALIGNMENT
    return slices_len, gt_offset + W * H * 4


class Publisher:
    """A stand-in for focusd: same service names and types, crafted headers."""

    def __init__(self, root: str, prefix: str, max_subscribers: int = 4) -> None:
        self.node = (
            iox.NodeBuilder.new()
            .name(iox.NodeName.new("test-publisher"))
            .config(fr.ipc_config(root))
            .create(iox.ServiceType.Ipc)
        )
        service = (
            self.node.service_builder(iox.ServiceName.new(f"{prefix}/stack"))
            .publish_subscribe(iox.Slice[ctypes.c_uint8])
            .user_header(shm.StackHeader)
            .max_publishers(1)
            .max_subscribers(max_subscribers)
            .subscriber_max_buffer_size(8)
            .subscriber_max_borrowed_samples(BORROWED)
            .history_size(0)
            .create()
        )
        _, self.max_len = payload_layout(True)
        self.publisher = service.publisher_builder().initial_max_slice_len(self.max_len).create()
        self.notifier = (
            self.node.service_builder(iox.ServiceName.new(f"{prefix}/stack/ready"))
            .event()
            .open_or_create()
            .notifier_builder()
            .create()
        )
        self.service = service

    def send(self, sequence: int, corrupt: str | None = None) -> bytes:
        """Sends a stack (slice i filled with i+sequence, ground truth = 1.5 m); returns the payload."""
        slices_len, total = payload_layout(True)
        data = bytearray(total)
        for i in range(N):
            start = i * W * 3 * H
            data[start : start + W * 3 * H] = bytes([(i + sequence) % 256]) * (W * 3 * H)
        gt_offset = total - W * H * 4
        data[gt_offset:] = np.full(W * H, 1.5, dtype=np.float32).tobytes()
        sample = self.publisher.loan_slice_uninit(total)
        h = sample.user_header().contents
        ctypes.memset(ctypes.addressof(h), 0, ctypes.sizeof(h))
        h.magic = shm.STACK_MAGIC
        h.layout_version = shm.LAYOUT_VERSION
        h.sequence = sequence
        h.slice_count, h.width, h.height = N, W, H
        h.row_stride_bytes = W * 3
        h.pixel_format = shm.FOURCC_RGB24
        h.flags = shm.FLAG_GROUND_TRUTH | shm.FLAG_CHECKSUM
        h.slices.offset, h.slices.length = 0, slices_len
        h.ground_truth.offset, h.ground_truth.length = gt_offset, W * H * 4
        for i in range(N):
            h.slice_meta[i].focus_requested = 10 * i
            h.slice_meta[i].timestamp_nanos = 1000 + i
        h.payload_crc32 = zlib.crc32(data) & 0xFFFFFFFF
        if corrupt == "magic":
            h.magic = 0
        elif corrupt == "overflow":
            h.ground_truth.offset = total  # block past the end of the payload
        elif corrupt == "crc":
            h.payload_crc32 ^= 1
        ctypes.memmove(sample.payload().as_ptr(), bytes(data), total)
        sample.assume_init().send()
        self.notifier.notify()
        return bytes(data)


class ReaderTest(unittest.TestCase):
    def setUp(self) -> None:
        self.tmp = tempfile.TemporaryDirectory(prefix="focusd-pyreader-")
        self.root = os.path.join(self.tmp.name, "ipc")
        self.prefix = f"t-py-{os.getpid()}-{self.id().rsplit('.', 1)[-1]}"
        self.pub = Publisher(self.root, self.prefix)
        self.reader = fr.StackReader(self.prefix, root=self.root, buffer=8)
        self.assertIsNone(self.reader.next(timeout_s=0.05))  # connects; nothing sent yet
        self.assertEqual(self.reader.connects, 1)

    def tearDown(self) -> None:
        del self.reader, self.pub
        gc.collect()
        # The root goes away with the temporary directory; so does its node counter.
        for path in fr.node_counter_files(self.root):
            os.remove(path)
        self.tmp.cleanup()

    def test_zero_copy_views_match_what_was_sent(self) -> None:
        sent = self.pub.send(5)
        s = self.reader.next(timeout_s=2.0)
        self.assertIsNotNone(s)
        self.assertEqual(s.sequence, 5)
        self.assertEqual(s.slices.shape, (N, H, W, 3))
        self.assertEqual(s.payload.tobytes(), sent)
        self.assertTrue(np.all(s.slices[2] == 7))
        self.assertTrue(np.all(s.ground_truth == np.float32(1.5)))
        self.assertIsNone(s.depth)
        self.assertEqual(s.crc32(), s.header.payload_crc32)
        self.assertTrue(s.is_zero_copy())
        self.assertFalse(s.slices.flags.owndata)
        self.assertFalse(s.slices.flags.writeable)
        ptr = s._sample.payload().as_ptr()
        self.assertEqual(s.slices.__array_interface__["data"][0], ptr)
        rec = fr.stack_record(s)
        self.assertEqual(rec["focus_requested"], [0, 10, 20])
        self.assertEqual(rec["pixel_format"], "RGB3")
        self.assertTrue(rec["zero_copy"])

    def test_malformed_messages_are_skipped_and_counted(self) -> None:
        self.pub.send(0, corrupt="magic")
        self.pub.send(1, corrupt="overflow")
        self.pub.send(2)
        s = self.reader.next(timeout_s=2.0)
        self.assertIsNotNone(s)
        self.assertEqual(s.sequence, 2)
        self.assertEqual(self.reader.malformed, 2)
        self.assertEqual(self.reader.received, 1)

    def test_sequence_gaps_are_counted(self) -> None:
        for seq in (0, 1, 4, 5, 9):
            self.pub.send(seq)
        missed = []
        for _ in range(5):
            s = self.reader.next(timeout_s=2.0)
            missed.append(s.missed_before)
            del s
        self.assertEqual(missed, [0, 0, 2, 0, 3])
        self.assertEqual(self.reader.missed, 5)
        self.assertEqual(self.reader.publisher_restarts, 0)

    def test_refused_messages_are_not_missed(self) -> None:
        self.pub.send(0)
        self.pub.send(1, corrupt="magic")
        self.pub.send(2, corrupt="crc")
        self.pub.send(3)
        got = []
        for _ in range(2):
            s = self.reader.next(timeout_s=2.0)
            got.append((s.sequence, s.missed_before))
            del s
        self.assertEqual(got, [(0, 0), (3, 0)])
        c = self.reader.counters()
        self.assertEqual((c["received"], c["missed"], c["malformed"], c["checksum_mismatches"]), (2, 0, 1, 1))

    def test_a_wrong_checksum_is_refused(self) -> None:
        self.pub.send(7, corrupt="crc")
        self.assertIsNone(self.reader.next(timeout_s=0.3))
        self.assertEqual(self.reader.checksum_mismatches, 1)
        self.assertIn("CRC-32", self.reader.last_error)

    def test_jumps_and_regressions_are_counted_apart_from_missed(self) -> None:
        for seq in (10, 1 << 62, 5, 6):
            self.pub.send(seq)
        for _ in range(4):
            s = self.reader.next(timeout_s=2.0)
            self.assertEqual(s.missed_before, 0)
            del s
        c = self.reader.counters()
        self.assertEqual((c["missed"], c["sequence_jumps"], c["sequence_regressions"]), (0, 1, 1))

    def test_sequence_rules_saturate(self) -> None:
        seq = fr.Sequence()
        c = {"missed": (1 << 64) - 2, "received": 0, "sequence_regressions": 0, "sequence_jumps": 0}
        seq.valid(0, False, c)
        self.assertEqual(seq.valid(fr.MAX_GAP + 1, False, c), fr.MAX_GAP)
        self.assertEqual(c["missed"], (1 << 64) - 1)
        self.assertEqual(seq.valid(fr.MAX_GAP + 3, True, c), 0)  # a new publisher starts afresh

    def test_a_full_service_is_explained(self) -> None:
        prefix = self.prefix + "-full"
        pub = Publisher(self.root, prefix, max_subscribers=1)
        first = fr.StackReader(prefix, root=self.root)
        self.assertIsNone(first.next(timeout_s=0.05))
        second = fr.StackReader(prefix, root=self.root, node_name="second")
        self.assertIsNone(second.next(timeout_s=0.05))
        self.assertEqual(second.connects, 0)
        self.assertIn("admits no more subscribers", second.last_error)
        del first, second, pub

    def test_a_service_of_another_type_is_explained(self) -> None:
        prefix = self.prefix + "-other"
        other = (
            self.pub.node.service_builder(iox.ServiceName.new(f"{prefix}/stack"))
            .publish_subscribe(ctypes.c_uint64)
            .create()
        )
        r = fr.StackReader(prefix, root=self.root, node_name="typed")
        self.assertIsNone(r.next(timeout_s=0.05))
        self.assertIn("something else than focusd stacks", r.last_error)
        del r, other

    def test_a_root_others_can_write_is_refused(self) -> None:
        bad = os.path.join(self.tmp.name, "open")
        os.mkdir(bad)
        os.chmod(bad, 0o777)
        with self.assertRaisesRegex(fr.ReaderError, "writable by every user"):
            fr.ipc_config(bad)
        plain = os.path.join(self.tmp.name, "file")
        open(plain, "w").close()
        with self.assertRaisesRegex(fr.ReaderError, "not a directory"):
            fr.ipc_config(plain)

    def test_stop_and_continue_do_not_end_the_stream(self) -> None:
        env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(fr.__file__))))
        proc = subprocess.Popen(
            [sys.executable, "-m", "focusd.reader", "--prefix", self.prefix, "--root", self.root,
             "--count", "2", "--timeout", "20", "--json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True,
        )
        try:
            deadline = time.monotonic() + 10
            while self.pub.service.dynamic_config.number_of_subscribers < 2:  # ours and its
                self.assertLess(time.monotonic(), deadline, "the reader did not subscribe")
                time.sleep(0.05)
            time.sleep(0.2)  # let it enter its wait
            for _ in range(3):
                os.kill(proc.pid, signal.SIGSTOP)
                time.sleep(0.05)
                os.kill(proc.pid, signal.SIGCONT)
                time.sleep(0.05)
            self.assertIsNone(proc.poll(), "the reader ended its stream after SIGSTOP/SIGCONT")
            self.pub.send(1)
            self.pub.send(2)
            out, err = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
        self.assertEqual(proc.returncode, 0, err)
        self.assertEqual([__import__("json").loads(l)["sequence"] for l in out.splitlines()], [1, 2])
        self.assertIn('"interrupted_waits": ', err)

    def test_the_node_counter_is_the_owners_only(self) -> None:
        files = fr.node_counter_files(self.root)
        self.assertEqual(len(files), 1)
        self.assertEqual(os.stat(files[0]).st_mode & 0o777, 0o600)

    def test_arrays_keep_the_sample_alive(self) -> None:
        for seq in range(BORROWED + 1):
            self.pub.send(seq)
        kept = []
        for _ in range(BORROWED):
            s = self.reader.next(timeout_s=2.0)
            kept.append((s.slices, s.header))  # only the views survive the stack object
            del s
        gc.collect()
        # Each view still holds its sample: iceoryx2 refuses to lend one more.
        with self.assertRaises(fr.ReaderError):
            self.reader.next(timeout_s=0.5)
        self.assertTrue(np.all(kept[1][0][0] == 1))
        self.assertEqual([h.sequence for _, h in kept], [0, 1])
        kept.clear()
        gc.collect()
        s = self.reader.next(timeout_s=2.0)
        self.assertIsNotNone(s)
        self.assertEqual(s.sequence, BORROWED)


if __name__ == "__main__":
    unittest.main()
