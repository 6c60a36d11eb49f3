//! Finding and loading ONNX Runtime (`load-dynamic`: the library is opened at run time), and
//! opening a model in it. The library comes from `[infer] onnxruntime`, else
//! `$ORT_DYLIB_PATH`, else `libonnxruntime.so*` next to the `focus-infer` binary: the first of
//! those that is set is the one tried, and a failure names it with the loader's reason.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};

use focusd_core::config::ExecutionProvider;
use ort::environment::Environment;
use ort::session::builder::SessionBuilder;
use ort::session::Session;

use crate::model::{ModelError, ModelFacts, Port};

/// The environment variable naming the library.
pub const ENV: &str = "ORT_DYLIB_PATH";

/// Where the library was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// `[infer] onnxruntime`.
    Config,
    /// `$ORT_DYLIB_PATH`.
    Env,
    /// Next to the binary.
    NextToBinary,
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Config => "infer.onnxruntime",
            Self::Env => "$ORT_DYLIB_PATH",
            Self::NextToBinary => "next to focus-infer",
        })
    }
}

/// Why ONNX Runtime or a model could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// No library named and none next to the binary.
    #[error(
        "no ONNX Runtime library: set infer.onnxruntime or $ORT_DYLIB_PATH to \
         libonnxruntime.so (1.31 or newer: `pip install onnxruntime==1.31.1` ships it in \
         onnxruntime/capi/), or put it next to focus-infer ({dir})"
    )]
    NotFound {
        /// The binary's directory, looked in.
        dir: String,
    },
    /// The library did not load (missing, not a library, too old).
    #[error("cannot load ONNX Runtime from {path} ({origin}): {reason}")]
    Load {
        /// The path tried.
        path: PathBuf,
        /// Where it came from.
        origin: Origin,
        /// The loader's reason (its Debug form: the dlopen message or the version found).
        reason: String,
    },
    /// The library loaded but its environment could not be made.
    #[error("ONNX Runtime from {path} failed to start: {reason}")]
    Environment {
        /// The library.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The model file could not be opened as a model.
    #[error("cannot open the model {path}: {reason}")]
    Model {
        /// The model.
        path: PathBuf,
        /// ONNX Runtime's reason.
        reason: String,
    },
    /// The model is not one focus-infer can run.
    #[error("{path}: {source}")]
    Facts {
        /// The model.
        path: PathBuf,
        /// What is wrong.
        source: ModelError,
    },
}

/// The library to try: the first source that is set. Pure: `exe_dir`'s candidates are the
/// names that exist there (`libonnxruntime.so`, then any `libonnxruntime.so.*`).
#[must_use]
pub fn choose(
    config: Option<&Path>,
    env: Option<OsString>,
    next_to_binary: &[PathBuf],
) -> Option<(PathBuf, Origin)> {
    if let Some(p) = config {
        return Some((p.to_owned(), Origin::Config));
    }
    if let Some(p) = env.filter(|p| !p.is_empty()) {
        return Some((PathBuf::from(p), Origin::Env));
    }
    next_to_binary
        .first()
        .map(|p| (p.clone(), Origin::NextToBinary))
}

/// The `libonnxruntime.so*` files in `dir`, plain name first.
#[must_use]
pub fn libraries_in(dir: &Path) -> Vec<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n == "libonnxruntime.so" || n.starts_with("libonnxruntime.so."))
        })
        .collect();
    found.sort_by_key(|p| (p.file_name().map(std::ffi::OsStr::len), p.clone()));
    found
}

/// A loaded ONNX Runtime.
pub struct Runtime {
    /// The library.
    pub library: PathBuf,
    /// Where it came from.
    pub origin: Origin,
    env: Environment,
}

impl std::fmt::Debug for Runtime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runtime")
            .field("library", &self.library)
            .field("origin", &self.origin)
            .finish_non_exhaustive()
    }
}

