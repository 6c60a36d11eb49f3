//! The inference consumer's library (the binary is `src/main.rs`): finding and loading ONNX
//! Runtime and an exported model ([`runtime`]), the model's facts and the stream check
//! ([`model`], free of ONNX Runtime), and a stack as the network's input ([`preprocess`], free
//! of it too).
#![forbid(unsafe_code)]

pub mod model;
pub mod preprocess;
pub mod runtime;
