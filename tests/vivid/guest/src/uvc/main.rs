//! Guest side of the emulated-UVC harness: plugs `focusd-uvc-camera` into the guest's
//! `vhci-hcd`, lets the kernel's `uvcvideo` bind it, and drives the real backend against it.
//! Prints one line per check, `VIVID check=<name> ok=<0|1> key=value ...`, then `VIVID done`.
//!
//! usage: `focusd-uvc-check [IGNORED_DEVICE] --bin BIN_DIR [--run-s SECONDS]` — `BIN_DIR`
//! holds `focusd-uvc-camera` and, for the `daemon` check, `focusd` (feature `v4l2`),
//! `focusctl` and `udevadm` (the host test puts them in `/opt/focusd/bin`); `--run-s` is
//! how long the daemon runs before its figures are read (default 20).
//!
//! What the camera's side saw comes from its event log (`--events`): every `SET_CUR` it
//! accepted or refused, each stream on/off, and each frame it sent with the focus it was
//! exposed at — `uvcvideo` numbers frames from 0 at every stream-on exactly as the camera
//! sends them, so a kept frame's sequence finds its exposure.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use focusd_core::capture::{SliceCapture, Step};
use focusd_core::device::{Camera, CameraError, FrameMeta};
use focusd_v4l2::{DeviceSelector, V4l2Camera, V4l2Config};
use focusd_vivid_guest::{no_spaces, report};
use serde_json::Value;

mod daemon;
mod physics;

const SERIAL: &str = "FOCUSD0001";
pub(crate) const FPS: f64 = 10.0;
/// The sweep: the lens's whole range in five steps.
pub(crate) const SWEEP: [i32; 6] = [0, 50, 100, 150, 200, 250];
pub(crate) const WORK: &str = "/tmp/focusd-uvc";
/// The lens's focus breathing (what `calibrate-breathing` must find).
pub(crate) const FOCUS_BREATHING: f64 = 0.01;
/// Share of the judged pixels whose sharpest slice must be the one the lens blurs least at
/// their exact depth (the simulator's own noisy frames reach 0.92).
const MIN_EXACT: f64 = 0.8;
/// The main camera's lens settle, frames (what `calibrate-settle` must find).
const MAIN_SETTLE: u32 = 2;

/// The emulated camera process and its event log.
pub(crate) struct EmulatedCamera {
    child: Child,
    events: PathBuf,
    bin: PathBuf,
}

impl EmulatedCamera {
    /// Starts the camera with the focuses it renders ahead (`prewarm`: a focus rendered
    /// first when asked would take longer than a frame under TCG).
    fn start(
        bin_dir: &Path,
        name: &str,
        settle: u32,
        latency_ms: u32,
        prewarm: &[i32],
    ) -> Result<Self> {
        let bin = bin_dir.join("focusd-uvc-camera");
        let events = Path::new(WORK).join(format!("{name}.events.jsonl"));
        let prewarm: Vec<String> = prewarm.iter().map(ToString::to_string).collect();
        let child = Command::new(&bin)
            .args(["serve", "--attach", "--serial", SERIAL, "--settle-frames"])
            .arg(settle.to_string())
            .arg("--control-latency-ms")
            .arg(latency_ms.to_string())
            .arg("--prewarm")
            .arg(prewarm.join(","))
            .arg("--events")
            .arg(&events)
            .arg("--focus-breathing")
            .arg(FOCUS_BREATHING.to_string())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok(Self { child, events, bin })
    }

