//! [`V4l2Camera`]: the [`Camera`] implementation for V4L2 devices.

use std::io;
use std::path::{Path, PathBuf};

use focusd_core::device::{Camera, CameraError, CameraInfo, FrameMeta};
use v4l::video::Capture;
use v4l::{Device, Format, FourCC, Fraction};

use crate::config::{DeviceSelector, V4l2Config};
use crate::controls::{self, ControlDesc, ControlError, ControlState, SweepControl};
use crate::convert::{self, YuvColorimetry};
use crate::select::{self, FormatOffer, Interval, IntervalRange, Selection, SizeOffer, SizeRange};
use crate::seq::{frame_start_nanos, SequenceTracker, StampRule};
use crate::sys::{self, FdControls, MmapQueue};
use focusd_core::format::CaptureFormat;

const SYSFS_VIDEO: &str = "/sys/class/video4linux";

/// Whether `errno` from a control request means the device is gone: `ENODEV`/`ENXIO` once
/// the node is removed, `ESHUTDOWN` while the USB device is being torn down (a control
/// transfer in flight when the cable is pulled). Not `EIO`: `uvcvideo` also reports a
/// camera's refusal of a value so.
fn control_gone(errno: Option<i32>) -> bool {
    matches!(errno, Some(libc::ENODEV | libc::ENXIO | libc::ESHUTDOWN))
}

/// Maps an OS error of the stream to the variant the daemon reacts to: the control's "gone"
/// family, `ENOENT` and `EIO` are a disconnect, the rest plain I/O.
fn os_error(context: &str, e: &io::Error) -> CameraError {
    if control_gone(e.raw_os_error()) || matches!(e.raw_os_error(), Some(libc::ENOENT | libc::EIO))
    {
        CameraError::Disconnected(format!("{context}: {e}"))
    } else {
        CameraError::Io(format!("{context}: {e}"))
    }
}

fn control_error(e: &ControlError) -> CameraError {
    match e.os_error() {
        Some(os) if control_gone(os.raw_os_error()) => CameraError::Disconnected(e.to_string()),
        Some(_) => CameraError::Io(e.to_string()),
        None => CameraError::Unsupported(e.to_string()),
    }
}

/// An open V4L2 device (field order is drop order: buffers before the fd).
struct Opened {
    queue: MmapQueue,
    device: Device,
    path: PathBuf,
    selection: Selection,
    bytes_per_line: usize,
    colorimetry: YuvColorimetry,
    interval_nanos: u64,
    stamp_rule: StampRule,
    description: String,
}

impl std::fmt::Debug for V4l2Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Camera")
            .field("config", &self.config)
            .field("info", &self.info)
            .field("open", &self.opened.as_ref().map(|o| &o.path))
            .finish_non_exhaustive()
    }
}

/// A V4L2 webcam, locked for focus sweeping.
///
/// Opening negotiates format, size and rate, maps at least 4 buffers, starts streaming and
/// then (after STREAMON, which the C920 needs for focus) locks autofocus off, white balance
/// and exposure manual. Every control changed is restored by [`V4l2Camera::close`] or drop.
///
/// Stale frames: [`FrameMeta::timestamp_nanos`] is the frame's start on `CLOCK_MONOTONIC`
/// (end-of-frame buffer stamps are moved back one frame interval, `uvcvideo`'s first-packet
/// stamps by the exposure time, see [`crate::seq::frame_start_nanos`]), the same clock as
/// [`V4l2Camera::last_control_change_nanos`] and [`focusd_core::clock::monotonic_nanos`]; a frame whose
/// timestamp is earlier than the last change was (at least partly) captured before it.
pub struct V4l2Camera {
    config: V4l2Config,
    opened: Option<Opened>,
    controls: ControlState,
    sweep: SweepControl,
    info: CameraInfo,
    seq: SequenceTracker,
    last_change_nanos: u64,
    exposure_micros: u32,
    lock_log: Vec<String>,
}

