pub mod format;
pub mod forward;
pub mod sampler;
pub mod training;
