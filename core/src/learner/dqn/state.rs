//! The learner's saved state (`abs-dqn-state`): everything an iteration warm-starts from, so
//! that it runs on another machine exactly as it would in process; and its delta
//! (`abs-dqn-delta`): what one iteration changed — the networks, the optimiser, the
//! transitions it appended and the weights it relabelled the memory for — which composes onto
//! the state the iteration started from to give the state it ended with, byte for byte
//! (docs/service.md "Learner states").

use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

use super::*;

/// Version of the learner-state layout written by [`Dqn::to_bytes`]. Version 2 added the
/// replay memory's reward features; version 1 states still load, their transitions keeping
/// the rewards they were stored with.
pub const DQN_STATE_VERSION: u32 = 2;

/// Version of the delta layout written by [`Dqn::to_delta`].
pub const DQN_DELTA_VERSION: u32 = 1;

/// Whether an iteration's delta (`delta` bytes) is worth sending and storing in place of its
/// whole state (`whole` bytes): when it is at most half the size. A delta saves its bytes once
/// but is read again whenever its chain is composed (a worker that lacks the state, a chain
/// made whole), so one nearly as large as the state it stands for costs more than it saves —
/// the 1,000-transition climb learner's 93 kB against 122 kB, where the combined learner's
/// 2.4 MB against 8.1 MB pays.
pub fn delta_pays(delta: usize, whole: usize) -> bool {
    delta.saturating_mul(2) <= whole
}

/// What can be wrong with a saved learner state.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("learner state: {0}")]
pub struct StateError(String);

fn error(message: impl Into<String>) -> StateError {
    StateError(message.into())
}

/// The two layouts a learner is saved in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateFormat {
    /// The whole state (`abs-dqn-state`).
    State,
    /// What one iteration changed (`abs-dqn-delta`).
    Delta,
}

impl StateFormat {
    fn name(self) -> &'static str {
        match self {
            StateFormat::State => "abs-dqn-state",
            StateFormat::Delta => "abs-dqn-delta",
        }
    }
}

/// The `state` header of a saved learner, without reading its tensors.
fn header_of(bytes: &[u8]) -> Result<serde_json::Value, StateError> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| error(e.to_string()))?;
    let metadata = header.metadata().clone().unwrap_or_default();
    metadata
        .get("state")
        .and_then(|text| serde_json::from_str(text).ok())
        .ok_or_else(|| error("no state in the metadata"))
}

/// A saved learner's tensors and its `state` header, once it reads as `format` of a known
/// version saved with `config`.
fn read<'a>(
    config: &DqnConfig,
    bytes: &'a [u8],
    format: StateFormat,
) -> Result<(SafeTensors<'a>, serde_json::Value), StateError> {
    let tensors = SafeTensors::deserialize(bytes).map_err(|e| error(e.to_string()))?;
    let header = header_of(bytes)?;
    if header["format"] != format.name() {
        return Err(error(format!("not an {} file", format.name())));
    }
    let version = header["format_version"].as_u64();
    match format {
        StateFormat::State if !matches!(version, Some(1 | 2)) => {
            return Err(error(format!(
                "format_version {} is not 1 or {DQN_STATE_VERSION}",
                header["format_version"]
            )));
        }
        StateFormat::Delta if version != Some(u64::from(DQN_DELTA_VERSION)) => {
            return Err(error(format!(
                "format_version {} is not {DQN_DELTA_VERSION}",
                header["format_version"]
            )));
        }
        _ => {}
    }
    let saved: DqnConfig = serde_json::from_value(header["config"].clone())
        .map_err(|e| error(format!("config: {e}")))?;
    if saved != *config {
        return Err(error("saved with another DQN configuration"));
    }
    Ok((tensors, header))
}

