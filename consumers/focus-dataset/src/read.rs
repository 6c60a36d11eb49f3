//! Reading a dataset back: the shards its manifest lists, each checked against the manifest's
//! size and SHA-256 before a sample of it is used, samples grouped by key and filtered by the
//! manifest's split. What offline depth (`focus-dff offline DATASET`) runs on; Python's
//! `focusd_training.shards` is the other reader of the same format.

use std::collections::{BTreeMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Context, Result};
use ndarray_npy::ReadNpyExt;
use sha2::{Digest, Sha256};

use crate::shards::{hex, Manifest, ShardEntry};

/// Which captures of a dataset to read (also a command-line value: `test`, `train`, `all`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum SplitChoice {
    /// The manifest's test captures.
    #[default]
    Test,
    /// Its training captures.
    Train,
    /// Every capture (a dataset kept for evaluation).
    All,
}

/// A dataset directory opened for reading.
#[derive(Debug)]
pub struct DatasetReader {
    dir: PathBuf,
    manifest: Manifest,
    wanted: Option<HashSet<String>>,
}

/// One sample: its key, capture, JSON and members by suffix (`stack.npy`, `raw.npy`, …).
#[derive(Debug)]
pub struct ShardSample {
    /// The sample's key (member names are `key.suffix`).
    pub key: String,
    /// The capture it belongs to.
    pub capture: String,
    /// Its `json` member.
    pub meta: serde_json::Value,
    /// Which shard it came from.
    pub shard: String,
    members: BTreeMap<String, Vec<u8>>,
}

/// A source stack kept with its sample (`[dataset] raw-stacks`).
#[derive(Debug)]
pub struct RawSlices {
    /// Wire format of the slices.
    pub format: focusd_core::format::SliceFormat,
    /// Slices.
    pub slices: usize,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The slices, dense and one after another.
    pub bytes: Vec<u8>,
}

impl SplitChoice {
    /// Its name, as the command line spells it.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Test => "test",
            Self::Train => "train",
            Self::All => "all",
        }
    }
}

/// Why [`DatasetReader::visit`] stopped.
#[derive(Debug)]
pub enum Visit<E> {
    /// The dataset could not be read (a shard missing, corrupt or malformed).
    Read(anyhow::Error),
    /// The visitor failed.
    Visitor(E),
}

impl DatasetReader {
    /// Opens `dir` (which must hold a `manifest.json`) for the captures of `split`.
    ///
    /// # Errors
    /// When `dir` is no dataset, or its manifest cannot be read.
    pub fn open(dir: &Path, split: SplitChoice) -> Result<Self> {
        let manifest = Manifest::load(dir)?.ok_or_else(|| {
            anyhow!(
                "{} has no manifest.json: give a directory focus-dataset (or focusctl collect) \
                 wrote",
                dir.display()
            )
        })?;
        let wanted = match split {
            SplitChoice::All => None,
            SplitChoice::Test => Some(manifest.split.test.iter().cloned().collect()),
            SplitChoice::Train => Some(manifest.split.train.iter().cloned().collect()),
        };
        Ok(Self {
            dir: dir.to_owned(),
            manifest,
            wanted,
        })
    }

    /// Whether `path` looks like a dataset directory (it holds a `manifest.json`).
    #[must_use]
    pub fn is_dataset(path: &Path) -> bool {
        path.join("manifest.json").is_file()
    }

    /// The manifest.
    #[must_use]
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Calls `f` with every sample of the chosen captures, shard by shard in manifest order.
    /// Each shard is read whole and checked against its manifest entry first.
    ///
    /// # Errors
    /// A shard that is missing, of another size or checksum, or not a tar of samples (named,
    /// with what to do), or whatever `f` returns.
    pub fn for_each(&self, mut f: impl FnMut(ShardSample) -> Result<()>) -> Result<()> {
        for entry in &self.manifest.shards {
            if let Some(w) = &self.wanted {
                if !entry.captures.iter().any(|c| w.contains(c)) {
                    continue;
                }
            }
            let data = self.read_checked(entry)?;
            for s in samples_of(&entry.name, &data)? {
                if self.wanted.as_ref().is_none_or(|w| w.contains(&s.capture)) {
                    f(s)?;
                }
            }
        }
        Ok(())
    }

