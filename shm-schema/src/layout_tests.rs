//! Validation of crafted good and bad stack headers, and the layout table shared with Python.

use core::mem::{offset_of, size_of};

use crate::*;

fn layout() -> StackLayout {
    StackLayout {
        slice_count: 3,
        width: 8,
        height: 4,
        row_stride_bytes: 24,
        pixel_format: FOURCC_RGB24,
        depth_size: Some((5, 3)),
        ground_truth: true,
    }
}

fn good() -> (StackHeader, usize) {
    let mut h = StackHeader::default();
    let l = layout();
    l.write_into(&mut h).unwrap();
    (h, usize::try_from(l.payload_len().unwrap()).unwrap())
}

#[test]
fn layout_places_blocks_aligned_and_in_order() {
    let (h, len) = good();
    assert_eq!(
        h.slices,
        BlockRef {
            offset: 0,
            length: 3 * 24 * 4
        }
    );
    assert_eq!(h.depth.offset, 320);
    assert_eq!(h.depth.length, 5 * 3 * 4);
    assert_eq!(h.depth_valid_frames.offset, 384);
    assert_eq!(h.depth_valid_frames.length, 5 * 3 * 2);
    assert_eq!(h.ground_truth.offset, 448);
    assert_eq!(h.ground_truth.length, 8 * 4 * 4);
    assert_eq!(len, 448 + 128);
    assert_eq!(
        h.flags & (FLAG_DEPTH | FLAG_GROUND_TRUTH),
        FLAG_DEPTH | FLAG_GROUND_TRUTH
    );
    h.validate(len).unwrap();
}

#[test]
fn view_exposes_slices_and_depth() {
    let (h, len) = good();
    // A u32-backed buffer is 4-aligned, which is what the f32 views need.
    let mut words = vec![0u32; len / 4];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    bytes[24 * 4] = 7; // first byte of slice 1
    bytes[320..324].copy_from_slice(&1.5f32.to_le_bytes());
    let v = StackView::new(&h, bytes).unwrap();
    assert_eq!(v.len(), 3);
    assert_eq!(v.slice(1).unwrap()[0], 7);
    assert_eq!(v.slice(3), None);
    assert!((v.depth_m().unwrap()[0] - 1.5).abs() < f32::EPSILON);
    assert_eq!(v.ground_truth_m().unwrap().len(), 32);
    assert!(v.is_packed_rgb24());
    // Padded rows, or YUYV, are not what a resize of packed RGB24 reads.
    for (stride, format) in [(32, FOURCC_RGB24), (16, FOURCC_YUYV)] {
        let other = StackLayout {
            row_stride_bytes: stride,
            pixel_format: format,
            ..layout()
        };
        let mut h = StackHeader::default();
        other.write_into(&mut h).unwrap();
        let len = usize::try_from(other.payload_len().unwrap()).unwrap();
        let words = vec![0u32; len.div_ceil(4)];
        let v = StackView::new(&h, &bytemuck::cast_slice(&words)[..len]).unwrap();
        assert!(
            !v.is_packed_rgb24(),
            "stride {stride}, {}",
            fourcc_name(format)
        );
    }
}

