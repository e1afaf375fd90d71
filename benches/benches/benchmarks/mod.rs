pub mod format;
pub mod forward;
pub mod sampler;