    pub(crate) fn events(&self) -> Vec<Value> {
        std::fs::read_to_string(&self.events)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    pub(crate) fn plug(&self, attach: bool) -> Result<()> {
        let status = Command::new(&self.bin)
            .arg(if attach { "attach" } else { "detach" })
            .status()
            .context("running focusd-uvc-camera attach/detach")?;
        if !status.success() {
            bail!(
                "focusd-uvc-camera {} failed: {status}",
                if attach { "attach" } else { "detach" }
            );
        }
        Ok(())
    }

    /// Unplugs the camera, waits for its node to go, and ends the process.
    fn stop(mut self) {
        let _ = self.plug(false);
        let until = Instant::now() + Duration::from_secs(10);
        while wait_for_node(Duration::ZERO).is_some() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The capture node `uvcvideo` made for the camera with our serial, once it is there.
fn wait_for_node(timeout: Duration) -> Option<PathBuf> {
    let until = Instant::now() + timeout;
    loop {
        if let Ok(dir) = std::fs::read_dir("/sys/class/video4linux") {
            for entry in dir.flatten() {
                let p = entry.path();
                let driver = std::fs::read_link(p.join("device/driver")).unwrap_or_default();
                let index = std::fs::read_to_string(p.join("index")).unwrap_or_default();
                let serial =
                    std::fs::read_to_string(p.join("device/../serial")).unwrap_or_default();
                if driver.ends_with("uvcvideo") && index.trim() == "0" && serial.trim() == SERIAL {
                    let dev = Path::new("/dev").join(entry.file_name());
                    if dev.exists() {
                        return Some(dev);
                    }
                }
            }
        }
        if Instant::now() >= until {
            return None;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn sysfs(node: &Path, rel: &str) -> String {
    let name = node
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    std::fs::read_to_string(Path::new("/sys/class/video4linux").join(name).join(rel))
        .map(|s| s.trim().to_owned())
        .unwrap_or_default()
}

fn config(format: focusd_core::format::CaptureFormat) -> V4l2Config {
    V4l2Config {
        device: DeviceSelector::Serial(SERIAL.into()),
        width_px: 640,
        height_px: 480,
        fps: FPS,
        pixel_formats: vec![format],
        sweep_control: "focus_absolute".into(),
        frame_timeout_ms: 5000,
        ..V4l2Config::default()
    }
}

/// One kept slice.
#[derive(Debug, Clone)]
struct Slice {
    value: i32,
    readback: i32,
    meta: FrameMeta,
    /// How long the control transfer took.
    control_nanos: u64,
    returned_nanos: u64,
    /// Every frame read for this slice, the kept one last.
    read: Vec<FrameMeta>,
    /// The backend's lead of exposure start before the driver's stamp.
    lead_nanos: u64,
}

impl Slice {
    /// The frames the rule before the UVC stamp fix read (settle 0), the one it kept last:
    /// the first whose driver stamp — taken as the exposure start — is not before the change.
    fn kept_by_driver_stamp(&self) -> &[FrameMeta] {
        let n = self
            .read
            .iter()
            .position(|m| m.timestamp_nanos + self.lead_nanos >= self.returned_nanos)
            .map_or(self.read.len(), |i| i + 1);
        &self.read[..n]
    }

    /// The verdict on the frame the backend kept.
    fn verdict(&self, exposed: &[Exposure]) -> Verdict {
        verdict(
            exposed,
            &self.read,
            self.value,
            self.lead_nanos,
            self.returned_nanos,
        )
    }

    /// When the camera applied this slice's focus (0 when its log has no such change).
    fn applied_nanos(&self, changes: &[(u64, i64)]) -> u64 {
        changes
            .iter()
            .rev()
            .find(|(t, v)| *v == i64::from(self.value) && *t <= self.returned_nanos)
            .map_or(0, |(t, _)| *t)
    }

    /// From the control's return to the kept frame's arrival (its driver stamp).
    fn fresh_frame_nanos(&self) -> u64 {
        (self.meta.timestamp_nanos + self.lead_nanos).saturating_sub(self.returned_nanos)
    }
}

/// Sets `value` and keeps a frame by the daemon's rules ([`SliceCapture`]).
fn slice(camera: &mut V4l2Camera, frame: &mut [u8], value: i32, settle: u32) -> Result<Slice> {
    let before = focusd_core::clock::monotonic_nanos();
    let readback = camera.set_sweep_control(value)?;
    let returned_nanos = camera.last_control_change_nanos();
    let lead_nanos = camera.stamp_lead_nanos().unwrap_or(0);
    let mut capture = SliceCapture::new(settle);
    let mut read = Vec::new();
    for _ in 0..64 {
        let meta = camera.next_frame(frame)?;
        read.push(meta);
        if let Step::Keep = capture.on_frame(&meta) {
            return Ok(Slice {
                value,
                readback,
                meta,
                control_nanos: returned_nanos - before,
                returned_nanos,
                read,
                lead_nanos,
            });
        }
    }
    bail!("no usable frame for focus {value} within 64 frames")
}

/// What the camera logged about one frame it sent.
#[derive(Debug, Clone, Copy, Default)]
struct Exposure {
    focus: i64,
    settling: bool,
    render_ms: f64,
    sent_ms: f64,
    dropped_before: u64,
    /// When the camera read the focus the frame shows: its exposure's real start.
    focus_read_nanos: u64,
    /// How long it was exposed.
    length_nanos: u64,
    /// When its first packet left the camera.
    send_start_nanos: u64,
}

impl Exposure {
    /// How much later than a real camera's the host stamped this frame: the driver's stamp
    /// (`meta` moved forward again by the backend's `lead_nanos`) less the end of the
    /// exposure that began when the focus was read. Rendering, a late wake-up and the
    /// USB/IP path add to it; a sensor's first packet leaves as its exposure ends.
    #[expect(clippy::cast_possible_wrap, reason = "monotonic nanoseconds fit i64")]
    fn delivery_late_nanos(&self, meta: &FrameMeta, lead_nanos: u64) -> i64 {
        (meta.timestamp_nanos + lead_nanos) as i64
            - (self.focus_read_nanos + self.length_nanos) as i64
    }
}

/// The focus each frame the camera sent since its last stream-on was exposed at, by
/// sequence.
fn exposures(events: &[Value]) -> Vec<Exposure> {
    let start = events
        .iter()
        .rposition(|e| e["event"] == "stream_on")
        .map_or(0, |i| i + 1);
    let mut by_seq = Vec::new();
    for e in &events[start..] {
        if e["event"] == "frame" {
            let seq = usize::try_from(e["sequence"].as_u64().unwrap_or(0)).unwrap_or(0);
            if by_seq.len() <= seq {
                by_seq.resize(
                    seq + 1,
                    Exposure {
                        focus: -1,
                        ..Exposure::default()
                    },
                );
            }
            by_seq[seq] = Exposure {
                focus: e["focus"].as_i64().unwrap_or(-1),
                settling: e["settling"].as_bool().unwrap_or(true),
                render_ms: e["render_ms"].as_f64().unwrap_or(f64::NAN),
                sent_ms: e["sent_ms"].as_f64().unwrap_or(f64::NAN),
                dropped_before: e["dropped_before"].as_u64().unwrap_or(0),
                focus_read_nanos: e["focus_read_nanos"].as_u64().unwrap_or(0),
                length_nanos: e["exposure_nanos"].as_u64().unwrap_or(0),
                send_start_nanos: e["send_start_nanos"].as_u64().unwrap_or(0),
            };
        }
    }
    by_seq
}

/// The camera's record of the frame `meta` (found by its sequence).
fn record_of(exposed: &[Exposure], meta: &FrameMeta) -> Option<Exposure> {
    usize::try_from(meta.sequence)
        .ok()
        .and_then(|i| exposed.get(i))
        .copied()
}

/// Whether the frame `meta` was exposed settled at `value`.
fn exposed_at(exposed: &[Exposure], meta: &FrameMeta, value: i32) -> bool {
    record_of(exposed, meta).is_some_and(|e| e.focus == i64::from(value) && !e.settling)
}

/// What a slice's kept frame shows against what the slice asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    /// Exposed settled at the slice's focus.
    Right,
    /// Not, and no frame of the slice misled the host: the backend kept it wrongly.
    Wrong,
    /// Not, and a frame read for the slice showed another focus though its first packet
    /// came so late that, less the exposure, it lies after the control returned: by its
    /// stamp it began after the change, so no rule resting on first-packet stamps could
    /// tell it from a fresh one (and it took a settle frame's place). A camera's first packet
    /// leaves as its exposure ends; under TCG the emulated camera's rendering, a late wake-up
    /// or the USB/IP path can delay it that much. Counted apart.
    Misled,
}

/// The verdict on a slice for `value` whose frames were `frames` (read in order, the one
/// kept last), the control call having returned at `returned_nanos`; `lead_nanos` is the
/// backend's lead of the exposure start before the driver's stamp (the stamp is the frame's
/// start plus it).
fn verdict(
    exposed: &[Exposure],
    frames: &[FrameMeta],
    value: i32,
    lead_nanos: u64,
    returned_nanos: u64,
) -> Verdict {
    let Some(kept) = frames.last() else {
        return Verdict::Wrong;
    };
    if exposed_at(exposed, kept, value) {
        return Verdict::Right;
    }
    let misled = frames.iter().any(|m| {
        record_of(exposed, m).is_some_and(|e| {
            e.focus != i64::from(value)
                && (m.timestamp_nanos + lead_nanos).saturating_sub(e.length_nanos) >= returned_nanos
        })
    });
    if misled {
        Verdict::Misled
    } else {
        Verdict::Wrong
    }
}

/// Whether `misled` slices are few enough for a check of `judged` slices to stand: at most a
/// quarter.
const fn judgeable(misled: usize, judged: usize) -> bool {
    misled * 4 <= judged
}

/// When the camera applied each focus it was sent (`SET_CUR` of `focus_absolute`), in order.
fn focus_changes(events: &[Value]) -> Vec<(u64, i64)> {
    events
        .iter()
        .filter(|e| e["event"] == "set_cur" && e["control"] == "focus_absolute")
        .map(|e| {
            (
                e["t_nanos"].as_u64().unwrap_or(0),
                e["value"].as_i64().unwrap_or(-1),
            )
        })
        .collect()
}

/// Every frame read for a wrongly kept slice, both sides' times in ms from the moment the
/// camera applied the slice's focus: the host's exposure start (`host`), the camera's focus
/// read (`read`) and first packet (`sent`), what the camera says the frame showed, and how
/// late the host stamped it ([`Exposure::delivery_late_nanos`]).
fn explain(slice: &Slice, exposed: &[Exposure], changes: &[(u64, i64)]) -> String {
    #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
    let ms = |a: u64, b: u64| (a as f64 - b as f64) * 1e-6;
    let applied = slice.applied_nanos(changes);
    let mut out = format!(
        "{}:returned={:.1}",
        slice.value,
        ms(slice.returned_nanos, applied)
    );
    for m in &slice.read {
        let e = record_of(exposed, m).unwrap_or_default();
        #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
        let late_ms = e.delivery_late_nanos(m, slice.lead_nanos) as f64 * 1e-6;
        let _ = write!(
            out,
            "/seq{}:stale={}:host={:.1}:read={:.1}:sent={:.1}:focus={}:settling={}:late={late_ms:.1}",
            m.sequence,
            u8::from(m.stale),
            ms(m.timestamp_nanos, applied),
            ms(e.focus_read_nanos, applied),
            ms(e.send_start_nanos, applied),
            e.focus,
            u8::from(e.settling),
        );
    }
    out
}

/// Median and largest of how late the host stamped the kept frames, ms
/// ([`Exposure::delivery_late_nanos`]), and the shortest time from the camera applying a
/// focus to the host's control call returning (a frame exposed just before the change must
/// arrive later than that to pass as fresh).
fn delivery_late(slices: &[Slice], exposed: &[Exposure], changes: &[(u64, i64)]) -> String {
    #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
    let mut late: Vec<f64> = slices
        .iter()
        .filter_map(|s| {
            let e = record_of(exposed, &s.meta)?;
            Some(e.delivery_late_nanos(&s.meta, s.lead_nanos) as f64 * 1e-6)
        })
        .collect();
    late.sort_by(f64::total_cmp);
    #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
    let applied_to_returned_ms = slices
        .iter()
        .map(|s| s.returned_nanos.saturating_sub(s.applied_nanos(changes)) as f64 * 1e-6)
        .fold(f64::INFINITY, f64::min);
    format!(
        "delivery_late_ms_median={:.1} delivery_late_ms_max={:.1} applied_to_returned_ms_min={applied_to_returned_ms:.1}",
        late.get(late.len() / 2).copied().unwrap_or(f64::NAN),
        late.last().copied().unwrap_or(f64::NAN)
    )
}

/// The camera's side of a run: frames sent, the slots it could not render in time, and its
/// median render time.
fn camera_side(exposed: &[Exposure]) -> String {
    let median = |f: &dyn Fn(&Exposure) -> f64| {
        let mut v: Vec<f64> = exposed.iter().map(f).filter(|v| v.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let dropped: u64 = exposed.iter().map(|e| e.dropped_before).sum();
    format!(
        "camera_frames={} camera_slots_missed={dropped} camera_render_ms_median={:.1} camera_send_ms_median={:.1}",
        exposed.len(),
        median(&|e| e.render_ms),
        median(&|e| e.sent_ms)
    )
}

/// What locking sends the camera: autofocus off, auto white balance off, manual exposure.
pub(crate) const LOCKS: [&str; 3] = [
    "focus_auto=0",
    "white_balance_auto=0",
    "auto_exposure_mode=1",
];
/// What closing sends it back: autofocus, auto white balance, aperture priority.
pub(crate) const RESTORES: [&str; 3] = [
    "focus_auto=1",
    "white_balance_auto=1",
    "auto_exposure_mode=8",
];

/// Whether `sent` holds every one of `wanted`.
pub(crate) fn has_all(sent: &[String], wanted: &[&str]) -> bool {
    wanted.iter().all(|w| sent.iter().any(|s| s == w))
}

/// The `SET_CUR`s the camera accepted, in order, as `control=value`.
pub(crate) fn sets(events: &[Value]) -> Vec<String> {
    events
        .iter()
        .filter(|e| e["event"] == "set_cur" || e["event"] == "refused")
        .map(|e| {
            let refused = if e["event"] == "refused" {
                "REFUSED:"
            } else {
                ""
            };
            format!(
                "{refused}{}={}",
                e["control"].as_str().unwrap_or("?"),
                if refused.is_empty() {
                    e["value"].to_string()
                } else {
                    e["error"].to_string()
                }
            )
        })
        .collect()
}

fn check_enumerate(node: &Path) -> bool {
    let vendor = sysfs(node, "device/../idVendor");
    let product = sysfs(node, "device/../idProduct");
    let speed = sysfs(node, "device/../speed");
    let name = sysfs(node, "name");
    let ok = vendor == "046d" && product == "082d" && speed == "480";
    report(
        "enumerate",
        ok,
        &format!(
            "node={} driver=uvcvideo id={vendor}:{product} serial={SERIAL} speed_mbps={speed} name={}",
            node.display(),
            no_spaces(&name)
        ),
    )
}

/// Opens by serial: the locks reach the camera (its own log), a sweep of the whole focus
/// range keeps frames each exposed at its slice's focus and matching the simulator's
/// rendering there, and closing restores the auto modes.
fn check_sweep(
    cam: &EmulatedCamera,
    settle: u32,
    name: &str,
    physics: &physics::Reference,
) -> Result<bool> {
    let before = cam.events().len();
    let mut camera = V4l2Camera::open(config(focusd_core::format::CaptureFormat::Yuyv))
        .context("opening the emulated camera by serial")?;
    let opened = cam.events();
    let locks = sets(&opened[before..]);
    let locked =
        has_all(&locks, &LOCKS) && locks.iter().any(|s| s.starts_with("exposure_absolute="));
    let mut frame = vec![0u8; 640 * 480 * 3];
    let mut slices = Vec::new();
    for &v in &SWEEP {
        slices.push(slice(&mut camera, &mut frame, v, settle)?);
    }
    // The second, timed sweep's frames go straight into buffers of their own, judged after
    // it (the comparison, or a copy, costs time between a kept frame and the next control
    // under TCG and would stretch the period).
    let mut kept = vec![vec![0u8; 640 * 480 * 3]; SWEEP.len()];
    for (&v, out) in SWEEP.iter().zip(&mut kept) {
        slices.push(slice(&mut camera, out, v, settle)?);
    }
    let last = slice(&mut camera, &mut frame, SWEEP[0], settle)?;
    let matches: Vec<i32> = kept.iter().map(|f| physics.nearest(f, &SWEEP)).collect();
    let events = cam.events();
    let exposed = exposures(&events);
    let judged = Judged::of(&slices, &events, &exposed);
    let (wrong, misled) = (&judged.wrong, &judged.misled);
    let wrong_exposure: Vec<String> = wrong
        .iter()
        .map(|s| format!("{}@seq{}", s.value, s.meta.sequence))
        .collect();
    let physics_ok = matches.iter().zip(SWEEP).all(|(m, v)| *m == v);
    let readback = slices.iter().all(|s| s.readback == s.value);
    let n = SWEEP.len();
    #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
    let period_s = (last.meta.timestamp_nanos - slices[n].meta.timestamp_nanos) as f64 * 1e-9;
    let ideal_s = f64::from(u32::try_from(n).unwrap_or(0) * (settle + 1)) / FPS;
    let (control_ms, fresh_ms) = latencies(&slices);
    // Frames of the timed sweep exposed before their control transfer ended: each costs a
    // frame period (the transfer ran past the next exposure's start).
    let stale: usize = slices[n + 1..]
        .iter()
        .chain([&last])
        .map(|s| s.read.len().saturating_sub(1 + settle as usize))
        .sum();
    let failures = camera.close();
    drop(camera);
    let after = sets(&cam.events()[events.len()..]);
    let restored = has_all(&after, &RESTORES);
    let mut nearest = String::new();
    for (m, v) in matches.iter().zip(SWEEP) {
        let _ = write!(nearest, "{v}:{m},");
    }
    let ok = locked
        && physics_ok
        && readback
        && wrong_exposure.is_empty()
        && judgeable(misled.len(), slices.len())
        && restored
        && failures.is_empty();
    Ok(report(
        name,
        ok,
        &format!(
            "settle={settle} locked={} locks={} exposed_as_set={} wrong_exposures={} misled={} nearest_render={} readback={} period_ms={:.1} ideal_ms={:.1} efficiency={:.3} stale_frames_in_timed_sweep={stale} control_ms={control_ms:.1} control_to_fresh_frame_ms={fresh_ms:.1} restored={} restores={} {} {}{}",
            u8::from(locked),
            locks.join(","),
            u8::from(wrong_exposure.is_empty()),
            if wrong_exposure.is_empty() { "none".into() } else { wrong_exposure.join(",") },
            misled.len(),
            nearest.trim_end_matches(','),
            u8::from(readback),
            period_s * 1e3,
            ideal_s * 1e3,
            period_s / ideal_s,
            u8::from(restored),
            after.join(","),
            camera_side(&exposed),
            delivery_late(&slices, &exposed, &judged.changes),
            judged.detail,
        ),
    ))
}

/// The backend's slices of one check sorted by [`Verdict`], with what a reader of a failure
/// needs.
struct Judged<'a> {
    wrong: Vec<&'a Slice>,
    misled: Vec<&'a Slice>,
    /// When the camera applied each focus ([`focus_changes`]).
    changes: Vec<(u64, i64)>,
    /// ` detail=…`: every frame of the wrong and misled slices ([`explain`]); empty when
    /// there are none.
    detail: String,
}

impl<'a> Judged<'a> {
    fn of(slices: &'a [Slice], events: &[Value], exposed: &[Exposure]) -> Self {
        let changes = focus_changes(events);
        let pick = |want: Verdict| -> Vec<&'a Slice> {
            slices
                .iter()
                .filter(|s| s.verdict(exposed) == want)
                .collect()
        };
        let (wrong, misled) = (pick(Verdict::Wrong), pick(Verdict::Misled));
        let shown: Vec<String> = wrong
            .iter()
            .chain(&misled)
            .map(|s| explain(s, exposed, &changes))
            .collect();
        let detail = if shown.is_empty() {
            String::new()
        } else {
            format!(" detail={}", shown.join(","))
        };
        Self {
            wrong,
            misled,
            changes,
            detail,
        }
    }
}

/// Mean control-transfer time and mean control-return → fresh-frame arrival, ms.
fn latencies(slices: &[Slice]) -> (f64, f64) {
    #[expect(
        clippy::cast_precision_loss,
        reason = "nanosecond spans and small counts"
    )]
    let mean = |f: &dyn Fn(&Slice) -> u64| {
        slices.iter().map(|s| f(s) as f64 * 1e-6).sum::<f64>() / slices.len().max(1) as f64
    };
    (mean(&|s| s.control_nanos), mean(&Slice::fresh_frame_nanos))
}

/// The stale-frame race: settle 0, a control latency of a few ms and a long exposure (80 ms
/// of the 100 ms frame). Each slice's frames are judged twice: by the driver's stamp taken
/// as the exposure start (the rule before the fix) and by the backend (`uvcvideo`'s stamp
/// moved back by the exposure). The camera's log says which frames were really exposed at
/// the new focus: the old rule must keep some that were not (reproduced), the backend none.
fn check_stale_race(bin_dir: &Path) -> Result<bool> {
    let cam = EmulatedCamera::start(bin_dir, "race", 0, 5, &SWEEP)?;
    if wait_for_node(Duration::from_mins(5)).is_none() {
        cam.stop();
        return Ok(report("stale_race", false, "reason=no_node_after_restart"));
    }
    let mut cfg = config(focusd_core::format::CaptureFormat::Yuyv);
    cfg.exposure = focusd_v4l2::ExposureSetting::Fixed(800);
    let mut camera = V4l2Camera::open(cfg).context("opening the emulated camera for the race")?;
    let rule = camera.stamp_rule();
    let mut frame = vec![0u8; 640 * 480 * 3];
    let mut slices = Vec::new();
    for _ in 0..2 {
        for &v in &SWEEP {
            slices.push(slice(&mut camera, &mut frame, v, 0)?);
        }
    }
    drop(camera);
    let events = cam.events();
    let exposed = exposures(&events);
    // Reproduced only on slices the emulation did not mislead: the old rule's fault alone.
    let old_wrong = slices
        .iter()
        .filter(|s| {
            verdict(
                &exposed,
                s.kept_by_driver_stamp(),
                s.value,
                s.lead_nanos,
                s.returned_nanos,
            ) == Verdict::Wrong
        })
        .count();
    let judged = Judged::of(&slices, &events, &exposed);
    let (new_wrong, misled) = (judged.wrong.len(), &judged.misled);
    let stale: usize = slices.iter().map(|s| s.read.len() - 1).sum();
    let (control_ms, fresh_ms) = latencies(&slices);
    cam.stop();
    Ok(report(
        "stale_race",
        old_wrong > 0 && new_wrong == 0 && judgeable(misled.len(), slices.len()),
        &format!(
            "settle=0 latency_ms=5 exposure_ms=80 slices={} wrong_by_driver_stamp={old_wrong} wrong_by_backend={new_wrong} misled_backend={} stale_discarded={stale} rule={} control_ms={control_ms:.1} control_to_fresh_frame_ms={fresh_ms:.1} {} {}{}",
            slices.len(),
            misled.len(),
            no_spaces(&format!("{rule:?}")),
            camera_side(&exposed),
            delivery_late(&slices, &exposed, &judged.changes),
            judged.detail,
        ),
    ))
}

/// Physics end to end through USB: a sweep planned by depth of field over the scene, and
/// per pixel the slice with the largest focus measure against the slice the lens blurs
/// least at the scene's exact depth there — each slice's sharpest pixels must lie at depths
/// it is the sharpest for. The same judgement on the simulator's noise-free renderings of
/// those focuses is reported beside it.
fn check_sharpest(cam: &EmulatedCamera, physics: &physics::Reference) -> Result<bool> {
    let values = &physics.depth_sweep;
    let mut camera = V4l2Camera::open(config(focusd_core::format::CaptureFormat::Yuyv))
        .context("opening the emulated camera for the depth sweep")?;
    let mut frames = vec![vec![0u8; 640 * 480 * 3]; values.len()];
    let mut slices = Vec::new();
    for _round in 0..2 {
        for (&v, frame) in values.iter().zip(&mut frames) {
            slices.push(slice(&mut camera, frame, v, MAIN_SETTLE)?);
        }
    }
    drop(camera);
    let exposed = exposures(&cam.events());
    let verdicts: Vec<Verdict> = slices.iter().map(|s| s.verdict(&exposed)).collect();
    let misled = verdicts.iter().filter(|v| **v == Verdict::Misled).count();
    let exposed_as_set = !verdicts.contains(&Verdict::Wrong) && judgeable(misled, verdicts.len());
    let usb: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    let through_usb = physics::sharpest(&usb, values, &physics.truth_m, &physics.lens);
    let clean: Vec<&[u8]> = values.iter().filter_map(|&v| physics.render(v)).collect();
    let rendered = physics::sharpest(&clean, values, &physics.truth_m, &physics.lens);
    let ok = exposed_as_set && through_usb.ok(MIN_EXACT);
    Ok(report(
        "sharpest_depth",
        ok,
        &format!(
            "values={} exposed_as_set={} misled={misled} judged_px={} exact={:.3} within_one={:.3} min_exact={MIN_EXACT} slices={} noise_free_exact={:.3} noise_free_slices={}",
            values.iter().map(ToString::to_string).collect::<Vec<_>>().join(","),
            u8::from(exposed_as_set),
            through_usb.judged,
            through_usb.exact,
            through_usb.within_one,
            through_usb.summary(),
            rendered.exact,
            rendered.summary(),
        ),
    ))
}

fn check_mjpeg(cam: &EmulatedCamera, physics: &physics::Reference) -> Result<bool> {
    let mut camera = V4l2Camera::open(config(focusd_core::format::CaptureFormat::Mjpg))
        .context("opening the emulated camera for MJPEG")?;
    let sel = camera.selection().context("closed")?;
    let mut frame = vec![0u8; 640 * 480 * 3];
    let s = slice(&mut camera, &mut frame, 150, MAIN_SETTLE)?;
    let nearest = physics.nearest(&frame, &SWEEP);
    let diff = physics.mean_abs_diff(&frame, 150);
    drop(camera);
    let events = cam.events();
    let exposed = exposures(&events);
    // A misled slice is not held against the backend; the picture is still judged.
    let as_set = s.verdict(&exposed) != Verdict::Wrong;
    // This open's stream start made uvcvideo rewrite its cached controls (the C920
    // quirk), which the camera partly refused: the close must still restore autofocus on.
    let open_at = events
        .iter()
        .rposition(|e| e["event"] == "stream_on")
        .unwrap_or(0);
    let closing = sets(&events[open_at..]);
    let restored = closing.last().is_some_and(|s| s == "focus_auto=1");
    let ok = sel.pixel_format == focusd_core::format::CaptureFormat::Mjpg
        && !s.meta.corrupt
        && as_set
        && nearest == 150
        && diff < 6.0
        && restored;
    Ok(report(
        "mjpeg",
        ok,
        &format!(
            "format={} exposed_as_set={} nearest_render={nearest} mean_abs_diff_dn={diff:.2} restored_after_reopen={} sets={} {}",
            sel.pixel_format,
            u8::from(as_set),
            u8::from(restored),
            closing.join(","),
            camera_side(&exposed)
        ),
    ))
}

/// Detach mid-sweep: `Disconnected`; re-attach: the reopen succeeds, the locks are sent to
/// the freshly powered-up camera again and frames flow.
fn check_unplug(cam: &EmulatedCamera) -> Result<bool> {
    let mut camera = V4l2Camera::open(config(focusd_core::format::CaptureFormat::Yuyv))?;
    let mut frame = vec![0u8; 640 * 480 * 3];
    slice(&mut camera, &mut frame, 100, MAIN_SETTLE)?;
    cam.plug(false)?;
    let mut message = None;
    for _ in 0..30 {
        match camera.next_frame(&mut frame) {
            Ok(_) => {}
            Err(CameraError::Disconnected(m)) => {
                message = Some(m);
                break;
            }
            Err(e) => {
                message = Some(format!("WRONG_VARIANT:{e}"));
                break;
            }
        }
    }
    let Some(message) = message else {
        return Ok(report("unplug", false, "reason=no_disconnect_reported"));
    };
    let before = cam.events().len();
    cam.plug(true)?;
    let mut attempts = 0;
    let mut delay = Duration::from_millis(100);
    loop {
        attempts += 1;
        match camera.reopen() {
            Ok(()) => break,
            Err(CameraError::Disconnected(_)) if attempts < 40 => {
                std::thread::sleep(delay);
                delay = (delay * 2).min(Duration::from_millis(500));
            }
            Err(e) => return Err(e).context("reopening after the re-attach"),
        }
    }
    let s = slice(&mut camera, &mut frame, 200, MAIN_SETTLE)?;
    let relocked = sets(&cam.events()[before..]);
    let locked = has_all(&relocked, &LOCKS);
    drop(camera);
    let ok = !message.starts_with("WRONG_VARIANT") && locked && s.readback == 200;
    Ok(report(
        "unplug",
        ok,
        &format!(
            "disconnected={} reopen_attempts={attempts} relocked={} sets_after_replug={} message={}",
            u8::from(!message.starts_with("WRONG_VARIANT")),
            u8::from(locked),
            relocked.join(","),
            no_spaces(&message)
        ),
    ))
}

/// The kernel's log as far as it goes now, one record a line. `/dev/kmsg` opened
/// non-blocking: a plain read of it (or of `/proc/kmsg`) waits for the next message forever.
fn kernel_log() -> String {
    use std::io::Read as _;
    use std::os::unix::fs::OpenOptionsExt as _;
    /// `O_NONBLOCK` on Linux for `x86_64`.
    const O_NONBLOCK: i32 = 0o4000;
    let Ok(mut kmsg) = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(O_NONBLOCK)
        .open("/dev/kmsg")
    else {
        return "unreadable".into();
    };
    let (mut log, mut record) = (String::new(), vec![0u8; 8192]);
    // Each read is one record; the end is EAGAIN (a record overwritten meanwhile: EPIPE,
    // and reading goes on).
    loop {
        match kmsg.read(&mut record) {
            Ok(0) => break,
            Ok(n) => {
                let text = String::from_utf8_lossy(&record[..n]);
                log.push_str(text.split_once(';').map_or(&*text, |(_, m)| m));
            }
            Err(e) if e.raw_os_error() == Some(32) => {}
            Err(_) => break,
        }
    }
    log
}

fn run(bin_dir: &Path, run_s: u64) -> Result<bool> {
    std::fs::create_dir_all(WORK)?;
    let udev = daemon::start_udev(bin_dir, Path::new(WORK))?;
    let t0 = Instant::now();
    let physics = physics::Reference::new(&SWEEP)?;
    println!(
        "VIVID info reference_render_s={:.1}",
        t0.elapsed().as_secs_f64()
    );
    let t0 = Instant::now();
    let prewarm: Vec<i32> = SWEEP
        .iter()
        .chain(&physics.depth_sweep)
        .chain(&daemon::CALIBRATION_SWEEP)
        .copied()
        .collect();
    let cam = EmulatedCamera::start(bin_dir, "main", MAIN_SETTLE, 2, &prewarm)?;
    // The camera renders its prewarm focuses before it attaches: over a minute on a busy
    // host.
    let Some(node) = wait_for_node(Duration::from_mins(5)) else {
        println!("VIVID info dmesg={}", no_spaces(&kernel_log()));
        let _ = report("enumerate", false, "reason=no_uvcvideo_node_within_300s");
        cam.stop();
        return Ok(false);
    };
    println!(
        "VIVID info attach_to_node_s={:.1}",
        t0.elapsed().as_secs_f64()
    );
    let mut all = check_enumerate(&node);
    all &= check_sweep(&cam, MAIN_SETTLE, "sweep", &physics)?;
    all &= check_sharpest(&cam, &physics)?;
    all &= check_mjpeg(&cam, &physics)?;
    all &= check_unplug(&cam)?;
    if udev.is_some() && bin_dir.join("focusd").is_file() {
        all &= daemon::check_daemon(&cam, bin_dir, run_s, MAIN_SETTLE, &physics)?;
    } else {
        println!(
            "VIVID info daemon=skipped_no_udevadm_or_focusd_in_{}",
            bin_dir.display()
        );
    }
    cam.stop();
    all &= check_stale_race(bin_dir)?;
    Ok(all)
}

fn main() -> ExitCode {
    let mut bin = None;
    let mut run_s = 20;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--bin" => bin = it.next().map(PathBuf::from),
            "--run-s" => run_s = it.next().and_then(|v| v.parse().ok()).unwrap_or(run_s),
            _ => {}
        }
    }
    let result = match bin {
        Some(b) => run(&b, run_s),
        None => Err(anyhow::anyhow!(
            "usage: focusd-uvc-check [DEVICE] --bin BIN_DIR [--run-s SECONDS]"
        )),
    };
    focusd_vivid_guest::finish(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame exposed for 25 ms at `focus`.
    fn exposure(focus: i64, settling: bool) -> Exposure {
        Exposure {
            focus,
            settling,
            length_nanos: 25_000_000,
            ..Exposure::default()
        }
    }

    /// Frame `sequence` as the backend reported it: its exposure start `start_ms` (the
    /// driver's stamp less the backend's 25 ms lead).
    fn meta(sequence: u64, start_ms: u64) -> FrameMeta {
        FrameMeta {
            timestamp_nanos: start_ms * 1_000_000,
            sequence,
            ..FrameMeta::default()
        }
    }

    const LEAD: u64 = 25_000_000;
    /// The control call returned at 100 ms.
    const RETURNED: u64 = 100_000_000;

    #[test]
    fn a_wrong_frame_is_held_against_the_backend_unless_a_stamp_said_fresh() {
        let v = |exposed: &[Exposure], frames: &[FrameMeta], lead| {
            verdict(exposed, frames, 50, lead, RETURNED)
        };
        // Kept frame 2 exposed settled at 50: right.
        let cam = [exposure(0, false), exposure(50, true), exposure(50, false)];
        assert_eq!(
            v(&cam, &[meta(0, 90), meta(1, 110), meta(2, 210)], LEAD),
            Verdict::Right
        );
        // The kept frame still settling, and no frame of the old focus stamped after the
        // return: the backend miscounted.
        assert_eq!(v(&cam, &[meta(0, 90), meta(1, 110)], LEAD), Verdict::Wrong);
        // Frame 0 showed the old focus, yet its stamp less the exposure lies after the
        // return (it arrived late): it took a settle frame's place and the kept one was
        // still settling. Misled, not the backend's fault.
        assert_eq!(
            v(&cam, &[meta(0, 101), meta(1, 110)], LEAD),
            Verdict::Misled
        );
        // A backend that forgot the lead (start = driver stamp) kept frame 0, of the old
        // focus: its driver stamp, 105 ms, less the 25 ms exposure lies before the return,
        // so the stamp told the truth and the backend is wrong.
        assert_eq!(v(&cam, &[meta(0, 105)], 0), Verdict::Wrong);
        // A frame the camera never logged is wrong; so is a slice with no frame.
        assert_eq!(v(&[], &[meta(0, 120)], LEAD), Verdict::Wrong);
        assert_eq!(v(&cam, &[], LEAD), Verdict::Wrong);
    }

    #[test]
    fn a_check_stands_with_at_most_a_quarter_of_its_slices_misled() {
        assert!(judgeable(0, 12));
        assert!(judgeable(3, 12));
        assert!(!judgeable(4, 12));
        assert!(!judgeable(1, 3));
    }
}
