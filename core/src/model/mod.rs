//! The networks, one module per part: the graph encoder φ, the reconstruction decoder ψ and
//! the goal classifier c; and the GraphIRL-style baseline encoder. Inputs are padded graphs from [`crate::scene::GraphBatch`].

pub mod attention;
pub mod classifier;
pub mod decoder;
pub mod encoder;
pub mod graphirl;
pub mod input;

pub use classifier::{GoalClassifier, GoalClassifierConfig};
pub use decoder::{Reconstruction, ReconstructionDecoder, ReconstructionDecoderConfig};
pub use encoder::{Encoded, GraphEncoder, GraphEncoderConfig};
pub use graphirl::{GraphIrlConfig, GraphIrlEncoder};
pub use input::GraphInput;
