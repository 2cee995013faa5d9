//! The worker protocol's conversions from what arrives over gRPC: a training job, a case and a
//! case's result decoded from any bytes, then turned into core types (or refused).
#![no_main]

use abs_proto::{convert, v1};
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(message) = v1::TrainIteration::decode(bytes) {
        let _ = convert::iteration_job(&message);
    }
    if let Ok(message) = v1::TrainIterationResult::decode(bytes) {
        for dimension in [0, 60, 120] {
            let _ = convert::iteration_result(message.clone(), dimension);
        }
    }
    if let Ok(message) = v1::TestCase::decode(bytes) {
        let _ = convert::case(&message);
    }
    if let Ok(message) = v1::CaseResult::decode(bytes) {
        let _ = convert::result_of_case(&message);
    }
});
