//! The worker library and its run loop (`abs worker --coordinator URL`): claims DQN-training
//! and evaluation jobs from the coordinator and runs them with `abs-core` on blocking threads.
//!
//! The run loop arrives with the experiment service; until then this crate only reserves its
//! place in the workspace layout.
