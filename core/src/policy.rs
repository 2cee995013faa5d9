//! A learned policy: the Q-network with what it takes to use it elsewhere (task, state layout,
//! normalisation, action table, layer sizes), saved as safetensors.
//!
//! Tensor names: `layers.{i}.weight` (outputs × inputs, f32) and `layers.{i}.bias` (outputs,
//! f32) for i = 0, 1, 2 (ReLU between layers, none after the last), and
//! `normalisation.offset`, `normalisation.scale` (state width, f32): the network's input is
//! `(state − offset) / scale`, its outputs are the Q-values of the task's actions, and the
//! policy acts greedily. Metadata (all strings): `format` (`abs-policy`), `format_version`,
//! `task`, `state_layout` (JSON list), `actions` (JSON list of names), `layer_sizes` (JSON
//! list), `activation` (`relu`), and free-form `provenance` (JSON). In PyTorch:
//! `safetensors.torch.load_file(path)` and an `nn.Sequential` of `Linear`/`ReLU` layers.
//!
//! An ensemble (`format_version` 2, `selection = "ensemble"`) holds `members` networks of the
//! same layer sizes: the first as above, the k-th (k ≥ 1) as `members.{k}.layers.{i}.weight` /
//! `.bias`; it acts greedily on the sum of their Q-values.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::environment::Normalisation;
use crate::learner::Mlp;
use crate::learner::dqn::argmax;
use crate::learner::mlp::Workspace;
use crate::task::Task;

/// Version of the policy file layout: 1 for one network; 2 for an ensemble, whose further
/// networks are stored as `members.<k>.layers.<i>.weight` / `.bias` (k from 1) beside the first's
/// `layers.<i>.*`, with `members` (how many networks in all) in the metadata. A file of one
/// network is written as version 1, byte for byte as before ensembles existed.
pub const POLICY_FORMAT_VERSION: u32 = 2;

/// Most networks one policy file may hold (an ensemble's members, the first included).
pub const MAX_MEMBERS: usize = 16;

/// A greedy policy over a Q-network.
#[derive(Debug, Clone, PartialEq)]
pub struct Policy {
    /// The task it flies.
    pub task: Task,
    /// The Q-network.
    pub network: Mlp,
    /// Further Q-networks of the same sizes: with any, the policy acts on the sum of every
    /// network's Q-values (an ensemble, `selection = "ensemble"`); empty for one network.
    pub members: Vec<Mlp>,
    /// Input normalisation.
    pub normalisation: Normalisation,
    /// Free-form JSON describing where it came from (method, seed, iteration, ...).
    pub provenance: serde_json::Value,
}

/// What can be wrong with a policy file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// Not a readable safetensors file.
    #[error("not a safetensors file: {0}")]
    Format(String),
    /// A required tensor or metadata entry is missing or malformed.
    #[error("policy file: {0}")]
    Content(String),
}