fn f32_le(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

/// One tensor to write: its name, type, shape and little-endian bytes.
type Buffer = (&'static str, Dtype, Vec<usize>, Vec<u8>);

/// The tensors of the replay memory's transitions in `slots`, in that order.
fn replay_buffers(
    memory: &ReplayMemory,
    slots: impl Iterator<Item = usize> + Clone,
) -> Vec<Buffer> {
    let width = memory.width;
    let rows = slots.clone().count();
    let rows_of = |values: &[f32]| -> Vec<u8> {
        let mut out = Vec::with_capacity(rows * width * 4);
        for slot in slots.clone() {
            for value in &values[slot * width..(slot + 1) * width] {
                out.extend_from_slice(&value.to_le_bytes());
            }
        }
        out
    };
    let (mut actions, mut rewards, mut terminal, mut active, mut scales) = (
        Vec::with_capacity(rows * 4),
        Vec::with_capacity(rows * 4),
        Vec::with_capacity(rows),
        Vec::with_capacity(rows * MAX_ACTIVE * 2),
        Vec::with_capacity(rows * 4),
    );
    for slot in slots.clone() {
        actions.extend_from_slice(&memory.actions[slot].to_le_bytes());
        rewards.extend_from_slice(&memory.rewards[slot].to_le_bytes());
        terminal.push(u8::from(memory.terminal[slot]));
        for index in memory.features[slot].active {
            active.extend_from_slice(&index.to_le_bytes());
        }
        scales.extend_from_slice(&memory.features[slot].scale.to_le_bytes());
    }
    vec![
        ("replay.states", Dtype::F32, vec![rows, width], rows_of(&memory.states)),
        ("replay.next_states", Dtype::F32, vec![rows, width], rows_of(&memory.next_states)),
        ("replay.actions", Dtype::U32, vec![rows], actions),
        ("replay.rewards", Dtype::F32, vec![rows], rewards),
        ("replay.terminal", Dtype::U8, vec![rows], terminal),
        ("replay.reward_features", Dtype::U16, vec![rows, MAX_ACTIVE], active),
        ("replay.reward_scales", Dtype::F32, vec![rows], scales),
    ]
}

/// The safetensors bytes of `buffers` with `header` as the one metadata entry (so the bytes do
/// not depend on a hash map's order).
fn serialize(buffers: &[Buffer], header: &serde_json::Value) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = buffers
        .iter()
        .filter_map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes).ok().map(|v| ((*name).to_owned(), v))
        })
        .collect();
    let metadata = std::collections::HashMap::from([("state".to_owned(), header.to_string())]);
    // Every view was built from a buffer of exactly its shape's size, so this cannot fail.
    safetensors::serialize(views, Some(metadata)).unwrap_or_default()
}

/// The checks a saved learner's tensors must pass, in place (no copy of its megabytes).
struct Tensors<'a>(&'a SafeTensors<'a>);

