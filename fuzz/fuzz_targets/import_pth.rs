//! Any byte string given to the `.pth` reader (zip + restricted unpickler): never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = srpo_model_format::import::read_pth(std::path::Path::new("fuzz.pth"), data);
});
