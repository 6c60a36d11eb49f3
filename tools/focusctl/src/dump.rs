//! `focusctl dump`: one stack to PNG + JSON.

use std::path::Path;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use focusd_core::config::Config;
use focusd_node::ipc::create_node;
use focusd_node::pictures::{
    contact_sheet, create_private_dir, depth_picture, save_png_private, write_private,
};
use focusd_node::{Next, StackSubscriber};
use focusd_shm_schema::{fourcc_name, ServiceNames, StackView, FOURCC_RGB24};
use serde_json::json;

/// Writes every slice, depth, ground truth, a contact sheet and `metadata.json` into `out`.
pub fn write_stack(view: &StackView<'_>, out: &Path) -> Result<()> {
    create_private_dir(out).with_context(|| format!("cannot create {}", out.display()))?;
    let h = view.header();
    if h.pixel_format != FOURCC_RGB24 {
        bail!(
            "stack pixel format {} cannot be written as PNG yet (only RGB3)",
            fourcc_name(h.pixel_format)
        );
    }
    let packed = |s: &[u8]| -> Vec<u8> {
        let row = h.width as usize * 3;
        s.chunks(h.row_stride_bytes as usize)
            .flat_map(|r| r[..row].iter().copied())
            .collect()
    };
    let mut slices = Vec::with_capacity(view.len());
    for i in 0..view.len() {
        let s = packed(view.slice(i).context("slice")?);
        let img = image::RgbImage::from_raw(h.width, h.height, s.clone())
            .context("slice size does not match its header")?;
        save_png_private(&img, &out.join(format!("slice_{i:02}.png")))
            .context("cannot write a slice PNG")?;
        slices.push(s);
    }
    let refs: Vec<&[u8]> = slices.iter().map(Vec::as_slice).collect();
    let focus: Vec<i32> = view
        .slice_meta()
        .iter()
        .map(|m| m.focus_requested)
        .collect();
    save_png_private(
        &contact_sheet(&refs, &focus, h.width, h.height),
        &out.join("contact_sheet.png"),
    )
    .context("cannot write contact_sheet.png")?;
    if let Some(d) = view.depth_m() {
        let pic = depth_picture(d, h.depth_meta.width, h.depth_meta.height, Some((0.4, 4.5)));
        save_png_private(&pic, &out.join("depth_sensor.png"))
            .context("cannot write depth_sensor.png")?;
    }
    if let Some(g) = view.ground_truth_m() {
        save_png_private(
            &depth_picture(g, h.width, h.height, Some((0.4, 4.5))),
            &out.join("ground_truth.png"),
        )
        .context("cannot write ground_truth.png")?;
    }
    write_private(
        &out.join("metadata.json"),
        serde_json::to_string_pretty(&metadata(view))?.as_bytes(),
    )
    .context("cannot write metadata.json")?;
    Ok(())
}

/// The header as JSON.
pub fn metadata(view: &StackView<'_>) -> serde_json::Value {
    let h = view.header();
    let k = &h.intrinsics;
    let l = &h.lens;
    let dm = &h.depth_meta;
    json!({
        "layout_version": h.layout_version,
        "sequence": h.sequence,
        "sweep_start_nanos": h.sweep_start_nanos,
        "sweep_end_nanos": h.sweep_end_nanos,
        "publish_nanos": h.publish_nanos,
        "slice_count": h.slice_count,
        "width": h.width,
        "height": h.height,
        "row_stride_bytes": h.row_stride_bytes,
        "pixel_format": fourcc_name(h.pixel_format),
        "flags": h.flags,
        "frames_dropped_total": h.frames_dropped_total,
        "stacks_dropped_total": h.stacks_dropped_total,
        "payload_crc32": h.payload_crc32,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "distortion": k.distortion,
                        "width": k.width, "height": k.height},
        "lens": {"focal_length_mm": l.focal_length_mm, "f_number": l.f_number,
                  "pixel_pitch_um": l.pixel_pitch_um,
                  "sensor_distance_at_min_mm": l.sensor_distance_at_min_mm,
                  "sensor_distance_at_max_mm": l.sensor_distance_at_max_mm,
                  "control_min": l.control_min, "control_max": l.control_max},
        "depth": {"width": dm.width, "height": dm.height, "frames_aggregated": dm.frames_aggregated,
                   "first_timestamp_nanos": dm.first_timestamp_nanos,
                   "last_timestamp_nanos": dm.last_timestamp_nanos,
                   "ir_intrinsics": {"fx": dm.ir_intrinsics.fx, "fy": dm.ir_intrinsics.fy,
                                      "cx": dm.ir_intrinsics.cx, "cy": dm.ir_intrinsics.cy,
                                      "distortion": dm.ir_intrinsics.distortion},
                   "webcam_from_kinect": {"rotation": dm.webcam_from_kinect.rotation,
                                           "translation_m": dm.webcam_from_kinect.translation_m}},
        "slices": view.slice_meta().iter().map(|m| json!({
            "focus_requested": m.focus_requested,
            "focus_readback": m.focus_readback,
            "exposure_micros": m.exposure_micros,
            "frames_discarded": m.frames_discarded,
            "timestamp_nanos": m.timestamp_nanos,
            "camera_sequence": m.camera_sequence,
        })).collect::<Vec<_>>(),
    })
}

pub fn run(cfg: &Config, out: &Path, timeout_s: f64) -> Result<ExitCode> {
    let (node, _) = create_node(&format!("focusctl-{}", std::process::id()), cfg)?;
    let names = ServiceNames::new(&cfg.publish.prefix)?;
    let mut sub = StackSubscriber::new(names, 1);
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    while Instant::now() < deadline {
        if let Next::Stack(s) = sub.next(&node, Duration::from_millis(200))? {
            let view = s.view();
            write_stack(&view, out)?;
            println!(
                "wrote stack {} ({} slices, {}x{}) to {}",
                view.header().sequence,
                view.len(),
                view.header().width,
                view.header().height,
                out.display()
            );
            return Ok(ExitCode::SUCCESS);
        }
    }
    eprintln!(
        "focusctl: no stack on {:?} within {timeout_s} s (is focusd running?)",
        cfg.publish.prefix
    );
    Ok(ExitCode::from(3))
}
