pub mod bench_load;
pub mod discover;
pub mod eval;
pub mod plot;
pub mod profile;
pub mod train;