impl V4l2Camera {
    /// Opens, negotiates, starts streaming and locks the controls.
    ///
    /// # Errors
    /// [`CameraError::Disconnected`] when the device is absent, [`CameraError::Unsupported`]
    /// when the format or a control cannot be had (the message lists what exists).
    pub fn open(config: V4l2Config) -> Result<Self, CameraError> {
        let mut camera = Self {
            config,
            opened: None,
            controls: ControlState::new(),
            sweep: SweepControl {
                id: 0,
                key: String::new(),
                range: focusd_core::device::ControlRange {
                    min: 0,
                    max: 0,
                    step: 1,
                    default: 0,
                },
            },
            info: CameraInfo {
                description: String::new(),
                width: 0,
                height: 0,
                fps: 0.0,
                sweep_control: focusd_core::device::ControlRange {
                    min: 0,
                    max: 0,
                    step: 1,
                    default: 0,
                },
                intrinsics: None,
                lens: None,
                breathing_per_control: None,
            },
            seq: SequenceTracker::new(),
            last_change_nanos: 0,
            exposure_micros: 0,
            lock_log: Vec::new(),
        };
        camera.open_device()?;
        Ok(camera)
    }

    /// `CLOCK_MONOTONIC` time right after the last successful `set_sweep_control` returned
    /// (0 before the first). Frames stamped earlier predate the change.
    #[must_use]
    pub const fn last_control_change_nanos(&self) -> u64 {
        self.last_change_nanos
    }

    /// The node that is open (the resolved path, links followed).
    #[must_use]
    pub fn device_path(&self) -> Option<&Path> {
        self.opened.as_ref().map(|o| o.path.as_path())
    }

    /// How the open driver's buffer stamps are turned into exposure starts.
    #[must_use]
    pub fn stamp_rule(&self) -> Option<StampRule> {
        self.opened.as_ref().map(|o| o.stamp_rule)
    }

    /// How far the last open's frame starts lie before the driver's buffer stamps (for
    /// start-of-exposure flagged buffers, as `uvcvideo` flags its own).
    #[must_use]
    pub fn stamp_lead_nanos(&self) -> Option<u64> {
        self.opened.as_ref().map(|o| {
            o.stamp_rule
                .lead_nanos(crate::seq::TSTAMP_SRC_SOE, o.interval_nanos)
        })
    }

    /// The negotiated format.
    #[must_use]
    pub fn selection(&self) -> Option<Selection> {
        self.opened.as_ref().map(|o| o.selection)
    }

    /// Number of mmap buffers in use.
    #[must_use]
    pub fn buffer_count(&self) -> usize {
        self.opened.as_ref().map_or(0, |o| o.queue.len())
    }

    /// What the control locks did at the last open (one line per control).
    #[must_use]
    pub fn lock_log(&self) -> &[String] {
        &self.lock_log
    }

    /// Restores every changed control and closes the device. Returns the restore failures.
    pub fn close(&mut self) -> Vec<ControlError> {
        let failures = match &self.opened {
            Some(o) => self
                .controls
                .restore(&mut FdControls(o.device.handle().fd())),
            None => Vec::new(),
        };
        self.opened = None;
        failures
    }

    fn resolve_path(&self) -> Result<PathBuf, CameraError> {
        match &self.config.device {
            DeviceSelector::Path(path) => std::fs::canonicalize(path).map_err(|e| {
                CameraError::Disconnected(format!(
                    "{} is not there ({e}); plug the camera in or fix [camera] device",
                    path.display()
                ))
            }),
            DeviceSelector::Serial(serial) => {
                let class_dir = Path::new(SYSFS_VIDEO);
                let nodes = select::nodes_with_serial(class_dir, serial)
                    .map_err(|e| os_error(&format!("reading {SYSFS_VIDEO}"), &e))?;
                for node in nodes {
                    let path = select::dev_path(&node);
                    let Ok(device) = Device::with_path(&path) else {
                        continue;
                    };
                    let is_capture = device.query_caps().is_ok_and(|caps| {
                        caps.capabilities.contains(
                            v4l::capability::Flags::VIDEO_CAPTURE
                                | v4l::capability::Flags::STREAMING,
                        )
                    }) && device.enum_formats().is_ok_and(|f| !f.is_empty());
                    if is_capture {
                        return Ok(path);
                    }
                }
                let present: Vec<String> = select::all_serials(class_dir)
                    .into_iter()
                    .map(|(node, serial)| format!("{node}={serial}"))
                    .collect();
                Err(CameraError::Disconnected(format!(
                    "no capture node has USB serial {serial}; present: {}",
                    if present.is_empty() {
                        "none".to_owned()
                    } else {
                        present.join(", ")
                    }
                )))
            }
        }
    }

