//! Any byte string given to the model-file parser: an error or a valid model, never a panic,
//! and a valid model always serialises and parses back to itself.
#![no_main]

use libfuzzer_sys::fuzz_target;
use srpo_model_format::ModelFile;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = ModelFile::parse(data) {
        let again = m.to_bytes().expect("a parsed model serialises");
        let back = ModelFile::parse(&again).expect("a serialised model parses");
        assert_eq!(back.policy, m.policy);
    }
});
