//! The ABS domain, pure and synchronous: the UAV–UGV world, the four tasks, the synthetic
//! demonstrator, demonstration formats and evaluation metrics. No I/O beyond byte buffers.

pub mod bounds;
pub mod cancel;
pub mod config;
pub mod convergence;
pub mod demonstration;
pub mod demonstrator;
pub mod environment;
pub mod evaluation;
pub mod experiment;
pub mod features;
pub mod irl;
pub mod learner;
pub mod math;
pub mod metrics;
pub mod policy;
pub mod protocol;
pub mod random;
pub mod sim;
pub mod task;
pub mod training;
pub mod verify;

pub use task::Task;