    fn open_device(&mut self) -> Result<(), CameraError> {
        let path = self.resolve_path()?;
        let shown = path.display().to_string();
        let device =
            Device::with_path(&path).map_err(|e| os_error(&format!("opening {shown}"), &e))?;
        let caps = device
            .query_caps()
            .map_err(|e| os_error(&format!("VIDIOC_QUERYCAP on {shown}"), &e))?;
        let needed = v4l::capability::Flags::VIDEO_CAPTURE | v4l::capability::Flags::STREAMING;
        if !caps.capabilities.contains(needed) {
            return Err(CameraError::Unsupported(format!(
                "{shown} ({}) is not a streaming video capture node; pick the camera's capture node",
                caps.card
            )));
        }
        let fd = device.handle().fd();
        let descs = sys::query_controls(fd)
            .map_err(|e| os_error(&format!("listing the controls of {shown}"), &e))?;
        let sweep = controls::resolve_sweep(&descs, &self.config.sweep_control)
            .map_err(|e| CameraError::Unsupported(format!("{shown}: {e}")))?;

        let (selection, set, colorimetry, got) = negotiate(&device, &self.config, &shown)?;

        let mut queue = MmapQueue::new(device.handle(), self.config.buffers.max(4))
            .map_err(|e| os_error(&format!("mapping buffers of {shown}"), &e))?;
        if queue.len() < 2 {
            return Err(CameraError::Unsupported(format!(
                "{shown} granted {} buffers; streaming needs at least 2",
                queue.len()
            )));
        }
        // The originals before STREAMON (see `ControlState::remember_originals`).
        self.controls
            .remember_originals(&mut FdControls(fd), &descs, sweep.id)
            .map_err(|e| control_error(&e))?;
        queue
            .start()
            .map_err(|e| os_error(&format!("starting the stream on {shown}"), &e))?;

        // After STREAMON: the C920 ignores focus written before it.
        let mut io = FdControls(fd);
        self.lock_log = self
            .controls
            .lock(&mut io, &descs, self.config.exposure)
            .map_err(|e| control_error(&e))?;
        if let Some(value) = self.controls.last_sweep_value {
            self.controls
                .set_sweep(&mut io, &sweep, value)
                .map_err(|e| control_error(&e))?;
        }
        self.exposure_micros = exposure_micros(&descs, &mut io);
        let stamp_rule =
            StampRule::for_driver(&caps.driver, self.exposure_micros, uvc_hw_timestamps());

        let description = format!("{} {} at {} ({shown})", caps.driver, caps.card, caps.bus);
        self.info = CameraInfo {
            description: description.clone(),
            width: selection.width_px,
            height: selection.height_px,
            fps: got.fps(),
            sweep_control: sweep.range,
            // A webcam knows none of these: they come from calibration, in `[camera]`.
            intrinsics: None,
            lens: None,
            breathing_per_control: None,
        };
        self.sweep = sweep;
        self.seq.reset();
        self.opened = Some(Opened {
            queue,
            device,
            path,
            selection,
            bytes_per_line: set.stride as usize,
            colorimetry,
            interval_nanos: u64::from(got.numerator) * 1_000_000_000
                / u64::from(got.denominator.max(1)),
            stamp_rule,
            description,
        });
        Ok(())
    }
}

