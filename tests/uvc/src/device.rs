//! The camera on one USB/IP connection: the reader (this thread) takes the host's commands,
//! a control thread answers endpoint 0 (each class request to a terminal or unit taking the
//! configured latency), a streaming thread exposes frames on the camera's own frame clock
//! at the focus in effect when each exposure began and sends each one after its exposure,
//! like a sensor read out at the end of the frame.
//!
//! Every `SET_CUR`, refusal, stream on/off and sent frame goes to the event log, one JSON
//! object per line: the emulated camera's side of what the host did.

use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::io::Write as _;
use std::net::TcpStream;
use std::path::Path;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use focusd_core::clock::{monotonic_nanos, sleep_until};
use focusd_core::device::Camera as _;
use focusd_sim::{SimCamera, SimRig};
use serde_json::{json, Value};

use crate::descriptors::{self, CAMERA_TERMINAL_ID, PROCESSING_UNIT_ID, STREAMING_INTERFACE};
use crate::model::{entity_of, CameraModel, ControlId, Controls, Encoding, Size};
use crate::stream::{
    rgb_to_jpeg, rgb_to_yuyv, FramePayloads, StreamParams, PROBE_BYTES, VS_COMMIT, VS_PROBE,
};
use crate::usbip::{self, Command, Submit, WireError, STATUS_STALL, STATUS_UNLINKED};

/// How the camera behaves.
#[derive(Debug, Clone)]
pub struct Options {
    /// Identity and formats.
    pub model: CameraModel,
    /// The simulated rig rendering the frames (its size and rate are replaced by the
    /// stream's; `settle_frames` is the lens's settle).
    pub rig: SimRig,
    /// How long each class control transfer to a terminal or unit takes.
    pub control_latency: Duration,
    /// Focus values rendered at the first size before the camera is attached (the first
    /// sweep then runs at the frame rate).
    pub prewarm: Vec<i32>,
    /// JPEG quality of MJPEG frames.
    pub jpeg_quality: u8,
}

/// The event log (JSON lines, owner-only); a no-op without a path.
#[derive(Debug, Clone, Default)]
pub struct EventLog(Option<Arc<Mutex<File>>>);

impl EventLog {
    /// Appends to `path`, created mode 0600.
    ///
    /// # Errors
    /// The file cannot be opened.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        use std::os::unix::fs::OpenOptionsExt as _;
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .mode(0o600)
            .open(path)?;
        Ok(Self(Some(Arc::new(Mutex::new(f)))))
    }

    /// Logs `event` with the time, `CLOCK_MONOTONIC` nanoseconds.
    pub fn log(&self, mut event: Value) {
        if let (Some(f), Some(obj)) = (&self.0, event.as_object_mut()) {
            obj.insert("t_nanos".into(), json!(monotonic_nanos()));
            let mut line = event.to_string();
            line.push('\n');
            if let Ok(mut f) = f.lock() {
                let _ = f.write_all(line.as_bytes());
            }
        }
    }
}

/// The frames the camera can show, one renderer per frame size, and the sensor's read
/// noise. The simulator renders each focus once (noise-free); what streams is that
/// rendering encoded once per format, a settling lens's frames blended from two of them,
/// and read noise added per frame — the per-frame work stays a copy and an add, which a
/// guest under TCG manages at the frame rate.
pub struct Renderers {
    sizes: Vec<SizeRenderer>,
    noise: ReadNoise,
    quality: u8,
}

impl std::fmt::Debug for Renderers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderers")
            .field("sizes", &self.sizes.len())
            .finish_non_exhaustive()
    }
}

/// Renderings kept per size before the cache starts over.
const CACHED_RENDERINGS: usize = 40;

struct SizeRenderer {
    size: Size,
    sim: SimCamera,
    rgb: HashMap<i32, Arc<Vec<u8>>>,
    encoded: HashMap<(i32, Encoding), Arc<Vec<u8>>>,
}

impl SizeRenderer {
    /// The noise-free 8-bit rendering at `focus`.
    fn rgb(&mut self, focus: i32) -> Arc<Vec<u8>> {
        if self.rgb.len() >= CACHED_RENDERINGS {
            self.rgb.clear();
        }
        let (w, h) = (self.size.width as usize, self.size.height as usize);
        let sim = &mut self.sim;
        Arc::clone(self.rgb.entry(focus).or_insert_with(|| {
            let mut out = vec![0u8; w * h * 3];
            sim.expose_at(focus, &mut out);
            Arc::new(out)
        }))
    }

