//! Publish→receive latency of a full focal stack: iceoryx2 zero-copy with an event wake-up
//! versus a Unix domain socket that copies the same bytes, measured in the same run between
//! two processes.
//!
//! Why it exists: the project moves ≈ 48 MB stacks to several consumer processes; this bench
//! shows what shared memory buys over the obvious copying alternative.
//!
//! The bench re-executes itself (`current_exe`) with [`CHILD_ARG`] to become the receiving
//! process. The iceoryx2 publisher writes only the user header and the first and last payload
//! byte of the loaned sample (transport, not memcpy, is measured); the socket sender writes the
//! whole payload. Sends are paced so every sample is measured with an idle receiver.
//!
//! Run: `cargo bench -p focusd-node --bench transport`.
#![deny(unsafe_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path as StdPath, PathBuf};
use std::process::{Child, ChildStdout, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use focusd_core::clock::monotonic_nanos as now_nanos;
use iceoryx2::prelude::*;

/// First argument that turns this binary into the receiving process.
const CHILD_ARG: &str = "__focusd-transport-child";
/// Line the receiver prints once its ports exist.
const READY_LINE: &str = "ready";
/// One 640×480 RGB24 slice.
const SLICE_BYTES: usize = 640 * 480 * 3;
/// Pause between sends, so the receiver is idle when each sample arrives.
const PACE: Duration = Duration::from_millis(20);
/// Samples sent first and discarded (first touch of the chunks, connection set-up).
const WARMUP: u64 = 5;
/// The receiver gives up after this long without a sample.
const RECEIVE_IDLE_LIMIT: Duration = Duration::from_secs(5);

/// The iceoryx2 user header: when the sender started publishing this sample.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[type_name("focusd::bench::TransportStamp")]
#[repr(C)]
struct TransportStamp {
    sequence: u64,
    send_nanos: u64,
}

/// The socket's per-message header, little-endian `sequence` then `send_nanos`.
const SOCKET_HEADER_BYTES: usize = 16;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Transport {
    Iceoryx2,
    Socket,
}

impl Transport {
    fn arg(self) -> &'static str {
        match self {
            Self::Iceoryx2 => "iceoryx2",
            Self::Socket => "socket",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Self::Iceoryx2 => "iceoryx2 zero-copy + event",
            Self::Socket => "unix socket (copy)",
        }
    }
}

/// One payload size to measure.
#[derive(Debug, Clone, Copy)]
struct Case {
    slices: usize,
    iceoryx2_samples: u64,
    socket_samples: u64,
}

impl Case {
    fn payload_bytes(self) -> usize {
        self.slices * SLICE_BYTES
    }
}

const CASES: [Case; 2] = [
    Case {
        slices: 52,
        iceoryx2_samples: 200,
        socket_samples: 100,
    },
    Case {
        slices: 10,
        iceoryx2_samples: 300,
        socket_samples: 200,
    },
];

