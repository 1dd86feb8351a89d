pub mod discover;
pub mod plot;
pub mod profile;
pub mod train;