#[test]
fn what_the_write_views_write_the_read_views_read() {
    let (mut h, len) = good();
    let mut words = vec![0u32; len / 4];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    {
        let mut w = StackMut::new(&mut h, bytes).unwrap();
        assert_eq!(w.len(), 3);
        w.slice_mut(2).unwrap().fill(9);
        assert!(w.slice_mut(3).is_none());
        let (depth, counts) = w.depth_mut().unwrap();
        depth.fill(2.5);
        counts[14] = 7;
        w.ground_truth_m_mut().unwrap()[31] = 4.0;
        w.header_mut().sequence = 11;
    }
    let v = StackView::new(&h, bytes).unwrap();
    assert_eq!(v.header().sequence, 11);
    assert!(v.slice(2).unwrap().iter().all(|&b| b == 9));
    assert!(v.slice(1).unwrap().iter().all(|&b| b == 0));
    assert!(v
        .depth_m()
        .unwrap()
        .iter()
        .all(|&d| (d - 2.5).abs() < f32::EPSILON));
    let counts = v.depth_valid_frames().unwrap();
    assert_eq!((counts.len(), counts[14], counts[13]), (15, 7, 0));
    assert!((v.ground_truth_m().unwrap()[31] - 4.0).abs() < f32::EPSILON);
    // A header that does not describe the buffer is refused, not written around.
    let (mut h2, _) = good();
    assert!(matches!(
        StackMut::new(&mut h2, &mut bytes[..len - 4]),
        Err(StackError::BlockBounds { .. })
    ));
    let (mut h3, _) = good();
    assert_eq!(
        StackMut::new(&mut h3, &mut bytes[1..=len - 3]).unwrap_err(),
        StackError::BlockBounds {
            block: "ground_truth",
            offset: 448,
            length: 128,
            payload_len: (len - 3) as u64
        }
    );
}

#[test]
fn the_depth_write_view_fills_both_blocks() {
    let layout = DepthLayout {
        width: 3,
        height: 2,
    };
    let (_, _, len) = layout.blocks();
    let mut words = vec![0u32; usize::try_from(len).unwrap() / 4];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    let mut h = DepthHeader::default();
    layout.write_into(&mut h, "test");
    {
        let mut w = DepthMut::new(&mut h, bytes).unwrap();
        let (header, d, c) = w.parts_mut();
        assert_eq!((d.len(), c.len()), (6, 6));
        d.fill(1.25);
        c.fill(0.5);
        header.source_sequence = 3;
    }
    let v = DepthView::new(&h, bytes).unwrap();
    assert_eq!(v.header().source_sequence, 3);
    assert!(v.depth_m().iter().all(|&x| (x - 1.25).abs() < f32::EPSILON));
    assert!(v
        .confidence()
        .iter()
        .all(|&x| (x - 0.5).abs() < f32::EPSILON));
    let mut unlaid = DepthHeader::default();
    assert!(DepthMut::new(&mut unlaid, bytes).is_err());
}

#[test]
fn a_far_bound_needs_its_flag_and_a_distance() {
    let layout = DepthLayout {
        width: 3,
        height: 2,
    };
    let (_, _, len) = layout.blocks();
    let len = usize::try_from(len).unwrap();
    let mut h = DepthHeader::default();
    layout.write_into(&mut h, "test");
    assert!(h.validate(len).is_ok());
    h.flags = crate::DEPTH_FLAG_FAR_BOUND;
    for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        h.far_bound_m = bad;
        let e = h.validate(len).unwrap_err();
        assert!(e.to_string().contains("far_bound_m"), "{e}");
    }
    h.far_bound_m = 3.5;
    assert!(h.validate(len).is_ok());
    h.flags = 0;
    assert!(matches!(h.validate(len), Err(DepthError::FarBound(_))));
    h.flags = 2;
    h.far_bound_m = 0.0;
    assert!(matches!(h.validate(len), Err(DepthError::Flags(2))));
}

