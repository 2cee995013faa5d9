//! The command-line commands apart from the coordinator: demonstration files, train and
//! evaluate, the reproduce protocol and its report, and the benchmarks.

pub mod bench;
pub mod commands;
pub mod reproduce;
