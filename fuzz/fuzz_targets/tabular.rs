//! The CSV and NPZ demonstration readers (NPZ: a zip archive of .npy arrays), for each task:
//! the first byte picks the task (its low two bits) and the format (the next bit).
#![no_main]

use abs_core::Task;
use abs_core::demonstration::{self, Format, ReadOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let Some((pick, rest)) = bytes.split_first() else { return };
    let task = Task::ALL[usize::from(*pick & 3)];
    let format = if *pick & 4 == 0 { Format::Csv } else { Format::Npz };
    let options = ReadOptions { task: Some(task), ..ReadOptions::default() };
    let _ = demonstration::read(format, rest, &options);
});