#[test]
fn a_depth_map_carries_its_sweeps_times_and_in_focus_range() {
    let (mut sh, len) = good();
    let lens = focusd_core::optics::LensModel::c920();
    sh.flags |= FLAG_LENS;
    sh.lens = LensMeta::new(lens, 0.0);
    sh.sequence = 41;
    (sh.sweep_start_nanos, sh.sweep_end_nanos, sh.publish_nanos) = (1_000, 3_000, 3_500);
    // Control 0 focuses at infinity: it says nothing about the measurable range.
    for (m, c) in sh.slice_meta.iter_mut().zip([0, 100, 250]) {
        m.focus_readback = c;
    }
    let words = vec![0u32; len / 4];
    let view = StackView::new(&sh, bytemuck::cast_slice(&words)).unwrap();
    let (near, far) = view.in_focus_range_m().unwrap();
    let at = |c: f64| lens.in_focus_distance_m(c);
    assert!((f64::from(near) - at(250.0)).abs() < 1e-6, "{near}");
    assert!((f64::from(far) - at(100.0)).abs() < 1e-6, "{far}");

    let l = DepthLayout {
        width: 3,
        height: 2,
    };
    let dlen = usize::try_from(l.blocks().2).unwrap();
    let mut h = DepthHeader::default();
    l.write_into(&mut h, "test");
    h.set_source(&view);
    assert_eq!((h.source_sequence, h.stack_sent_nanos), (41, 3_500));
    assert_eq!(h.captured_nanos(), 2_000);
    assert_eq!(h.focus_range_m(), Some((near, far)));
    h.validate(dlen).unwrap();
    for (bad_near, bad_far) in [(far, near), (0.0, far), (near, f32::INFINITY), (-1.0, 0.0)] {
        let mut b = h;
        (b.focus_near_m, b.focus_far_m) = (bad_near, bad_far);
        assert!(
            matches!(b.validate(dlen), Err(DepthError::FocusRange { .. })),
            "{bad_near}..{bad_far}"
        );
    }
    let mut b = h;
    b.sweep_end_nanos = 999;
    assert!(matches!(b.validate(dlen), Err(DepthError::Sweep { .. })));

    // Without a lens model the range is absent, and so is the header's.
    sh.flags &= !FLAG_LENS;
    let view = StackView::new(&sh, bytemuck::cast_slice(&words)).unwrap();
    assert_eq!(view.in_focus_range_m(), None);
    h.set_source(&view);
    assert_eq!(h.focus_range_m(), None);
    h.validate(dlen).unwrap();
}

type Mutation = Box<dyn Fn(&mut StackHeader)>;

#[test]
fn crafted_bad_headers_are_rejected_with_the_field_named() {
    let (base, len) = good();
    let cases: Vec<(&str, Mutation, usize)> = vec![
        ("magic", Box::new(|h| h.magic = 0xdead_beef), len),
        ("version", Box::new(|h| h.layout_version = 99), len),
        ("slice_count", Box::new(|h| h.slice_count = 0), len),
        ("slice_count", Box::new(|h| h.slice_count = 65), len),
        ("width", Box::new(|h| h.width = 0), len),
        ("height", Box::new(|h| h.height = 9000), len),
        (
            "pixel format",
            Box::new(|h| h.pixel_format = focusd_core::format::fourcc(b"MJPG")),
            len,
        ),
        ("row stride", Box::new(|h| h.row_stride_bytes = 23), len),
        ("`slices`", Box::new(|h| h.slices.length += 1), len),
        ("`depth`", Box::new(|_| {}), len - 200),
        ("`depth`", Box::new(|h| h.depth.offset = u64::MAX - 8), len),
        ("`depth`", Box::new(|h| h.depth.offset = 321), len),
        (
            "`ground_truth`",
            Box::new(|h| h.ground_truth.offset = 512),
            len,
        ),
        ("`depth`", Box::new(|h| h.flags &= !FLAG_DEPTH), len),
        (
            "`ground_truth`",
            Box::new(|h| h.flags &= !FLAG_GROUND_TRUTH),
            len,
        ),
        (
            "depth_meta.width",
            Box::new(|h| h.depth_meta.width = 0),
            len,
        ),
        ("overlap", Box::new(|h| h.ground_truth.offset = 320), len),
        (
            "`depth_valid_frames`",
            Box::new(|h| h.depth_valid_frames.length += 2),
            len,
        ),
        (
            "`depth_valid_frames`",
            Box::new(|h| h.depth_valid_frames = BlockRef::default()),
            len,
        ),
        (
            "FLAG_DEPTH_MISSING",
            Box::new(|h| h.flags |= FLAG_DEPTH_MISSING),
            len,
        ),
        ("truncated", Box::new(|_| {}), 10),
    ];
    for (what, mutate, plen) in cases {
        let mut h = base;
        mutate(&mut h);
        let err = h.validate(plen).expect_err(what);
        let msg = err.to_string();
        assert!(!msg.is_empty(), "{what}");
        match what {
            "overlap" => assert!(
                msg.contains("overlap") || msg.contains("fit"),
                "{what}: {msg}"
            ),
            "truncated" => assert!(msg.contains("payload"), "{what}: {msg}"),
            "version" => assert!(
                msg.contains("99") && msg.contains(&LAYOUT_VERSION.to_string()),
                "{msg}"
            ),
            other => assert!(msg.contains(other), "{what}: {msg}"),
        }
    }
}