impl Runtime {
    /// Loads the library (see the module documentation). Once per process.
    ///
    /// # Errors
    /// [`RuntimeError::NotFound`], [`RuntimeError::Load`] or [`RuntimeError::Environment`].
    pub fn load(config: Option<&Path>) -> Result<Self, RuntimeError> {
        let exe_dir = std::env::current_exe()
            .ok()
            .and_then(|p| p.parent().map(Path::to_owned))
            .unwrap_or_default();
        let (library, origin) = choose(config, std::env::var_os(ENV), &libraries_in(&exe_dir))
            .ok_or_else(|| RuntimeError::NotFound {
                dir: exe_dir.display().to_string(),
            })?;
        // ort's loader reads relative paths against the binary's directory; ours are the
        // user's, relative to the working directory.
        let absolute = std::path::absolute(&library).unwrap_or_else(|_| library.clone());
        let builder = ort::init_from(&absolute).map_err(|e| RuntimeError::Load {
            path: absolute.clone(),
            origin,
            reason: format!("{e:?}"),
        })?;
        let env =
            builder
                .with_name("focus-infer")
                .build()
                .map_err(|e| RuntimeError::Environment {
                    path: absolute.clone(),
                    reason: e.to_string(),
                })?;
        Ok(Self {
            library: absolute,
            origin,
            env,
        })
    }

    /// Opens a model with `threads` intra-op threads on the CPU and reads its facts.
    ///
    /// # Errors
    /// [`RuntimeError::Model`] or [`RuntimeError::Facts`].
    pub fn open(&self, path: &Path, threads: usize) -> Result<Model, RuntimeError> {
        self.open_on(path, threads, &[ExecutionProvider::Cpu])
    }

    /// [`Runtime::open`] on the first of `providers` that registers (the CPU, always
    /// possible, ends the list); every one that does not is in [`Model::declined`] with the
    /// reason, so the caller says so once (ONNX Runtime would fall back to the CPU silently).
    ///
    /// # Errors
    /// [`RuntimeError::Model`] or [`RuntimeError::Facts`].
    pub fn open_on(
        &self,
        path: &Path,
        threads: usize,
        providers: &[ExecutionProvider],
    ) -> Result<Model, RuntimeError> {
        let model_err = |e: &dyn std::fmt::Display| RuntimeError::Model {
            path: path.to_owned(),
            reason: e.to_string(),
        };
        if !path.is_file() {
            return Err(model_err(
                &"no such file (infer.model names the exported .onnx)",
            ));
        }
        let mut builder = Session::builder(&self.env)
            .map_err(|e| model_err(&e))?
            .with_intra_threads(threads)
            .map_err(|e| model_err(&e))?;
        let mut declined = Vec::new();
        let mut provider = ExecutionProvider::Cpu;
        for &p in providers {
            let tried = match p {
                ExecutionProvider::Cpu => break,
                ExecutionProvider::Cuda => register(&ort::ep::CUDA::default(), &mut builder),
                ExecutionProvider::Tensorrt => {
                    register(&ort::ep::TensorRT::default(), &mut builder)
                }
            };
            match tried {
                Ok(()) => {
                    provider = p;
                    break;
                }
                Err(reason) => declined.push((p, reason)),
            }
        }
        let session = builder.commit_from_file(path).map_err(|e| model_err(&e))?;
        let ports = |outlets: &[ort::value::Outlet]| -> Vec<Port> {
            outlets
                .iter()
                .map(|o| Port {
                    name: o.name().to_owned(),
                    shape: o
                        .dtype()
                        .tensor_shape()
                        .map(|s| s.to_vec())
                        .unwrap_or_default(),
                })
                .collect()
        };
        let (inputs, outputs) = (ports(session.inputs()), ports(session.outputs()));
        let md = session.metadata().map_err(|e| model_err(&e))?;
        let mut meta = BTreeMap::new();
        for k in md.custom_keys().map_err(|e| model_err(&e))? {
            if let Some(v) = md.custom(&k) {
                meta.insert(k, v);
            }
        }
        drop(md);
        let facts =
            ModelFacts::parse(&meta, &inputs, &outputs).map_err(|source| RuntimeError::Facts {
                path: path.to_owned(),
                source,
            })?;
        Ok(Model {
            session,
            facts,
            provider,
            declined,
        })
    }
}