/// Latency statistics of one transport and payload.
#[derive(Debug, Clone, Copy)]
struct Summary {
    samples: usize,
    missing: u64,
    corrupt: u64,
    median_micros: f64,
    p99_micros: f64,
    max_micros: f64,
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let result = if args.get(1).map(String::as_str) == Some(CHILD_ARG) {
        child_main(&args[2..])
    } else {
        parent_main()
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("transport bench: {e:#}");
            ExitCode::from(1)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Parent: the sending process, orchestration and the table.

fn parent_main() -> Result<()> {
    let pid = std::process::id();
    let work_dir = PathBuf::from(format!("/tmp/focusd-bench-transport-{pid}"));
    create_private_dir(&work_dir)?;
    let outcome = run_all(&work_dir, pid);
    // Nodes have been dropped by now; remove what is left of the private root and sockets.
    let _ = std::fs::remove_dir_all(&work_dir);
    outcome
}

fn run_all(work_dir: &StdPath, pid: u32) -> Result<()> {
    let load_before = load_average();
    println!("# focusd transport bench: publish→receive latency, sender and receiver in separate processes");
    println!(
        "# cores online: {}; /proc/loadavg at start: {load_before}",
        cores()
    );
    println!(
        "# iceoryx2 0.10.0 ipc::Service, [u8] payload, AllocationStrategy::Static, event notify after each send;"
    );
    println!("#   the publisher writes only the user header and the first and last payload byte: this measures transport, not memcpy");
    println!("# unix socket: SOCK_STREAM, sender writes a {SOCKET_HEADER_BYTES}-byte header plus every payload byte, receiver reads into a preallocated buffer");
    println!("# latency = receive time (after reading the first and last byte / the last byte) − send timestamp taken before loan / write; CLOCK_MONOTONIC");
    println!(
        "# one send every {} ms after the previous one; {WARMUP} warm-up samples per run discarded",
        PACE.as_millis()
    );
    println!();

    let iox_root = work_dir.join("iceoryx2");
    create_private_dir(&iox_root)?;
    let mut rows = Vec::new();
    for case in CASES {
        let iox = bench_iceoryx2(case, &iox_root, pid)
            .with_context(|| format!("iceoryx2 run with {} slices", case.slices))?;
        let sock = bench_socket(case, work_dir)
            .with_context(|| format!("socket run with {} slices", case.slices))?;
        rows.push((case, iox, sock));
    }

    println!(
        "{:<28} {:>22} {:>8} {:>12} {:>12} {:>12}",
        "transport", "payload", "samples", "median µs", "p99 µs", "max µs"
    );
    for (case, iox, sock) in &rows {
        for (t, s) in [(Transport::Iceoryx2, iox), (Transport::Socket, sock)] {
            println!(
                "{:<28} {:>22} {:>8} {:>12.1} {:>12.1} {:>12.1}",
                t.label(),
                payload_label(*case),
                s.samples,
                s.median_micros,
                s.p99_micros,
                s.max_micros
            );
            if s.missing > 0 || s.corrupt > 0 {
                println!(
                    "  !! {} samples missing, {} with wrong first/last byte",
                    s.missing, s.corrupt
                );
            }
        }
    }
    println!();
    for (case, iox, sock) in &rows {
        let speedup = sock.median_micros / iox.median_micros;
        println!(
            "speedup {}: socket median / iceoryx2 median = {speedup:.0}×",
            payload_label(*case)
        );
    }
    println!();
    println!("targets (reported, not asserted):");
    if let Some((case, iox, sock)) = rows.iter().find(|(c, _, _)| c.slices == 52) {
        let speedup = sock.median_micros / iox.median_micros;
        println!(
            "  {} ≥ 500× faster than the socket at {}: {speedup:.0}×",
            pass(speedup >= 500.0),
            payload_label(*case)
        );
    }
    for (case, iox, _) in &rows {
        println!(
            "  {} iceoryx2 p99 < 1 ms at {}: {:.1} µs",
            pass(iox.p99_micros < 1000.0),
            payload_label(*case),
            iox.p99_micros
        );
    }
    println!();
    println!("# /proc/loadavg at end: {}", load_average());
    Ok(())
}

fn pass(ok: bool) -> &'static str {
    if ok {
        "PASS"
    } else {
        "MISS"
    }
}

fn payload_label(case: Case) -> String {
    #[expect(
        clippy::cast_precision_loss,
        reason = "a byte count shown in MB with one decimal"
    )]
    let mb = case.payload_bytes() as f64 / 1e6;
    format!("{}×640×480 RGB {mb:.1} MB", case.slices)
}