#[test]
fn random_headers_never_panic() {
    // A deterministic xorshift over header bytes: validate() must return, never panic, and a
    // header it accepts must describe blocks inside the payload.
    let (base, len) = good();
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let words = vec![0u32; len / 4 + 16];
    let bytes: &[u8] = bytemuck::cast_slice(&words);
    for _ in 0..20_000 {
        let mut h = base;
        let fields: [&mut u64; 8] = [
            &mut h.slices.offset,
            &mut h.slices.length,
            &mut h.depth.offset,
            &mut h.depth.length,
            &mut h.ground_truth.offset,
            &mut h.ground_truth.length,
            &mut h.depth_valid_frames.offset,
            &mut h.depth_valid_frames.length,
        ];
        let pick = usize::try_from(next() % 8).unwrap();
        *fields[pick] = next() % 1024;
        h.slice_count = u32::try_from(next() % 70).unwrap();
        h.width = u32::try_from(next() % 20).unwrap();
        h.flags = u32::try_from(next() % 256).unwrap();
        let plen = usize::try_from(next() % (len as u64 + 64)).unwrap();
        if let Ok(v) = StackView::new(&h, &bytes[..plen]) {
            for i in 0..v.len() {
                assert!(v.slice(i).is_some());
            }
            let _ = v.depth_m();
            let _ = v.depth_valid_frames();
            let _ = v.ground_truth_m();
        }
    }
}

#[test]
fn misaligned_payload_is_an_error_not_ub() {
    let (h, len) = good();
    let words = vec![0u32; len / 4 + 1];
    let bytes: &[u8] = bytemuck::cast_slice(&words);
    assert_eq!(
        StackView::new(&h, &bytes[1..=len]).unwrap_err(),
        StackError::Misaligned
    );
}

#[test]
fn depth_message_validates() {
    let l = DepthLayout {
        width: 6,
        height: 5,
    };
    let mut h = DepthHeader::default();
    l.write_into(&mut h, "dff-sml");
    let (_, _, len) = l.blocks();
    let len = usize::try_from(len).unwrap();
    let words = vec![0u32; len / 4];
    let bytes: &[u8] = bytemuck::cast_slice(&words);
    let v = DepthView::new(&h, bytes).unwrap();
    assert_eq!(v.depth_m().len(), 30);
    assert_eq!(v.header().method(), "dff-sml");
    assert!(matches!(
        DepthView::new(&h, &bytes[..len - 4]),
        Err(DepthError::Block { .. })
    ));
    let mut bad = h;
    bad.magic = 1;
    assert!(matches!(bad.validate(len), Err(DepthError::BadMagic(1))));
}

