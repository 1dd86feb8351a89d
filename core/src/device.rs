//! The CPU devices the method runs on (burn's ndarray backend).
use burn::tensor::Device;

/// Inference device: ndarray, no autodiff.
pub fn inference() -> Device {
    Device::ndarray()
}

/// Training device: ndarray wrapped in autodiff.
pub fn training() -> Device {
    Device::ndarray().autodiff()
}