    /// [`DatasetReader::for_each`] with a visitor of its own error type, kept apart from the
    /// reader's.
    ///
    /// # Errors
    /// [`Visit::Read`] or [`Visit::Visitor`].
    pub fn visit<E>(
        &self,
        mut f: impl FnMut(ShardSample) -> Result<(), E>,
    ) -> Result<(), Visit<E>> {
        let mut failed = None;
        let walk = self.for_each(|s| {
            f(s).map_err(|e| {
                failed = Some(e);
                anyhow!("the visitor failed")
            })
        });
        match (failed, walk) {
            (Some(e), _) => Err(Visit::Visitor(e)),
            (None, Err(e)) => Err(Visit::Read(e)),
            (None, Ok(())) => Ok(()),
        }
    }

    fn read_checked(&self, entry: &ShardEntry) -> Result<Vec<u8>> {
        let path = self.dir.join(&entry.name);
        let data = std::fs::read(&path).with_context(|| {
            format!(
                "cannot read {} (manifest.json lists it): restore it, or remove its entry from \
                 manifest.json to use the rest",
                path.display()
            )
        })?;
        let sha = hex(&Sha256::digest(&data));
        ensure!(
            data.len() as u64 == entry.bytes && sha == entry.sha256,
            "{} is corrupt: {} bytes with SHA-256 {sha}, the manifest says {} bytes with {}; \
             restore it from a copy, or remove its entry from manifest.json to use the rest",
            path.display(),
            data.len(),
            entry.bytes,
            entry.sha256
        );
        Ok(data)
    }
}

/// The samples of one shard's bytes, in order.
fn samples_of(shard: &str, data: &[u8]) -> Result<Vec<ShardSample>> {
    let mut archive = tar::Archive::new(data);
    let mut out: Vec<ShardSample> = Vec::new();
    let mut current: Option<(String, BTreeMap<String, Vec<u8>>)> = None;
    let entries = archive
        .entries()
        .with_context(|| format!("{shard} is not a tar archive"))?;
    for e in entries {
        let mut e = e.with_context(|| format!("{shard}: a damaged tar header"))?;
        let name = e
            .path()
            .with_context(|| format!("{shard}: a member name that is not a path"))?
            .to_string_lossy()
            .into_owned();
        let (key, suffix) = name
            .split_once('.')
            .ok_or_else(|| anyhow!("{shard}: member {name:?} has no key.suffix name"))?;
        let mut bytes = Vec::with_capacity(usize::try_from(e.size()).unwrap_or(0));
        e.read_to_end(&mut bytes)
            .with_context(|| format!("{shard}: cannot read member {name}"))?;
        if current.as_ref().is_none_or(|(k, _)| k != key) {
            if let Some((k, m)) = current.take() {
                out.push(ShardSample::new(shard, k, m)?);
            }
            current = Some((key.to_owned(), BTreeMap::new()));
        }
        if let Some((_, m)) = current.as_mut() {
            m.insert(suffix.to_owned(), bytes);
        }
    }
    if let Some((k, m)) = current {
        out.push(ShardSample::new(shard, k, m)?);
    }
    Ok(out)
}

impl ShardSample {
    fn new(shard: &str, key: String, members: BTreeMap<String, Vec<u8>>) -> Result<Self> {
        let json = members
            .get("json")
            .ok_or_else(|| anyhow!("{shard}: sample {key} has no json member"))?;
        let meta: serde_json::Value = serde_json::from_slice(json)
            .with_context(|| format!("{shard}: sample {key}'s json is not JSON"))?;
        let capture = meta["capture"]
            .as_str()
            .ok_or_else(|| anyhow!("{shard}: sample {key}'s json names no capture"))?
            .to_owned();
        Ok(Self {
            key,
            capture,
            meta,
            shard: shard.to_owned(),
            members,
        })
    }

    /// A member's bytes.
    #[must_use]
    pub fn member(&self, suffix: &str) -> Option<&[u8]> {
        self.members.get(suffix).map(Vec::as_slice)
    }

    /// A 2-D member of element type `T` as `(height, width, values)`, `None` when the sample
    /// has none.
    fn array_2d<T: ndarray_npy::ReadableElement>(
        &self,
        suffix: &str,
        what: &str,
    ) -> Result<Option<(usize, usize, Vec<T>)>> {
        let Some(bytes) = self.member(suffix) else {
            return Ok(None);
        };
        let a = ndarray::Array2::<T>::read_npy(bytes).with_context(|| {
            format!(
                "{}: {}.{suffix} is not a 2-D {what} .npy",
                self.shard, self.key
            )
        })?;
        let (h, w) = a.dim();
        Ok(Some((h, w, a.into_raw_vec_and_offset().0)))
    }

    /// A 2-D float32 member as `(height, width, values)`, `None` when the sample has none.
    ///
    /// # Errors
    /// When it is not a 2-D float32 `.npy`.
    pub fn f32_2d(&self, suffix: &str) -> Result<Option<(usize, usize, Vec<f32>)>> {
        self.array_2d(suffix, "float32")
    }

