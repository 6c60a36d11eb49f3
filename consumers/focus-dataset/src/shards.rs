//! `WebDataset` shards and their manifest, written so that a crash at any moment leaves every
//! listed shard complete: a shard is written as `focusd-NNNNNN.tar.partial`, fsynced, renamed
//! and its directory fsynced, and only then listed in `manifest.json`, which is itself
//! replaced atomically (temporary file, fsync, rename, directory fsync).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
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
                "sequence, capture, focus controls and distances, lens, crop, timestamps",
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

/// A shard being written.
pub struct ShardWriter {
    name: String,
    partial: PathBuf,
    builder: tar::Builder<BufWriter<File>>,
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

impl ShardWriter {
    /// Starts shard `index` in `dir` (as `….tar.partial`).
    ///
    /// # Errors
    /// When the file cannot be created.
    pub fn create(dir: &Path, index: u64) -> Result<Self> {
        let name = shard_name(index);
        let partial = dir.join(format!("{name}.partial"));
        let file = create_private(&partial)?;
        let mut builder = tar::Builder::new(BufWriter::with_capacity(1 << 20, file));
        builder.mode(tar::HeaderMode::Deterministic);
        Ok(Self {
            name,
            partial,
            builder,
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

    /// Appends one sample's members (`key.suffix`, contents).
    ///
    /// # Errors
    /// When writing fails (a full disk among others).
    pub fn append(&mut self, key: &str, capture: &str, members: &[(&str, &[u8])]) -> Result<()> {
        for (suffix, data) in members {
            let mut h = tar::Header::new_gnu();
            h.set_size(data.len() as u64);
            h.set_mode(0o600);
            h.set_mtime(0);
            h.set_entry_type(tar::EntryType::Regular);
            self.builder
                .append_data(&mut h, format!("{key}.{suffix}"), *data)
                .with_context(|| format!("cannot write {} into {}", key, self.partial.display()))?;
            self.bytes += data.len() as u64;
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
    pub fn finish(self, dir: &Path) -> Result<ShardEntry> {
        let partial = self.partial.clone();
        let writer = self
            .builder
            .into_inner()
            .with_context(|| format!("cannot finish {}", partial.display()))?;
        let file = writer
            .into_inner()
            .map_err(std::io::IntoInnerError::into_error)
            .with_context(|| format!("cannot flush {}", partial.display()))?;
        file.sync_all()
            .with_context(|| format!("cannot sync {}", partial.display()))?;
        drop(file);
        let (sha256, bytes) = sha256_of(&partial)?;
        let done = dir.join(&self.name);
        std::fs::rename(&partial, &done)
            .with_context(|| format!("cannot rename {} into place", partial.display()))?;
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
    let hex = h.finalize().iter().fold(String::new(), |mut s, b| {
        use std::fmt::Write as _;
        let _ = write!(s, "{b:02x}");
        s
    });
    Ok((hex, n))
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
        w.append(
            "a-000-00000001",
            "a-000",
            &[("json", b"{}"), ("depth.npy", b"xyz")],
        )
        .unwrap();
        let e = w.finish(&dir).unwrap();
        assert_eq!((e.name.as_str(), e.samples), ("focusd-000003.tar", 1));
        assert!(!dir.join("focusd-000003.tar.partial").exists());
        assert_eq!(sha256_of(&dir.join(&e.name)).unwrap().0, e.sha256);
        let mut names = Vec::new();
        let mut archive = tar::Archive::new(File::open(dir.join(&e.name)).unwrap());
        for entry in archive.entries().unwrap() {
            names.push(entry.unwrap().path().unwrap().display().to_string());
        }
        assert_eq!(names, ["a-000-00000001.json", "a-000-00000001.depth.npy"]);
        let mut m = Manifest::new(0.15, 0);
        m.shards.push(e);
        m.store(&dir).unwrap();
        assert_eq!(Manifest::load(&dir).unwrap().unwrap(), m);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