impl Tensors<'_> {
    fn raw(&self, name: &str, dtype: Dtype, elements: usize) -> Result<&[u8], StateError> {
        let view = self.0.tensor(name).map_err(|_| error(format!("no tensor {name}")))?;
        let size = match dtype {
            Dtype::U8 => 1,
            Dtype::U16 => 2,
            _ => 4,
        };
        if view.dtype() != dtype || view.data().len() != elements * size {
            return Err(error(format!(
                "tensor {name} is {:?} of {} bytes, expected {dtype:?} of {elements} values",
                view.dtype(),
                view.data().len()
            )));
        }
        Ok(view.data())
    }

    fn finite(&self, name: &str, elements: usize) -> Result<(), StateError> {
        let data = self.raw(name, Dtype::F32, elements)?;
        if data.chunks_exact(4).all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()) {
            Ok(())
        } else {
            Err(error(format!("{name} holds a number that is not finite")))
        }
    }

    /// Rows of the replay tensors (read off the rewards).
    fn rows(&self) -> Result<usize, StateError> {
        Ok(self
            .0
            .tensor("replay.rewards")
            .map_err(|_| error("no tensor replay.rewards"))?
            .data()
            .len()
            / 4)
    }

    /// The networks and optimiser moments fit `sizes` and hold finite numbers.
    fn check_networks(&self, sizes: &[usize]) -> Result<(), StateError> {
        let parameters: usize = sizes.windows(2).map(|pair| pair[0] * pair[1] + pair[1]).sum();
        for name in ["online", "target", "optimiser.first_moment", "optimiser.second_moment"] {
            self.finite(name, parameters)?;
        }
        Ok(())
    }

    /// `rows` transitions of `width`-wide states, every number finite and every action one of
    /// the network's `outputs`; `features`: whether the reward features are there (version 1
    /// states have none).
    fn check_transitions(
        &self,
        rows: usize,
        width: usize,
        outputs: usize,
        features: bool,
    ) -> Result<(), StateError> {
        self.finite("replay.states", rows * width)?;
        self.finite("replay.next_states", rows * width)?;
        self.finite("replay.rewards", rows)?;
        let actions = self.raw("replay.actions", Dtype::U32, rows)?;
        if actions
            .chunks_exact(4)
            .any(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize >= outputs)
        {
            return Err(error("replay memory holds an action outside the network"));
        }
        self.raw("replay.terminal", Dtype::U8, rows)?;
        if features {
            self.raw("replay.reward_features", Dtype::U16, rows * MAX_ACTIVE)?;
            self.finite("replay.reward_scales", rows)?;
        }
        Ok(())
    }

    fn typed(&self, name: &str, dtype: Dtype) -> Result<&[u8], StateError> {
        let view = self.0.tensor(name).map_err(|_| error(format!("no tensor {name}")))?;
        if view.dtype() != dtype {
            return Err(error(format!("tensor {name} is {:?}, expected {dtype:?}", view.dtype())));
        }
        Ok(view.data())
    }

    fn floats(&self, name: &str) -> Result<Vec<f32>, StateError> {
        Ok(f32s(self.typed(name, Dtype::F32)?))
    }

    /// The two networks and the optimiser's moments, for layer `sizes`.
    fn networks(&self, sizes: &[usize]) -> Result<(Mlp, Mlp, Vec<f32>, Vec<f32>), StateError> {
        let network = |name: &str| {
            if sizes.len() < 2 || sizes.contains(&0) {
                return Err(error(format!("bad layer sizes {sizes:?}")));
            }
            Mlp::from_parameters(sizes, self.floats(name)?)
                .ok_or_else(|| error(format!("{name} does not fit layer sizes {sizes:?}")))
        };
        let online = network("online")?;
        let target = network("target")?;
        let parameters = online.parameters().len();
        let first = self.floats("optimiser.first_moment")?;
        let second = self.floats("optimiser.second_moment")?;
        if first.len() != parameters || second.len() != parameters {
            return Err(error("optimiser moments do not fit the network"));
        }
        Ok((online, target, first, second))
    }

    /// The replay tensors' transitions, for states `width` wide and `outputs` actions; `features`
    /// as in [`Tensors::check_transitions`].
    fn transitions(
        &self,
        width: usize,
        outputs: usize,
        features: bool,
    ) -> Result<Transitions, StateError> {
        let states = self.floats("replay.states")?;
        let next_states = self.floats("replay.next_states")?;
        let rewards = self.floats("replay.rewards")?;
        let actions: Vec<u32> = self
            .typed("replay.actions", Dtype::U32)?
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let terminal: Vec<bool> =
            self.typed("replay.terminal", Dtype::U8)?.iter().map(|flag| *flag != 0).collect();
        let rows = rewards.len();
        let features: Vec<RewardFeatures> = if features {
            let active: Vec<u16> = self
                .typed("replay.reward_features", Dtype::U16)?
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect();
            let scales = self.floats("replay.reward_scales")?;
            if active.len() != rows * MAX_ACTIVE || scales.len() != rows {
                return Err(error("replay reward features do not fit the memory"));
            }
            active
                .chunks_exact(MAX_ACTIVE)
                .zip(scales)
                .map(|(indices, scale)| RewardFeatures {
                    active: indices.try_into().unwrap_or([INACTIVE; MAX_ACTIVE]),
                    scale,
                })
                .collect()
        } else {
            vec![RewardFeatures::UNKNOWN; rows]
        };
        if states.len() != rows * width
            || next_states.len() != rows * width
            || actions.len() != rows
            || terminal.len() != rows
        {
            return Err(error("replay memory does not fit the configuration"));
        }
        if actions.iter().any(|a| *a as usize >= outputs) {
            return Err(error("replay memory holds an action outside the network"));
        }
        Ok(Transitions { states, next_states, actions, rewards, terminal, features })
    }
}

