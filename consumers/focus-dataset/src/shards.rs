//! `WebDataset` shards and their manifest, written so that a crash at any moment leaves every
//! listed shard complete: a shard is written as `focusd-NNNNNN.tar.partial`, fsynced, renamed
//! and its directory fsynced, and only then listed in `manifest.json`, which is itself
//! replaced atomically (temporary file, fsync, rename, directory fsync).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// Version of the manifest and of the members' layout.
pub const SCHEMA_VERSION: u32 = 1;

/// One listed shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// File name in the dataset directory.
    pub name: String,
    /// Samples in it.
    pub samples: u64,
    /// Bytes.
    pub bytes: u64,
    /// SHA-256 of the whole file, hex.
    pub sha256: String,
    /// The captures its samples belong to.
    pub captures: Vec<String>,
}

/// Samples a capture lost before they reached the writer: `missing` samples after source
/// sequence `after_sequence`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Gap {
    /// The capture.
    pub capture: String,
    /// Source sequence of the last sample before the gap.
    pub after_sequence: u64,
    /// Samples missing.
    pub missing: u64,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Members of every sample, by suffix: what each holds.
    pub members: BTreeMap<String, String>,
    /// Calibration and optics of the first sample (webcam intrinsics, lens, sizes, crop).
    pub calibration: serde_json::Value,
    /// The shards, in order.
    pub shards: Vec<ShardEntry>,
    /// Train/test split by capture.
    pub split: Split,
    /// Samples lost between the registration consumer and the writer.
    pub gaps: Vec<Gap>,
    /// Samples written without their source stack although `[dataset] raw-stacks` asked for
    /// it (the stack was gone before its sample came).
    #[serde(default)]
    pub raw_stacks_missing: u64,
}

/// Which captures are for training and which for testing.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Split {
    /// The fraction of captures asked for in `test`.
    pub test_fraction: f64,
    /// The seed of the split.
    pub seed: u64,
    /// Training captures.
    pub train: Vec<String>,
    /// Test captures.
    pub test: Vec<String>,
}

/// Whether `capture` goes to the test set: a hash of the seed and the name against the
/// fraction (the same capture lands on the same side in every run, whatever else was
/// recorded).
#[must_use]
pub fn is_test_capture(capture: &str, seed: u64, fraction: f64) -> bool {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(capture.as_bytes());
    let d = h.finalize();
    let v = u64::from_le_bytes([d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7]]);
    #[expect(clippy::cast_precision_loss, reason = "a uniform draw")]
    let u = v as f64 / u64::MAX as f64;
    u < fraction
}

impl Manifest {
    /// An empty manifest.
    #[must_use]
    pub fn new(test_fraction: f64, seed: u64) -> Self {
        let members = [
            (
                "stack.npy",
                "uint8 [N, H, W, 3]: the slices at the model input",
            ),
            (
                "depth.npy",
                "float32 [h, w]: registered depth at the model output, metres, 0 = invalid",
            ),
            ("mask.npy", "uint8 [h, w]: 1 where depth is valid"),
            (
                "support.npy",
                "uint16 [h, w]: webcam pixels each depth averages",
            ),
            (
                "json",
                "sequence, capture, focus controls and distances, lens, crop, timestamps; \
                 raw: what the raw members hold (null without them)",
            ),
            (
                "raw.npy",
                "with [dataset] raw-stacks: uint8 [N, H, W, bytes per pixel], the source \
                 stack's slices at full resolution in their wire format (json raw.format)",
            ),
            (
                "raw_depth.npy",
                "with raw-stacks and a depth sensor: float32 [h, w], its depth per stack, \
                 metres, in its own frame, 0 = invalid",
            ),
            (
                "raw_ground_truth.npy",
                "with raw-stacks on the simulator: float32 [H, W], exact depth in the \
                 webcam's frame, metres",
            ),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect();
        Self {
            schema_version: SCHEMA_VERSION,
            members,
            calibration: serde_json::Value::Null,
            shards: Vec::new(),
            split: Split {
                test_fraction,
                seed,
                ..Split::default()
            },
            gaps: Vec::new(),
            raw_stacks_missing: 0,
        }
    }

    /// Adds `capture` to its side of the split (once).
    pub fn note_capture(&mut self, capture: &str) {
        let s = &mut self.split;
        if s.train.iter().chain(&s.test).any(|c| c == capture) {
            return;
        }
        if is_test_capture(capture, s.seed, s.test_fraction) {
            s.test.push(capture.to_owned());
        } else {
            s.train.push(capture.to_owned());
        }
    }

    /// Reads `dir/manifest.json`, or `None` when there is none yet.
    ///
    /// # Errors
    /// When it exists but cannot be read or parsed, or is of another schema version.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join("manifest.json");
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let m: Self = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a focusd dataset manifest", path.display()))?;
        anyhow::ensure!(
            m.schema_version == SCHEMA_VERSION,
            "{} has schema version {}; this writer writes {SCHEMA_VERSION}: use a new dataset.dir",
            path.display(),
            m.schema_version
        );
        Ok(Some(m))
    }