fn bench_iceoryx2(case: Case, root: &StdPath, pid: u32) -> Result<Summary> {
    let len = case.payload_bytes();
    let total = WARMUP + case.iceoryx2_samples;
    let config = iceoryx_config(root)?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("transport-bench-publisher").map_err(|e| anyhow::anyhow!("{e:?}"))?)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("cannot create the publisher node: {e:?}"))?;
    let data_name = format!("bench-{pid}/transport/{}", case.slices);
    let ready_name = format!("{data_name}/ready");
    let service = node
        .service_builder(&service_name(&data_name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<TransportStamp>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .create()
        .map_err(|e| anyhow::anyhow!("cannot create service {data_name}: {e:?}"))?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(len)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(1)
        .create()
        .map_err(|e| anyhow::anyhow!("cannot create the publisher on {data_name}: {e:?}"))?;
    let notifier = node
        .service_builder(&service_name(&ready_name)?)
        .event()
        .create()
        .map_err(|e| anyhow::anyhow!("cannot create event service {ready_name}: {e:?}"))?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("cannot create the notifier on {ready_name}: {e:?}"))?;

    let root_text = root
        .to_str()
        .context("the bench's root directory is not UTF-8")?;
    let (mut child, mut out) = spawn_child(&[
        Transport::Iceoryx2.arg(),
        &len.to_string(),
        &total.to_string(),
        root_text,
        &data_name,
        &ready_name,
    ])?;
    wait_ready(&mut out)?;

    for sequence in 0..total {
        std::thread::sleep(PACE);
        let send_nanos = now_nanos();
        let mut sample = publisher
            .loan_slice_uninit(len)
            .map_err(|e| anyhow::anyhow!("cannot loan a {len}-byte sample: {e:?}"))?;
        *sample.user_header_mut() = TransportStamp {
            sequence,
            send_nanos,
        };
        let (first, last) = marker_bytes(sequence);
        let payload = sample.payload_mut();
        payload[0].write(first);
        payload[len - 1].write(last);
        #[expect(
            unsafe_code,
            reason = "assume_init of a shared-memory payload, see SAFETY"
        )]
        // SAFETY: the payload lives in a chunk of a shared-memory file that iceoryx2 mmaps; every
        // byte of such a mapping holds a defined value (zero from the file's creation, or what an
        // earlier sample wrote), so no byte is uninitialised memory in the sense of the abstract
        // machine. Not writing them is the point: the bench measures transport, not memcpy, and
        // the receiver only reads the two bytes written above.
        let sample = unsafe { sample.assume_init() };
        sample
            .send()
            .map_err(|e| anyhow::anyhow!("cannot send sample {sequence}: {e:?}"))?;
        notifier
            .notify()
            .map_err(|e| anyhow::anyhow!("cannot notify {ready_name}: {e:?}"))?;
    }
    let summary = collect(&mut child, out, case.iceoryx2_samples)?;
    drop(publisher);
    drop(notifier);
    drop(service);
    drop(node);
    Ok(summary)
}

fn bench_socket(case: Case, work_dir: &StdPath) -> Result<Summary> {
    let len = case.payload_bytes();
    let total = WARMUP + case.socket_samples;
    let path = work_dir.join(format!("socket-{}.sock", case.slices));
    let listener =
        UnixListener::bind(&path).with_context(|| format!("cannot bind {}", path.display()))?;
    let path_text = path.to_str().context("the socket path is not UTF-8")?;
    let (mut child, mut out) = spawn_child(&[
        Transport::Socket.arg(),
        &len.to_string(),
        &total.to_string(),
        path_text,
    ])?;
    let (mut stream, _) = listener
        .accept()
        .context("the receiver never connected to the socket")?;
    wait_ready(&mut out)?;
    // Touched once here so that page faults of the sender's buffer are not measured.
    let mut payload = vec![0x5a_u8; len];
    for sequence in 0..total {
        std::thread::sleep(PACE);
        let send_nanos = now_nanos();
        let (first, last) = marker_bytes(sequence);
        payload[0] = first;
        payload[len - 1] = last;
        let mut header = [0_u8; SOCKET_HEADER_BYTES];
        header[..8].copy_from_slice(&sequence.to_le_bytes());
        header[8..].copy_from_slice(&send_nanos.to_le_bytes());
        stream
            .write_all(&header)
            .and_then(|()| stream.write_all(&payload))
            .with_context(|| format!("cannot write message {sequence} to the socket"))?;
    }
    let summary = collect(&mut child, out, case.socket_samples)?;
    drop(stream);
    let _ = std::fs::remove_file(&path);
    Ok(summary)
}

fn spawn_child(args: &[&str]) -> Result<(Child, BufReader<ChildStdout>)> {
    let exe = std::env::current_exe().context("cannot find this bench's executable")?;
    let mut child = Command::new(&exe)
        .arg(CHILD_ARG)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("cannot start the receiver {}", exe.display()))?;
    let out = child
        .stdout
        .take()
        .context("the receiver's stdout was not piped")?;
    Ok((child, BufReader::new(out)))
}

fn wait_ready(out: &mut BufReader<ChildStdout>) -> Result<()> {
    let mut line = String::new();
    out.read_line(&mut line)
        .context("cannot read the receiver's ready line")?;
    ensure!(
        line.trim() == READY_LINE,
        "the receiver did not become ready (said {line:?}); see its error above"
    );
    Ok(())
}