/// Transitions read from a saved learner, oldest first.
struct Transitions {
    states: Vec<f32>,
    next_states: Vec<f32>,
    actions: Vec<u32>,
    rewards: Vec<f32>,
    terminal: Vec<bool>,
    features: Vec<RewardFeatures>,
}

fn number(header: &serde_json::Value, key: &str) -> Result<u64, StateError> {
    header[key].as_u64().ok_or_else(|| error(format!("{key} is not a number")))
}

fn layer_sizes(header: &serde_json::Value) -> Result<Vec<usize>, StateError> {
    serde_json::from_value(header["layer_sizes"].clone())
        .map_err(|e| error(format!("layer_sizes: {e}")))
}

/// What [`Dqn::check_delta`] found in a delta.
#[derive(Debug, Clone, PartialEq)]
pub struct DeltaSummary {
    /// Transitions it appends to the replay memory.
    pub appended: usize,
    /// The weights it relabels the memory for first (none: it keeps the stored rewards).
    pub relabelled: Option<Vec<f64>>,
}

impl Dqn {
    /// The networks, optimiser moments and the header entries every layout shares.
    fn network_buffers(&self) -> (Vec<Buffer>, serde_json::Value) {
        let (online, target, (first, second, steps)) = self.parts();
        let parameters = online.parameters().len();
        let buffers = vec![
            ("online", Dtype::F32, vec![parameters], f32_le(online.parameters())),
            ("target", Dtype::F32, vec![parameters], f32_le(target.parameters())),
            ("optimiser.first_moment", Dtype::F32, vec![parameters], f32_le(&first)),
            ("optimiser.second_moment", Dtype::F32, vec![parameters], f32_le(&second)),
        ];
        let header = serde_json::json!({
            "layer_sizes": online.sizes(),
            "config": self.config,
            "optimiser_steps": steps,
            "updates": self.updates,
        });
        (buffers, header)
    }

    /// The learner's whole state — online and target networks, optimiser moments and step
    /// count, the replay memory's filled part, the update count — as safetensors bytes, so an
    /// iteration can warm-start from it on another machine exactly as it would in process.
    /// Scratch buffers are not part of it.
    pub fn to_bytes(&self) -> Vec<u8> {
        let memory = &self.memory;
        let (mut buffers, shared) = self.network_buffers();
        buffers.extend(replay_buffers(memory, 0..memory.len));
        let header = serde_json::json!({
            "format": StateFormat::State.name(),
            "format_version": DQN_STATE_VERSION,
            "layer_sizes": shared["layer_sizes"],
            "config": shared["config"],
            "optimiser_steps": shared["optimiser_steps"],
            "replay_next": memory.next,
            "updates": shared["updates"],
        });
        serialize(&buffers, &header)
    }

    /// What this learner changed since it was made or restored ([`Dqn::from_bytes`]): its
    /// networks, optimiser and update count as they are now, the transitions it appended
    /// (oldest first) and the weights it last relabelled the memory for. Applied to the state
    /// it was restored from ([`Dqn::apply_delta`]) it gives [`Dqn::to_bytes`] exactly. `None`
    /// when it appended more than the memory holds (the whole state is then no larger).
    pub fn to_delta(&self) -> Option<Vec<u8>> {
        let memory = &self.memory;
        let appended = memory.appended;
        if appended > memory.len {
            return None;
        }
        let capacity = memory.capacity;
        let first = (memory.next + capacity - appended % capacity) % capacity;
        let (mut buffers, shared) = self.network_buffers();
        buffers.extend(replay_buffers(memory, (0..appended).map(|i| (first + i) % capacity)));
        let header = serde_json::json!({
            "format": StateFormat::Delta.name(),
            "format_version": DQN_DELTA_VERSION,
            "layer_sizes": shared["layer_sizes"],
            "config": shared["config"],
            "optimiser_steps": shared["optimiser_steps"],
            "updates": shared["updates"],
            "appended": appended,
            "relabelled": memory.relabelled,
        });
        Some(serialize(&buffers, &header))
    }

