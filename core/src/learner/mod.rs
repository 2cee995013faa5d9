//! The learner: the fast native one (its compute kernels and the choice between them, a checked
//! GEMM front, the MLP with its backward pass and optimisers), the optional libtorch backend,
//! the choice between backends, and the DQN over either.

pub mod backend;
pub mod dqn;
pub mod gemm;
pub mod kernel;
pub mod mlp;
#[cfg(feature = "tch")]
pub mod torch;

pub use backend::{Backend, Device, Learner};
pub use dqn::{Dqn, DqnConfig, Experience, ReplayMemory, RewardFeatures, StateFormat};
pub use kernel::Kernel;
pub use mlp::{Mlp, Optimiser, OptimiserKind, Workspace};
