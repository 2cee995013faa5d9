//! The DQN's networks on libtorch through tch (`--features tch`): the same MLP (ReLU after every
//! layer but the last, weights `inputs × outputs` as the native layout keeps them), Huber loss
//! averaged over the batch, and Adam or RMSprop as PyTorch formulates them, on a CPU or CUDA
//! device. The replay memory, the sampling of batches and the bootstrap targets stay with
//! [`super::Dqn`], so both backends learn from the same transitions in the same order; only the
//! arithmetic differs (libtorch's kernels sum in their own order).

use tch::{Kind, Reduction, Tensor};

use super::backend::Device;
use super::mlp::{LayerShape, Mlp, OptimiserKind};

const ADAM_BETA1: f64 = 0.9;
const ADAM_BETA2: f64 = 0.999;
const ADAM_EPSILON: f64 = 1e-8;
const RMSPROP_ALPHA: f64 = 0.99;
const RMSPROP_EPSILON: f64 = 1e-8;

/// Online and target networks with the optimiser's moments, as libtorch tensors on one device:
/// per layer a weight (inputs × outputs) and a bias.
pub struct TorchNetworks {
    placed: Device,
    device: tch::Device,
    sizes: Vec<usize>,
    layers: Vec<LayerShape>,
    online: Vec<Tensor>,
    target: Vec<Tensor>,
    first: Vec<Tensor>,
    second: Vec<Tensor>,
    steps: u64,
    kind: OptimiserKind,
    learning_rate: f64,
}

impl std::fmt::Debug for TorchNetworks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TorchNetworks")
            .field("device", &self.device)
            .field("sizes", &self.sizes)
            .field("steps", &self.steps)
            .finish_non_exhaustive()
    }
}

impl Clone for TorchNetworks {
    fn clone(&self) -> Self {
        let copy = |tensors: &[Tensor], grad: bool| -> Vec<Tensor> {
            tensors.iter().map(|t| t.detach().copy().set_requires_grad(grad)).collect()
        };
        TorchNetworks {
            placed: self.placed,
            device: self.device,
            sizes: self.sizes.clone(),
            layers: self.layers.clone(),
            online: copy(&self.online, true),
            target: copy(&self.target, false),
            first: copy(&self.first, false),
            second: copy(&self.second, false),
            steps: self.steps,
            kind: self.kind,
            learning_rate: self.learning_rate,
        }
    }
}

/// tch's device for a concrete [`Device`].
pub fn tch_device(device: Device) -> tch::Device {
    match device {
        Device::Cpu => tch::Device::Cpu,
        Device::Cuda(index) => tch::Device::Cuda(index.unwrap_or(0)),
    }
}

fn split(layers: &[LayerShape], flat: &[f32], device: tch::Device, grad: bool) -> Vec<Tensor> {
    let mut tensors = Vec::with_capacity(layers.len() * 2);
    for layer in layers {
        let weights = &flat[layer.weights..layer.biases];
        let biases = &flat[layer.biases..layer.biases + layer.outputs];
        let shape = [layer.inputs as i64, layer.outputs as i64];
        tensors.push(Tensor::from_slice(weights).reshape(shape).to_device(device));
        tensors.push(Tensor::from_slice(biases).to_device(device));
    }
    tensors.into_iter().map(|t| t.set_requires_grad(grad)).collect()
}

fn join(tensors: &[Tensor]) -> Vec<f32> {
    let mut flat = Vec::new();
    for tensor in tensors {
        flat.extend(to_host(tensor));
    }
    flat
}

fn to_host(tensor: &Tensor) -> Vec<f32> {
    let host = tensor.detach().to_device(tch::Device::Cpu).to_kind(Kind::Float).flatten(0, -1);
    let mut values = vec![0.0f32; host.numel()];
    host.copy_data(&mut values, host.numel());
    values
}

fn forward(parameters: &[Tensor], input: &Tensor) -> Tensor {
    let last = parameters.len() / 2 - 1;
    let mut x = input.shallow_clone();
    for (index, pair) in parameters.chunks_exact(2).enumerate() {
        x = x.matmul(&pair[0]) + &pair[1];
        if index < last {
            x = x.relu();
        }
    }
    x
}

impl TorchNetworks {
    /// Networks on `device` holding `online` and `target`, with the optimiser's moments and
    /// step count (flat, in the native layout).
    pub fn new(
        device: Device,
        online: &Mlp,
        target: &Mlp,
        moments: (&[f32], &[f32], u64),
        kind: OptimiserKind,
        learning_rate: f64,
    ) -> TorchNetworks {
        let placed = device;
        let device = tch_device(device);
        let layers = online.layers().to_vec();
        TorchNetworks {
            placed,
            device,
            sizes: online.sizes().to_vec(),
            online: split(&layers, online.parameters(), device, true),
            target: split(&layers, target.parameters(), device, false),
            first: split(&layers, moments.0, device, false),
            second: split(&layers, moments.1, device, false),
            layers,
            steps: moments.2,
            kind,
            learning_rate,
        }
    }

