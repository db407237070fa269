//! The policy loading path: arbitrary bytes as an ONNX policy file (`Policy::from_bytes`, what
//! `Policy::load` does with the file's bytes), and one action if it loads.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use policy::Policy;

fuzz_target!(|data: &[u8]| {
    if let Ok(policy) = Policy::from_bytes(data, Path::new("fuzz.onnx")) {
        let n = policy.contract().layout.n_values();
        let _ = policy.act(&vec![0.5; n]);
    }
});
