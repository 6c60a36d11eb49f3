//! Shard writing against `dd` of the same bytes, in the same run:
//! `cargo bench -p focus-dataset --bench write`.
//!
//! Each round writes one shard of `SAMPLES` samples at the consumer's default sizes (16 slices
//! of 224×224 RGB, depth, mask and support at 24×24, the JSON) through `ShardWriter`, with
//! everything a shard gets (tar, fsync, SHA-256, rename, directory fsync), then copies that
//! shard with `dd bs=1M conv=fdatasync`: the same bytes, written sequentially and synced.
//! A third row is SHA-256 alone over the same bytes on one core: the floor of any writer that
//! checksums what it writes, and on a disk faster than that hash, the limit.
//! The directory is `FOCUSD_BENCH_DIR` or Cargo's target tmp dir (a disk, not tmpfs).
#![expect(clippy::unwrap_used, reason = "a benchmark fails loudly")]

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use focus_dataset::shards::{hex, ShardWriter};
use ndarray_npy::WriteNpyExt;

/// Samples per shard (`FOCUSD_BENCH_SAMPLES` overrides; 210 is the default shard limit of
/// 512 MiB at these sizes).
const SAMPLES: usize = 40;
const ROUNDS: usize = 6;

fn npy<A: ndarray_npy::WritableElement, D: ndarray::Dimension>(
    a: &ndarray::Array<A, D>,
) -> Vec<u8> {
    let mut v = Vec::new();
    a.write_npy(&mut v).unwrap();
    v
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Seconds `dd bs=1M conv=fdatasync` takes to copy `src` into `dir` (the copy removed).
fn copy_with_dd(src: &std::path::Path, dir: &std::path::Path) -> f64 {
    let copy = dir.join("dd.bin");
    let t = Instant::now();
    let status = Command::new("dd")
        .arg(format!("if={}", src.display()))
        .arg(format!("of={}", copy.display()))
        .args(["bs=1M", "conv=fdatasync", "status=none"])
        .status()
        .unwrap();
    let secs = t.elapsed().as_secs_f64();
    assert!(status.success(), "dd failed: {status}");
    std::fs::remove_file(&copy).unwrap();
    secs
}

fn main() {
    let samples_per_shard = std::env::var("FOCUSD_BENCH_SAMPLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(SAMPLES);
    let dir = std::env::var_os("FOCUSD_BENCH_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_TARGET_TMPDIR")), PathBuf::from)
        .join(format!("dataset-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Pseudo-random slices: nothing in the path compresses, but the bytes are not all equal.
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let stack = ndarray::Array4::from_shape_fn((16, 224, 224, 3), |_| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 56) as u8
    });
    let depth = ndarray::Array2::<f32>::from_elem((24, 24), 1.5);
    let mask = ndarray::Array2::<u8>::from_elem((24, 24), 1);
    let support = ndarray::Array2::<u16>::from_elem((24, 24), 87);
    let json = vec![b' '; 900];
    let members: Vec<(&str, Vec<u8>)> = vec![
        ("stack.npy", npy(&stack)),
        ("depth.npy", npy(&depth)),
        ("mask.npy", npy(&mask)),
        ("support.npy", npy(&support)),
        ("json", json),
    ];
    let (mut ours, mut dd, mut hash) = (Vec::new(), Vec::new(), Vec::new());
    let mut bytes = 0;
    // The order alternates (odd rounds copy the previous round's shard first), so neither
    // side always meets the other's writeback.
    let mut previous: Option<PathBuf> = None;
    for round in 0..ROUNDS {
        let dd_first = previous.as_ref().filter(|_| round % 2 == 1);
        if let Some(src) = dd_first {
            dd.push(copy_with_dd(src, &dir));
        }
        // The consumer hands over freshly encoded members; they are made before the clock
        // starts.
        let samples: Vec<_> = (0..samples_per_shard).map(|_| members.clone()).collect();
        let t = Instant::now();
        let mut w = ShardWriter::create(&dir, round as u64).unwrap();
        for (i, m) in samples.into_iter().enumerate() {
            w.append(&format!("bench-000-{i:08}"), "bench-000", m)
                .unwrap();
        }
        let entry = w.finish(&dir).unwrap();
        ours.push(t.elapsed().as_secs_f64());
        bytes = entry.bytes;
        let shard = dir.join(&entry.name);
        let data = std::fs::read(&shard).unwrap();
        let t = Instant::now();
        let digest = sha2::Digest::finalize(<sha2::Sha256 as sha2::Digest>::new_with_prefix(&data));
        hash.push(t.elapsed().as_secs_f64());
        assert_eq!(hex(&digest), entry.sha256);
        if dd_first.is_none() {
            dd.push(copy_with_dd(&shard, &dir));
        }
        if let Some(old) = previous.replace(shard) {
            std::fs::remove_file(old).unwrap();
        }
    }
    if let Some(old) = previous {
        std::fs::remove_file(old).unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
    #[expect(clippy::cast_precision_loss, reason = "sizes")]
    let mb = bytes as f64 / 1e6;
    let (o, d, h) = (median(ours), median(dd), median(hash));
    println!(
        "shard of {samples_per_shard} samples, {mb:.1} MB, median of {ROUNDS} rounds, in {}",
        dir.display()
    );
    println!("| writer | seconds | MB/s |");
    println!("|---|---|---|");
    println!("| focus-dataset ShardWriter (tar + fsync + SHA-256 + rename + dir fsync) | {o:.3} | {:.0} |", mb / o);
    println!(
        "| dd bs=1M conv=fdatasync (same bytes) | {d:.3} | {:.0} |",
        mb / d
    );
    println!("| SHA-256 of the same bytes in memory, one core (the floor of any writer that checksums) | {h:.3} | {:.0} |", mb / h);
    println!("throughput ratio focus-dataset / dd: {:.2}x", d / o);
}