    /// The device the networks are on.
    pub fn device(&self) -> Device {
        self.placed
    }

    fn input(&self, values: &[f32], rows: usize) -> Tensor {
        let width = self.sizes[0] as i64;
        Tensor::from_slice(values).reshape([rows as i64, width]).to_device(self.device)
    }

    /// The online network, in the native layout.
    pub fn online(&self) -> Mlp {
        Mlp::from_parameters(&self.sizes, join(&self.online))
            .unwrap_or_else(|| Mlp::zeros(&self.sizes))
    }

    /// The target network, in the native layout.
    pub fn target(&self) -> Mlp {
        Mlp::from_parameters(&self.sizes, join(&self.target))
            .unwrap_or_else(|| Mlp::zeros(&self.sizes))
    }

    /// The optimiser's moments (flat) and step count.
    pub fn moments(&self) -> (Vec<f32>, Vec<f32>, u64) {
        (join(&self.first), join(&self.second), self.steps)
    }

    /// The online network's outputs for `rows` inputs.
    pub fn q_values(&self, states: &[f32], rows: usize) -> Vec<f32> {
        tch::no_grad(|| to_host(&forward(&self.online, &self.input(states, rows))))
    }

    /// The greedy action for one state (the first on ties).
    pub fn greedy(&self, state: &[f32]) -> usize {
        super::mlp::argmax(&self.q_values(state, 1))
    }

    /// The bootstrap value of each of `rows` next states: the target network's largest value,
    /// or with `double` its value of the online network's greedy action.
    pub fn bootstrap(&self, next_states: &[f32], rows: usize, double: bool, out: &mut [f32]) {
        let values = tch::no_grad(|| {
            let input = self.input(next_states, rows);
            let target = forward(&self.target, &input);
            let chosen = if double {
                let actions = forward(&self.online, &input).argmax(1, true);
                target.gather(1, &actions, false).squeeze_dim(1)
            } else {
                target.max_dim(1, false).0
            };
            to_host(&chosen)
        });
        out[..rows].copy_from_slice(&values[..rows]);
    }

    /// One optimiser step on the batch's mean Huber loss between the online network's value of
    /// each row's action and its target; returns that loss.
    pub fn step(
        &mut self,
        states: &[f32],
        rows: usize,
        actions: &[usize],
        targets: &[f32],
        delta: f64,
    ) -> f32 {
        for parameter in &mut self.online {
            parameter.zero_grad();
        }
        let input = self.input(states, rows);
        let chosen: Vec<i64> = actions[..rows].iter().map(|a| *a as i64).collect();
        let chosen = Tensor::from_slice(&chosen).reshape([rows as i64, 1]).to_device(self.device);
        let target = Tensor::from_slice(&targets[..rows]).to_device(self.device);
        let q = forward(&self.online, &input).gather(1, &chosen, false).squeeze_dim(1);
        let loss = q.huber_loss(&target, Reduction::Mean, delta);
        loss.backward();
        self.steps += 1;
        let t = self.steps.min(i32::MAX as u64) as i32;
        tch::no_grad(|| {
            for ((parameter, first), second) in
                self.online.iter_mut().zip(&mut self.first).zip(&mut self.second)
            {
                let gradient = parameter.grad();
                match self.kind {
                    OptimiserKind::Adam => {
                        let step_size = self.learning_rate / (1.0 - ADAM_BETA1.powi(t));
                        let correction2_sqrt = (1.0 - ADAM_BETA2.powi(t)).sqrt();
                        let _ = first.g_mul_scalar_(ADAM_BETA1);
                        let _ = first.g_add_(&(&gradient * (1.0 - ADAM_BETA1)));
                        let _ = second.g_mul_scalar_(ADAM_BETA2);
                        let _ = second.g_add_(&(&gradient * &gradient * (1.0 - ADAM_BETA2)));
                        let denominator = second.sqrt() / correction2_sqrt + ADAM_EPSILON;
                        let _ = parameter.g_sub_(&(&*first * step_size / denominator));
                    }
                    OptimiserKind::Rmsprop => {
                        let _ = second.g_mul_scalar_(RMSPROP_ALPHA);
                        let _ = second.g_add_(&(&gradient * &gradient * (1.0 - RMSPROP_ALPHA)));
                        let denominator = second.sqrt() + RMSPROP_EPSILON;
                        let _ = parameter.g_sub_(&(&gradient * self.learning_rate / denominator));
                    }
                }
            }
        });
        loss.double_value(&[]) as f32
    }

    /// Copy the online network into the target network.
    pub fn sync_target(&mut self) {
        tch::no_grad(|| {
            for (target, online) in self.target.iter_mut().zip(&self.online) {
                target.copy_(online);
            }
        });
    }
}
