"""ctypes mirror of focusd's shared-memory message layouts (crate `focusd-shm-schema`).

Every Structure here has the same size, field order and offsets as its `#[repr(C)]` Rust
counterpart; `python3 -m focusd.shm --layout` prints the table the Rust test compares against.
`type_name()` returns the explicit iceoryx2 type name, so iceoryx2's Python binding can open
the services the daemon creates.
"""

from __future__ import annotations

import ctypes
import sys
import zlib

LAYOUT_VERSION = 6
STACK_MAGIC = int.from_bytes(b"FDST", "little")
STATS_MAGIC = int.from_bytes(b"FDSS", "little")
DEPTH_MAGIC = int.from_bytes(b"FDDP", "little")
OBSTACLE_MAGIC = int.from_bytes(b"FDOB", "little")
SAMPLE_MAGIC = int.from_bytes(b"FDSA", "little")
# SampleHeader.flags
SAMPLE_FLAG_FULL_DEPTH = 1 << 0
SAMPLE_FLAG_LENS = 1 << 1
MAX_SLICES = 64
MAX_STAT_ENTRIES = 32
MAX_BANDS = 32
PAYLOAD_ALIGNMENT = 64
DEPTH_INVALID_M = 0.0
FOURCC_RGB24 = int.from_bytes(b"RGB3", "little")
FOURCC_YUYV = int.from_bytes(b"YUYV", "little")

FLAG_ROLLING = 1 << 0
FLAG_INTRINSICS = 1 << 1
FLAG_LENS = 1 << 2
FLAG_DEPTH = 1 << 3
FLAG_GROUND_TRUTH = 1 << 4
FLAG_CHECKSUM = 1 << 5
FLAG_DEPTH_POSE = 1 << 6
# A depth sensor is configured but no depth frame arrived during this stack's sweep: FLAG_DEPTH
# is clear and the depth blocks are absent.
FLAG_DEPTH_MISSING = 1 << 7

# DepthHeader.flags: far_bound_m holds the lower bound of the pixels whose confidence is
# DEPTH_FARTHER_THAN_BOUND (no depth, but at least that far).
DEPTH_FLAG_FAR_BOUND = 1 << 0
DEPTH_FARTHER_THAN_BOUND = -1.0


class _Named(ctypes.Structure):
    _type_name = ""

    @staticmethod
    def _name(cls) -> str:
        return cls._type_name

    @classmethod
    def type_name(cls) -> str:
        return cls._type_name


class BlockRef(_Named):
    _type_name = "focusd::BlockRef"
    _fields_ = [("offset", ctypes.c_uint64), ("length", ctypes.c_uint64)]


class CameraIntrinsics(_Named):
    _type_name = "focusd::CameraIntrinsics"
    _fields_ = [
        ("fx", ctypes.c_double),
        ("fy", ctypes.c_double),
        ("cx", ctypes.c_double),
        ("cy", ctypes.c_double),
        ("distortion", ctypes.c_double * 5),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
    ]


class LensMeta(_Named):
    _type_name = "focusd::LensMeta"
    _fields_ = [
        ("focal_length_mm", ctypes.c_double),
        ("f_number", ctypes.c_double),
        ("pixel_pitch_um", ctypes.c_double),
        ("sensor_distance_at_min_mm", ctypes.c_double),
        ("sensor_distance_at_max_mm", ctypes.c_double),
        ("control_min", ctypes.c_int32),
        ("control_max", ctypes.c_int32),
        ("breathing_per_control", ctypes.c_double),
    ]


class Transform(_Named):
    _type_name = "focusd::Transform"
    _fields_ = [("rotation", ctypes.c_double * 9), ("translation_m", ctypes.c_double * 3)]