/// Offsets of every field, as `name offset size` lines. The Python mirror must print the same.
#[expect(clippy::too_many_lines, reason = "one line per mirrored field")]
pub(crate) fn layout_table() -> String {
    macro_rules! rows {
        ($out:ident, $t:ty, [$($f:ident),*]) => {
            $out.push_str(&format!("{} size {}\n", stringify!($t), size_of::<$t>()));
            $( $out.push_str(&format!("{}.{} {}\n", stringify!($t), stringify!($f), offset_of!($t, $f))); )*
        };
    }
    let mut o = String::new();
    rows!(o, BlockRef, [offset, length]);
    rows!(
        o,
        CameraIntrinsics,
        [fx, fy, cx, cy, distortion, width, height]
    );
    rows!(
        o,
        LensMeta,
        [
            focal_length_mm,
            f_number,
            pixel_pitch_um,
            sensor_distance_at_min_mm,
            sensor_distance_at_max_mm,
            control_min,
            control_max,
            breathing_per_control
        ]
    );
    rows!(o, Transform, [rotation, translation_m]);
    rows!(
        o,
        DepthMeta,
        [
            width,
            height,
            frames_aggregated,
            reserved,
            first_timestamp_nanos,
            last_timestamp_nanos,
            first_device_ticks,
            last_device_ticks,
            ir_intrinsics,
            webcam_from_kinect
        ]
    );
    rows!(
        o,
        SliceMeta,
        [
            focus_requested,
            focus_readback,
            exposure_micros,
            frames_discarded,
            timestamp_nanos,
            camera_sequence
        ]
    );
    rows!(
        o,
        StackHeader,
        [
            magic,
            layout_version,
            sequence,
            sweep_start_nanos,
            sweep_end_nanos,
            publish_nanos,
            slice_count,
            width,
            height,
            row_stride_bytes,
            pixel_format,
            flags,
            frames_dropped_total,
            stacks_dropped_total,
            payload_crc32,
            reserved,
            slices,
            depth,
            ground_truth,
            depth_valid_frames,
            intrinsics,
            lens,
            depth_meta,
            slice_meta
        ]
    );
    rows!(o, StatEntry, [key, value]);
    rows!(
        o,
        StatsMessage,
        [
            magic,
            layout_version,
            process_id,
            entry_count,
            timestamp_nanos,
            uptime_s,
            name,
            entries
        ]
    );
    rows!(
        o,
        DepthHeader,
        [
            magic,
            layout_version,
            source_sequence,
            method,
            model_id,
            width,
            height,
            flags,
            far_bound_m,
            focus_near_m,
            focus_far_m,
            depth,
            confidence,
            sweep_start_nanos,
            sweep_end_nanos,
            stack_sent_nanos,
            stack_received_nanos,
            preprocessed_nanos,
            computed_nanos,
            published_nanos,
            intrinsics
        ]
    );
    rows!(
        o,
        ObstacleScan,
        [
            magic,
            layout_version,
            source_sequence,
            method,
            band_count,
            reserved,
            angle_min_rad,
            angle_max_rad,
            published_nanos,
            nearest_m,
            coverage,
            closer_than_m,
            closer_mask,
            evidence_nanos
        ]
    );
    rows!(
        o,
        SampleHeader,
        [
            magic,
            layout_version,
            source_sequence,
            sweep_start_nanos,
            sweep_end_nanos,
            stack_sent_nanos,
            published_nanos,
            slice_count,
            flags,
            input_width,
            input_height,
            output_width,
            output_height,
            crop_x0,
            crop_y0,
            crop_width,
            crop_height,
            valid_outputs,
            reserved,
            slices,
            depth,
            mask,
            support,
            full_depth,
            intrinsics,
            lens,
            focus_controls,
            focus_distances_m
        ]
    );
    o
}