    /// Which layout `bytes` are in, read off the header alone; `None` when they are neither.
    pub fn format_of(bytes: &[u8]) -> Option<StateFormat> {
        let header = header_of(bytes).ok()?;
        [StateFormat::State, StateFormat::Delta]
            .into_iter()
            .find(|format| header["format"] == format.name())
    }

    /// Check a learner state someone else wrote (a worker) without building it (no copy of its
    /// megabytes is made): it reads as a state saved with `config`, its networks have `sizes`
    /// (inputs, hidden..., actions), every tensor has the shape those give, its replay memory
    /// fits the configuration, its actions the network, and every number it holds — weights,
    /// optimiser moments, replay states, rewards and reward scales — is finite.
    pub fn check_state(
        config: &DqnConfig,
        sizes: &[usize],
        bytes: &[u8],
    ) -> Result<(), StateError> {
        let (tensors, header) = read(config, bytes, StateFormat::State)?;
        let tensors = Tensors(&tensors);
        check_sizes(&header, sizes)?;
        tensors.check_networks(sizes)?;
        let held = tensors.rows()?;
        let capacity = config.replay_capacity.max(1);
        let next = header["replay_next"].as_u64().unwrap_or(u64::MAX) as usize;
        if held > capacity || next >= capacity || (held < capacity && next != held % capacity) {
            return Err(error("replay memory does not fit the configuration"));
        }
        let version = header["format_version"].as_u64();
        tensors.check_transitions(held, sizes[0], sizes[sizes.len() - 1], version == Some(2))?;
        for key in ["optimiser_steps", "updates"] {
            number(&header, key)?;
        }
        Ok(())
    }

    /// Check a delta someone else wrote (a worker) as [`Dqn::check_state`] checks a state: it
    /// reads as a delta saved with `config` for networks of `sizes`, every number it holds is
    /// finite, it appends no more than the memory holds, and what it relabels the memory for
    /// is exactly `weights` (the iteration's) or nothing.
    pub fn check_delta(
        config: &DqnConfig,
        sizes: &[usize],
        weights: &[f64],
        bytes: &[u8],
    ) -> Result<DeltaSummary, StateError> {
        let (tensors, header) = read(config, bytes, StateFormat::Delta)?;
        let tensors = Tensors(&tensors);
        check_sizes(&header, sizes)?;
        tensors.check_networks(sizes)?;
        let appended = number(&header, "appended")? as usize;
        if appended > config.replay_capacity.max(1) || tensors.rows()? != appended {
            return Err(error(format!(
                "the delta appends {appended} transitions: more than the memory's {} or not \
                 the rows it holds",
                config.replay_capacity
            )));
        }
        tensors.check_transitions(appended, sizes[0], sizes[sizes.len() - 1], true)?;
        for key in ["optimiser_steps", "updates"] {
            number(&header, key)?;
        }
        let relabelled: Option<Vec<f64>> = serde_json::from_value(header["relabelled"].clone())
            .map_err(|e| error(format!("relabelled: {e}")))?;
        if let Some(those) = &relabelled
            && (those.len() != weights.len()
                || those.iter().zip(weights).any(|(a, b)| a.to_bits() != b.to_bits()))
        {
            return Err(error("the delta relabels the memory for other weights than the job's"));
        }
        Ok(DeltaSummary { appended, relabelled })
    }