/// Picks and sets format, size and frame interval.
fn negotiate(
    device: &Device,
    config: &V4l2Config,
    shown: &str,
) -> Result<(Selection, Format, YuvColorimetry, Interval), CameraError> {
    let offers = enumerate_offers(device, config)
        .map_err(|e| os_error(&format!("listing the formats of {shown}"), &e))?;
    let selection = select::select_format(
        &offers,
        &config.pixel_formats,
        config.width_px,
        config.height_px,
        config.fps,
    )
    .map_err(|e| CameraError::Unsupported(format!("{shown}: {e}")))?;

    let fourcc = FourCC::new(&selection.pixel_format.code());
    let set = device
        .set_format(&Format::new(
            selection.width_px,
            selection.height_px,
            fourcc,
        ))
        .map_err(|e| os_error(&format!("VIDIOC_S_FMT on {shown}"), &e))?;
    if set.fourcc != fourcc || set.width != selection.width_px || set.height != selection.height_px
    {
        return Err(CameraError::Unsupported(format!(
            "{shown} was asked for {} {}x{} but set {} {}x{}",
            selection.pixel_format,
            selection.width_px,
            selection.height_px,
            set.fourcc,
            set.width,
            set.height
        )));
    }
    let colorimetry = YuvColorimetry {
        full_range: matches!(set.quantization, v4l::format::Quantization::FullRange)
            || matches!(set.colorspace, v4l::format::Colorspace::JPEG),
        bt709: matches!(set.colorspace, v4l::format::Colorspace::Rec709),
    };
    let params = device
        .set_params(&v4l::video::capture::Parameters::new(Fraction::new(
            selection.interval.numerator,
            selection.interval.denominator,
        )))
        .map_err(|e| os_error(&format!("VIDIOC_S_PARM on {shown}"), &e))?;
    let got = Interval {
        numerator: params.interval.numerator,
        denominator: params.interval.denominator,
    };
    if (got.fps() - selection.interval.fps()).abs() > selection.interval.fps() * 0.01 {
        return Err(CameraError::Unsupported(format!(
            "{shown} was asked for {} fps but runs at {} fps",
            selection.interval.fps(),
            got.fps()
        )));
    }

    Ok((selection, set, colorimetry, got))
}

/// Whether `uvcvideo` converts the camera's own clock into buffer stamps (its
/// `hwtimestamps` parameter); off when the module or the parameter is absent.
fn uvc_hw_timestamps() -> bool {
    std::fs::read_to_string("/sys/module/uvcvideo/parameters/hwtimestamps")
        .is_ok_and(|v| matches!(v.trim(), "1" | "Y" | "y"))
}

fn exposure_micros(descs: &[ControlDesc], io: &mut FdControls) -> u32 {
    if !descs
        .iter()
        .any(|d| d.id == controls::ids::EXPOSURE_ABSOLUTE)
    {
        return 0;
    }
    controls::ControlIo::get(io, controls::ids::EXPOSURE_ABSOLUTE)
        .ok()
        .and_then(|v| u32::try_from(v).ok())
        .map_or(0, |v| v.saturating_mul(100))
}

/// Formats × sizes × rates; rates only for the formats the backend can convert.
fn enumerate_offers(device: &Device, config: &V4l2Config) -> io::Result<Vec<FormatOffer>> {
    let mut offers = Vec::new();
    for desc in device.enum_formats()? {
        let fourcc = desc.fourcc.repr;
        let mut sizes = Vec::new();
        if CaptureFormat::from_code(fourcc).is_some() {
            for size in device.enum_framesizes(desc.fourcc).unwrap_or_default() {
                let (range, probe) = match size.size {
                    v4l::framesize::FrameSizeEnum::Discrete(d) => (
                        SizeRange::Discrete {
                            width_px: d.width,
                            height_px: d.height,
                        },
                        (d.width, d.height),
                    ),
                    v4l::framesize::FrameSizeEnum::Stepwise(s) => (
                        SizeRange::Stepwise {
                            min_width_px: s.min_width,
                            max_width_px: s.max_width,
                            step_width_px: s.step_width,
                            min_height_px: s.min_height,
                            max_height_px: s.max_height,
                            step_height_px: s.step_height,
                        },
                        (config.width_px, config.height_px),
                    ),
                };
                let intervals = device
                    .enum_frameintervals(desc.fourcc, probe.0, probe.1)
                    .unwrap_or_default()
                    .into_iter()
                    .map(|i| match i.interval {
                        v4l::frameinterval::FrameIntervalEnum::Discrete(f) => {
                            IntervalRange::Discrete(Interval {
                                numerator: f.numerator,
                                denominator: f.denominator,
                            })
                        }
                        v4l::frameinterval::FrameIntervalEnum::Stepwise(s) => {
                            IntervalRange::Stepwise {
                                min: Interval {
                                    numerator: s.min.numerator,
                                    denominator: s.min.denominator,
                                },
                                max: Interval {
                                    numerator: s.max.numerator,
                                    denominator: s.max.denominator,
                                },
                            }
                        }
                    })
                    .collect();
                sizes.push(SizeOffer {
                    size: range,
                    intervals,
                });
            }
        }
        offers.push(FormatOffer {
            fourcc,
            description: desc.description,
            sizes,
        });
    }
    Ok(offers)
}