    /// The rendering at `focus` encoded as `encoding`.
    fn encoded(&mut self, focus: i32, encoding: Encoding, quality: u8) -> Arc<Vec<u8>> {
        if let Some(e) = self.encoded.get(&(focus, encoding)) {
            return Arc::clone(e);
        }
        if self.encoded.len() >= CACHED_RENDERINGS {
            self.encoded.clear();
        }
        let rgb = self.rgb(focus);
        let e = Arc::new(encode(&rgb, self.size, encoding, quality));
        self.encoded.insert((focus, encoding), Arc::clone(&e));
        e
    }
}

fn encode(rgb: &[u8], size: Size, encoding: Encoding, quality: u8) -> Vec<u8> {
    match encoding {
        Encoding::Yuyv => rgb_to_yuyv(rgb, size.width as usize, size.height as usize),
        // A size this camera offers always encodes.
        Encoding::Mjpeg => rgb_to_jpeg(rgb, size.width, size.height, quality).unwrap_or_default(),
    }
}

/// Gaussian read noise from a table, added in integers (the simulator's own noise model
/// computes in floating point per sample, which a guest under TCG cannot do at the frame
/// rate). The table holds the simulator's normal quantiles scaled to `σ` in a seeded random
/// order; each frame starts at a pseudo-random offset into it.
struct ReadNoise {
    table: Vec<i8>,
    state: u64,
}

/// One xorshift64 step.
fn xorshift(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

impl ReadNoise {
    const LEN: usize = 1 << 21;
    /// Quantiles in the table (12 random bits pick one).
    const QUANTILES: usize = 1 << 12;

    /// `sigma_dn` standard deviation, seeded.
    fn new(sigma_dn: f64, seed: u64) -> Self {
        let quantiles = focusd_sim::normal_quantiles(Self::QUANTILES);
        let mut state = seed ^ 0x9e37_79b9_7f4a_7c15;
        #[expect(
            clippy::cast_possible_truncation,
            reason = "12 random bits index the table; the sample is clamped to i8"
        )]
        let table = (0..Self::LEN)
            .map(|_| {
                let z = quantiles[(xorshift(&mut state) >> 52) as usize];
                (f64::from(z) * sigma_dn).round().clamp(-127.0, 127.0) as i8
            })
            .collect();
        Self {
            table,
            state: seed | 1,
        }
    }

    fn add(&mut self, frame: &mut [u8]) {
        if frame.len() >= Self::LEN {
            return;
        }
        let room = u64::try_from(Self::LEN - frame.len()).unwrap_or(1);
        let start = usize::try_from(xorshift(&mut self.state) % room).unwrap_or(0);
        for (p, &n) in frame.iter_mut().zip(&self.table[start..]) {
            *p = p.saturating_add_signed(n);
        }
    }
}

/// `(from · (steps - step) + to · step) / steps`, rounded, byte by byte: a lens `step/steps`
/// of the way from one focus to the other.
fn blend(from: &[u8], to: &[u8], step: u32, steps: u32) -> Vec<u8> {
    let steps = u16::try_from(steps.max(1)).unwrap_or(1);
    let step = u16::try_from(step).unwrap_or(steps).min(steps);
    from.iter()
        .zip(to)
        .map(|(&x, &y)| {
            let mixed = (u16::from(x) * (steps - step) + u16::from(y) * step + steps / 2) / steps;
            u8::try_from(mixed).unwrap_or(u8::MAX)
        })
        .collect()
}

impl Renderers {
    /// One simulator per size of `opts.model` (noise off: the camera adds its own), the
    /// prewarm values rendered and encoded at the first size.
    ///
    /// # Errors
    /// The rig is invalid.
    pub fn new(opts: &Options) -> Result<Self, focusd_sim::SimError> {
        let mut sizes = Vec::new();
        for (i, size) in opts.model.sizes.iter().enumerate() {
            let rig = SimRig {
                width: size.width,
                height: size.height,
                realtime: false,
                read_noise: 0.0,
                shot_noise: false,
                ..opts.rig.clone()
            };
            let mut r = SizeRenderer {
                size: *size,
                sim: SimCamera::new(&rig)?,
                rgb: HashMap::new(),
                encoded: HashMap::new(),
            };
            if i == 0 {
                for &v in &opts.prewarm {
                    for &e in &opts.model.encodings {
                        r.encoded(v, e, opts.jpeg_quality);
                    }
                }
            }
            sizes.push(r);
        }
        Ok(Self {
            sizes,
            noise: ReadNoise::new(opts.rig.read_noise, opts.rig.seed),
            quality: opts.jpeg_quality,
        })
    }

