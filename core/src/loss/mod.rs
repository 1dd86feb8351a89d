//! Training objectives (DESIGN 2.4): `L = L_tcc + λ_rec · L_rec`.
pub mod recon;
pub mod tcc;

pub use recon::{giou, reconstruction_loss, ReconTargets, ReconWeights};
pub use tcc::{tcc_loss, TccVariant};
