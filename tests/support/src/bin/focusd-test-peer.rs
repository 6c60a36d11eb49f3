//! A peer for end-to-end tests: another process on a prefix that behaves as no focusd process
//! does — subscribers that hold every stack they may, a publisher of crafted (odd, malformed or
//! corrupted) stacks, a statistics service of the wrong type.
//!
//! ```text
//! focusd-test-peer hold  PREFIX SUBSCRIBERS SECONDS
//! focusd-test-peer stacks PREFIX CASE COUNT
//!     CASE: tiny | narrow | bad-crc | malformed | seq-jump | bad-lens | outside-lens
//! focusd-test-peer wrong-stats PREFIX NAME SECONDS
//! focusd-test-peer odd-stats PREFIX SECONDS      (a statistics key with a terminal escape)
//! ```
//! The iceoryx2 root is `FOCUSD_IPC_ROOT`, as for every focusd process. It prints `ready` once
//! its ports exist, and what it did as `key=value` lines.
#![forbid(unsafe_code)]

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use focusd_core::config::Config;
use focusd_core::optics::LensModel;
use focusd_node::ipc::{create_node, service_name, IpcNode};
use focusd_node::{Next, StackSubscriber};
use focusd_shm_schema::{
    LensMeta, ServiceNames, StackHeader, StackLayout, StackMut, FLAG_CHECKSUM, FLAG_LENS,
    FOURCC_RGB24,
};

fn usage() -> ! {
    eprintln!("usage: focusd-test-peer hold PREFIX SUBSCRIBERS SECONDS | stacks PREFIX CASE COUNT | wrong-stats PREFIX NAME SECONDS | odd-stats PREFIX SECONDS");
    std::process::exit(2)
}

fn node(prefix: &str) -> (IpcNode, ServiceNames, Config) {
    let mut cfg = Config::default();
    prefix.clone_into(&mut cfg.publish.prefix);
    let names = ServiceNames::new(prefix).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(2)
    });
    let (node, _) =
        create_node(&format!("test-peer-{}", std::process::id()), &cfg).unwrap_or_else(|e| {
            eprintln!("{e}");
            std::process::exit(4)
        });
    (node, names, cfg)
}

/// Subscribers that each keep the last two stacks they received (every chunk they may borrow).
fn hold(prefix: &str, subscribers: usize, seconds: f64) {
    let (node, names, _) = node(prefix);
    let mut subs: Vec<(StackSubscriber, VecDeque<focusd_node::ReceivedStack>)> = (0..subscribers)
        .map(|_| (StackSubscriber::new(&names, 2), VecDeque::new()))
        .collect();
    // Ready once every subscriber is connected (or after 10 s, when the service never came).
    let connecting = Instant::now() + Duration::from_secs(10);
    while Instant::now() < connecting && subs.iter().any(|(s, _)| s.counters().connects == 0) {
        for (sub, held) in &mut subs {
            if sub.counters().connects == 0 {
                if let Ok(Next::Stack(s)) = sub.next(&node, Duration::from_millis(5)) {
                    held.push_back(s);
                }
            }
        }
    }
    let mut received = subs.iter().map(|(_, h)| h.len() as u64).sum::<u64>();
    println!("ready");
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < deadline {
        for (sub, held) in &mut subs {
            if let Ok(Next::Stack(s)) = sub.next(&node, Duration::from_millis(5)) {
                received += 1;
                held.push_back(s);
                if held.len() > 2 {
                    held.pop_front();
                }
            }
        }
    }
    println!("received={received}");
}