/// `next_frame` converts every frame except those that started before the last
/// `set_sweep_control` returned ([`V4l2Camera::last_control_change_nanos`]): those are
/// reported [`FrameMeta::stale`] and `out` is left untouched for them.
impl Camera for V4l2Camera {
    fn info(&self) -> CameraInfo {
        self.info.clone()
    }

    fn set_sweep_control(&mut self, value: i32) -> Result<i32, CameraError> {
        let Some(opened) = &self.opened else {
            return Err(CameraError::Disconnected(
                "the camera is closed; reopen it first".into(),
            ));
        };
        let mut io = FdControls(opened.device.handle().fd());
        let got = self
            .controls
            .set_sweep(&mut io, &self.sweep, value)
            .map_err(|e| control_error(&e))?;
        self.last_change_nanos = focusd_core::clock::monotonic_nanos();
        Ok(got)
    }

    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, CameraError> {
        let timeout_ms = i32::try_from(self.config.frame_timeout_ms).unwrap_or(i32::MAX);
        let Some(opened) = self.opened.as_mut() else {
            return Err(CameraError::Disconnected(
                "the camera is closed; reopen it first".into(),
            ));
        };
        let (w, h) = (opened.selection.width_px, opened.selection.height_px);
        let need = w as usize * h as usize * 3;
        if out.len() != need {
            return Err(CameraError::Io(format!(
                "the output holds {} bytes but a {w}x{h} RGB24 frame needs {need}",
                out.len()
            )));
        }
        let buffer = loop {
            match opened.queue.dequeue() {
                Ok(d) => break d,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    let ready = opened
                        .queue
                        .wait(timeout_ms)
                        .map_err(|e| os_error(&format!("polling {}", opened.description), &e))?;
                    if !ready {
                        return Err(CameraError::Io(format!(
                            "no frame from {} within {timeout_ms} ms",
                            opened.description
                        )));
                    }
                }
                Err(e) => {
                    return Err(os_error(
                        &format!("VIDIOC_DQBUF on {}", opened.description),
                        &e,
                    ))
                }
            }
        };
        if buffer.flags & sys::BUF_FLAG_TIMESTAMP_MASK != sys::BUF_FLAG_TIMESTAMP_MONOTONIC {
            let _ = opened.queue.requeue(buffer.index);
            return Err(CameraError::Unsupported(format!(
                "{} stamps buffers with clock type {:#x}, not CLOCK_MONOTONIC; stale frames cannot be told apart",
                opened.description,
                buffer.flags & sys::BUF_FLAG_TIMESTAMP_MASK
            )));
        }
        let start_nanos = frame_start_nanos(
            buffer.timestamp_nanos,
            buffer.flags,
            opened.interval_nanos,
            opened.stamp_rule,
        );
        let mut corrupt = buffer.flags & sys::BUF_FLAG_ERROR != 0;
        // A frame that started before the last control change is stale: it is reported so and
        // not converted (`out` keeps what it held). This is the only place the rule lives.
        let stale = start_nanos < self.last_change_nanos;
        if !corrupt && !stale {
            let converted = convert::to_rgb24(
                opened.selection.pixel_format,
                opened.colorimetry,
                opened.queue.data(&buffer),
                opened.bytes_per_line,
                w,
                h,
                out,
            );
            // A short or undecodable frame is a corrupt frame: the daemon retakes it.
            corrupt = converted.is_err();
        }
        opened
            .queue
            .requeue(buffer.index)
            .map_err(|e| os_error(&format!("VIDIOC_QBUF on {}", opened.description), &e))?;
        let step = self.seq.observe(buffer.sequence);
        Ok(FrameMeta {
            timestamp_nanos: start_nanos,
            sequence: step.sequence,
            dropped_before: step.dropped_before,
            exposure_micros: self.exposure_micros,
            corrupt,
            stale,
        })
    }

    fn reopen(&mut self) -> Result<(), CameraError> {
        // Every fd and mapping goes before the node is opened again (vivid, like a real
        // unplug, only comes back once all are closed).
        self.opened = None;
        self.open_device()
    }
}

