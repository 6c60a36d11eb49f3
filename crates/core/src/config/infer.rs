//! `[infer]`: the ONNX Runtime inference consumer (`focus-infer`).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};

/// An ONNX Runtime execution provider `focus-infer` asks for, in order of preference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExecutionProvider {
    /// The CPU (always there; what every other falls back to).
    Cpu,
    /// NVIDIA CUDA (a library built with it, and a GPU).
    Cuda,
    /// NVIDIA `TensorRT`.
    Tensorrt,
}

/// `[infer]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct InferConfig {
    /// The exported network (`.onnx` with `focusd.*` metadata from `focusd_training export`).
    pub model: PathBuf,
    /// `libonnxruntime.so` to load; unset: `$ORT_DYLIB_PATH`, then next to the binary.
    pub onnxruntime: Option<PathBuf>,
    /// Threads ONNX Runtime uses inside one operator.
    pub intra_threads: u32,
    /// Threads that crop and resize a stack's slices into the input (each takes a share of
    /// the slices).
    pub preprocess_threads: u32,
    /// Execution providers, most preferred first (a provider the library lacks is reported
    /// once, then the next is tried; the CPU is always last).
    pub execution_providers: Vec<ExecutionProvider>,
}

impl Default for InferConfig {
    fn default() -> Self {
        Self {
            model: PathBuf::from("/usr/share/focusd/models/focus-volume.onnx"),
            onnxruntime: None,
            intra_threads: 1,
            preprocess_threads: 2,
            execution_providers: vec![ExecutionProvider::Cpu],
        }
    }
}

impl InferConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if self.model.as_os_str().is_empty() {
            return invalid("infer.model", "is empty; name the exported .onnx model");
        }
        if self
            .onnxruntime
            .as_ref()
            .is_some_and(|p| p.as_os_str().is_empty())
        {
            return invalid(
                "infer.onnxruntime",
                "is empty; name libonnxruntime.so, or leave the key out to use \
                 $ORT_DYLIB_PATH or the library next to focus-infer",
            );
        }
        if !(1..=256).contains(&self.intra_threads) {
            return invalid(
                "infer.intra-threads",
                format!("is {}; use 1–256", self.intra_threads),
            );
        }
        if !(1..=64).contains(&self.preprocess_threads) {
            return invalid(
                "infer.preprocess-threads",
                format!("is {}; use 1–64", self.preprocess_threads),
            );
        }
        if self.execution_providers.is_empty() {
            return invalid(
                "infer.execution-providers",
                "is empty; use e.g. [\"cpu\"] or [\"cuda\", \"cpu\"]",
            );
        }
        Ok(())
    }
}