    /// A 2-D uint8 member as `(height, width, values)`, `None` when the sample has none.
    ///
    /// # Errors
    /// When it is not a 2-D uint8 `.npy`.
    pub fn u8_2d(&self, suffix: &str) -> Result<Option<(usize, usize, Vec<u8>)>> {
        self.array_2d(suffix, "uint8")
    }

    /// The registered depth at the output grid (`depth.npy`) with the cells `mask.npy` marks
    /// invalid set to 0, as `(height, width, values)`: what a method's output is scored against.
    ///
    /// # Errors
    /// When either member is missing or malformed, or their sizes differ.
    pub fn registered_depth(&self) -> Result<(usize, usize, Vec<f32>)> {
        let missing = |m: &str| anyhow!("{}: sample {} has no {m}", self.shard, self.key);
        let (h, w, mut depth) = self
            .f32_2d("depth.npy")?
            .ok_or_else(|| missing("depth.npy"))?;
        let (mh, mw, mask) = self.u8_2d("mask.npy")?.ok_or_else(|| missing("mask.npy"))?;
        ensure!(
            (mh, mw) == (h, w),
            "{}: sample {}'s mask is {mw}×{mh}, its depth {w}×{h}",
            self.shard,
            self.key
        );
        for (d, &m) in depth.iter_mut().zip(&mask) {
            if m == 0 {
                *d = 0.0;
            }
        }
        Ok((h, w, depth))
    }

    /// Each slice's in-focus distance, metres (`None`: at infinity; JSON null, or 0 from
    /// writers before infinity was written as null — no slice is in focus at 0 m).
    ///
    /// # Errors
    /// When the JSON field is missing or not a list of numbers and nulls.
    pub fn focus_distances_m(&self) -> Result<Vec<Option<f64>>> {
        let d: Vec<Option<f64>> = serde_json::from_value(self.meta["focus_distances_m"].clone())
            .with_context(|| {
                format!(
                    "{}: sample {}'s json field \"focus_distances_m\"",
                    self.shard, self.key
                )
            })?;
        Ok(d.into_iter().map(|x| x.filter(|&v| v > 0.0)).collect())
    }

    /// The slices at the model input (`stack.npy`, uint8 `[N, H, W, 3]`) as
    /// `(N, H, W, values)`.
    ///
    /// # Errors
    /// When the member is missing or not a 4-D uint8 `.npy` of RGB slices.
    pub fn model_stack(&self) -> Result<(usize, usize, usize, Vec<u8>)> {
        let bytes = self
            .member("stack.npy")
            .ok_or_else(|| anyhow!("{}: sample {} has no stack.npy", self.shard, self.key))?;
        let stack = ndarray::Array4::<u8>::read_npy(bytes).with_context(|| {
            format!(
                "{}: {}.stack.npy is not a 4-D uint8 .npy",
                self.shard, self.key
            )
        })?;
        let (slices, height, width, channels) = stack.dim();
        ensure!(
            channels == 3,
            "{}: {}.stack.npy has {channels} channels, not RGB",
            self.shard,
            self.key
        );
        Ok((slices, height, width, stack.into_raw_vec_and_offset().0))
    }

