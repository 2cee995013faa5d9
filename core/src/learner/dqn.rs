//! The DQN of docs/method.md §8: online and target networks, a replay memory, Huber loss, ε-greedy
//! exploration, and one gradient step per environment step.
//!
//! Transitions carry two flags: `terminal` (the absorbing lost state: no bootstrap) and
//! time-limit truncation, which is not stored as terminal at all (the next state's value is
//! bootstrapped), so the two are never confused.
//!
//! Each stored transition also keeps how its reward follows from the reward weights
//! ([`RewardFeatures`]), so that when the weights change between IRL iterations the whole
//! memory is relabelled ([`Dqn::relabel`]) and a warm-started learner trains on the current
//! reward only, never on the rewards of earlier iterations.

use serde::{Deserialize, Serialize};

use super::backend::Learner;
use super::mlp::{Mlp, Optimiser, OptimiserKind, Workspace};
use crate::random::Rng;

pub use super::mlp::argmax;

/// DQN settings; defaults are the paper's where it gives them (docs/method.md §8) and marked
/// [choice] where it does not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DqnConfig {
    /// Hidden layer sizes; empty means the task's default (100, 50 or 300, 300).
    pub hidden: Vec<usize>,
    /// Replay memory capacity (100,000).
    pub replay_capacity: usize,
    /// Mini-batch size (32).
    pub batch_size: usize,
    /// Discount (0.99).
    pub discount: f64,
    /// Learning rate (0.00025).
    pub learning_rate: f64,
    /// Initial ε (1.0).
    pub epsilon_start: f64,
    /// Floor of ε (0.05).
    pub epsilon_floor: f64,
    /// ε is multiplied by this after every episode (0.995).
    pub epsilon_decay: f64,
    /// DQN episodes per IRL iteration (100).
    pub episodes: usize,
    /// [choice] Gradient steps between target-network copies (500).
    pub target_sync: usize,
    /// [choice] Transitions collected before learning starts (500).
    pub warm_up: usize,
    /// [choice] Adam or RMSprop.
    pub optimiser: OptimiserKind,
    /// [choice] Huber loss threshold (1.0).
    pub huber_delta: f64,
    /// [choice] Gradient steps per environment step (1).
    pub updates_per_step: usize,
    /// [choice] Double DQN targets (off: the paper's plain DQN).
    pub double: bool,
    /// [choice] Clamp every bootstrapped target to the values a return can take under the
    /// iteration's reward (off: the paper's plain DQN). The reward of a step lies between the
    /// sums over φ's blocks of their lowest and highest weights, so every return of the
    /// horizon lies within those times the horizon's discounted mass (and 0): a target outside
    /// is an estimate's error, and clamping it keeps such errors from compounding through the
    /// bootstrap.
    pub clip_targets: bool,
    /// [choice] The share of a warm-started network that is kept (1: the plain warm start). Below
    /// 1, each warm start mixes the learner's network with a fresh one, `keep · θ + (1 − keep) ·
    /// θ_fresh` ("shrink and perturb", Ash & Adams 2020), copies it to the target network and
    /// restarts the optimiser, keeping the replay memory: a learner trained on many earlier
    /// rewards regains the plasticity a fresh one has without forgetting what it has seen.
    pub warm_start_keep: f64,
}

impl Default for DqnConfig {
    fn default() -> Self {
        DqnConfig {
            hidden: Vec::new(),
            replay_capacity: 100_000,
            batch_size: 32,
            discount: 0.99,
            learning_rate: 0.00025,
            epsilon_start: 1.0,
            epsilon_floor: 0.05,
            epsilon_decay: 0.995,
            episodes: 100,
            target_sync: 500,
            warm_up: 500,
            optimiser: OptimiserKind::Adam,
            huber_delta: 1.0,
            updates_per_step: 1,
            double: false,
            clip_targets: false,
            warm_start_keep: 1.0,
        }
    }
}