    /// The focus range of the lens.
    #[must_use]
    pub fn focus_range(&self) -> focusd_core::device::ControlRange {
        self.sizes[0].sim.info().sweep_control
    }

    /// One frame at `size`: `focus` settled, or `k` of `n` steps of the way there from
    /// `from`.
    fn frame(
        &mut self,
        size: Size,
        encoding: Encoding,
        focus: i32,
        moving: Option<(i32, u32, u32)>,
    ) -> Option<Vec<u8>> {
        let quality = self.quality;
        let renderer = self.sizes.iter_mut().find(|r| r.size == size)?;
        let mut data = match moving {
            Some((from, step, steps)) => {
                let (old, new) = (renderer.rgb(from), renderer.rgb(focus));
                encode(&blend(&old, &new, step, steps), size, encoding, quality)
            }
            None => renderer.encoded(focus, encoding, quality).as_ref().clone(),
        };
        // Noise on compressed data would corrupt it; an MJPEG frame is its noise-free
        // rendering.
        if encoding == Encoding::Yuyv {
            self.noise.add(&mut data);
        }
        Some(data)
    }
}

#[derive(Debug)]
struct State {
    controls: Controls,
    probe: StreamParams,
    commit: Option<StreamParams>,
    alt: u8,
    /// Counts every alternate-setting change: a stream belongs to one.
    stream_generation: u64,
    control_queue: VecDeque<Submit>,
    iso_queue: VecDeque<Submit>,
    /// URBs being answered now, with the unlink that came for them meanwhile.
    in_progress: HashMap<u32, Option<u32>>,
    closed: bool,
}

struct Shared {
    writer: Mutex<TcpStream>,
    state: Mutex<State>,
    wake: Condvar,
    events: EventLog,
    model: CameraModel,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn send(&self, bytes: &[u8]) {
        let mut w = self
            .writer
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if w.write_all(bytes).is_err() {
            drop(w);
            self.lock().closed = true;
            self.wake.notify_all();
        }
    }