/// Registers one execution provider, or says why it cannot be: the library was built without
/// it (the CPU wheel has only the CPU), or it failed to start (no GPU, no CUDA libraries).
fn register<E: ort::ep::ExecutionProvider>(
    ep: &E,
    builder: &mut SessionBuilder,
) -> Result<(), String> {
    if !E::is_available().unwrap_or(false) {
        return Err(format!(
            "this ONNX Runtime library has no {} (the CPU build; onnxruntime-gpu's library has \
             CUDA and TensorRT)",
            E::NAME
        ));
    }
    ep.register(builder)
        .map_err(|e| format!("{} failed to register: {e}", E::NAME))
}

/// An opened model.
pub struct Model {
    session: Session,
    /// What it says about itself.
    pub facts: ModelFacts,
    /// The execution provider it runs on.
    pub provider: ExecutionProvider,
    /// The providers asked for before it that did not register, with the reason.
    pub declined: Vec<(ExecutionProvider, String)>,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("facts", &self.facts)
            .field("provider", &self.provider)
            .field("declined", &self.declined)
            .finish_non_exhaustive()
    }
}

/// One inference's outputs at the model's output grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Inferred {
    /// Depth, metres.
    pub depth_m: Vec<f32>,
    /// Confidence in [0, 1], when the model gives it.
    pub confidence: Option<Vec<f32>>,
}

impl Model {
    /// Runs one stack: `stack` is float32 `[n, 3, h, w]` (RGB / 255) of the selected slices,
    /// `focus_distances_m` their in-focus distances (+inf at infinity).
    ///
    /// # Errors
    /// When ONNX Runtime fails, or the outputs are not what the facts promised.
    pub fn run(&mut self, stack: &[f32], focus_distances_m: &[f32]) -> anyhow::Result<Inferred> {
        let n = focus_distances_m.len();
        let (w, h) = self.facts.input;
        anyhow::ensure!(
            stack.len() == n * 3 * w * h,
            "the stack holds {} values; {n} slices of 3 × {h} × {w} are {}",
            stack.len(),
            n * 3 * w * h
        );
        let stack_t = ort::value::TensorRef::from_array_view(([1, n, 3, h, w], stack))?;
        let outputs = if self.facts.takes_distances {
            let dist_t = ort::value::TensorRef::from_array_view(([1, n], focus_distances_m))?;
            self.session
                .run(ort::inputs!["stack" => stack_t, "focus_distances_m" => dist_t])?
        } else {
            self.session.run(ort::inputs!["stack" => stack_t])?
        };
        let (ow, oh) = self.facts.output;
        let take = |name: &str| -> anyhow::Result<Vec<f32>> {
            let (_, data) = outputs[name].try_extract_tensor::<f32>()?;
            anyhow::ensure!(
                data.len() == ow * oh,
                "output {name} holds {} values, not {ow} × {oh}",
                data.len()
            );
            Ok(data.to_vec())
        };
        let depth_m = take("depth_m")?;
        let confidence = if self.facts.gives_confidence {
            Some(take("confidence")?)
        } else {
            None
        };
        Ok(Inferred {
            depth_m,
            confidence,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_source_set_is_the_one_tried() {
        let next = vec![PathBuf::from("/opt/f/libonnxruntime.so")];
        assert_eq!(
            choose(Some(Path::new("/c.so")), Some("/e.so".into()), &next),
            Some((PathBuf::from("/c.so"), Origin::Config))
        );
        assert_eq!(
            choose(None, Some("/e.so".into()), &next),
            Some((PathBuf::from("/e.so"), Origin::Env))
        );
        assert_eq!(
            choose(None, Some(OsString::new()), &next),
            Some((next[0].clone(), Origin::NextToBinary))
        );
        assert_eq!(choose(None, None, &[]), None);
    }

    #[test]
    fn libraries_next_to_the_binary_are_found_plain_name_first() {
        let d = std::env::temp_dir().join(format!("focus-infer-lib-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("dir");
        for n in ["libonnxruntime.so.1.31.1", "libonnxruntime.so", "other.so"] {
            std::fs::write(d.join(n), b"").expect("file");
        }
        let found = libraries_in(&d);
        assert_eq!(
            found,
            vec![
                d.join("libonnxruntime.so"),
                d.join("libonnxruntime.so.1.31.1")
            ]
        );
        std::fs::remove_dir_all(&d).expect("clean");
    }
}