/// The same safetensors file with its header's keys in sorted order, so that the bytes do not
/// depend on a hash map's order: the header is the same JSON object, written again by
/// `serde_json` (whose maps are sorted), as compact as before and so of the same length.
fn sorted_header(mut bytes: Vec<u8>) -> Vec<u8> {
    let Some(length) = bytes.get(..8).map(|b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
    else {
        return bytes;
    };
    let end = 8 + length as usize;
    let Some(header) = bytes.get(8..end) else { return bytes };
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(header) else { return bytes };
    let text = value.to_string();
    let trimmed = header.iter().rposition(|b| *b != b' ').map_or(0, |p| p + 1);
    if text.len() == trimmed {
        bytes[8..8 + trimmed].copy_from_slice(text.as_bytes());
    }
    bytes
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

impl Policy {
    /// Serialise as safetensors.
    pub fn to_safetensors(&self) -> Result<Vec<u8>, Error> {
        let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (member, network) in std::iter::once(&self.network).chain(&self.members).enumerate() {
            let prefix = if member == 0 { String::new() } else { format!("members.{member}.") };
            let parameters = network.parameters();
            for (index, layer) in network.layers().iter().enumerate() {
                // Stored input-major; written as PyTorch's (outputs × inputs).
                let weights = &parameters[layer.weights..layer.biases];
                let mut transposed = vec![0.0f32; weights.len()];
                for input in 0..layer.inputs {
                    for output in 0..layer.outputs {
                        transposed[output * layer.inputs + input] =
                            weights[input * layer.outputs + output];
                    }
                }
                buffers.push((
                    format!("{prefix}layers.{index}.weight"),
                    vec![layer.outputs, layer.inputs],
                    f32_bytes(&transposed),
                ));
                buffers.push((
                    format!("{prefix}layers.{index}.bias"),
                    vec![layer.outputs],
                    f32_bytes(&parameters[layer.biases..layer.biases + layer.outputs]),
                ));
            }
        }
        let width = self.normalisation.offset.len();
        buffers.push((
            "normalisation.offset".into(),
            vec![width],
            f32_bytes(&self.normalisation.offset),
        ));
        buffers.push((
            "normalisation.scale".into(),
            vec![width],
            f32_bytes(&self.normalisation.scale),
        ));
        let views = buffers
            .iter()
            .map(|(name, shape, bytes)| {
                TensorView::new(Dtype::F32, shape.clone(), bytes)
                    .map(|view| (name.clone(), view))
                    .map_err(|error| Error::Format(error.to_string()))
            })
            .collect::<Result<Vec<_>, Error>>()?;
        let names: Vec<&str> = self.task.state_layout().iter().map(|v| v.name()).collect();
        let actions: Vec<String> = self.task.actions().map(|a| a.name()).collect();
        if self.members.len() >= MAX_MEMBERS {
            return Err(Error::Content(format!(
                "an ensemble of {} networks, more than the {MAX_MEMBERS} a policy may hold",
                self.members.len() + 1
            )));
        }
        if let Some(other) = self.members.iter().find(|m| m.sizes() != self.network.sizes()) {
            return Err(Error::Content(format!(
                "an ensemble member has layer sizes {:?}, the first {:?}",
                other.sizes(),
                self.network.sizes()
            )));
        }
        let version = if self.members.is_empty() { 1 } else { POLICY_FORMAT_VERSION };
        let mut metadata = HashMap::from([
            ("format".to_owned(), "abs-policy".to_owned()),
            ("format_version".to_owned(), version.to_string()),
            ("task".to_owned(), self.task.name().to_owned()),
            ("state_layout".to_owned(), serde_json::json!(names).to_string()),
            ("actions".to_owned(), serde_json::json!(actions).to_string()),
            ("layer_sizes".to_owned(), serde_json::json!(self.network.sizes()).to_string()),
            ("activation".to_owned(), "relu".to_owned()),
            ("provenance".to_owned(), self.provenance.to_string()),
        ]);
        if !self.members.is_empty() {
            metadata.insert("members".to_owned(), (self.members.len() + 1).to_string());
        }
        let bytes = safetensors::serialize(views, Some(metadata))
            .map_err(|error| Error::Format(error.to_string()))?;
        Ok(sorted_header(bytes))
    }

    /// Read a policy written by [`Policy::to_safetensors`] (or by anyone following its names).
    pub fn from_safetensors(bytes: &[u8]) -> Result<Policy, Error> {
        let tensors =
            SafeTensors::deserialize(bytes).map_err(|error| Error::Format(error.to_string()))?;
        let (_, metadata) =
            SafeTensors::read_metadata(bytes).map_err(|error| Error::Format(error.to_string()))?;
        let metadata = metadata.metadata().clone().unwrap_or_default();
        let entry = |key: &str| -> Result<&String, Error> {
            metadata.get(key).ok_or_else(|| Error::Content(format!("no {key} in the metadata")))
        };
        let task: Task = entry("task")?
            .parse()
            .map_err(|error: crate::task::UnknownTask| Error::Content(error.to_string()))?;
        let sizes: Vec<usize> = serde_json::from_str(entry("layer_sizes")?)
            .map_err(|error| Error::Content(format!("layer_sizes: {error}")))?;
        let read = |name: &str, shape: &[usize]| -> Result<Vec<f32>, Error> {
            let view =
                tensors.tensor(name).map_err(|_| Error::Content(format!("no tensor {name}")))?;
            if view.dtype() != Dtype::F32 || view.shape() != shape {
                return Err(Error::Content(format!(
                    "tensor {name} is {:?} {:?}, expected F32 {shape:?}",
                    view.dtype(),
                    view.shape()
                )));
            }
            Ok(view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        };
        if sizes.len() < 2
            || sizes[0] != task.state_width()
            || sizes[sizes.len() - 1] != task.action_count()
        {
            return Err(Error::Content(format!(
                "layer_sizes {sizes:?} do not fit the {task} task"
            )));
        }
        let count = match metadata.get("members") {
            None => 1,
            Some(text) => {
                text.parse::<usize>().ok().filter(|n| (2..=MAX_MEMBERS).contains(n)).ok_or_else(
                    || {
                        Error::Content(format!(
                            "members: {text:?} is not a count of 2 to {MAX_MEMBERS} networks"
                        ))
                    },
                )?
            }
        };
        let mut networks = (0..count)
            .map(|member| {
                let prefix = if member == 0 { String::new() } else { format!("members.{member}.") };
                let mut parameters = Vec::new();
                for (index, pair) in sizes.windows(2).enumerate() {
                    let (inputs, outputs) = (pair[0], pair[1]);
                    let weights =
                        read(&format!("{prefix}layers.{index}.weight"), &[outputs, inputs])?;
                    for input in 0..inputs {
                        for output in 0..outputs {
                            parameters.push(weights[output * inputs + input]);
                        }
                    }
                    parameters.extend(read(&format!("{prefix}layers.{index}.bias"), &[pair[1]])?);
                }
                Mlp::from_parameters(&sizes, parameters)
                    .ok_or_else(|| Error::Content(format!("bad layer sizes {sizes:?}")))
            })
            .collect::<Result<Vec<Mlp>, Error>>()?;
        let network = networks.remove(0);
        let members = networks;
        let width = task.state_width();
        let normalisation = Normalisation {
            offset: read("normalisation.offset", &[width])?,
            scale: read("normalisation.scale", &[width])?,
        };
        let provenance = metadata
            .get("provenance")
            .and_then(|text| serde_json::from_str(text).ok())
            .unwrap_or(serde_json::Value::Null);
        Ok(Policy { task, network, members, normalisation, provenance })
    }
}

/// The provenance of a policy file, read from its header alone (`None` for a file that is no
/// policy): cheap beside reading its networks.
pub fn provenance_of(bytes: &[u8]) -> Option<serde_json::Value> {
    let (_, metadata) = SafeTensors::read_metadata(bytes).ok()?;
    serde_json::from_str(metadata.metadata().as_ref()?.get("provenance")?).ok()
}

impl Policy {
    /// Several policies of one task and network shape flown as one (an ensemble): it acts on
    /// the sum of their Q-values. The first policy's normalisation and provenance are kept
    /// (members' own members too); what is wrong is said: none, more than [`MAX_MEMBERS`]
    /// networks, or policies of another task, shape or normalisation.
    pub fn ensemble(policies: Vec<Policy>) -> Result<Policy, Error> {
        let mut policies = policies.into_iter();
        let mut first = policies
            .next()
            .ok_or_else(|| Error::Content("an ensemble needs at least one policy".into()))?;
        for policy in policies {
            if policy.task != first.task
                || policy.network.sizes() != first.network.sizes()
                || policy.normalisation != first.normalisation
            {
                return Err(Error::Content(format!(
                    "an ensemble's policies share one task, network shape and normalisation: \
                     {} {:?} and {} {:?}",
                    first.task,
                    first.network.sizes(),
                    policy.task,
                    policy.network.sizes()
                )));
            }
            first.members.push(policy.network);
            first.members.extend(policy.members);
        }
        if first.members.len() >= MAX_MEMBERS {
            return Err(Error::Content(format!(
                "an ensemble of {} networks, more than the {MAX_MEMBERS} a policy may hold",
                first.members.len() + 1
            )));
        }
        Ok(first)
    }
}

/// A policy ready to act: its buffers allocated once.
#[derive(Debug, Clone)]
pub struct Actor {
    policy: Policy,
    workspace: Workspace,
    /// One workspace per further member of an ensemble.
    member_workspaces: Vec<Workspace>,
    raw: Vec<f64>,
    input: Vec<f32>,
    /// An ensemble's summed Q-values.
    total: Vec<f32>,
}

impl Actor {
    /// An actor for `policy`.
    pub fn new(policy: Policy) -> Actor {
        let width = policy.task.state_width();
        Actor {
            workspace: Workspace::new(&policy.network, 1),
            member_workspaces: policy.members.iter().map(|m| Workspace::new(m, 1)).collect(),
            raw: vec![0.0; width],
            input: vec![0.0; width],
            total: vec![0.0; policy.task.action_count()],
            policy,
        }
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Q-values of a raw state in the task's layout (an ensemble's: the sum over its networks).
    pub fn q_values(&mut self, state: &[f64]) -> &[f32] {
        self.policy.normalisation.apply(state, &mut self.input);
        self.forward()
    }

    /// The greedy action for a camera reading.
    pub fn act(&mut self, reading: &crate::sim::CameraReading) -> usize {
        reading.write_task_state(self.policy.task, &mut self.raw);
        self.policy.normalisation.apply(&self.raw, &mut self.input);
        argmax(self.forward())
    }

    fn forward(&mut self) -> &[f32] {
        let first = self.policy.network.forward(&self.input, 1, &mut self.workspace);
        if self.policy.members.is_empty() {
            return first;
        }
        self.total.copy_from_slice(first);
        for (member, workspace) in self.policy.members.iter().zip(&mut self.member_workspaces) {
            for (sum, q) in self.total.iter_mut().zip(member.forward(&self.input, 1, workspace)) {
                *sum += q;
            }
        }
        &self.total
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::random::Rng;
    use crate::sim::WorldConfig;

    #[test]
    fn a_saved_policy_reloads_to_identical_q_values() {
        let task = Task::Combined;
        let network = Mlp::new(&[6, 30, 20, 24], &mut Rng::new(3));
        let policy = Policy {
            task,
            network,
            members: Vec::new(),
            normalisation: Normalisation::for_task(task, &WorldConfig::default()),
            provenance: serde_json::json!({"method": "abs", "seed": 1}),
        };
        let bytes = policy.to_safetensors().unwrap();
        let back = Policy::from_safetensors(&bytes).unwrap();
        assert_eq!(back, policy);
        let mut first = Actor::new(policy);
        let mut second = Actor::new(back);
        let state = [300.0, 170.0, 330.0, 190.0, 90.0, 97.0];
        let a: Vec<u32> = first.q_values(&state).iter().map(|v| v.to_bits()).collect();
        let b: Vec<u32> = second.q_values(&state).iter().map(|v| v.to_bits()).collect();
        assert_eq!(a, b);
    }

    #[test]
    fn bad_policy_files_are_rejected() {
        assert!(
            Policy::from_safetensors(b"nonsense")
                .unwrap_err()
                .to_string()
                .starts_with("not a safetensors file")
        );
        let network = Mlp::new(&[2, 8, 3], &mut Rng::new(3));
        let policy = Policy {
            task: Task::Climb,
            network,
            members: Vec::new(),
            normalisation: Normalisation::for_task(Task::Climb, &WorldConfig::default()),
            provenance: serde_json::Value::Null,
        };
        let mut bytes = policy.to_safetensors().unwrap();
        // Claim an unknown task in the header (same length, so the file stays well-formed).
        let position = bytes.windows(7).position(|w| w == b"\"climb\"").unwrap();
        bytes[position + 1..position + 6].copy_from_slice(b"hover");
        let error = Policy::from_safetensors(&bytes).unwrap_err().to_string();
        assert!(error.contains("unknown task"), "{error}");
    }

    #[test]
    fn an_ensemble_acts_on_the_sum_of_its_members_q_values_and_saves_as_one_file() {
        let task = Task::Combined;
        let world = WorldConfig::default();
        let policy = |seed| Policy {
            task,
            network: Mlp::new(&[6, 30, 20, 24], &mut Rng::new(seed)),
            members: Vec::new(),
            normalisation: Normalisation::for_task(task, &world),
            provenance: serde_json::Value::Null,
        };
        let single = policy(1).to_safetensors().unwrap();
        assert!(String::from_utf8_lossy(&single).contains("\"format_version\":\"1\""));
        let pair = Policy::ensemble(vec![policy(1), policy(2)]).unwrap();
        let bytes = pair.to_safetensors().unwrap();
        let back = Policy::from_safetensors(&bytes).unwrap();
        assert_eq!(back, pair, "an ensemble reloads to itself");
        assert_eq!(back.members.len(), 1);
        let mut sim = crate::sim::World::new(task, world);
        let mut reading = sim.reset(5);
        let mut alone = Actor::new(policy(1));
        let mut twice = Actor::new(Policy::ensemble(vec![policy(1), policy(1)]).unwrap());
        let mut pair = Actor::new(back);
        let (mut first, mut second) = (Actor::new(policy(1)), Actor::new(policy(2)));
        let mut differed = false;
        for _ in 0..40 {
            assert_eq!(twice.act(&reading), alone.act(&reading));
            let mut raw = [0.0; 6];
            reading.write_task_state(task, &mut raw);
            let sum: Vec<f32> = first
                .q_values(&raw)
                .to_vec()
                .iter()
                .zip(second.q_values(&raw))
                .map(|(a, b)| a + b)
                .collect();
            assert_eq!(pair.q_values(&raw), &sum[..]);
            let action = pair.act(&reading);
            assert_eq!(action, argmax(&sum));
            differed |= action != alone.act(&reading);
            reading = sim.step(action);
        }
        assert!(differed, "two different networks never changed the action");
        let climb = Policy {
            task: Task::Climb,
            network: Mlp::new(&[2, 8, 3], &mut Rng::new(3)),
            members: Vec::new(),
            normalisation: Normalisation::for_task(Task::Climb, &world),
            provenance: serde_json::Value::Null,
        };
        let error = Policy::ensemble(vec![policy(1), climb]).unwrap_err().to_string();
        assert!(error.contains("combined") && error.contains("climb"), "{error}");
        assert!(Policy::ensemble(Vec::new()).is_err());
        let crowd = Policy::ensemble((0..MAX_MEMBERS as u64 + 1).map(policy).collect());
        assert!(crowd.unwrap_err().to_string().contains("more than the 16"));
        // A file claiming more members than it holds, or too many, is refused.
        let mut forged = bytes.clone();
        let at = forged.windows(13).position(|w| w == b"\"members\":\"2\"").unwrap();
        forged[at + 11] = b'3';
        let error = Policy::from_safetensors(&forged).unwrap_err().to_string();
        assert!(error.contains("no tensor members.2.layers.0.weight"), "{error}");
        forged[at + 11] = b'1';
        let error = Policy::from_safetensors(&forged).unwrap_err().to_string();
        assert!(error.contains("members: \"1\""), "{error}");
    }
}