    /// Replaces `dir/manifest.json` atomically.
    ///
    /// # Errors
    /// When the file cannot be written, synced or renamed.
    pub fn store(&self, dir: &Path) -> Result<()> {
        let tmp = dir.join("manifest.json.tmp");
        let text = serde_json::to_string_pretty(self).context("manifest as JSON")?;
        let mut f = create_private(&tmp)?;
        f.write_all(text.as_bytes())
            .and_then(|()| f.sync_all())
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, dir.join("manifest.json"))
            .with_context(|| format!("cannot rename {} into place", tmp.display()))?;
        sync_dir(dir)
    }
}

/// Creates `path` readable by its owner only (camera data is private).
fn create_private(path: &Path) -> Result<File> {
    OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("cannot create {}", path.display()))
}

/// fsyncs a directory, so a rename in it survives a crash.
fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("cannot sync directory {}", dir.display()))
}

/// The SHA-256 of a shard, computed on a thread of its own from the very buffers written
/// (moved, not copied): the shard is never read back, and the hash overlaps the writing and
/// the fdatasync (`cargo bench -p focus-dataset`).
struct HashThread {
    chunks: Option<std::sync::mpsc::Sender<Vec<u8>>>,
    /// Bytes handed over and not yet hashed, and the signal that some were.
    pending: std::sync::Arc<(std::sync::Mutex<usize>, std::sync::Condvar)>,
    handle: Option<std::thread::JoinHandle<(Sha256, u64)>>,
}

/// Bytes the writer may run ahead of the hash: enough that, on a disk faster than SHA-256,
/// the whole hash overlaps the write and the fdatasync; bounded, so memory is too.
const AHEAD_BYTES: usize = 64 << 20;

impl HashThread {
    fn start() -> Result<Self> {
        let (tx, rx) = std::sync::mpsc::channel::<Vec<u8>>();
        let pending =
            std::sync::Arc::new((std::sync::Mutex::new(0usize), std::sync::Condvar::new()));
        let done = std::sync::Arc::clone(&pending);
        let handle = std::thread::Builder::new()
            .name("shard-sha256".into())
            .spawn(move || {
                let mut sha = Sha256::new();
                let mut bytes = 0u64;
                for chunk in rx {
                    sha.update(&chunk);
                    bytes += chunk.len() as u64;
                    let (lock, signal) = &*done;
                    if let Ok(mut n) = lock.lock() {
                        *n = n.saturating_sub(chunk.len());
                        signal.notify_one();
                    }
                }
                (sha, bytes)
            })
            .context("cannot start the shard hashing thread")?;
        Ok(Self {
            chunks: Some(tx),
            pending,
            handle: Some(handle),
        })
    }