/// How a transition's reward follows from the reward weights w: `scale · Σ w[i]` over the
/// `active` entries of a binary φ (at most two: one per block of docs/method.md §5), so that a
/// stored transition can be relabelled when w changes. The scale is 1 for an ordinary step and the
/// remaining horizon's discounted mass for the step into the absorbing lost state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardFeatures {
    active: [u16; MAX_ACTIVE],
    scale: f32,
}

/// Most entries a binary φ has set: one per block.
const MAX_ACTIVE: usize = 2;
/// An unused slot of [`RewardFeatures::active`].
const INACTIVE: u16 = u16::MAX;

impl RewardFeatures {
    /// A transition whose reward cannot be recomputed (random transitions in benchmarks and
    /// tests, or a learner state saved before rewards could be): relabelling keeps its reward.
    pub const UNKNOWN: RewardFeatures =
        RewardFeatures { active: [INACTIVE; MAX_ACTIVE], scale: 0.0 };

    /// The features of a binary `phi` scaled by `scale`; `None` unless every entry is 0 or 1,
    /// at most two are 1 and φ is shorter than 65,535 entries.
    pub fn new(phi: &[f64], scale: f64) -> Option<RewardFeatures> {
        if phi.len() >= usize::from(INACTIVE) {
            return None;
        }
        let mut active = [INACTIVE; MAX_ACTIVE];
        let mut count = 0;
        for (index, value) in phi.iter().enumerate() {
            if *value == 1.0 {
                *active.get_mut(count)? = index as u16;
                count += 1;
            } else if *value != 0.0 {
                return None;
            }
        }
        Some(RewardFeatures { active, scale: scale as f32 })
    }

    /// Whether the reward can be recomputed from weights.
    pub fn is_known(&self) -> bool {
        *self != RewardFeatures::UNKNOWN
    }

    /// The reward under `weights`; `None` for [`RewardFeatures::UNKNOWN`] or when an active
    /// entry lies outside `weights`.
    pub fn reward(&self, weights: &[f64]) -> Option<f64> {
        if !self.is_known() {
            return None;
        }
        let mut sum = 0.0;
        for index in self.active.iter().filter(|i| **i != INACTIVE) {
            sum += weights.get(usize::from(*index))?;
        }
        Some(f64::from(self.scale) * sum)
    }
}

/// One transition, as the learner is given it.
#[derive(Debug, Clone, Copy)]
pub struct Experience<'a> {
    /// The state acted in.
    pub state: &'a [f32],
    /// The action taken.
    pub action: usize,
    /// Its reward.
    pub reward: f32,
    /// How the reward follows from the reward weights.
    pub features: RewardFeatures,
    /// The state reached.
    pub next_state: &'a [f32],
    /// Whether that state is absorbing (no bootstrap).
    pub terminal: bool,
}

/// A ring buffer of transitions, allocated once.
#[derive(Debug, Clone)]
pub struct ReplayMemory {
    width: usize,
    capacity: usize,
    states: Vec<f32>,
    next_states: Vec<f32>,
    actions: Vec<u32>,
    rewards: Vec<f32>,
    features: Vec<RewardFeatures>,
    terminal: Vec<bool>,
    next: usize,
    len: usize,
    /// Transitions pushed since the memory was made or restored (not part of the saved state:
    /// what a delta carries, [`Dqn::to_delta`]).
    appended: usize,
    /// The weights of the last relabelling since the memory was made or restored (not part of
    /// the saved state).
    relabelled: Option<Vec<f64>>,
}

