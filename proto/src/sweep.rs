//! Sweep scheduling.
