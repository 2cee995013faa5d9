//! The fast native learner: a checked GEMM front, the MLP with its backward pass and
//! optimisers, and the DQN.

pub mod dqn;
pub mod gemm;
pub mod mlp;

pub use dqn::{Dqn, DqnConfig, Experience, ReplayMemory, RewardFeatures};
pub use mlp::{Mlp, Optimiser, OptimiserKind, Workspace};