/// Reads the receiver's samples (`sequence latency_nanos ok`), drops the warm-up ones and
/// summarises.
fn collect(child: &mut Child, out: BufReader<ChildStdout>, expected: u64) -> Result<Summary> {
    let mut latencies = Vec::new();
    let mut corrupt = 0;
    for line in out.lines() {
        let line = line.context("cannot read the receiver's samples")?;
        let mut fields = line.split_ascii_whitespace();
        let (Some(seq), Some(nanos), Some(ok)) = (fields.next(), fields.next(), fields.next())
        else {
            bail!("the receiver printed a malformed sample line {line:?}");
        };
        let seq: u64 = seq.parse().context("sample sequence")?;
        let nanos: u64 = nanos.parse().context("sample latency")?;
        if seq < WARMUP {
            continue;
        }
        if ok != "1" {
            corrupt += 1;
        }
        latencies.push(nanos);
    }
    let status = child.wait().context("cannot wait for the receiver")?;
    ensure!(status.success(), "the receiver failed: {status}");
    ensure!(
        !latencies.is_empty(),
        "the receiver reported no samples after the warm-up"
    );
    let received = u64::try_from(latencies.len()).unwrap_or(u64::MAX);
    latencies.sort_unstable();
    Ok(Summary {
        samples: latencies.len(),
        missing: expected.saturating_sub(received),
        corrupt,
        median_micros: micros(nearest_rank(&latencies, 0.50)),
        p99_micros: micros(nearest_rank(&latencies, 0.99)),
        max_micros: micros(latencies[latencies.len() - 1]),
    })
}

/// The nearest-rank percentile `q` of sorted, non-empty `values`.
fn nearest_rank(values: &[u64], q: f64) -> u64 {
    #[expect(
        clippy::cast_precision_loss,
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "a rank among a few hundred samples"
    )]
    let rank = (q * values.len() as f64).ceil() as usize;
    values[rank.clamp(1, values.len()) - 1]
}

fn micros(nanos: u64) -> f64 {
    #[expect(clippy::cast_precision_loss, reason = "latencies far below 2^52 ns")]
    let n = nanos as f64;
    n / 1e3
}

/// The bytes written at the payload's first and last position for `sequence`.
fn marker_bytes(sequence: u64) -> (u8, u8) {
    let first = sequence.to_le_bytes()[0];
    (first, !first)
}

// ---------------------------------------------------------------------------------------------
// Child: the receiving process.

fn child_main(args: &[String]) -> Result<()> {
    let Some(kind) = args.first() else {
        bail!("the receiver needs a transport argument");
    };
    let len: usize = args
        .get(1)
        .context("payload length argument")?
        .parse()
        .context("payload length")?;
    let total: u64 = args
        .get(2)
        .context("sample count argument")?
        .parse()
        .context("sample count")?;
    let samples = match kind.as_str() {
        "iceoryx2" => {
            let [root, data, ready] = &args[3..] else {
                bail!("the iceoryx2 receiver needs root, service and event names");
            };
            receive_iceoryx2(len, total, StdPath::new(root), data, ready)?
        }
        "socket" => {
            let [path] = &args[3..] else {
                bail!("the socket receiver needs the socket path");
            };
            receive_socket(len, total, StdPath::new(path))?
        }
        other => bail!("unknown transport {other:?}"),
    };
    let mut text = String::with_capacity(samples.len() * 24);
    for (seq, nanos, ok) in samples {
        use std::fmt::Write as _;
        let _ = writeln!(text, "{seq} {nanos} {}", u8::from(ok));
    }
    let mut stdout = std::io::stdout().lock();
    stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
        .context("cannot report the samples")?;
    Ok(())
}

fn say_ready() -> Result<()> {
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "{READY_LINE}")
        .and_then(|()| stdout.flush())
        .context("cannot tell the sender that the receiver is ready")
}

type Sample = (u64, u64, bool);

