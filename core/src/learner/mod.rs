//! The fast native learner: its compute kernels and the choice between them, a checked GEMM
//! front, the MLP with its backward pass and optimisers, and the DQN.

pub mod dqn;
pub mod gemm;
pub mod kernel;
pub mod mlp;

pub use dqn::{Dqn, DqnConfig, Experience, ReplayMemory, RewardFeatures};
pub use kernel::Kernel;
pub use mlp::{Mlp, Optimiser, OptimiserKind, Workspace};