    fn push(&self, chunk: Vec<u8>) -> Result<()> {
        let gone = || anyhow::anyhow!("the shard hashing thread is gone");
        {
            let (lock, signal) = &*self.pending;
            let mut n = lock.lock().map_err(|_| gone())?;
            while *n > 0 && *n + chunk.len() > AHEAD_BYTES {
                n = signal.wait(n).map_err(|_| gone())?;
            }
            *n += chunk.len();
        }
        self.chunks
            .as_ref()
            .and_then(|c| c.send(chunk).ok())
            .ok_or_else(gone)
    }

    /// SHA-256 (hex) and length of everything pushed.
    fn finish(mut self) -> Result<(String, u64)> {
        drop(self.chunks.take());
        let (sha, bytes) = self
            .handle
            .take()
            .context("the shard hashing thread is gone")?
            .join()
            .map_err(|_| anyhow::anyhow!("the shard hashing thread panicked"))?;
        Ok((hex(&sha.finalize()), bytes))
    }
}

/// A digest as lowercase hex (as `sha256sum` prints it and the manifest lists it).
#[must_use]
pub fn hex(digest: &[u8]) -> String {
    digest.iter().fold(String::new(), |mut s, b| {
        use std::fmt::Write as _;
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// A shard being written: a tar stream (GNU headers from the `tar` crate, each member's data
/// written straight from its buffer in one piece, zero padding to 512-byte blocks, two zero
/// blocks at the end).
pub struct ShardWriter {
    name: String,
    partial: PathBuf,
    file: File,
    hash: HashThread,
    samples: u64,
    bytes: u64,
    captures: Vec<String>,
}

impl std::fmt::Debug for ShardWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShardWriter")
            .field("name", &self.name)
            .field("samples", &self.samples)
            .finish_non_exhaustive()
    }
}

/// The shard file name of index `i`.
#[must_use]
pub fn shard_name(i: u64) -> String {
    format!("focusd-{i:06}.tar")
}

/// Tar block size.
const BLOCK: usize = 512;

impl ShardWriter {
    /// Starts shard `index` in `dir` (as `….tar.partial`).
    ///
    /// # Errors
    /// When the file cannot be created.
    pub fn create(dir: &Path, index: u64) -> Result<Self> {
        let name = shard_name(index);
        let partial = dir.join(format!("{name}.partial"));
        let file = create_private(&partial)?;
        Ok(Self {
            name,
            partial,
            file,
            hash: HashThread::start()?,
            samples: 0,
            bytes: 0,
            captures: Vec::new(),
        })
    }

    /// Samples written so far.
    #[must_use]
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Member bytes written so far.
    #[must_use]
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    fn put(&mut self, chunk: Vec<u8>) -> Result<()> {
        self.file
            .write_all(&chunk)
            .with_context(|| format!("cannot write {}", self.partial.display()))?;
        self.hash.push(chunk)
    }

    /// Appends one sample's members (`key.suffix`, contents).
    ///
    /// # Errors
    /// When a member's name does not fit a tar header, or writing fails (a full disk among
    /// others).
    pub fn append(
        &mut self,
        key: &str,
        capture: &str,
        members: Vec<(&str, Vec<u8>)>,
    ) -> Result<()> {
        for (suffix, data) in members {
            let mut h = tar::Header::new_gnu();
            let path = format!("{key}.{suffix}");
            h.set_path(&path)
                .with_context(|| format!("{path} does not fit a tar header"))?;
            h.set_size(data.len() as u64);
            h.set_mode(0o600);
            h.set_mtime(0);
            h.set_entry_type(tar::EntryType::Regular);
            h.set_cksum();
            let pad = (BLOCK - data.len() % BLOCK) % BLOCK;
            self.bytes += data.len() as u64;
            self.put(h.as_bytes().to_vec())?;
            self.put(data)?;
            if pad > 0 {
                self.put(vec![0; pad])?;
            }
        }
        if !self.captures.iter().any(|c| c == capture) {
            self.captures.push(capture.to_owned());
        }
        self.samples += 1;
        Ok(())
    }

    /// Finishes the tar, fsyncs it, renames it into place and fsyncs the directory; returns its
    /// manifest entry.
    ///
    /// # Errors
    /// When any of those steps fails (nothing is listed then).
    pub fn finish(mut self, dir: &Path) -> Result<ShardEntry> {
        self.put(vec![0; 2 * BLOCK])?;
        // fdatasync (data and size; the name is the directory's, synced below) while the
        // hashing thread finishes the last chunks.
        self.file
            .sync_data()
            .with_context(|| format!("cannot sync {}", self.partial.display()))?;
        let (sha256, bytes) = self
            .hash
            .finish()
            .with_context(|| format!("cannot checksum {}", self.partial.display()))?;
        drop(self.file);
        let done = dir.join(&self.name);
        std::fs::rename(&self.partial, &done)
            .with_context(|| format!("cannot rename {} into place", self.partial.display()))?;
        sync_dir(dir)?;
        Ok(ShardEntry {
            name: self.name,
            samples: self.samples,
            bytes,
            sha256,
            captures: self.captures,
        })
    }
}

/// SHA-256 (hex) and length of a file.
///
/// # Errors
/// When the file cannot be read.
pub fn sha256_of(path: &Path) -> Result<(String, u64)> {
    let mut f = File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut h = Sha256::new();
    let n =
        std::io::copy(&mut f, &mut h).with_context(|| format!("cannot read {}", path.display()))?;
    Ok((hex(&h.finalize()), n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_split_is_by_capture_stable_and_near_the_fraction() {
        let tests = (0..1000)
            .filter(|i| is_test_capture(&format!("capture-{i:03}"), 7, 0.15))
            .count();
        assert!((100..200).contains(&tests), "{tests} of 1000");
        assert_eq!(
            is_test_capture("kitchen-004", 7, 0.15),
            is_test_capture("kitchen-004", 7, 0.15)
        );
        let mut m = Manifest::new(0.15, 7);
        m.note_capture("a-000");
        m.note_capture("a-000");
        assert_eq!(m.split.train.len() + m.split.test.len(), 1);
    }

    #[test]
    fn a_finished_shard_is_listed_with_its_checksum_and_reads_back() {
        let dir = std::env::temp_dir().join(format!("focus-dataset-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut w = ShardWriter::create(&dir, 3).unwrap();
        // Members that need padding, one that fills its blocks exactly, and a large one.
        let big: Vec<u8> = (0..1_000_001u32).map(|i| (i % 251) as u8).collect();
        let members = vec![
            ("json", b"{}".to_vec()),
            ("depth.npy", b"xyz".to_vec()),
            ("mask.npy", vec![7; 512]),
            ("stack.npy", big.clone()),
        ];
        w.append("a-000-00000001", "a-000", members.clone())
            .unwrap();
        w.append("a-000-00000002", "a-000", members.clone())
            .unwrap();
        let e = w.finish(&dir).unwrap();
        assert_eq!((e.name.as_str(), e.samples), ("focusd-000003.tar", 2));
        assert!(!dir.join("focusd-000003.tar.partial").exists());
        assert_eq!(
            sha256_of(&dir.join(&e.name)).unwrap(),
            (e.sha256.clone(), e.bytes)
        );
        let mut read = Vec::new();
        let mut archive = tar::Archive::new(File::open(dir.join(&e.name)).unwrap());
        for entry in archive.entries().unwrap() {
            let mut entry = entry.unwrap();
            let mut data = Vec::new();
            std::io::Read::read_to_end(&mut entry, &mut data).unwrap();
            read.push((entry.path().unwrap().display().to_string(), data));
        }
        let want: Vec<(String, Vec<u8>)> = ["a-000-00000001", "a-000-00000002"]
            .iter()
            .flat_map(|k| {
                members
                    .iter()
                    .map(move |(s, d)| (format!("{k}.{s}"), d.clone()))
            })
            .collect();
        assert_eq!(read, want);
        let mut m = Manifest::new(0.15, 0);
        m.shards.push(e);
        m.store(&dir).unwrap();
        assert_eq!(Manifest::load(&dir).unwrap().unwrap(), m);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
