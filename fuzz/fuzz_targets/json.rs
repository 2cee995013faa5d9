//! The JSON demonstration reader, with validation: any bytes give a set or an error.
#![no_main]

use abs_core::demonstration::{self, Format, ReadOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let _ = demonstration::read(Format::Json, bytes, &ReadOptions::default());
});
