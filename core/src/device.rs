//! The CPU devices the method runs on (burn's ndarray backend).
use burn::tensor::Device;

/// Inference device: ndarray, no autodiff.
// ndarray is the CPU backend measured here (BENCHMARKS.md; the root Cargo.toml explains why not cubecl `cpu`); burn 0.22 marks it deprecated.
#[allow(deprecated)]
pub fn inference() -> Device {
    Device::ndarray()
}

/// Training device: ndarray wrapped in autodiff.
#[allow(deprecated)]
pub fn training() -> Device {
    Device::ndarray().autodiff()
}