    /// A native learner restored from [`Dqn::to_bytes`] (move it with [`Dqn::on`]); `config`
    /// must be the one it was saved with (the state's own copy is checked against it). The
    /// state is the same whichever backend wrote it.
    pub fn from_bytes(config: DqnConfig, bytes: &[u8]) -> Result<Dqn, StateError> {
        let (tensors, header) = read(&config, bytes, StateFormat::State)?;
        let tensors = Tensors(&tensors);
        let version = header["format_version"].as_u64();
        let sizes = layer_sizes(&header)?;
        let (online, target, first, second) = tensors.networks(&sizes)?;
        let outputs = online.outputs();
        let mut native = Native::new(&config, online, target);
        native.optimiser.restore(first, second, number(&header, "optimiser_steps")?);
        let mut dqn = Dqn::with_native(config, native);
        dqn.updates = number(&header, "updates")?;
        let memory = &mut dqn.memory;
        let width = memory.width;
        let stored = tensors.transitions(width, outputs, version != Some(1))?;
        let held = stored.rewards.len();
        let next = number(&header, "replay_next")? as usize;
        if held > memory.capacity
            || next >= memory.capacity
            || (held < memory.capacity && next != held % memory.capacity)
        {
            return Err(error("replay memory does not fit the configuration"));
        }
        memory.states[..held * width].copy_from_slice(&stored.states);
        memory.next_states[..held * width].copy_from_slice(&stored.next_states);
        memory.actions[..held].copy_from_slice(&stored.actions);
        memory.rewards[..held].copy_from_slice(&stored.rewards);
        memory.features[..held].copy_from_slice(&stored.features);
        memory.terminal[..held].copy_from_slice(&stored.terminal);
        memory.len = held;
        memory.next = next;
        Ok(dqn)
    }

    /// Apply a delta ([`Dqn::to_delta`]) of a learner restored from this one's state: the
    /// memory is relabelled for the delta's weights, its transitions appended, and the networks,
    /// optimiser and update count become the delta's. Nothing changes when the delta does not
    /// read as one saved with this learner's configuration and networks.
    pub fn apply_delta(&mut self, bytes: &[u8]) -> Result<(), StateError> {
        let (tensors, header) = read(&self.config, bytes, StateFormat::Delta)?;
        let tensors = Tensors(&tensors);
        check_sizes(&header, &self.sizes)?;
        let (online, target, first, second) = tensors.networks(&self.sizes)?;
        let stored = tensors.transitions(self.memory.width, online.outputs(), true)?;
        let appended = number(&header, "appended")? as usize;
        if appended != stored.rewards.len() || appended > self.memory.capacity {
            return Err(error("the delta's transitions do not fit the memory"));
        }
        let relabelled: Option<Vec<f64>> = serde_json::from_value(header["relabelled"].clone())
            .map_err(|e| error(format!("relabelled: {e}")))?;
        let steps = number(&header, "optimiser_steps")?;
        let updates = number(&header, "updates")?;
        let mut native = Native::new(&self.config, online, target);
        native.optimiser.restore(first, second, steps);
        self.networks = Networks::Native(Box::new(native));
        self.updates = updates;
        if let Some(weights) = relabelled {
            self.memory.relabel(&weights);
        }
        let width = self.memory.width;
        for row in 0..appended {
            self.memory.push(&Experience {
                state: &stored.states[row * width..(row + 1) * width],
                action: stored.actions[row] as usize,
                reward: stored.rewards[row],
                features: stored.features[row],
                next_state: &stored.next_states[row * width..(row + 1) * width],
                terminal: stored.terminal[row],
            });
        }
        Ok(())
    }

    /// The state `deltas` (oldest first) make of the learner state `base`, as
    /// [`Dqn::to_bytes`] writes it.
    pub fn compose(
        config: &DqnConfig,
        base: &[u8],
        deltas: &[&[u8]],
    ) -> Result<Vec<u8>, StateError> {
        let mut dqn = Dqn::from_bytes(config.clone(), base)?;
        for delta in deltas {
            dqn.apply_delta(delta)?;
        }
        Ok(dqn.to_bytes())
    }
}

fn check_sizes(header: &serde_json::Value, sizes: &[usize]) -> Result<(), StateError> {
    let saved = layer_sizes(header)?;
    if saved != sizes || sizes.len() < 2 {
        return Err(error(format!("layer sizes {saved:?}, but the job's network is {sizes:?}")));
    }
    Ok(())
}