class DepthMeta(_Named):
    _type_name = "focusd::DepthMeta"
    _fields_ = [
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("frames_aggregated", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("first_timestamp_nanos", ctypes.c_uint64),
        ("last_timestamp_nanos", ctypes.c_uint64),
        ("first_device_ticks", ctypes.c_uint64),
        ("last_device_ticks", ctypes.c_uint64),
        ("ir_intrinsics", CameraIntrinsics),
        ("webcam_from_kinect", Transform),
    ]


class SliceMeta(_Named):
    _type_name = "focusd::SliceMeta"
    _fields_ = [
        ("focus_requested", ctypes.c_int32),
        ("focus_readback", ctypes.c_int32),
        ("exposure_micros", ctypes.c_uint32),
        ("frames_discarded", ctypes.c_uint32),
        ("timestamp_nanos", ctypes.c_uint64),
        ("camera_sequence", ctypes.c_uint64),
    ]


class StackHeader(_Named):
    _type_name = "focusd::StackHeader"
    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("layout_version", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("sweep_start_nanos", ctypes.c_uint64),
        ("sweep_end_nanos", ctypes.c_uint64),
        ("publish_nanos", ctypes.c_uint64),
        ("slice_count", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("row_stride_bytes", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("frames_dropped_total", ctypes.c_uint64),
        ("stacks_dropped_total", ctypes.c_uint64),
        ("payload_crc32", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("slices", BlockRef),
        ("depth", BlockRef),
        ("ground_truth", BlockRef),
        ("depth_valid_frames", BlockRef),
        ("intrinsics", CameraIntrinsics),
        ("lens", LensMeta),
        ("depth_meta", DepthMeta),
        ("slice_meta", SliceMeta * MAX_SLICES),
    ]


class StatEntry(_Named):
    _type_name = "focusd::StatEntry"
    _fields_ = [("key", ctypes.c_uint8 * 24), ("value", ctypes.c_double)]


class StatsMessage(_Named):
    _type_name = "focusd::StatsMessage"
    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("layout_version", ctypes.c_uint32),
        ("process_id", ctypes.c_uint32),
        ("entry_count", ctypes.c_uint32),
        ("timestamp_nanos", ctypes.c_uint64),
        ("uptime_s", ctypes.c_double),
        ("name", ctypes.c_uint8 * 32),
        ("entries", StatEntry * MAX_STAT_ENTRIES),
    ]


class DepthHeader(_Named):
    _type_name = "focusd::DepthHeader"
    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("layout_version", ctypes.c_uint32),
        ("source_sequence", ctypes.c_uint64),
        ("method", ctypes.c_uint8 * 16),
        ("model_id", ctypes.c_uint8 * 32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("far_bound_m", ctypes.c_float),
        ("focus_near_m", ctypes.c_float),
        ("focus_far_m", ctypes.c_float),
        ("depth", BlockRef),
        ("confidence", BlockRef),
        ("sweep_start_nanos", ctypes.c_uint64),
        ("sweep_end_nanos", ctypes.c_uint64),
        ("stack_sent_nanos", ctypes.c_uint64),
        ("stack_received_nanos", ctypes.c_uint64),
        ("preprocessed_nanos", ctypes.c_uint64),
        ("computed_nanos", ctypes.c_uint64),
        ("published_nanos", ctypes.c_uint64),
        ("intrinsics", CameraIntrinsics),
    ]


class ObstacleScan(_Named):
    _type_name = "focusd::ObstacleScan"
    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("layout_version", ctypes.c_uint32),
        ("source_sequence", ctypes.c_uint64),
        ("method", ctypes.c_uint8 * 16),
        ("band_count", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("angle_min_rad", ctypes.c_float),
        ("angle_max_rad", ctypes.c_float),
        ("published_nanos", ctypes.c_uint64),
        ("nearest_m", ctypes.c_float * MAX_BANDS),
        ("coverage", ctypes.c_float * MAX_BANDS),
        ("closer_than_m", ctypes.c_float),
        ("closer_mask", ctypes.c_uint32),
        ("evidence_nanos", ctypes.c_uint64 * MAX_BANDS),
    ]


class SampleHeader(_Named):
    """A registered sample (`focus-register` on `{prefix}/sample`): slices at the model input,
    cleaned depth at the model output with its mask and support, the crop, lens and focus."""

    _type_name = "focusd::SampleHeader"
    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("layout_version", ctypes.c_uint32),
        ("source_sequence", ctypes.c_uint64),
        ("sweep_start_nanos", ctypes.c_uint64),
        ("sweep_end_nanos", ctypes.c_uint64),
        ("stack_sent_nanos", ctypes.c_uint64),
        ("published_nanos", ctypes.c_uint64),
        ("slice_count", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("input_width", ctypes.c_uint32),
        ("input_height", ctypes.c_uint32),
        ("output_width", ctypes.c_uint32),
        ("output_height", ctypes.c_uint32),
        ("crop_x0", ctypes.c_uint32),
        ("crop_y0", ctypes.c_uint32),
        ("crop_width", ctypes.c_uint32),
        ("crop_height", ctypes.c_uint32),
        ("valid_outputs", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("slices", BlockRef),
        ("depth", BlockRef),
        ("mask", BlockRef),
        ("support", BlockRef),
        ("full_depth", BlockRef),
        ("intrinsics", CameraIntrinsics),
        ("lens", LensMeta),
        ("focus_controls", ctypes.c_int32 * MAX_SLICES),
        ("focus_distances_m", ctypes.c_float * MAX_SLICES),
    ]


class SampleError(ValueError):
    """A malformed or truncated sample message."""


def sample_arrays(h: SampleHeader, payload):
    """Validates a sample like `SampleHeader::validate` and returns zero-copy numpy views:
    (slices [N,H,W,3] uint8, depth [h,w] f32, mask [h,w] uint8, support [h,w] uint16,
    full-resolution depth [crop_h,crop_w] f32 or None)."""
    import numpy as np

    buf = np.frombuffer(payload, dtype=np.uint8)
    if h.magic != SAMPLE_MAGIC:
        raise SampleError(f"sample header magic is {h.magic:#010x}, expected FDSA")
    if h.layout_version != LAYOUT_VERSION:
        raise SampleError(
            f"sample layout version {h.layout_version} is not supported (this reader reads {LAYOUT_VERSION})"
        )
    if h.flags & ~(SAMPLE_FLAG_FULL_DEPTH | SAMPLE_FLAG_LENS):
        raise SampleError(f"sample header flags {h.flags:#x} hold bits this reader does not know")
    if not 1 <= h.slice_count <= MAX_SLICES:
        raise SampleError(f"sample header field `slice_count` is {h.slice_count}, outside 1..=64")
    for f in ("input_width", "input_height", "output_width", "output_height"):
        if not 1 <= getattr(h, f) <= MAX_IMAGE_SIDE:
            raise SampleError(f"sample header field `{f}` is {getattr(h, f)}, outside 1..=8192")
    n_in = h.input_width * h.input_height
    n_out = h.output_width * h.output_height
    full = bool(h.flags & SAMPLE_FLAG_FULL_DEPTH)
    blocks = [
        ("slices", h.slices, h.slice_count * n_in * 3),
        ("depth", h.depth, n_out * 4),
        ("mask", h.mask, n_out),
        ("support", h.support, n_out * 2),
        ("full_depth", h.full_depth, h.crop_width * h.crop_height * 4 if full else 0),
    ]
    for name, b, length in blocks:
        if length == 0 and b.offset == 0 and b.length == 0:
            continue
        if b.length != length or b.offset % PAYLOAD_ALIGNMENT or b.offset + b.length > buf.size:
            raise SampleError(
                f"sample block `{name}` (offset {b.offset}, length {b.length}) does not match a "
                f"{length}-byte block at a 64-byte aligned offset inside a {buf.size}-byte payload"
            )
    for i, (na, a, _) in enumerate(blocks):
        for nb, b, _ in blocks[i + 1:]:
            if a.length and b.length and a.offset < b.offset + b.length and b.offset < a.offset + a.length:
                raise SampleError(f"sample blocks `{na}` and `{nb}` overlap")
    if buf.ctypes.data % 4:
        raise SampleError("sample payload is not 4-byte aligned in memory, so its f32 blocks cannot be read in place")

    def view(b, dtype, shape):
        return buf[b.offset : b.offset + b.length].view(dtype).reshape(shape)

    oh, ow = h.output_height, h.output_width
    return (
        view(h.slices, np.uint8, (h.slice_count, h.input_height, h.input_width, 3)),
        view(h.depth, np.float32, (oh, ow)),
        view(h.mask, np.uint8, (oh, ow)),
        view(h.support, np.uint16, (oh, ow)),
        view(h.full_depth, np.float32, (h.crop_height, h.crop_width)) if full else None,
    )


class StackError(ValueError):
    """A malformed or truncated stack message."""


MAX_IMAGE_SIDE = 8192


def _check_side(field: str, v: int) -> None:
    if not 1 <= v <= MAX_IMAGE_SIDE:
        raise StackError(f"stack header field `{field}` is {v}, outside the accepted range 1..=8192")


def _check_block(name: str, b: BlockRef, expected: int, payload_len: int) -> None:
    if b.length != expected:
        raise StackError(f"stack block `{name}` is {b.length} bytes long, but its geometry needs {expected}")
    if b.offset + b.length > payload_len or b.offset % PAYLOAD_ALIGNMENT:
        raise StackError(
            f"stack block `{name}` at offset {b.offset} with length {b.length} does not fit a "
            f"payload of {payload_len} bytes aligned to 64"
        )


def _flagged(name: str, flag_set: bool, b: BlockRef) -> bool:
    present = b.length != 0 or b.offset != 0
    if flag_set and not present:
        raise StackError(f"stack block `{name}` is absent but its flag says set")
    if present and not flag_set:
        raise StackError(f"stack block `{name}` is present but its flag says clear")
    return present


def validate_stack(h: StackHeader, payload_len: int, payload_address: int | None = None) -> None:
    """Python twin of `StackHeader::validate` (and `StackView::new`'s alignment check when
    `payload_address` is given): raises StackError naming the first bad field. A Rust test runs
    both over the same corpus of crafted and random headers."""
    if h.magic != STACK_MAGIC:
        raise StackError(f"stack header magic is {h.magic:#010x}, expected FDST")
    if h.layout_version != LAYOUT_VERSION:
        raise StackError(
            f"stack layout version {h.layout_version} is not supported (this reader reads {LAYOUT_VERSION})"
        )
    if not 1 <= h.slice_count <= MAX_SLICES:
        raise StackError(f"stack header field `slice_count` is {h.slice_count}, outside 1..={MAX_SLICES}")
    _check_side("width", h.width)
    _check_side("height", h.height)
    bpp = {FOURCC_RGB24: 3, FOURCC_YUYV: 2}.get(h.pixel_format)
    if bpp is None:
        raise StackError(f"stack pixel format {h.pixel_format:#010x} is not supported (expected RGB3 or YUYV)")
    if h.row_stride_bytes < h.width * bpp:
        raise StackError(
            f"stack row stride {h.row_stride_bytes} bytes is smaller than a row of {h.width} pixels × {bpp} bytes"
        )
    _check_block("slices", h.slices, h.row_stride_bytes * h.height * h.slice_count, payload_len)
    depth = bool(h.flags & FLAG_DEPTH)
    if depth and h.flags & FLAG_DEPTH_MISSING:
        raise StackError(
            "stack flags say both that depth is present (FLAG_DEPTH) and that it is missing "
            "(FLAG_DEPTH_MISSING): the publisher is broken"
        )
    present = _flagged("depth", depth, h.depth)
    _flagged("depth_valid_frames", depth, h.depth_valid_frames)
    if present:
        _check_side("depth_meta.width", h.depth_meta.width)
        _check_side("depth_meta.height", h.depth_meta.height)
        pixels = h.depth_meta.width * h.depth_meta.height
        _check_block("depth", h.depth, pixels * 4, payload_len)
        _check_block("depth_valid_frames", h.depth_valid_frames, pixels * 2, payload_len)
    if _flagged("ground_truth", bool(h.flags & FLAG_GROUND_TRUTH), h.ground_truth):
        _check_block("ground_truth", h.ground_truth, h.width * h.height * 4, payload_len)
    blocks = [
        ("slices", h.slices),
        ("depth", h.depth),
        ("depth_valid_frames", h.depth_valid_frames),
        ("ground_truth", h.ground_truth),
    ]
    for i, (na, a) in enumerate(blocks):
        for nb, b in blocks[i + 1:]:
            if a.length and b.length and a.offset < b.offset + b.length and b.offset < a.offset + a.length:
                raise StackError(f"stack blocks `{na}` and `{nb}` overlap")
    if (
        payload_address is not None
        and h.flags & (FLAG_DEPTH | FLAG_GROUND_TRUTH)
        and payload_address % 4
    ):
        raise StackError("stack payload is not 4-byte aligned in memory, so its f32 blocks cannot be read in place")


CORPUS_FIELDS = (
    "magic", "layout_version", "slice_count", "width", "height", "row_stride_bytes",
    "pixel_format", "flags", "slices.offset", "slices.length", "depth.offset", "depth.length",
    "ground_truth.offset", "ground_truth.length", "depth_valid_frames.offset",
    "depth_valid_frames.length", "depth_meta.width", "depth_meta.height",
)


def validate_corpus(path: str) -> str:
    """Verdicts on a corpus file (the Rust layout test writes it): records of little-endian
    u64s, the header fields CORPUS_FIELDS names and then the payload length. One line per
    record: `ok` or `err <message>`."""
    import struct

    data = open(path, "rb").read()
    per = len(CORPUS_FIELDS) + 1
    out = []
    for at in range(0, len(data) - per * 8 + 1, per * 8):
        values = struct.unpack_from(f"<{per}Q", data, at)
        h = StackHeader()
        for name, v in zip(CORPUS_FIELDS, values):
            target = h
            *path_, last = name.split(".")
            for part in path_:
                target = getattr(target, part)
            setattr(target, last, v)
        try:
            validate_stack(h, values[-1])
            out.append("ok")
        except StackError as e:
            out.append(f"err {e}")
    return "\n".join(out) + "\n"


def stack_arrays(h: StackHeader, payload):
    """Zero-copy numpy views: (slices [N,H,W,C] uint8, depth f32 or None, ground truth f32 or None).

    `payload` is any buffer (memoryview, ctypes array). The views borrow it: keep the sample
    alive while using them.
    """
    import numpy as np

    buf = np.frombuffer(payload, dtype=np.uint8)
    validate_stack(h, buf.size, buf.ctypes.data)
    n, height, stride = h.slice_count, h.height, h.row_stride_bytes
    bpp = 3 if h.pixel_format == FOURCC_RGB24 else 2
    sl = buf[h.slices.offset : h.slices.offset + h.slices.length]
    sl = np.lib.stride_tricks.as_strided(
        sl, shape=(n, height, h.width, bpp), strides=(stride * height, stride, bpp, 1), writeable=False
    )
    depth = gt = None
    if h.flags & FLAG_DEPTH:
        d = buf[h.depth.offset : h.depth.offset + h.depth.length].view(np.float32)
        depth = d.reshape(h.depth_meta.height, h.depth_meta.width)
    if h.flags & FLAG_GROUND_TRUTH:
        g = buf[h.ground_truth.offset : h.ground_truth.offset + h.ground_truth.length].view(np.float32)
        gt = g.reshape(h.height, h.width)
    return sl, depth, gt


def depth_valid_frames(h: StackHeader, payload):
    """Zero-copy uint16 view [depth height, depth width]: per depth pixel, how many of the
    sweep's depth frames were valid there; None when the stack carries no depth."""
    import numpy as np

    buf = np.frombuffer(payload, dtype=np.uint8)
    validate_stack(h, buf.size, buf.ctypes.data)
    if not h.flags & FLAG_DEPTH:
        return None
    b = h.depth_valid_frames
    return buf[b.offset : b.offset + b.length].view(np.uint16).reshape(
        h.depth_meta.height, h.depth_meta.width
    )


def crc32(payload) -> int:
    """CRC-32 (zlib polynomial) as the daemon writes into `payload_crc32`."""
    return zlib.crc32(memoryview(payload)) & 0xFFFFFFFF


def layout_table() -> str:
    out = []
    for t in (BlockRef, CameraIntrinsics, LensMeta, Transform, DepthMeta, SliceMeta, StackHeader,
              StatEntry, StatsMessage, DepthHeader, ObstacleScan, SampleHeader):
        out.append(f"{t.__name__} size {ctypes.sizeof(t)}")
        for name, _ in t._fields_:
            out.append(f"{t.__name__}.{name} {getattr(t, name).offset}")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    if sys.argv[1:] == ["--layout"]:
        sys.stdout.write(layout_table())
    elif len(sys.argv) == 3 and sys.argv[1] == "--validate":
        sys.stdout.write(validate_corpus(sys.argv[2]))
    else:
        sys.stderr.write("usage: python3 -m focusd.shm --layout | --validate CORPUS\n")
        sys.exit(2)
