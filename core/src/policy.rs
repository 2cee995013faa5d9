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

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::environment::Normalisation;
use crate::learner::Mlp;
use crate::learner::dqn::argmax;
use crate::learner::mlp::Workspace;
use crate::task::Task;

/// Version of the policy file layout.
pub const POLICY_FORMAT_VERSION: u32 = 1;

/// A greedy policy over a Q-network.
#[derive(Debug, Clone, PartialEq)]
pub struct Policy {
    /// The task it flies.
    pub task: Task,
    /// The Q-network.
    pub network: Mlp,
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
        let parameters = self.network.parameters();
        for (index, layer) in self.network.layers().iter().enumerate() {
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
                format!("layers.{index}.weight"),
                vec![layer.outputs, layer.inputs],
                f32_bytes(&transposed),
            ));
            buffers.push((
                format!("layers.{index}.bias"),
                vec![layer.outputs],
                f32_bytes(&parameters[layer.biases..layer.biases + layer.outputs]),
            ));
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
        let metadata = HashMap::from([
            ("format".to_owned(), "abs-policy".to_owned()),
            ("format_version".to_owned(), POLICY_FORMAT_VERSION.to_string()),
            ("task".to_owned(), self.task.name().to_owned()),
            ("state_layout".to_owned(), serde_json::json!(names).to_string()),
            ("actions".to_owned(), serde_json::json!(actions).to_string()),
            ("layer_sizes".to_owned(), serde_json::json!(self.network.sizes()).to_string()),
            ("activation".to_owned(), "relu".to_owned()),
            ("provenance".to_owned(), self.provenance.to_string()),
        ]);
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
        let mut parameters = Vec::new();
        for (index, pair) in sizes.windows(2).enumerate() {
            let (inputs, outputs) = (pair[0], pair[1]);
            let weights = read(&format!("layers.{index}.weight"), &[outputs, inputs])?;
            for input in 0..inputs {
                for output in 0..outputs {
                    parameters.push(weights[output * inputs + input]);
                }
            }
            parameters.extend(read(&format!("layers.{index}.bias"), &[pair[1]])?);
        }
        let network = Mlp::from_parameters(&sizes, parameters)
            .ok_or_else(|| Error::Content(format!("bad layer sizes {sizes:?}")))?;
        let width = task.state_width();
        let normalisation = Normalisation {
            offset: read("normalisation.offset", &[width])?,
            scale: read("normalisation.scale", &[width])?,
        };
        let provenance = metadata
            .get("provenance")
            .and_then(|text| serde_json::from_str(text).ok())
            .unwrap_or(serde_json::Value::Null);
        Ok(Policy { task, network, normalisation, provenance })
    }
}

/// A policy ready to act: its buffers allocated once.
#[derive(Debug, Clone)]
pub struct Actor {
    policy: Policy,
    workspace: Workspace,
    raw: Vec<f64>,
    input: Vec<f32>,
}

impl Actor {
    /// An actor for `policy`.
    pub fn new(policy: Policy) -> Actor {
        let width = policy.task.state_width();
        Actor {
            workspace: Workspace::new(&policy.network, 1),
            raw: vec![0.0; width],
            input: vec![0.0; width],
            policy,
        }
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Q-values of a raw state in the task's layout.
    pub fn q_values(&mut self, state: &[f64]) -> &[f32] {
        self.policy.normalisation.apply(state, &mut self.input);
        self.policy.network.forward(&self.input, 1, &mut self.workspace)
    }

    /// The greedy action for a camera reading.
    pub fn act(&mut self, reading: &crate::sim::CameraReading) -> usize {
        reading.write_task_state(self.policy.task, &mut self.raw);
        self.policy.normalisation.apply(&self.raw, &mut self.input);
        argmax(self.policy.network.forward(&self.input, 1, &mut self.workspace))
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
}
