//! The one on-disk form of a focal stack, written by `focusctl dump` and `focus-sim render`,
//! read back by this crate and by numpy/PIL without project code.
//!
//! A record is a directory:
//!
//! | file | what |
//! |---|---|
//! | `stack.json` | the header's facts ([`RecordMeta`]): sequence, timestamps, per-slice focus controls and in-focus distances, lens, intrinsics, depth-sensor metadata and pose |
//! | `slice_000.png` … | every slice, lossless 8-bit RGB PNG, in stack order |
//! | `ground_truth.npy` | exact depth in the webcam grid (simulator), float32 metres, 0 = invalid |
//! | `depth_sensor.npy` | depth-sensor depth in its own grid, float32 metres, 0 = invalid |
//! | `depth.npy`, `confidence.npy` | a depth method's result at the slices' size (offline runs) |
//! | `*.png` beside each `.npy` | a turbo-coloured preview with a scale bar; `contact_sheet.png` |
//!
//! Files are owner-only. A record is written into a fresh private directory beside its target
//! and renamed into place only when complete, so a record on disk is whole or absent.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use focusd_core::geometry::{Intrinsics, RigidTransform};
use focusd_core::optics::LensModel;
use focusd_shm_schema::{StackView, FLAG_ROLLING};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::files::{check_output_dir, create_private_dir, png_bytes, sibling, write_new_private};
use crate::{npy, pictures};

/// `format` of every `stack.json`.
pub const FORMAT: &str = "focusd-stack-record";
/// `version` of this layout.
pub const VERSION: u32 = 1;
/// Depth range of the previews, metres.
const PREVIEW_RANGE_M: (f32, f32) = (0.4, 4.5);