#[test]
fn python_ctypes_mirror_has_the_same_layout() {
    // The mirror is module `focusd.shm` of the Python package in `python/` (stdlib only).
    let package = concat!(env!("CARGO_MANIFEST_DIR"), "/../python");
    let out = std::process::Command::new("python3")
        .args(["-m", "focusd.shm", "--layout"])
        .env("PYTHONPATH", package)
        .output()
        .expect("python3 is needed to check the Python mirror (apt-get install python3)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py = String::from_utf8(out.stdout).unwrap();
    let rust = layout_table();
    for (r, p) in rust.lines().zip(py.lines()) {
        assert_eq!(r, p, "Rust and Python layouts differ");
    }
    assert_eq!(rust.lines().count(), py.lines().count());
}

#[test]
fn type_names_are_explicit() {
    // SAFETY: type_name() is an unsafe fn of the ZeroCopySend trait only because implementors
    // must return a stable name; calling it has no preconditions.
    #[expect(unsafe_code, reason = "reading ZeroCopySend::type_name, see SAFETY")]
    let names = unsafe {
        use iceoryx2::prelude::ZeroCopySend;
        [
            StackHeader::type_name(),
            StatsMessage::type_name(),
            DepthHeader::type_name(),
            ObstacleScan::type_name(),
        ]
    };
    assert_eq!(
        names,
        [
            "focusd::StackHeader",
            "focusd::StatsMessage",
            "focusd::DepthHeader",
            "focusd::ObstacleScan"
        ]
    );
}

/// Headers both validators must judge: the crafted bad cases, the ones the Python validator
/// once let through, and random mutations of a good header (deterministic xorshift).
fn shared_corpus() -> Vec<(StackHeader, u64)> {
    let (base, len) = good();
    let len = len as u64;
    let mut out = vec![(base, len), (base, len - 1), (base, 10)];
    let crafted: Vec<Mutation> = vec![
        Box::new(|h| h.magic = 0xdead_beef),
        Box::new(|h| h.layout_version = 1),
        Box::new(|h| h.slice_count = 0),
        Box::new(|h| h.slice_count = 65),
        Box::new(|h| h.width = 8193),
        Box::new(|h| h.height = 0),
        Box::new(|h| h.row_stride_bytes = 23),
        Box::new(|h| h.slices.length += 1),
        // Overlaps of each pair of blocks.
        Box::new(|h| h.depth.offset = 0),
        Box::new(|h| h.ground_truth.offset = 0),
        Box::new(|h| {
            h.depth.offset = 384;
            h.ground_truth.offset = 320;
        }),
        Box::new(|h| h.depth_valid_frames.offset = 320),
        Box::new(|h| h.depth_valid_frames.length = 0),
        Box::new(|h| h.flags |= FLAG_DEPTH_MISSING),
        Box::new(|h| {
            h.flags = (h.flags & !FLAG_DEPTH) | FLAG_DEPTH_MISSING;
            h.depth = BlockRef::default();
            h.depth_valid_frames = BlockRef::default();
        }),
        // A block present with its flag clear, and a flag set with its block absent.
        Box::new(|h| h.flags &= !FLAG_DEPTH),
        Box::new(|h| h.flags &= !FLAG_GROUND_TRUTH),
        Box::new(|h| h.depth = BlockRef::default()),
        // FLAG_DEPTH with a 0×0 depth size (and a block to match it).
        Box::new(|h| {
            h.depth_meta.width = 0;
            h.depth_meta.height = 0;
            h.depth.length = 0;
        }),
        Box::new(|h| h.depth_meta.width = 9000),
        Box::new(|h| h.depth.offset = 321),
        Box::new(|h| h.depth.offset = u64::MAX - 8),
    ];
    for mutate in &crafted {
        let mut h = base;
        mutate(&mut h);
        out.push((h, len));
    }
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for _ in 0..4000 {
        let mut h = base;
        for _ in 0..=next() % 3 {
            let small = next() % 600;
            let tiny = u32::try_from(next() % 12).unwrap();
            match next() % 16 {
                0 => h.slices.offset = small & !63,
                1 => h.slices.length = small,
                2 => h.depth.offset = small,
                3 => h.depth.length = small & !3,
                4 => h.ground_truth.offset = small & !63,
                5 => h.ground_truth.length = small,
                6 => h.flags = u32::try_from(next() % 256).unwrap(),
                12 => h.depth_valid_frames.offset = small & !7,
                13 => h.depth_valid_frames.length = small & !1,
                7 => h.depth_meta.width = tiny,
                8 => h.depth_meta.height = tiny,
                9 => h.width = tiny + 6,
                10 => h.slice_count = tiny,
                11 => h.row_stride_bytes = tiny + 20,
                // Flags that need no block: a valid header stays valid.
                _ => {
                    h.flags ^= [FLAG_ROLLING, FLAG_INTRINSICS, FLAG_LENS, FLAG_CHECKSUM]
                        [tiny as usize % 4];
                }
            }
        }
        let plen = if next() % 4 == 0 {
            next() % (len + 64)
        } else {
            len + next() % 64
        };
        out.push((h, plen));
    }
    out
}

#[test]
fn python_validate_agrees_with_rust_on_every_header() {
    let corpus = shared_corpus();
    let mut file = Vec::new();
    for (h, plen) in &corpus {
        // The fields either validator reads, in the order `focusd.shm.CORPUS_FIELDS` names.
        let fields = [
            u64::from(h.magic),
            u64::from(h.layout_version),
            u64::from(h.slice_count),
            u64::from(h.width),
            u64::from(h.height),
            u64::from(h.row_stride_bytes),
            u64::from(h.pixel_format),
            u64::from(h.flags),
            h.slices.offset,
            h.slices.length,
            h.depth.offset,
            h.depth.length,
            h.ground_truth.offset,
            h.ground_truth.length,
            h.depth_valid_frames.offset,
            h.depth_valid_frames.length,
            u64::from(h.depth_meta.width),
            u64::from(h.depth_meta.height),
            *plen,
        ];
        for f in fields {
            file.extend_from_slice(&f.to_le_bytes());
        }
    }
    let path = std::env::temp_dir().join(format!("focusd-corpus-{}.bin", std::process::id()));
    std::fs::write(&path, &file).unwrap();
    let package = concat!(env!("CARGO_MANIFEST_DIR"), "/../python");
    let out = std::process::Command::new("python3")
        .args(["-m", "focusd.shm", "--validate"])
        .arg(&path)
        .env("PYTHONPATH", package)
        .output()
        .expect("python3 is needed to check the Python mirror (apt-get install python3)");
    let _ = std::fs::remove_file(&path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py = String::from_utf8(out.stdout).unwrap();
    let verdicts: Vec<&str> = py.lines().collect();
    assert_eq!(verdicts.len(), corpus.len());
    let mut accepted = 0;
    for (i, ((h, plen), py)) in corpus.iter().zip(&verdicts).enumerate() {
        let rust = h.validate(usize::try_from(*plen).unwrap());
        assert_eq!(
            rust.is_ok(),
            *py == "ok",
            "header {i} (payload {plen} B): Rust says {rust:?}, Python says {py}; header {h:?}"
        );
        accepted += usize::from(rust.is_ok());
    }
    // Both outcomes are well represented, so agreement means something.
    assert!(
        accepted > 200 && accepted < corpus.len() - 1000,
        "{accepted} of {}",
        corpus.len()
    );
}

#[test]
fn packed_slices_leave_the_row_padding_out_and_borrow_unpadded_rows() {
    let mut l = layout();
    l.row_stride_bytes = 32; // 8 px × 3 B = 24 B of pixels, 8 B of padding per row
    let mut h = StackHeader::default();
    l.write_into(&mut h).unwrap();
    let len = usize::try_from(l.payload_len().unwrap()).unwrap();
    let mut words = vec![0u32; len.div_ceil(4)];
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    for (i, b) in bytes[..3 * 32 * 4].iter_mut().enumerate() {
        // Pixel bytes carry their offset; padding is 0xff.
        *b = if i % 32 < 24 {
            u8::try_from(i % 251).unwrap()
        } else {
            0xff
        };
    }
    let v = StackView::new(&h, &bytes[..len]).unwrap();
    let p = v.packed_slice(1).unwrap();
    assert!(matches!(p, std::borrow::Cow::Owned(_)));
    assert_eq!(p.len(), 24 * 4);
    assert!(p.iter().all(|&b| b != 0xff));
    assert_eq!(
        p[24], 160,
        "row 1 (byte 128 + 32 of the block) follows row 0"
    );
    assert!(v.packed_slice(3).is_none());
    let (h, len) = good();
    let words = vec![0u32; len / 4];
    let v = StackView::new(&h, bytemuck::cast_slice(&words)).unwrap();
    assert!(matches!(
        v.packed_slice(0).unwrap(),
        std::borrow::Cow::Borrowed(_)
    ));
}