    /// The source stack (`raw.npy`), `None` when the dataset was written without
    /// `[dataset] raw-stacks`.
    ///
    /// # Errors
    /// When `raw.npy` or the JSON's `raw.format` is malformed.
    pub fn raw_slices(&self) -> Result<Option<RawSlices>> {
        let Some(bytes) = self.member("raw.npy") else {
            return Ok(None);
        };
        let name = self.meta["raw"]["format"].as_str().unwrap_or_default();
        let code: [u8; 4] = name.as_bytes().try_into().map_err(|_| {
            anyhow!(
                "{}: sample {}'s raw.format is {name:?}, not a fourcc",
                self.shard,
                self.key
            )
        })?;
        let format = focusd_core::format::SliceFormat::from_fourcc(u32::from_le_bytes(code))
            .ok_or_else(|| {
                anyhow!(
                    "{}: sample {}'s raw slices are {name}, which this build does not read \
                     (RGB3, YUYV)",
                    self.shard,
                    self.key
                )
            })?;
        let slices = ndarray::Array4::<u8>::read_npy(bytes).with_context(|| {
            format!(
                "{}: {}.raw.npy is not a 4-D uint8 .npy",
                self.shard, self.key
            )
        })?;
        let (n, height, width, bpp) = slices.dim();
        if bpp != format.bytes_per_pixel() {
            bail!(
                "{}: {}.raw.npy has {bpp} bytes per pixel; {name} has {}",
                self.shard,
                self.key,
                format.bytes_per_pixel()
            );
        }
        Ok(Some(RawSlices {
            format,
            slices: n,
            width: u32::try_from(width).context("raw width")?,
            height: u32::try_from(height).context("raw height")?,
            bytes: slices.into_raw_vec_and_offset().0,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shards::ShardWriter;

    fn npy<A: ndarray_npy::WritableElement, D: ndarray::Dimension>(
        a: &ndarray::Array<A, D>,
    ) -> Vec<u8> {
        let mut out = Vec::new();
        ndarray_npy::WriteNpyExt::write_npy(a, &mut out).expect("npy");
        out
    }

    fn dataset(dir: &Path) -> Manifest {
        let mut m = Manifest::new(0.5, 0);
        let mut w = ShardWriter::create(dir, 0).expect("shard");
        for (i, cap) in ["a", "b", "a"].iter().enumerate() {
            let meta = serde_json::json!({"capture": cap, "raw": {"format": "RGB3"},
                                          "focus_distances_m": [null, 0.0, 1.5]});
            let raw = ndarray::Array4::<u8>::from_elem((3, 2, 4, 3), u8::try_from(i).unwrap());
            let depth = ndarray::Array2::<f32>::from_elem((2, 2), 1.5);
            let mask = ndarray::Array2::<u8>::from_shape_vec((2, 2), vec![1, 0, 1, 1]).unwrap();
            w.append(
                &format!("k{i}"),
                cap,
                vec![
                    ("json", serde_json::to_vec(&meta).unwrap()),
                    ("raw.npy", npy(&raw)),
                    ("depth.npy", npy(&depth)),
                    ("mask.npy", npy(&mask)),
                ],
            )
            .expect("append");
        }
        m.shards.push(w.finish(dir).expect("finish"));
        m.split.train = vec!["a".into()];
        m.split.test = vec!["b".into()];
        m.store(dir).expect("manifest");
        m
    }

    /// A fresh directory of this test process.
    fn temp(tag: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("focus-dataset-read-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    }

    #[test]
    fn reads_the_samples_of_a_split_with_their_members() {
        let dir = temp("split");
        dataset(&dir);
        let r = DatasetReader::open(&dir, SplitChoice::Train).expect("open");
        let mut keys = Vec::new();
        r.for_each(|s| {
            let raw = s.raw_slices()?.expect("raw");
            assert_eq!((raw.slices, raw.width, raw.height), (3, 4, 2));
            assert_eq!(raw.bytes.len(), 3 * 2 * 4 * 3);
            let (h, w, d) = s.f32_2d("depth.npy")?.expect("depth");
            assert_eq!((h, w), (2, 2));
            assert!(d.iter().all(|&z| (z - 1.5).abs() < 1e-6));
            assert_eq!(s.registered_depth()?.2, vec![1.5, 0.0, 1.5, 1.5]);
            assert_eq!(s.focus_distances_m()?, vec![None, None, Some(1.5)]);
            keys.push((s.key.clone(), raw.bytes[0]));
            Ok(())
        })
        .expect("read");
        assert_eq!(keys, vec![("k0".to_owned(), 0), ("k2".to_owned(), 2)]);
        let all = DatasetReader::open(&dir, SplitChoice::All).expect("open");
        let mut n = 0;
        all.for_each(|_| {
            n += 1;
            Ok(())
        })
        .expect("read");
        assert_eq!(n, 3);
    }

    #[test]
    fn a_corrupt_shard_is_refused_by_name() {
        let dir = temp("corrupt");
        let m = dataset(&dir);
        let path = &dir.join(&m.shards[0].name);
        let mut bytes = std::fs::read(path.clone()).expect("shard");
        bytes[700] ^= 0xff;
        std::fs::write(path, bytes).expect("write");
        let r = DatasetReader::open(&dir, SplitChoice::All).expect("open");
        let e = r.for_each(|_| Ok(())).expect_err("corrupt");
        let text = format!("{e:#}");
        assert!(text.contains("focusd-000000.tar is corrupt"), "{text}");
        assert!(text.contains("restore it"), "{text}");
    }

    #[test]
    fn a_directory_without_a_manifest_is_no_dataset() {
        let dir = temp("none");
        assert!(!DatasetReader::is_dataset(&dir));
        let e = DatasetReader::open(&dir, SplitChoice::Test).expect_err("none");
        assert!(format!("{e:#}").contains("has no manifest.json"), "{e:#}");
    }
}