impl Drop for V4l2Camera {
    fn drop(&mut self) {
        for failure in self.close() {
            // Nothing to return to: a camera unplugged mid-run cannot be restored.
            tracing::warn!("restoring a control on close failed: {failure}");
        }
    }
}

/// One control on a separately opened node, looked up by its `v4l2-ctl` name (tools and
/// tests: error injection on vivid). Holding it keeps an fd open: drop it before a reopen
/// after an unplug.
pub struct NamedControl {
    device: Device,
    id: u32,
    key: String,
}

impl std::fmt::Debug for NamedControl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NamedControl")
            .field("id", &self.id)
            .field("key", &self.key)
            .finish_non_exhaustive()
    }
}

impl NamedControl {
    /// Opens `path` and finds the control `key`.
    ///
    /// # Errors
    /// [`CameraError`] when the node or the control is missing.
    pub fn open(path: &Path, key: &str) -> Result<Self, CameraError> {
        let device = Device::with_path(path)
            .map_err(|e| os_error(&format!("opening {}", path.display()), &e))?;
        let descs = sys::query_controls(device.handle().fd())
            .map_err(|e| os_error("listing controls", &e))?;
        let Some(desc) = descs.iter().find(|d| d.key() == key) else {
            return Err(CameraError::Unsupported(format!(
                "{} has no control named {key}",
                path.display()
            )));
        };
        Ok(Self {
            id: desc.id,
            key: key.to_owned(),
            device,
        })
    }

    /// Writes the control.
    ///
    /// # Errors
    /// [`CameraError`] when the driver refuses or the device is gone.
    pub fn set(&self, value: i32) -> Result<(), CameraError> {
        controls::ControlIo::set(&mut FdControls(self.device.handle().fd()), self.id, value)
            .map_err(|e| os_error(&format!("setting {}={value}", self.key), &e))
    }

    /// Reads the control.
    ///
    /// # Errors
    /// [`CameraError`] when the device is gone.
    pub fn get(&self) -> Result<i32, CameraError> {
        controls::ControlIo::get(&mut FdControls(self.device.handle().fd()), self.id)
            .map_err(|e| os_error(&format!("reading {}", self.key), &e))
    }
}

/// Sets one control on a separately opened node by its `v4l2-ctl` name; the fd is closed
/// before returning.
///
/// # Errors
/// [`CameraError`] when the node or the control is missing or the driver refuses.
pub fn set_control_on(path: &Path, key: &str, value: i32) -> Result<(), CameraError> {
    NamedControl::open(path, key)?.set(value)
}

/// Reads one control on a separately opened node by its `v4l2-ctl` name.
///
/// # Errors
/// [`CameraError`] when the node or the control is missing.
pub fn get_control_on(path: &Path, key: &str) -> Result<i32, CameraError> {
    NamedControl::open(path, key)?.get()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_control_transfer_cut_by_an_unplug_is_a_disconnect_a_refusal_is_not() {
        let set = |errno| ControlError::Set {
            key: "focus_absolute".into(),
            value: 150,
            source: io::Error::from_raw_os_error(errno),
        };
        assert!(matches!(
            control_error(&set(libc::ESHUTDOWN)),
            CameraError::Disconnected(_)
        ));
        assert!(matches!(
            control_error(&set(libc::ENODEV)),
            CameraError::Disconnected(_)
        ));
        assert!(matches!(control_error(&set(libc::EIO)), CameraError::Io(_)));
        assert!(matches!(
            os_error("VIDIOC_DQBUF", &io::Error::from_raw_os_error(libc::EIO)),
            CameraError::Disconnected(_)
        ));
    }
}
