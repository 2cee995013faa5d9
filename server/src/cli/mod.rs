//! The command-line commands apart from the coordinator: demonstration files, train and
//! evaluate, the reproduce protocol and its report, the benchmarks, and the commands that
//! talk to a running coordinator (`client`: sweeps and exports).

pub mod bench;
pub mod client;
pub mod commands;
pub mod reproduce;