fn receive_iceoryx2(
    len: usize,
    total: u64,
    root: &StdPath,
    data_name: &str,
    ready_name: &str,
) -> Result<Vec<Sample>> {
    let config = iceoryx_config(root)?;
    let node = NodeBuilder::new()
        .name(&NodeName::new("transport-bench-subscriber").map_err(|e| anyhow::anyhow!("{e:?}"))?)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("cannot create the subscriber node: {e:?}"))?;
    let subscriber = node
        .service_builder(&service_name(data_name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<TransportStamp>()
        .open()
        .map_err(|e| anyhow::anyhow!("cannot open service {data_name}: {e:?}"))?
        .subscriber_builder()
        .buffer_size(2)
        .create()
        .map_err(|e| anyhow::anyhow!("cannot subscribe to {data_name}: {e:?}"))?;
    let listener = node
        .service_builder(&service_name(ready_name)?)
        .event()
        .open()
        .map_err(|e| anyhow::anyhow!("cannot open event service {ready_name}: {e:?}"))?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("cannot listen on {ready_name}: {e:?}"))?;
    say_ready()?;

    let capacity = usize::try_from(total).unwrap_or(0);
    let mut samples = Vec::with_capacity(capacity);
    let mut last_sample = Instant::now();
    while (samples.len() as u64) < total {
        listener
            .timed_wait(|_| {}, Duration::from_millis(500))
            .map_err(|e| anyhow::anyhow!("waiting on {ready_name} failed: {e:?}"))?;
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| anyhow::anyhow!("cannot receive on {data_name}: {e:?}"))?
        {
            let payload = sample.payload();
            let first = std::hint::black_box(payload[0]);
            let last = std::hint::black_box(payload[payload.len() - 1]);
            let received_nanos = now_nanos();
            let stamp = *sample.user_header();
            let ok = payload.len() == len && (first, last) == marker_bytes(stamp.sequence);
            samples.push((
                stamp.sequence,
                received_nanos.saturating_sub(stamp.send_nanos),
                ok,
            ));
            last_sample = Instant::now();
        }
        if last_sample.elapsed() > RECEIVE_IDLE_LIMIT {
            break;
        }
    }
    Ok(samples)
}

fn receive_socket(len: usize, total: u64, path: &StdPath) -> Result<Vec<Sample>> {
    let mut stream = UnixStream::connect(path)
        .with_context(|| format!("cannot connect to {}", path.display()))?;
    // Touched once here so that page faults of the receive buffer are not measured.
    let mut buffer = vec![0_u8; len];
    say_ready()?;
    let capacity = usize::try_from(total).unwrap_or(0);
    let mut samples = Vec::with_capacity(capacity);
    let mut header = [0_u8; SOCKET_HEADER_BYTES];
    for _ in 0..total {
        stream
            .read_exact(&mut header)
            .and_then(|()| stream.read_exact(&mut buffer))
            .context("cannot read a message from the socket")?;
        let received_nanos = now_nanos();
        let mut word = [0_u8; 8];
        word.copy_from_slice(&header[..8]);
        let sequence = u64::from_le_bytes(word);
        word.copy_from_slice(&header[8..]);
        let send_nanos = u64::from_le_bytes(word);
        let ok = (buffer[0], buffer[len - 1]) == marker_bytes(sequence);
        samples.push((sequence, received_nanos.saturating_sub(send_nanos), ok));
    }
    Ok(samples)
}

// ---------------------------------------------------------------------------------------------
// Shared helpers.

/// An iceoryx2 configuration whose root directory is `root` (private to this bench run).
fn iceoryx_config(root: &StdPath) -> Result<iceoryx2::config::Config> {
    let mut text = root
        .to_str()
        .context("the bench's root directory is not UTF-8")?
        .to_owned();
    if !text.ends_with('/') {
        text.push('/');
    }
    let path = Path::new(text.as_bytes())
        .map_err(|e| anyhow::anyhow!("{text:?} is not a valid iceoryx2 root: {e:?}"))?;
    let mut config = iceoryx2::config::Config::default();
    config.global.set_root_path(&path);
    Ok(config)
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow::anyhow!("invalid service name {name:?}: {e:?}"))
}

fn create_private_dir(dir: &StdPath) -> Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
        .with_context(|| format!("cannot create {}", dir.display()))
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map_or_else(|e| format!("unreadable ({e})"), |s| s.trim().to_owned())
}

fn cores() -> String {
    std::thread::available_parallelism().map_or_else(|_| "unknown".to_owned(), |n| n.to_string())
}