/// A stack publisher of crafted messages on `{prefix}/stack`.
fn stacks(prefix: &str, case: &str, count: u64) {
    let (node, names, _) = node(prefix);
    let (w, h) = match case {
        "tiny" => (1, 1),
        "narrow" => (24, 16),
        _ => (32, 24),
    };
    let layout = StackLayout {
        slice_count: 3,
        width: w,
        height: h,
        row_stride_bytes: w * 3,
        pixel_format: FOURCC_RGB24,
        depth_size: None,
        ground_truth: false,
    };
    let len = usize::try_from(layout.payload_len().unwrap_or(0)).unwrap_or(0);
    let stack = names.stack();
    let publisher = node
        .service_builder(&service_name(&stack).unwrap_or_else(|e| panic!("{e}")))
        .publish_subscribe::<[u8]>()
        .user_header::<StackHeader>()
        .max_publishers(1)
        .open_or_create()
        .unwrap_or_else(|e| panic!("cannot create {stack}: {e:?}"))
        .publisher_builder()
        .initial_max_slice_len(len)
        .create()
        .unwrap_or_else(|e| panic!("cannot publish on {stack}: {e:?}"));
    let ready = names.stack_ready();
    let notifier = node
        .service_builder(&service_name(&ready).unwrap_or_else(|e| panic!("{e}")))
        .event()
        .open_or_create()
        .unwrap_or_else(|e| panic!("{e:?}"))
        .notifier_builder()
        .create()
        .unwrap_or_else(|e| panic!("{e:?}"));
    println!("ready");
    // Give subscribers time to connect before the first message.
    std::thread::sleep(Duration::from_millis(1500));
    let mut sent = 0;
    for i in 0..count {
        let Ok(sample) = publisher.loan_slice_uninit(len) else {
            continue;
        };
        let mut sample = sample.write_from_fn(|k| u8::try_from(k % 251).unwrap_or(0));
        let mut header = StackHeader::default();
        layout
            .write_into(&mut header)
            .unwrap_or_else(|e| panic!("{e}"));
        let mut lens = LensModel::dslr();
        if case == "bad-lens" {
            lens.lens.focal_length_mm = f64::NAN;
        }
        header.lens = LensMeta::new(lens, 0.0);
        header.flags |= FLAG_LENS;
        header.sequence = match case {
            "seq-jump" if i > 0 => (1 << 62) + i,
            _ => i,
        };
        for (k, m) in header.slice_meta[..3].iter_mut().enumerate() {
            m.focus_requested = 50 * i32::try_from(k).unwrap_or(0);
            if case == "outside-lens" {
                m.focus_requested += lens.focus.control_min.max(lens.focus.control_max) + 1000;
            }
            m.focus_readback = m.focus_requested;
        }
        {
            let mut view =
                StackMut::new(&mut header, sample.payload_mut()).unwrap_or_else(|e| panic!("{e}"));
            if case == "bad-crc" {
                let crc = crc32fast::hash(view.payload());
                let h = view.header_mut();
                h.flags |= FLAG_CHECKSUM;
                h.payload_crc32 = crc ^ 1;
            }
        }
        if case == "malformed" {
            header.slices.length += 1;
        }
        *sample.user_header_mut() = header;
        if sample.send().is_ok() {
            sent += 1;
        }
        let _ = notifier.notify();
        std::thread::sleep(Duration::from_millis(100));
    }
    println!("sent={sent}");
    // Stay until the subscribers have read everything.
    std::thread::sleep(Duration::from_millis(1500));
}

/// `{prefix}/stats/{name}` with a payload that is not a `StatsMessage`.
fn wrong_stats(prefix: &str, name: &str, seconds: f64) {
    let (node, names, _) = node(prefix);
    let svc = names.stats(name).unwrap_or_else(|e| panic!("{e}"));
    let publisher = node
        .service_builder(&service_name(&svc).unwrap_or_else(|e| panic!("{e}")))
        .publish_subscribe::<u64>()
        .history_size(1)
        .open_or_create()
        .unwrap_or_else(|e| panic!("cannot create {svc}: {e:?}"))
        .publisher_builder()
        .create()
        .unwrap_or_else(|e| panic!("{e:?}"));
    let _ = publisher.send_copy(7);
    println!("ready");
    std::thread::sleep(Duration::from_secs_f64(seconds));
}

/// `{prefix}/stats/odd`, a valid statistics service whose key carries a terminal escape.
fn odd_stats(prefix: &str, seconds: f64) {
    let (node, names, _) = node(prefix);
    let stats =
        focusd_node::StatsPublisher::new(&node, &names, "odd").unwrap_or_else(|e| panic!("{e}"));
    println!("ready");
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < deadline {
        let _ = stats.publish(&[("\u{1b}[2Jcleared", 1.0)]);
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize| args.get(i).map_or_else(|| usage(), String::as_str);
    let number = |i: usize| arg(i).parse::<f64>().unwrap_or_else(|_| usage());
    let count = |i: usize| arg(i).parse::<u64>().unwrap_or_else(|_| usage());
    match arg(0) {
        "hold" => hold(
            arg(1),
            usize::try_from(count(2)).unwrap_or_else(|_| usage()),
            number(3),
        ),
        "stacks" => stacks(arg(1), arg(2), count(3)),
        "wrong-stats" => wrong_stats(arg(1), arg(2), number(3)),
        "odd-stats" => odd_stats(arg(1), number(2)),
        _ => usage(),
    }
}
