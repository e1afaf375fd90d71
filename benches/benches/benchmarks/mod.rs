pub mod format;
pub mod forward;