    /// The next URB of `queue`, marked in progress, waiting for one while `go_on` holds;
    /// `None` once it does not.
    fn take(
        &self,
        queue: impl Fn(&mut State) -> &mut VecDeque<Submit>,
        go_on: impl Fn(&State) -> bool,
    ) -> Option<Submit> {
        let mut st = self.lock();
        loop {
            if !go_on(&st) {
                return None;
            }
            if let Some(urb) = queue(&mut st).pop_front() {
                st.in_progress.insert(urb.seqnum, None);
                return Some(urb);
            }
            st = self
                .wake
                .wait(st)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    /// Sends the reply of an URB taken from a queue, then the unlink that waited for it.
    fn finish(&self, urb: &Submit, reply: &[u8]) {
        self.send(reply);
        let unlink = self.lock().in_progress.remove(&urb.seqnum).flatten();
        if let Some(seqnum) = unlink {
            self.send(&usbip::ret_unlink(seqnum, urb.devid, 0));
        }
    }
}

/// Why a connection ended.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The connection failed or carried something this device does not understand.
    #[error(transparent)]
    Wire(#[from] WireError),
    /// The socket could not be duplicated for the writer.
    #[error("cannot share the USB/IP socket between threads: {0}")]
    Socket(std::io::Error),
}

/// Serves one attachment until the host detaches (`Ok`) or the wire fails. The camera
/// powers up afresh: its controls at their defaults.
///
/// # Errors
/// [`SessionError`] when the connection breaks other than by a detach.
pub fn serve_connection(
    stream: TcpStream,
    opts: &Options,
    renderers: &mut Renderers,
    events: &EventLog,
) -> Result<(), SessionError> {
    let _ = stream.set_nodelay(true);
    let writer = stream.try_clone().map_err(SessionError::Socket)?;
    let shared = Arc::new(Shared {
        writer: Mutex::new(writer),
        state: Mutex::new(State {
            controls: Controls::new(renderers.focus_range()),
            probe: StreamParams::default_for(&opts.model),
            commit: None,
            alt: 0,
            stream_generation: 0,
            control_queue: VecDeque::new(),
            iso_queue: VecDeque::new(),
            in_progress: HashMap::new(),
            closed: false,
        }),
        wake: Condvar::new(),
        events: events.clone(),
        model: opts.model.clone(),
    });
    events.log(json!({"event": "attached"}));
    let result = std::thread::scope(|scope| {
        let control = {
            let shared = Arc::clone(&shared);
            let latency = opts.control_latency;
            scope.spawn(move || control_thread(&shared, latency))
        };
        let streamer = {
            let shared = Arc::clone(&shared);
            let settle = opts.rig.settle_frames;
            scope.spawn(move || stream_thread(&shared, renderers, settle))
        };
        let result = read_loop(&shared, stream);
        shared.lock().closed = true;
        shared.wake.notify_all();
        let _ = control.join();
        let _ = streamer.join();
        result
    });
    events
        .log(json!({"event": "detached", "error": result.as_ref().err().map(ToString::to_string)}));
    match result {
        Ok(()) | Err(SessionError::Wire(WireError::Closed)) => Ok(()),
        Err(SessionError::Wire(WireError::Io(e)))
            if matches!(
                e.kind(),
                std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::UnexpectedEof
            ) =>
        {
            Ok(())
        }
        Err(e) => Err(e),
    }
}

fn read_loop(shared: &Shared, mut stream: TcpStream) -> Result<(), SessionError> {
    loop {
        let command = usbip::read_command(&mut stream)?;
        match command {
            Command::Submit(urb) => {
                let mut st = shared.lock();
                if urb.endpoint == 0 {
                    st.control_queue.push_back(urb);
                } else if urb.direction_in && !urb.iso.is_empty() {
                    st.iso_queue.push_back(urb);
                } else {
                    drop(st);
                    shared.send(&usbip::ret_submit(&urb, STATUS_STALL, &[]));
                    continue;
                }
                drop(st);
                shared.wake.notify_all();
            }
            Command::Unlink {
                seqnum,
                devid,
                victim,
            } => {
                let mut st = shared.lock();
                let queued = |q: &mut VecDeque<Submit>| {
                    q.iter()
                        .position(|u| u.seqnum == victim)
                        .map(|i| q.remove(i))
                };
                let cancelled =
                    queued(&mut st.iso_queue).is_some() || queued(&mut st.control_queue).is_some();
                let status = if cancelled {
                    Some(STATUS_UNLINKED)
                } else if let Some(slot) = st.in_progress.get_mut(&victim) {
                    // Answered after its reply goes out.
                    *slot = Some(seqnum);
                    None
                } else {
                    Some(0)
                };
                drop(st);
                if let Some(status) = status {
                    shared.send(&usbip::ret_unlink(seqnum, devid, status));
                }
            }
        }
    }
}

fn control_thread(shared: &Shared, latency: Duration) {
    loop {
        let Some(urb) = shared.take(|st| &mut st.control_queue, |st| !st.closed) else {
            return;
        };
        let reply = match answer_control(shared, &urb, latency) {
            Ok(data) => {
                let w_length = usize::from(u16::from_le_bytes([urb.setup[6], urb.setup[7]]));
                let n = data.len().min(w_length).min(urb.transfer_length as usize);
                usbip::ret_submit(&urb, 0, &data[..n])
            }
            Err(()) => usbip::ret_submit(&urb, STATUS_STALL, &[]),
        };
        shared.finish(&urb, &reply);
    }
}

/// The reply data of one endpoint-0 request, or a stall.
fn answer_control(shared: &Shared, urb: &Submit, latency: Duration) -> Result<Vec<u8>, ()> {
    let s = urb.setup;
    let (request_type, request) = (s[0], s[1]);
    let w_value = u16::from_le_bytes([s[2], s[3]]);
    let w_index = u16::from_le_bytes([s[4], s[5]]);
    let selector = w_value.to_le_bytes()[1];
    match (request_type >> 5) & 3 {
        0 => standard_request(shared, request_type, request, w_value, w_index),
        1 => {
            if let Some(entity) = entity_of(w_index) {
                if entity == CAMERA_TERMINAL_ID || entity == PROCESSING_UNIT_ID {
                    std::thread::sleep(latency);
                }
                control_request(shared, entity, selector, request, &urb.out_data)
            } else if w_index.to_le_bytes()[0] == STREAMING_INTERFACE {
                streaming_request(shared, selector, request, &urb.out_data)
            } else {
                Err(())
            }
        }
        _ => Err(()),
    }
}

fn standard_request(
    shared: &Shared,
    request_type: u8,
    request: u8,
    w_value: u16,
    w_index: u16,
) -> Result<Vec<u8>, ()> {
    let [index, kind] = w_value.to_le_bytes();
    match request {
        // GET_STATUS
        0x00 => Ok(vec![0, 0]),
        // CLEAR_FEATURE, SET_FEATURE, SET_CONFIGURATION
        0x01 | 0x03 | 0x09 => Ok(Vec::new()),
        0x06 => match kind {
            1 => Ok(descriptors::device(&shared.model)),
            2 => Ok(descriptors::configuration(&shared.model)),
            3 => descriptors::string(&shared.model, index).ok_or(()),
            _ => Err(()),
        },
        0x08 => Ok(vec![1]),
        0x0A => Ok(vec![shared.lock().alt]),
        0x0B if request_type & 0x1f == 1 => {
            if w_index.to_le_bytes()[0] == STREAMING_INTERFACE {
                let alt = u8::try_from(w_value).map_err(|_| ())?;
                if alt > 1 {
                    return Err(());
                }
                let mut st = shared.lock();
                if st.alt != alt {
                    st.alt = alt;
                    st.stream_generation += 1;
                    let params = st.commit.unwrap_or(st.probe);
                    drop(st);
                    shared.wake.notify_all();
                    let size = params.size(&shared.model);
                    shared.events.log(json!({
                        "event": if alt == 1 { "stream_on" } else { "stream_off" },
                        "format": format!("{:?}", params.encoding(&shared.model)),
                        "width": size.width,
                        "height": size.height,
                        "fps": params.fps(),
                    }));
                }
            }
            Ok(Vec::new())
        }
        _ => Err(()),
    }
}

fn control_request(
    shared: &Shared,
    entity: u8,
    selector: u8,
    request: u8,
    data: &[u8],
) -> Result<Vec<u8>, ()> {
    let mut st = shared.lock();
    match st.controls.request(entity, selector, request, data) {
        Ok((reply, change)) => {
            drop(st);
            if let Some(c) = change {
                shared.events.log(
                    json!({"event": "set_cur", "control": c.id, "from": c.from, "value": c.to}),
                );
                if c.id == ControlId::FocusAbsolute {
                    shared.wake.notify_all();
                }
            }
            Ok(reply)
        }
        Err(refused) => {
            drop(st);
            if request == crate::model::request::SET_CUR {
                let id = ControlId::from_address(entity, selector);
                shared.events.log(json!({"event": "refused", "control": id, "data": data, "error": format!("{:?}", refused.0)}));
            }
            Err(())
        }
    }
}

fn streaming_request(
    shared: &Shared,
    selector: u8,
    request: u8,
    data: &[u8],
) -> Result<Vec<u8>, ()> {
    use crate::model::request::{
        GET_CUR, GET_DEF, GET_INFO, GET_LEN, GET_MAX, GET_MIN, GET_RES, SET_CUR,
    };
    if selector != VS_PROBE && selector != VS_COMMIT {
        return Err(());
    }
    let mut st = shared.lock();
    match request {
        SET_CUR => {
            let p = StreamParams::negotiate(&shared.model, data);
            if selector == VS_PROBE {
                st.probe = p;
            } else {
                st.commit = Some(p);
            }
            Ok(Vec::new())
        }
        GET_CUR => Ok(if selector == VS_COMMIT {
            st.commit.unwrap_or(st.probe)
        } else {
            st.probe
        }
        .encode(&shared.model)),
        GET_MIN | GET_MAX | GET_RES => Ok(st.probe.encode(&shared.model)),
        GET_DEF => Ok(StreamParams::default_for(&shared.model).encode(&shared.model)),
        GET_LEN => Ok(u16::try_from(PROBE_BYTES)
            .unwrap_or(0)
            .to_le_bytes()
            .to_vec()),
        GET_INFO => Ok(vec![0x03]),
        _ => Err(()),
    }
}

/// What a stream is sending.
struct StreamRun {
    params: StreamParams,
    generation: u64,
}

fn stream_thread(shared: &Shared, renderers: &mut Renderers, settle_frames: u32) {
    loop {
        let run = {
            let mut st = shared.lock();
            loop {
                if st.closed {
                    return;
                }
                if st.alt == 1 {
                    break StreamRun {
                        params: st.commit.unwrap_or(st.probe),
                        generation: st.stream_generation,
                    };
                }
                st = shared
                    .wake
                    .wait(st)
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
            }
        };
        run_stream(shared, renderers, &run, settle_frames);
    }
}

fn streaming(st: &State, run: &StreamRun) -> bool {
    !st.closed && st.alt == 1 && st.stream_generation == run.generation
}

fn run_stream(shared: &Shared, renderers: &mut Renderers, run: &StreamRun, settle_frames: u32) {
    let size = run.params.size(&shared.model);
    let encoding = run.params.encoding(&shared.model);
    let period_nanos = u64::from(run.params.interval_100ns) * 100;
    let start = monotonic_nanos();
    let (mut slot, mut sequence, mut dropped) = (0u64, 0u64, 0u64);
    let mut fid = false;
    // The lens: where it is heading, where it came from, frames since it was told.
    let (mut target, mut from, mut since_change) = (None::<i32>, 0, u32::MAX);
    loop {
        let exposure_start = start + slot * period_nanos;
        sleep_until(exposure_start);
        let (focus, exposure_nanos, focus_read_nanos) = {
            let st = shared.lock();
            if !streaming(&st, run) {
                break;
            }
            let exposure = st.controls.get(ControlId::ExposureAbsolute).cur;
            (
                st.controls.get(ControlId::FocusAbsolute).cur,
                u64::try_from(exposure).unwrap_or(0) * 100_000,
                // The frame shows the focus read now: its exposure really begins here
                // (after a late wake-up, later than `exposure_start`).
                monotonic_nanos(),
            )
        };
        if target != Some(focus) {
            from = target.unwrap_or(focus);
            target = Some(focus);
            since_change = 0;
        }
        let settling = since_change < settle_frames && from != focus;
        let moving = settling.then(|| (from, since_change + 1, settle_frames + 1));
        since_change = since_change.saturating_add(1);
        let Some(data) = renderers.frame(size, encoding, focus, moving) else {
            break;
        };
        let rendered = monotonic_nanos();
        // Read out when the exposure ends (at most a frame later): only then does the
        // frame's first packet leave the camera.
        sleep_until(exposure_start + exposure_nanos.min(period_nanos));
        let sending = monotonic_nanos();
        if !send_frame(shared, run, FramePayloads::new(data, fid)) {
            break;
        }
        #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
        let (render_ms, sent_ms) = (
            (rendered - exposure_start) as f64 * 1e-6,
            (monotonic_nanos() - sending) as f64 * 1e-6,
        );
        shared.events.log(json!({
            "event": "frame",
            "sequence": sequence,
            "focus": focus,
            "settling": settling,
            "exposure_start_nanos": exposure_start,
            "focus_read_nanos": focus_read_nanos,
            "exposure_nanos": exposure_nanos,
            "render_ms": render_ms,
            "send_start_nanos": sending,
            "sent_ms": sent_ms,
            "dropped_before": dropped,
        }));
        sequence += 1;
        fid = !fid;
        // A frame that took longer than its period costs the slots it overran: a real
        // sensor would have exposed them, and nobody saw them.
        let next = slot + 1;
        let now_slot = (monotonic_nanos() - start) / period_nanos;
        dropped = now_slot.saturating_sub(next);
        slot = next.max(now_slot);
    }
}

/// Sends one frame through the queued isochronous URBs; `false` when the stream stopped.
fn send_frame(shared: &Shared, run: &StreamRun, mut frame: FramePayloads) -> bool {
    while !frame.is_done() {
        let Some(urb) = shared.take(|st| &mut st.iso_queue, |st| streaming(st, run)) else {
            return false;
        };
        let packets: Vec<Vec<u8>> = urb
            .iso
            .iter()
            .map_while(|p| frame.next_payload(p.length as usize))
            .collect();
        shared.finish(&urb, &usbip::ret_submit_iso(&urb, &packets));
    }
    true
}