impl ReplayMemory {
    /// Room for `capacity` transitions of `width`-wide states.
    pub fn new(width: usize, capacity: usize) -> ReplayMemory {
        let capacity = capacity.max(1);
        ReplayMemory {
            width,
            capacity,
            states: vec![0.0; width * capacity],
            next_states: vec![0.0; width * capacity],
            actions: vec![0; capacity],
            rewards: vec![0.0; capacity],
            features: vec![RewardFeatures::UNKNOWN; capacity],
            terminal: vec![false; capacity],
            next: 0,
            len: 0,
            appended: 0,
            relabelled: None,
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether it holds nothing.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Store one transition, overwriting the oldest when full.
    pub fn push(&mut self, experience: &Experience<'_>) {
        let slot = self.next;
        let range = slot * self.width..(slot + 1) * self.width;
        self.states[range.clone()].copy_from_slice(experience.state);
        self.next_states[range].copy_from_slice(experience.next_state);
        self.actions[slot] = experience.action as u32;
        self.rewards[slot] = experience.reward;
        self.features[slot] = experience.features;
        self.terminal[slot] = experience.terminal;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.appended = self.appended.saturating_add(1);
    }

    /// The stored rewards, oldest slot first (slot order, not age order once full).
    pub fn rewards(&self) -> &[f32] {
        &self.rewards[..self.len]
    }

    /// Recompute every stored reward whose features are known for the weights `weights`;
    /// returns how many were recomputed.
    pub fn relabel(&mut self, weights: &[f64]) -> usize {
        self.relabelled = Some(weights.to_vec());
        let mut relabelled = 0;
        for (reward, features) in self.rewards[..self.len].iter_mut().zip(&self.features) {
            if let Some(value) = features.reward(weights) {
                *reward = value as f32;
                relabelled += 1;
            }
        }
        relabelled
    }
}

/// The native learner's networks, optimiser and scratch space.
#[derive(Debug, Clone)]
struct Native {
    online: Mlp,
    target: Mlp,
    optimiser: Optimiser,
    chosen: Vec<usize>,
    output_gradient: Vec<f32>,
    online_workspace: Workspace,
    target_workspace: Workspace,
    act_workspace: Workspace,
}

impl Native {
    fn new(config: &DqnConfig, online: Mlp, target: Mlp) -> Native {
        let batch = config.batch_size.max(1);
        Native {
            optimiser: Optimiser::new(config.optimiser, config.learning_rate as f32, &online),
            chosen: vec![0; batch],
            output_gradient: vec![0.0; batch * online.outputs()],
            online_workspace: Workspace::new(&online, batch),
            target_workspace: Workspace::new(&online, batch),
            act_workspace: Workspace::new(&online, 1),
            target,
            online,
        }
    }

    fn greedy(&mut self, state: &[f32]) -> usize {
        argmax(self.online.forward(state, 1, &mut self.act_workspace))
    }

    fn bootstrap(&mut self, next_states: &[f32], batch: usize, double: bool, out: &mut [f32]) {
        let actions = self.online.outputs();
        if double {
            // Double DQN: the online network picks the action, the target network values it.
            let online_next = self.online.forward(next_states, batch, &mut self.online_workspace);
            for (chosen, values) in self.chosen.iter_mut().zip(online_next.chunks_exact(actions)) {
                *chosen = argmax(values);
            }
        }
        let next_q = self.target.forward(next_states, batch, &mut self.target_workspace);
        for (row, values) in next_q.chunks_exact(actions).enumerate().take(batch) {
            out[row] = if double {
                values[self.chosen[row]]
            } else {
                values.iter().copied().fold(f32::NEG_INFINITY, f32::max)
            };
        }
    }

    fn step(
        &mut self,
        states: &[f32],
        batch: usize,
        chosen: &[usize],
        targets: &[f32],
        delta: f32,
    ) -> f32 {
        let actions = self.online.outputs();
        let q = self.online.forward(states, batch, &mut self.online_workspace);
        let mut loss = 0.0f32;
        self.output_gradient.fill(0.0);
        for row in 0..batch {
            let action = chosen[row];
            let error = q[row * actions + action] - targets[row];
            let magnitude = error.abs();
            loss += if magnitude <= delta {
                0.5 * error * error
            } else {
                delta * (magnitude - 0.5 * delta)
            };
            self.output_gradient[row * actions + action] =
                error.clamp(-delta, delta) / batch as f32;
        }
        self.online.backward_and_step(
            states,
            batch,
            &self.output_gradient,
            &mut self.online_workspace,
            &mut self.optimiser,
        );
        loss / batch as f32
    }
}

/// Where the networks live: the native learner, or libtorch.
#[derive(Debug, Clone)]
enum Networks {
    Native(Box<Native>),
    #[cfg(feature = "tch")]
    Torch(Box<super::torch::TorchNetworks>),
}

/// The learner: networks, optimiser, replay memory and the scratch space for an update, on the
/// native backend or (with `--features tch`) on libtorch ([`Dqn::on`]).
#[derive(Debug, Clone)]
pub struct Dqn {
    config: DqnConfig,
    networks: Networks,
    sizes: Vec<usize>,
    memory: ReplayMemory,
    updates: u64,
    batch_states: Vec<f32>,
    batch_next_states: Vec<f32>,
    batch_actions: Vec<usize>,
    batch_rewards: Vec<f32>,
    batch_terminal: Vec<bool>,
    bootstrap: Vec<f32>,
    targets: Vec<f32>,
    /// With `clip_targets`, the range targets are clamped to (set for each iteration's reward
    /// by [`Dqn::set_value_range`]; not part of the saved state).
    value_range: Option<(f32, f32)>,
}

impl Dqn {
    /// A native learner with a fresh network of `sizes` (inputs, hidden..., actions).
    pub fn new(config: DqnConfig, sizes: &[usize], rng: &mut Rng) -> Dqn {
        Dqn::from_network(config, Mlp::new(sizes, rng))
    }

    /// A native learner starting from `network` (warm start).
    pub fn from_network(config: DqnConfig, network: Mlp) -> Dqn {
        let native = Native::new(&config, network.clone(), network);
        Dqn::with_native(config, native)
    }

    fn with_native(config: DqnConfig, native: Native) -> Dqn {
        let batch = config.batch_size.max(1);
        let inputs = native.online.inputs();
        Dqn {
            memory: ReplayMemory::new(inputs, config.replay_capacity),
            sizes: native.online.sizes().to_vec(),
            networks: Networks::Native(Box::new(native)),
            updates: 0,
            batch_states: vec![0.0; batch * inputs],
            batch_next_states: vec![0.0; batch * inputs],
            batch_actions: vec![0; batch],
            batch_rewards: vec![0.0; batch],
            batch_terminal: vec![false; batch],
            bootstrap: vec![0.0; batch],
            targets: vec![0.0; batch],
            value_range: None,
            config,
        }
    }

    /// The range every target is clamped to when the settings ask for `clip_targets` (none:
    /// no clamping).
    pub fn set_value_range(&mut self, range: Option<(f32, f32)>) {
        self.value_range = range.filter(|(low, high)| low <= high);
    }

    /// The same learner — networks, optimiser moments, replay memory, update count — moved to
    /// `learner`'s backend and device (unchanged if it is there already).
    pub fn on(self, learner: Learner) -> Dqn {
        if self.learner_kind() == learner {
            return self;
        }
        let (online, target, (first, second, steps)) = self.parts();
        let mut dqn = self;
        dqn.networks = match learner {
            Learner::Native => {
                let mut native = Native::new(&dqn.config, online, target);
                native.optimiser.restore(first, second, steps);
                Networks::Native(Box::new(native))
            }
            #[cfg(feature = "tch")]
            Learner::Tch(device) => Networks::Torch(Box::new(super::torch::TorchNetworks::new(
                device,
                &online,
                &target,
                (&first, &second, steps),
                dqn.config.optimiser,
                dqn.config.learning_rate,
            ))),
            #[cfg(not(feature = "tch"))]
            Learner::Tch(_) => unreachable!("a tch learner resolves only in a build with tch"),
        };
        dqn
    }

    /// The same learner with its online network mixed with `fresh`: `keep · θ + (1 − keep) ·
    /// θ_fresh` ([`DqnConfig::warm_start_keep`]), copied to the target network, on a restarted
    /// optimiser; the replay memory and update count are kept, and so are the backend and device.
    ///
    /// # Panics
    /// If `fresh` has other layer sizes than the learner's network.
    pub fn shrunk_towards(self, fresh: &Mlp, keep: f64) -> Dqn {
        assert_eq!(fresh.sizes(), &self.sizes[..], "a fresh network of another shape");
        let on = self.learner_kind();
        let mut online = self.network();
        let keep = keep as f32;
        for (value, fresh) in online.parameters_mut().iter_mut().zip(fresh.parameters()) {
            *value = keep * *value + (1.0 - keep) * fresh;
        }
        let mut dqn = self;
        dqn.networks = Networks::Native(Box::new(Native::new(&dqn.config, online.clone(), online)));
        dqn.on(on)
    }

    /// The backend and device the learner computes on.
    pub fn learner_kind(&self) -> Learner {
        match &self.networks {
            Networks::Native(_) => Learner::Native,
            #[cfg(feature = "tch")]
            Networks::Torch(torch) => Learner::Tch(torch.device()),
        }
    }

    /// Online and target networks and the optimiser's moments, in the native layout.
    fn parts(&self) -> (Mlp, Mlp, (Vec<f32>, Vec<f32>, u64)) {
        match &self.networks {
            Networks::Native(native) => {
                let (first, second, steps) = native.optimiser.moments();
                (
                    native.online.clone(),
                    native.target.clone(),
                    (first.to_vec(), second.to_vec(), steps),
                )
            }
            #[cfg(feature = "tch")]
            Networks::Torch(torch) => (torch.online(), torch.target(), torch.moments()),
        }
    }

    /// The settings.
    pub fn config(&self) -> &DqnConfig {
        &self.config
    }

    /// The online network (a copy, in the native layout, whatever the backend).
    pub fn network(&self) -> Mlp {
        match &self.networks {
            Networks::Native(native) => native.online.clone(),
            #[cfg(feature = "tch")]
            Networks::Torch(torch) => torch.online(),
        }
    }

    /// The replay memory.
    pub fn memory(&self) -> &ReplayMemory {
        &self.memory
    }

    /// Gradient steps taken.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The greedy action for `state`.
    pub fn greedy(&mut self, state: &[f32]) -> usize {
        match &mut self.networks {
            Networks::Native(native) => native.greedy(state),
            #[cfg(feature = "tch")]
            Networks::Torch(torch) => torch.greedy(state),
        }
    }

    /// The online network's action values for `rows` states (rows × actions).
    pub fn q_values(&mut self, states: &[f32], rows: usize) -> Vec<f32> {
        match &mut self.networks {
            Networks::Native(native) => {
                let mut workspace = Workspace::new(&native.online, rows);
                native.online.forward(states, rows, &mut workspace).to_vec()
            }
            #[cfg(feature = "tch")]
            Networks::Torch(torch) => torch.q_values(states, rows),
        }
    }

    /// ε-greedy action for `state`.
    pub fn act(&mut self, state: &[f32], epsilon: f64, rng: &mut Rng) -> usize {
        let actions = self.sizes[self.sizes.len() - 1];
        if rng.chance(epsilon) { rng.below(actions) } else { self.greedy(state) }
    }

    /// Store a transition and, past the warm-up, take the configured gradient steps; returns
    /// the last step's mean loss, if any.
    pub fn observe(&mut self, experience: &Experience<'_>, rng: &mut Rng) -> Option<f32> {
        self.memory.push(experience);
        if self.memory.len() < self.config.warm_up.max(self.config.batch_size) {
            return None;
        }
        let mut loss = None;
        for _ in 0..self.config.updates_per_step {
            loss = Some(self.update(rng));
        }
        loss
    }

    /// Store a transition without learning (to fill the memory, e.g. in benchmarks).
    pub fn observe_only(&mut self, experience: &Experience<'_>) {
        self.memory.push(experience);
    }

    /// Recompute the stored rewards for new reward weights (see [`ReplayMemory::relabel`]);
    /// returns how many were recomputed.
    pub fn relabel(&mut self, weights: &[f64]) -> usize {
        self.memory.relabel(weights)
    }

    /// One gradient step on a mini-batch sampled uniformly from the replay memory; returns the
    /// batch's mean Huber loss.
    pub fn update(&mut self, rng: &mut Rng) -> f32 {
        let batch = self.config.batch_size;
        let width = self.memory.width;
        for row in 0..batch {
            let index = rng.below(self.memory.len.max(1));
            let source = index * width..(index + 1) * width;
            let target = row * width..(row + 1) * width;
            self.batch_states[target.clone()].copy_from_slice(&self.memory.states[source.clone()]);
            self.batch_next_states[target].copy_from_slice(&self.memory.next_states[source]);
            self.batch_actions[row] = self.memory.actions[index] as usize;
            self.batch_rewards[row] = self.memory.rewards[index];
            self.batch_terminal[row] = self.memory.terminal[index];
        }
        self.step_on_batch()
    }

    /// One gradient step on the batch in the batch buffers.
    fn step_on_batch(&mut self) -> f32 {
        let batch = self.config.batch_size;
        let discount = self.config.discount as f32;
        let double = self.config.double;
        match &mut self.networks {
            Networks::Native(native) => {
                native.bootstrap(&self.batch_next_states, batch, double, &mut self.bootstrap);
            }
            #[cfg(feature = "tch")]
            Networks::Torch(torch) => {
                torch.bootstrap(&self.batch_next_states, batch, double, &mut self.bootstrap);
            }
        }
        for row in 0..batch {
            self.targets[row] = self.batch_rewards[row]
                + if self.batch_terminal[row] { 0.0 } else { discount * self.bootstrap[row] };
        }
        if self.config.clip_targets
            && let Some((low, high)) = self.value_range
        {
            for target in &mut self.targets[..batch] {
                *target = target.clamp(low, high);
            }
        }
        let delta = self.config.huber_delta;
        let loss = match &mut self.networks {
            Networks::Native(native) => native.step(
                &self.batch_states,
                batch,
                &self.batch_actions,
                &self.targets,
                delta as f32,
            ),
            #[cfg(feature = "tch")]
            Networks::Torch(torch) => {
                torch.step(&self.batch_states, batch, &self.batch_actions, &self.targets, delta)
            }
        };
        self.updates += 1;
        if self.config.target_sync > 0
            && self.updates.is_multiple_of(self.config.target_sync as u64)
        {
            match &mut self.networks {
                Networks::Native(native) => native.target.copy_from(&native.online),
                #[cfg(feature = "tch")]
                Networks::Torch(torch) => torch.sync_target(),
            }
        }
        loss
    }

    /// One gradient step on a given batch (states, actions, rewards, next states, terminal
    /// flags; `batch_size` rows), as [`Dqn::update`] takes on a sampled one. For checking one
    /// backend against another on the same batches.
    pub fn update_on(
        &mut self,
        states: &[f32],
        actions: &[usize],
        rewards: &[f32],
        next_states: &[f32],
        terminal: &[bool],
    ) -> f32 {
        let batch = self.config.batch_size;
        let width = self.memory.width;
        assert!(
            states.len() == batch * width
                && next_states.len() == batch * width
                && actions.len() == batch
                && rewards.len() == batch
                && terminal.len() == batch,
            "a batch of {batch} rows of width {width}"
        );
        self.batch_states.copy_from_slice(states);
        self.batch_next_states.copy_from_slice(next_states);
        self.batch_actions.copy_from_slice(actions);
        self.batch_rewards.copy_from_slice(rewards);
        self.batch_terminal.copy_from_slice(terminal);
        self.step_on_batch()
    }
}

mod state;
pub use state::{
    DQN_DELTA_VERSION, DQN_STATE_VERSION, DeltaSummary, StateError, StateFormat, delta_pays,
};