/// `stack.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`VERSION`].
    pub version: u32,
    /// What wrote it (`focusctl dump`, `focus-sim render`, …).
    pub source: String,
    /// Stack sequence number (0 for rendered stacks).
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` ns when the sweep started.
    pub sweep_start_nanos: u64,
    /// `CLOCK_MONOTONIC` ns of the last slice.
    pub sweep_end_nanos: u64,
    /// `CLOCK_MONOTONIC` ns when the stack was sent.
    pub publish_nanos: u64,
    /// Slice width, pixels.
    pub width: u32,
    /// Slice height, pixels.
    pub height: u32,
    /// A rolling window (latest slice per position) rather than one sweep.
    pub rolling: bool,
    /// Frames the daemon had counted as dropped when it sent the stack.
    pub frames_dropped_total: u64,
    /// Stacks the daemon could not publish until then.
    pub stacks_dropped_total: u64,
    /// Every slice, in stack order.
    pub slices: Vec<SliceRecord>,
    /// Webcam intrinsics at the slices' size.
    pub intrinsics: Option<Intrinsics>,
    /// The lens focus model.
    pub lens: Option<LensRecord>,
    /// The depth sensor's block.
    pub depth_sensor: Option<DepthSensorRecord>,
    /// `ground_truth.npy` is present.
    pub ground_truth: bool,
    /// `depth.npy` and `confidence.npy` are present: which method made them.
    pub depth_method: Option<String>,
    /// Pixels whose confidence is [`focusd_core::depthmap::FARTHER_THAN_BOUND`] are at
    /// least this far, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_far_bound_m: Option<f32>,
}

/// One slice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SliceRecord {
    /// Its PNG file in the record.
    pub file: String,
    /// Focus control value requested.
    pub focus_requested: i32,
    /// Focus control value the device read back (for rendered stacks: the exact
    /// control the renderer used).
    pub focus_control: f64,
    /// Where the lens focuses at that control, metres (none without a lens model; infinite
    /// focus is left out).
    pub in_focus_distance_m: Option<f64>,
    /// Exposure in effect, µs.
    pub exposure_micros: u32,
    /// Frames discarded before it while the lens settled.
    pub frames_discarded: u32,
    /// Frame start, `CLOCK_MONOTONIC` ns.
    pub timestamp_nanos: u64,
    /// Device frame sequence number.
    pub camera_sequence: u64,
}

/// The lens focus model and its focus breathing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LensRecord {
    /// Focal length, mm.
    pub focal_length_mm: f64,
    /// Aperture f-number (none when unknown).
    pub f_number: Option<f64>,
    /// Pixel pitch at the slices' resolution, µm (none when unknown).
    pub pixel_pitch_um: Option<f64>,
    /// Control of the first model point.
    pub control_min: i32,
    /// Control of the second model point.
    pub control_max: i32,
    /// Lens-to-sensor distance at `control_min`, mm.
    pub sensor_distance_at_min_mm: f64,
    /// Lens-to-sensor distance at `control_max`, mm.
    pub sensor_distance_at_max_mm: f64,
    /// Relative magnification per control unit from `control_min`.
    pub breathing_per_control: f64,
}

impl LensRecord {
    /// The record of a lens model.
    #[must_use]
    pub fn new(m: &LensModel, breathing_per_control: f64) -> Self {
        let known = |v: f64| v.is_finite().then_some(v);
        Self {
            focal_length_mm: m.lens.focal_length_mm,
            f_number: known(m.lens.f_number),
            pixel_pitch_um: known(m.lens.pixel_pitch_um),
            control_min: m.focus.control_min,
            control_max: m.focus.control_max,
            sensor_distance_at_min_mm: m.focus.sensor_distance_at_min_mm,
            sensor_distance_at_max_mm: m.focus.sensor_distance_at_max_mm,
            breathing_per_control,
        }
    }

    /// The lens model (unknown f-number and pixel pitch as NaN).
    #[must_use]
    pub fn model(&self) -> LensModel {
        LensModel {
            lens: focusd_core::optics::ThinLens {
                focal_length_mm: self.focal_length_mm,
                f_number: self.f_number.unwrap_or(f64::NAN),
                pixel_pitch_um: self.pixel_pitch_um.unwrap_or(f64::NAN),
            },
            focus: focusd_core::optics::FocusModel {
                control_min: self.control_min,
                control_max: self.control_max,
                sensor_distance_at_min_mm: self.sensor_distance_at_min_mm,
                sensor_distance_at_max_mm: self.sensor_distance_at_max_mm,
            },
        }
    }
}

/// A rigid transform `a_from_b`: `p_a = rotation · p_b + translation_m`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformRecord {
    /// Row-major 3×3 rotation.
    pub rotation: [[f64; 3]; 3],
    /// Translation, metres.
    pub translation_m: [f64; 3],
}

/// The depth sensor's block.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthSensorRecord {
    /// Width of `depth_sensor.npy`.
    pub width: u32,
    /// Height of `depth_sensor.npy`.
    pub height: u32,
    /// Depth frames in its per-pixel temporal median (those stamped inside the sweep).
    pub frames_aggregated: u32,
    /// First of those frames, host `CLOCK_MONOTONIC` ns.
    pub first_timestamp_nanos: u64,
    /// Last of those frames.
    pub last_timestamp_nanos: u64,
    /// The device clock at the first of those frames (Kinect V2: unwrapped 0.125 ms ticks).
    #[serde(default)]
    pub first_device_ticks: u64,
    /// The device clock at the last of those frames.
    #[serde(default)]
    pub last_device_ticks: u64,
    /// The depth camera's intrinsics.
    pub intrinsics: Intrinsics,
    /// `webcam_from_kinect`, when known.
    pub webcam_from_kinect: Option<TransformRecord>,
}

/// A record in memory: its facts and its data.
#[derive(Debug, Clone)]
pub struct Record<'a> {
    /// `stack.json`.
    pub meta: RecordMeta,
    /// Every slice, packed RGB24 (`width × height × 3` bytes), in stack order.
    pub slices: Vec<Cow<'a, [u8]>>,
    /// Exact webcam-grid depth, metres.
    pub ground_truth_m: Option<Cow<'a, [f32]>>,
    /// Depth-sensor depth in its own grid, metres.
    pub depth_sensor_m: Option<Cow<'a, [f32]>>,
    /// A depth method's result at the slices' size.
    pub depth: Option<DepthMap<'a>>,
}

/// A depth method's result: depth in metres (0 = invalid) and confidence (0..1).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap<'a> {
    /// Depth, metres.
    pub depth_m: Cow<'a, [f32]>,
    /// Confidence, 0..1.
    pub confidence: Cow<'a, [f32]>,
}

/// Why a record could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file or directory could not be written or read.
    #[error("cannot {what} {path}: {source}")]
    Io {
        /// What was attempted.
        what: &'static str,
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The stack cannot be stored as a record.
    #[error("{0}")]
    Unsupported(String),
    /// The output directory is not safe to write into.
    #[error("output directory {path} {why}")]
    Unsafe {
        /// The directory.
        path: PathBuf,
        /// What is wrong with it and what to do.
        why: String,
    },
    /// A PNG could not be encoded or decoded.
    #[error("PNG {path}: {source}")]
    Png {
        /// The file.
        path: PathBuf,
        /// Why.
        source: image::ImageError,
    },
    /// `stack.json` is not a record's.
    #[error("{path} is not a focusd stack record: {message}")]
    Meta {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// An array file is unusable.
    #[error(transparent)]
    Npy(#[from] npy::NpyError),
    /// Sizes in `stack.json` and the files disagree.
    #[error("{path}: {message}")]
    Size {
        /// The file.
        path: PathBuf,
        /// What disagrees.
        message: String,
    },
}

fn io<'p>(what: &'static str, path: &'p Path) -> impl FnOnce(std::io::Error) -> RecordError + 'p {
    move |source| RecordError::Io {
        what,
        path: path.to_owned(),
        source,
    }
}

impl<'a> Record<'a> {
    /// The record of a received stack (slices borrowed from shared memory).
    ///
    /// # Errors
    /// [`RecordError::Unsupported`] for slices that are not RGB24.
    pub fn from_stack(view: &StackView<'a>, source: &str) -> Result<Self, RecordError> {
        let h = view.header();
        if view.slice_format() != focusd_core::format::SliceFormat::Rgb24 {
            return Err(RecordError::Unsupported(format!(
                "stack pixel format {} cannot be written as PNG slices yet (only RGB3); set \
                 camera.pixel-format so the daemon publishes RGB",
                focusd_shm_schema::fourcc_name(h.pixel_format)
            )));
        }
        let slices = (0..view.len())
            .map(|i| view.packed_slice(i).unwrap_or_default())
            .collect();
        let lens = view.lens();
        let meta = RecordMeta {
            format: FORMAT.to_owned(),
            version: VERSION,
            source: source.to_owned(),
            sequence: h.sequence,
            sweep_start_nanos: h.sweep_start_nanos,
            sweep_end_nanos: h.sweep_end_nanos,
            publish_nanos: h.publish_nanos,
            width: h.width,
            height: h.height,
            rolling: h.flags & FLAG_ROLLING != 0,
            frames_dropped_total: h.frames_dropped_total,
            stacks_dropped_total: h.stacks_dropped_total,
            slices: view
                .slice_meta()
                .iter()
                .enumerate()
                .map(|(i, m)| SliceRecord {
                    file: slice_file(i),
                    focus_requested: m.focus_requested,
                    focus_control: f64::from(m.focus_readback),
                    in_focus_distance_m: lens.and_then(|(l, _)| {
                        Some(l.in_focus_distance_m(f64::from(m.focus_readback)))
                            .filter(|d| d.is_finite())
                    }),
                    exposure_micros: m.exposure_micros,
                    frames_discarded: m.frames_discarded,
                    timestamp_nanos: m.timestamp_nanos,
                    camera_sequence: m.camera_sequence,
                })
                .collect(),
            intrinsics: view.intrinsics(),
            lens: lens.map(|(l, b)| LensRecord::new(&l, b)),
            depth_sensor: view.depth_intrinsics().map(|k| {
                let dm = &h.depth_meta;
                DepthSensorRecord {
                    width: dm.width,
                    height: dm.height,
                    frames_aggregated: dm.frames_aggregated,
                    first_timestamp_nanos: dm.first_timestamp_nanos,
                    last_timestamp_nanos: dm.last_timestamp_nanos,
                    first_device_ticks: dm.first_device_ticks,
                    last_device_ticks: dm.last_device_ticks,
                    intrinsics: k,
                    webcam_from_kinect: view.depth_pose().map(|p: RigidTransform| {
                        TransformRecord {
                            rotation: p.rotation,
                            translation_m: p.translation_m,
                        }
                    }),
                }
            }),
            ground_truth: view.ground_truth_m().is_some(),
            depth_method: None,
            depth_far_bound_m: None,
        };
        Ok(Self {
            meta,
            slices,
            ground_truth_m: view.ground_truth_m().map(Cow::Borrowed),
            depth_sensor_m: view.depth_m().map(Cow::Borrowed),
            depth: None,
        })
    }

    fn check(&self) -> Result<(), RecordError> {
        let m = &self.meta;
        let px = m.width as usize * m.height as usize;
        let bad = |message: String| RecordError::Size {
            path: PathBuf::from("stack.json"),
            message,
        };
        if self.slices.len() != m.slices.len() || self.slices.is_empty() {
            return Err(bad(format!(
                "{} slices but {} slice entries",
                self.slices.len(),
                m.slices.len()
            )));
        }
        if let Some(i) = self.slices.iter().position(|s| s.len() != px * 3) {
            return Err(bad(format!(
                "slice {i} is not {}×{} RGB",
                m.width, m.height
            )));
        }
        if self.ground_truth_m.as_ref().is_some_and(|g| g.len() != px) {
            return Err(bad("the ground truth is not the slices' size".into()));
        }
        if let (Some(d), Some(s)) = (&self.depth_sensor_m, &m.depth_sensor) {
            if d.len() != s.width as usize * s.height as usize {
                return Err(bad("the depth-sensor block is not its stated size".into()));
            }
        }
        if let Some(DepthMap {
            depth_m: d,
            confidence: c,
        }) = &self.depth
        {
            if d.len() != px || c.len() != px {
                return Err(bad("depth and confidence are not the slices' size".into()));
            }
        }
        Ok(())
    }

    /// Writes the record to directory `dir`: into a new private directory beside it, renamed
    /// over `dir` when complete (an earlier record there is replaced whole).
    ///
    /// # Errors
    /// [`RecordError`]; nothing at `dir` changes then.
    pub fn write(&self, dir: &Path) -> Result<(), RecordError> {
        self.check()?;
        check_output_dir(dir).map_err(|e| RecordError::Unsafe {
            path: dir.to_owned(),
            why: e.0,
        })?;
        let parent = dir
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        create_private_dir(parent).map_err(io("create", parent))?;
        // A fresh name: created exclusively, so nothing planted there can be written through.
        let tmp = sibling(
            dir,
            &format!(
                "partial-{}-{}",
                std::process::id(),
                focusd_core::clock::monotonic_nanos()
            ),
        );
        {
            use std::os::unix::fs::DirBuilderExt;
            std::fs::DirBuilder::new()
                .mode(0o700)
                .create(&tmp)
                .map_err(io("create", &tmp))?;
        }
        if let Err(e) = self.write_files(&tmp) {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        let old = sibling(dir, &format!("old-{}", std::process::id()));
        let had_old = std::fs::symlink_metadata(dir).is_ok();
        if had_old {
            std::fs::rename(dir, &old).map_err(io("move aside", dir))?;
        }
        if let Err(e) = std::fs::rename(&tmp, dir) {
            if had_old {
                let _ = std::fs::rename(&old, dir);
            }
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(io("replace", dir)(e));
        }
        if had_old {
            let _ = std::fs::remove_dir_all(&old);
        }
        Ok(())
    }

    fn write_files(&self, dir: &Path) -> Result<(), RecordError> {
        let m = &self.meta;
        let put = |name: &str, bytes: &[u8]| {
            let p = dir.join(name);
            write_new_private(&p, bytes).map_err(io("write", &p))
        };
        let png = |name: &str, img: &RgbImage| -> Result<(), RecordError> {
            let bytes = png_bytes(img).map_err(|source| RecordError::Png {
                path: dir.join(name),
                source,
            })?;
            put(name, &bytes)
        };
        for (s, rec) in self.slices.iter().zip(&m.slices) {
            let img = RgbImage::from_raw(m.width, m.height, s.to_vec())
                .ok_or_else(|| RecordError::Unsupported("slice size".into()))?;
            png(&rec.file, &img)?;
        }
        let refs: Vec<&[u8]> = self.slices.iter().map(AsRef::as_ref).collect();
        let focus: Vec<i32> = m.slices.iter().map(|s| s.focus_requested).collect();
        png(
            "contact_sheet.png",
            &pictures::contact_sheet(&refs, &focus, m.width, m.height),
        )?;
        let (w, h) = (m.width as usize, m.height as usize);
        let array = |name: &str, aw: usize, ah: usize, data: &[f32], range| {
            put(&format!("{name}.npy"), &npy::to_bytes(aw, ah, data))?;
            #[expect(clippy::cast_possible_truncation, reason = "image sides ≤ 8192")]
            let pic = pictures::depth_picture(data, aw as u32, ah as u32, range);
            png(&format!("{name}.png"), &pic)
        };
        if let Some(g) = &self.ground_truth_m {
            array("ground_truth", w, h, g, Some(PREVIEW_RANGE_M))?;
        }
        if let (Some(d), Some(s)) = (&self.depth_sensor_m, &m.depth_sensor) {
            array(
                "depth_sensor",
                s.width as usize,
                s.height as usize,
                d,
                Some(PREVIEW_RANGE_M),
            )?;
        }
        if let Some(d) = &self.depth {
            array("depth", w, h, &d.depth_m, Some(PREVIEW_RANGE_M))?;
            array("confidence", w, h, &d.confidence, Some((0.0, 1.0)))?;
            if let Some(g) = &self.ground_truth_m {
                png(
                    "depth_error.png",
                    &pictures::error_picture(&d.depth_m, g, m.width, m.height),
                )?;
            }
        }
        let json =
            serde_json::to_vec_pretty(m).map_err(|e| RecordError::Unsupported(e.to_string()))?;
        put("stack.json", &json)
    }

    /// Reads the record in directory `dir`.
    ///
    /// # Errors
    /// [`RecordError`] naming the file that is missing or wrong.
    pub fn read(dir: &Path) -> Result<Record<'static>, RecordError> {
        let meta_path = dir.join("stack.json");
        let text = std::fs::read(&meta_path).map_err(io("read", &meta_path))?;
        let meta: RecordMeta = serde_json::from_slice(&text).map_err(|e| RecordError::Meta {
            path: meta_path.clone(),
            message: e.to_string(),
        })?;
        if meta.format != FORMAT || meta.version != VERSION {
            return Err(RecordError::Meta {
                path: meta_path,
                message: format!(
                    "format {:?} version {}, this reader reads {FORMAT:?} version {VERSION}",
                    meta.format, meta.version
                ),
            });
        }
        let mut slices = Vec::with_capacity(meta.slices.len());
        for s in &meta.slices {
            let p = dir.join(&s.file);
            let img = image::open(&p)
                .map_err(|source| RecordError::Png {
                    path: p.clone(),
                    source,
                })?
                .to_rgb8();
            if (img.width(), img.height()) != (meta.width, meta.height) {
                return Err(RecordError::Size {
                    path: p,
                    message: format!(
                        "is {}×{}, stack.json says {}×{}",
                        img.width(),
                        img.height(),
                        meta.width,
                        meta.height
                    ),
                });
            }
            slices.push(Cow::Owned(img.into_raw()));
        }
        let array = |name: &str, w: u32, h: u32| -> Result<Vec<f32>, RecordError> {
            let p = dir.join(format!("{name}.npy"));
            let (aw, ah, data) = npy::read_f32(&p)?;
            if (aw, ah) != (w as usize, h as usize) {
                return Err(RecordError::Size {
                    path: p,
                    message: format!("is {aw}×{ah}, stack.json says {w}×{h}"),
                });
            }
            Ok(data)
        };
        let ground_truth_m = meta
            .ground_truth
            .then(|| array("ground_truth", meta.width, meta.height))
            .transpose()?
            .map(Cow::Owned);
        let depth_sensor_m = meta
            .depth_sensor
            .map(|s| array("depth_sensor", s.width, s.height))
            .transpose()?
            .map(Cow::Owned);
        let depth = if meta.depth_method.is_some() {
            Some(DepthMap {
                depth_m: Cow::Owned(array("depth", meta.width, meta.height)?),
                confidence: Cow::Owned(array("confidence", meta.width, meta.height)?),
            })
        } else {
            None
        };
        Ok(Record {
            meta,
            slices,
            ground_truth_m,
            depth_sensor_m,
            depth,
        })
    }
}

/// The file name of slice `i`.
#[must_use]
pub fn slice_file(i: usize) -> String {
    format!("slice_{i:03}.png")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Record<'static> {
        let (w, h) = (8u32, 6u32);
        let slices: Vec<Cow<'static, [u8]>> = (0..3u8)
            .map(|i| Cow::Owned(vec![40 * i; (w * h * 3) as usize]))
            .collect();
        let lens = LensModel::dslr();
        Record {
            meta: RecordMeta {
                format: FORMAT.into(),
                version: VERSION,
                source: "test".into(),
                sequence: 4,
                sweep_start_nanos: 1,
                sweep_end_nanos: 2,
                publish_nanos: 3,
                width: w,
                height: h,
                rolling: false,
                frames_dropped_total: 0,
                stacks_dropped_total: 0,
                slices: (0..3)
                    .map(|i| SliceRecord {
                        file: slice_file(i),
                        focus_requested: 100 * i32::try_from(i).unwrap(),
                        focus_control: 100.0 * f64::from(u32::try_from(i).unwrap()),
                        in_focus_distance_m: Some(1.0),
                        exposure_micros: 10_000,
                        frames_discarded: 1,
                        timestamp_nanos: 10,
                        camera_sequence: 5,
                    })
                    .collect(),
                intrinsics: Some(Intrinsics::pinhole(w, h, 10.0)),
                lens: Some(LensRecord::new(&lens, 1e-4)),
                depth_sensor: None,
                ground_truth: true,
                depth_method: Some("dff".into()),
                depth_far_bound_m: Some(4.0),
            },
            slices,
            ground_truth_m: Some(Cow::Owned(vec![1.5; (w * h) as usize])),
            depth_sensor_m: None,
            depth: Some(DepthMap {
                depth_m: Cow::Owned(vec![1.25; (w * h) as usize]),
                confidence: Cow::Owned(vec![0.5; (w * h) as usize]),
            }),
        }
    }

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("focusd-record-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_record_reads_back_as_written_and_is_private() {
        use std::os::unix::fs::PermissionsExt;
        let root = scratch("round");
        let dir = root.join("rec");
        let r = sample();
        r.write(&dir).unwrap();
        let back = Record::read(&dir).unwrap();
        assert_eq!(back.meta, r.meta);
        assert_eq!(back.slices, r.slices);
        assert_eq!(back.ground_truth_m, r.ground_truth_m);
        assert_eq!(back.depth, r.depth);
        assert_eq!(back.meta.lens.unwrap().model(), LensModel::dslr());
        for f in std::fs::read_dir(&dir).unwrap() {
            let mode = f.unwrap().metadata().unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600);
        }
        let mode = std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        std::fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn every_float_of_the_metadata_reads_back_bit_for_bit() {
        // A fitted lens's sensor distances are arbitrary doubles; a JSON reader that is off by
        // one unit in the last place makes a stack's lens differ from the configuration's.
        let root = scratch("floats");
        let dir = root.join("rec");
        let mut r = sample();
        let mut x = 0x9e37_79b9_7f4a_7c15_u64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            3.6 + f64::from(u32::try_from(x >> 40).unwrap()) * 1e-8
        };
        for _ in 0..100 {
            let lens = r.meta.lens.as_mut().unwrap();
            lens.sensor_distance_at_min_mm = next();
            lens.sensor_distance_at_max_mm = next();
            lens.breathing_per_control = next() * 1e-5;
            let lens = *lens;
            r.write(&dir).unwrap();
            let back = Record::read(&dir).unwrap().meta.lens.unwrap();
            assert_eq!(back.model().focus, lens.model().focus);
            assert_eq!(
                back.breathing_per_control.to_bits(),
                lens.breathing_per_control.to_bits()
            );
        }
        std::fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn a_rewrite_replaces_the_whole_record_and_a_failed_one_leaves_the_old() {
        let root = scratch("replace");
        let dir = root.join("rec");
        let mut r = sample();
        r.write(&dir).unwrap();
        // A new record with fewer slices and no ground truth: nothing of the old one remains.
        r.slices.truncate(2);
        r.meta.slices.truncate(2);
        r.meta.ground_truth = false;
        r.ground_truth_m = None;
        r.meta.sequence = 9;
        r.write(&dir).unwrap();
        assert!(!dir.join("slice_002.png").exists());
        assert!(!dir.join("ground_truth.npy").exists());
        assert_eq!(Record::read(&dir).unwrap().meta.sequence, 9);
        // An inconsistent record is refused before anything is written.
        r.slices.pop();
        assert!(r.write(&dir).is_err());
        assert_eq!(Record::read(&dir).unwrap().meta.sequence, 9);
        assert_eq!(
            std::fs::read_dir(&root).unwrap().count(),
            1,
            "no leftovers beside it"
        );
        std::fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn a_damaged_record_names_the_file() {
        let root = scratch("damaged");
        let dir = root.join("rec");
        sample().write(&dir).unwrap();
        std::fs::remove_file(dir.join("slice_001.png")).unwrap();
        let e = Record::read(&dir).unwrap_err().to_string();
        assert!(e.contains("slice_001.png"), "{e}");
        std::fs::remove_dir_all(root).unwrap();
    }
}
