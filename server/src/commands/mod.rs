pub mod profile;
pub mod train;
