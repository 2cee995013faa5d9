//! A fully connected ReLU network with its forward pass, backward pass and optimisers, built
//! for speed on small batches: one GEMM per layer and direction, parameters and gradients in
//! single flat buffers, and every buffer allocated once up front.

use serde::{Deserialize, Serialize};

use super::gemm::{AdamStep, adam, broadcast_gemm, mask_transposed};
use crate::random::Rng;

/// Position of one layer's parameters in the flat buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerShape {
    /// Inputs of the layer.
    pub inputs: usize,
    /// Outputs of the layer.
    pub outputs: usize,
    /// Offset of the weights in the parameters: inputs × outputs, row-major (input-major, so
    /// that the forward pass and ∂W multiply by contiguous rows without packing them).
    pub weights: usize,
    /// Offset of the biases (outputs) in the parameters.
    pub biases: usize,
}

/// A multilayer perceptron: ReLU after every layer but the last.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    sizes: Vec<usize>,
    layers: Vec<LayerShape>,
    parameters: Vec<f32>,
}

impl Mlp {
    /// A network with layer sizes `sizes` (inputs, hidden..., outputs), initialised as PyTorch
    /// initialises `nn.Linear`: weights and biases uniform in ±1/√inputs.
    pub fn new(sizes: &[usize], rng: &mut Rng) -> Mlp {
        let mut network = Mlp::zeros(sizes);
        for layer in network.layers.clone() {
            let bound = 1.0 / (layer.inputs as f64).sqrt();
            let end = layer.biases + layer.outputs;
            for value in &mut network.parameters[layer.weights..end] {
                *value = rng.uniform_in(-bound, bound) as f32;
            }
        }
        network
    }

    /// A network of the given sizes with every parameter zero.
    pub fn zeros(sizes: &[usize]) -> Mlp {
        assert!(sizes.len() >= 2 && sizes.iter().all(|s| *s > 0), "bad layer sizes {sizes:?}");
        let mut layers = Vec::with_capacity(sizes.len() - 1);
        let mut offset = 0;
        for pair in sizes.windows(2) {
            let (inputs, outputs) = (pair[0], pair[1]);
            layers.push(LayerShape {
                inputs,
                outputs,
                weights: offset,
                biases: offset + inputs * outputs,
            });
            offset += inputs * outputs + outputs;
        }
        Mlp { sizes: sizes.to_vec(), layers, parameters: vec![0.0; offset] }
    }

    /// Rebuild a network from its sizes and flat parameters.
    pub fn from_parameters(sizes: &[usize], parameters: Vec<f32>) -> Option<Mlp> {
        if sizes.len() < 2 || sizes.contains(&0) {
            return None;
        }
        let mut network = Mlp::zeros(sizes);
        if parameters.len() != network.parameters.len() {
            return None;
        }
        network.parameters = parameters;
        Some(network)
    }

    /// Layer sizes, inputs first.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Where each layer's parameters are.
    pub fn layers(&self) -> &[LayerShape] {
        &self.layers
    }

    /// Number of inputs.
    pub fn inputs(&self) -> usize {
        self.sizes[0]
    }

    /// Number of outputs.
    pub fn outputs(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// The flat parameters (per layer: weights inputs × outputs row-major, then biases).
    pub fn parameters(&self) -> &[f32] {
        &self.parameters
    }

    /// Mutable flat parameters.
    pub fn parameters_mut(&mut self) -> &mut [f32] {
        &mut self.parameters
    }

    /// Copy another network's parameters into this one (same sizes).
    pub fn copy_from(&mut self, other: &Mlp) {
        self.parameters.copy_from_slice(&other.parameters);
    }

    /// Run a batch forward; the outputs (batch × outputs) stay in `workspace`.
    pub fn forward<'w>(
        &self,
        input: &[f32],
        batch: usize,
        workspace: &'w mut Workspace,
    ) -> &'w [f32] {
        workspace.ensure(self, batch);
        let last = self.layers.len() - 1;
        for (index, layer) in self.layers.iter().enumerate() {
            let (before, rest) = workspace.activations.split_at_mut(index);
            let previous: &[f32] = if index == 0 { input } else { &before[index - 1] };
            let output = &mut rest[0][..batch * layer.outputs];
            let biases = &self.parameters[layer.biases..layer.biases + layer.outputs];
            for row in output.chunks_exact_mut(layer.outputs) {
                row.copy_from_slice(biases);
            }
            let weights = &self.parameters[layer.weights..layer.biases];
            // output (batch × outputs) += previous (batch × inputs) · W (inputs × outputs).
            broadcast_gemm(
                batch,
                layer.inputs,
                layer.outputs,
                previous,
                layer.inputs,
                1,
                weights,
                output,
                true,
            );
            if index != last {
                for value in output.iter_mut() {
                    *value = value.max(0.0);
                }
            }
        }
        &workspace.activations[last][..batch * self.outputs()]
    }

    /// Back-propagate `output_gradient` (batch × outputs, ∂loss/∂output) through the batch of
    /// the last [`Mlp::forward`] on the same `input`, writing ∂loss/∂parameters into
    /// `workspace.gradient`.
    pub fn backward(
        &self,
        input: &[f32],
        batch: usize,
        output_gradient: &[f32],
        workspace: &mut Workspace,
    ) {
        self.seed_backward(batch, output_gradient, workspace);
        for index in (0..self.layers.len()).rev() {
            self.backward_layer(index, input, batch, workspace);
        }
    }

    /// [`Mlp::backward`] with the optimiser's step fused in: each layer is updated as soon as
    /// its gradient is complete and the layer below no longer needs its weights, while the
    /// gradient is still in cache.
    pub fn backward_and_step(
        &mut self,
        input: &[f32],
        batch: usize,
        output_gradient: &[f32],
        workspace: &mut Workspace,
        optimiser: &mut Optimiser,
    ) {
        self.seed_backward(batch, output_gradient, workspace);
        optimiser.begin_step();
        for index in (0..self.layers.len()).rev() {
            self.backward_layer(index, input, batch, workspace);
            let layer = self.layers[index];
            let range = layer.weights..layer.biases + layer.outputs;
            optimiser.apply(
                &mut self.parameters[range.clone()],
                &workspace.gradient[range.clone()],
                range,
            );
        }
    }

    fn seed_backward(&self, batch: usize, output_gradient: &[f32], workspace: &mut Workspace) {
        let last = self.layers.len() - 1;
        let count = batch * self.outputs();
        let outputs = self.outputs();
        workspace.deltas[last][..count].copy_from_slice(&output_gradient[..count]);
        let transposed = &mut workspace.transposed_deltas[last];
        for (row, values) in output_gradient[..count].chunks_exact(outputs).enumerate() {
            for (output, value) in values.iter().enumerate() {
                transposed[output * batch + row] = *value;
            }
        }
    }

    /// Gradients of layer `index` from its δ, and the δ of the layer below.
    fn backward_layer(&self, index: usize, input: &[f32], batch: usize, workspace: &mut Workspace) {
        let Workspace { activations, deltas, transposed_deltas, gradient, .. } = workspace;
        let layer = self.layers[index];
        let previous: &[f32] = if index == 0 { input } else { &activations[index - 1] };
        let (lower, upper) = deltas.split_at_mut(index);
        let delta = &upper[0][..batch * layer.outputs];
        // ∂W = previousᵀ · δ (inputs × outputs); ∂b = column sums of δ.
        broadcast_gemm(
            layer.inputs,
            batch,
            layer.outputs,
            previous,
            1,
            layer.inputs,
            delta,
            &mut gradient[layer.weights..layer.biases],
            false,
        );
        let bias_gradient = &mut gradient[layer.biases..layer.biases + layer.outputs];
        bias_gradient.fill(0.0);
        for row in delta.chunks_exact(layer.outputs) {
            for (sum, value) in bias_gradient.iter_mut().zip(row) {
                *sum += value;
            }
        }
        if index > 0 {
            // δ of the layer below = (δ · Wᵀ) ⊙ ReLU′, with ReLU′ read off its output. It is
            // computed transposed, δ_belowᵀ = W · δᵀ, so that W (inputs × outputs, row-major)
            // is streamed as stored by the broadcast kernel instead of being packed.
            let (lower_transposed, upper_transposed) = transposed_deltas.split_at_mut(index);
            let below_transposed = &mut lower_transposed[index - 1][..batch * layer.inputs];
            let weights = &self.parameters[layer.weights..layer.biases];
            broadcast_gemm(
                layer.inputs,
                layer.outputs,
                batch,
                weights,
                layer.outputs,
                1,
                &upper_transposed[0][..batch * layer.outputs],
                below_transposed,
                false,
            );
            // Back to batch-major, masked (and the transposed copy masked too where the layer
            // below multiplies by it).
            mask_transposed(
                batch,
                layer.inputs,
                below_transposed,
                &activations[index - 1][..batch * layer.inputs],
                &mut lower[index - 1][..batch * layer.inputs],
                index > 1,
            );
        }
    }
}

/// Buffers for one batch size: activations, back-propagated deltas and the gradient.
#[derive(Debug, Clone, Default)]
pub struct Workspace {
    batch: usize,
    activations: Vec<Vec<f32>>,
    deltas: Vec<Vec<f32>>,
    /// The deltas again, transposed (outputs × batch): the operand of the next δ · Wᵀ.
    transposed_deltas: Vec<Vec<f32>>,
    /// ∂loss/∂parameters after [`Mlp::backward`], in the parameters' layout.
    pub gradient: Vec<f32>,
}

impl Workspace {
    /// Buffers for `network` with batches of up to `batch` rows.
    pub fn new(network: &Mlp, batch: usize) -> Workspace {
        let mut workspace = Workspace::default();
        workspace.ensure(network, batch);
        workspace
    }

    fn ensure(&mut self, network: &Mlp, batch: usize) {
        let fits = self.batch >= batch
            && self.activations.len() == network.layers.len()
            && self.gradient.len() == network.parameters.len()
            && self
                .activations
                .iter()
                .zip(&network.layers)
                .all(|(a, l)| a.len() >= batch * l.outputs);
        if fits {
            return;
        }
        self.batch = batch.max(self.batch);
        self.activations =
            network.layers.iter().map(|l| vec![0.0; self.batch * l.outputs]).collect();
        self.deltas = self.activations.clone();
        self.transposed_deltas = self.activations.clone();
        self.gradient = vec![0.0; network.parameters.len()];
    }
}

/// Which optimiser updates the parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OptimiserKind {
    /// Adam (Kingma & Ba), as PyTorch implements it.
    #[default]
    Adam,
    /// RMSprop (Hinton), as PyTorch implements it (no momentum, not centred).
    Rmsprop,
}

/// Optimiser state for one network, allocated once.
#[derive(Debug, Clone)]
pub struct Optimiser {
    kind: OptimiserKind,
    learning_rate: f32,
    first_moment: Vec<f32>,
    second_moment: Vec<f32>,
    steps: u64,
}

const ADAM_BETA1: f32 = 0.9;
const ADAM_BETA2: f32 = 0.999;
const ADAM_EPSILON: f32 = 1e-8;
const RMSPROP_ALPHA: f32 = 0.99;
const RMSPROP_EPSILON: f32 = 1e-8;

impl Optimiser {
    /// State for `network` with the given learning rate.
    pub fn new(kind: OptimiserKind, learning_rate: f32, network: &Mlp) -> Optimiser {
        let size = network.parameters.len();
        Optimiser {
            kind,
            learning_rate,
            first_moment: vec![0.0; size],
            second_moment: vec![0.0; size],
            steps: 0,
        }
    }

    /// The moments and the step count, for saving a learner's state.
    pub fn moments(&self) -> (&[f32], &[f32], u64) {
        (&self.first_moment, &self.second_moment, self.steps)
    }

    /// Put back moments and a step count saved with [`Optimiser::moments`] (same sizes).
    pub fn restore(&mut self, first: Vec<f32>, second: Vec<f32>, steps: u64) {
        debug_assert_eq!(first.len(), self.first_moment.len());
        self.first_moment = first;
        self.second_moment = second;
        self.steps = steps;
    }

    /// Apply one step of `gradient` to `network`'s parameters.
    pub fn step(&mut self, network: &mut Mlp, gradient: &[f32]) {
        self.begin_step();
        let range = 0..network.parameters.len();
        self.apply(&mut network.parameters, gradient, range);
    }

    /// Start a step whose parameters are then updated range by range with [`Optimiser::apply`].
    pub fn begin_step(&mut self) {
        self.steps += 1;
    }

    /// Update `parameters`, the slice `range` of the network's parameters, with its gradient.
    pub fn apply(
        &mut self,
        parameters: &mut [f32],
        gradient: &[f32],
        range: std::ops::Range<usize>,
    ) {
        let rate = self.learning_rate;
        let first = &mut self.first_moment[range.clone()];
        let second = &mut self.second_moment[range];
        match self.kind {
            OptimiserKind::Adam => {
                let t = self.steps.min(i32::MAX as u64) as i32;
                let step = AdamStep {
                    beta1: ADAM_BETA1,
                    beta2: ADAM_BETA2,
                    step_size: rate / (1.0 - ADAM_BETA1.powi(t)),
                    correction2_sqrt: (1.0 - ADAM_BETA2.powi(t)).sqrt(),
                    epsilon: ADAM_EPSILON,
                };
                adam(parameters, gradient, first, second, step);
            }
            OptimiserKind::Rmsprop => {
                for ((p, g), v) in parameters.iter_mut().zip(gradient).zip(second) {
                    *v = RMSPROP_ALPHA * *v + (1.0 - RMSPROP_ALPHA) * g * g;
                    *p -= rate * g / (v.sqrt() + RMSPROP_EPSILON);
                }
            }
        }
    }
}

/// Index of the largest value (the first on ties).
pub fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (index, value) in values.iter().enumerate() {
        if *value > values[best] {
            best = index;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ½‖output − target‖² summed in f64, and its gradient with respect to the output.
    fn loss(network: &Mlp, input: &[f32], batch: usize, target: &[f32]) -> f64 {
        let mut workspace = Workspace::new(network, batch);
        let output = network.forward(input, batch, &mut workspace);
        output.iter().zip(target).map(|(o, t)| 0.5 * (f64::from(*o) - f64::from(*t)).powi(2)).sum()
    }

    /// A plain reference: pre-activations of every layer, and the gradient by the chain rule,
    /// written as loops straight from the definitions.
    fn reference(
        network: &Mlp,
        input: &[f32],
        batch: usize,
        output_gradient: &[f32],
    ) -> (Vec<Vec<f64>>, Vec<f64>) {
        let p = network.parameters();
        let mut activations = vec![input.iter().map(|v| f64::from(*v)).collect::<Vec<f64>>()];
        let mut pre = Vec::new();
        let last = network.layers().len() - 1;
        for (index, layer) in network.layers().iter().enumerate() {
            let previous = activations.last().unwrap().clone();
            let mut z = vec![0.0; batch * layer.outputs];
            for b in 0..batch {
                for o in 0..layer.outputs {
                    let mut sum = f64::from(p[layer.biases + o]);
                    for i in 0..layer.inputs {
                        sum += previous[b * layer.inputs + i]
                            * f64::from(p[layer.weights + i * layer.outputs + o]);
                    }
                    z[b * layer.outputs + o] = sum;
                }
            }
            let a = if index == last { z.clone() } else { z.iter().map(|v| v.max(0.0)).collect() };
            pre.push(z);
            activations.push(a);
        }
        let mut gradient = vec![0.0; p.len()];
        let mut delta: Vec<f64> = output_gradient.iter().map(|v| f64::from(*v)).collect();
        for index in (0..network.layers().len()).rev() {
            let layer = network.layers()[index];
            let previous = &activations[index];
            for b in 0..batch {
                for o in 0..layer.outputs {
                    gradient[layer.biases + o] += delta[b * layer.outputs + o];
                    for i in 0..layer.inputs {
                        gradient[layer.weights + i * layer.outputs + o] +=
                            previous[b * layer.inputs + i] * delta[b * layer.outputs + o];
                    }
                }
            }
            if index > 0 {
                let mut below = vec![0.0; batch * layer.inputs];
                for b in 0..batch {
                    for i in 0..layer.inputs {
                        if pre[index - 1][b * layer.inputs + i] > 0.0 {
                            below[b * layer.inputs + i] = (0..layer.outputs)
                                .map(|o| {
                                    delta[b * layer.outputs + o]
                                        * f64::from(p[layer.weights + i * layer.outputs + o])
                                })
                                .sum();
                        }
                    }
                }
                delta = below;
            }
        }
        (pre, gradient)
    }

    #[test]
    fn backward_matches_the_chain_rule_written_out() {
        // Batches of 11 use the kernels' edge paths only; 37 × 40 also whole 16 × 16 tiles.
        for (seed, hidden, batch) in
            [(0, 33, 11), (1, 33, 11), (2, 33, 11), (3, 40, 37), (4, 40, 37)]
        {
            let mut rng = Rng::new(seed);
            let network = Mlp::new(&[5, hidden, 18, 7], &mut rng);
            let input: Vec<f32> = (0..batch * 5).map(|_| rng.gaussian(0.0, 1.0) as f32).collect();
            let output_gradient: Vec<f32> =
                (0..batch * 7).map(|_| rng.gaussian(0.0, 1.0) as f32).collect();
            let mut workspace = Workspace::new(&network, batch);
            network.forward(&input, batch, &mut workspace);
            network.backward(&input, batch, &output_gradient, &mut workspace);
            let (_, expected) = reference(&network, &input, batch, &output_gradient);
            for (got, want) in workspace.gradient.iter().zip(&expected) {
                assert!(
                    (f64::from(*got) - want).abs() < 1e-4 * (1.0 + want.abs()),
                    "seed {seed}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        // Finite differences are only valid away from ReLU kinks: take the first draw whose
        // hidden pre-activations all keep a margin the perturbations cannot cross.
        let sizes = [3, 7, 5, 4];
        let batch = 6;
        let epsilon = 1e-3f32;
        let (mut network, input, target, analytic) = (0..100)
            .find_map(|seed| {
                let mut rng = Rng::new(seed);
                let network = Mlp::new(&sizes, &mut rng);
                let input: Vec<f32> =
                    (0..batch * 3).map(|_| rng.gaussian(0.0, 1.0) as f32).collect();
                let target: Vec<f32> =
                    (0..batch * 4).map(|_| rng.gaussian(0.0, 1.0) as f32).collect();
                let mut workspace = Workspace::new(&network, batch);
                let output = network.forward(&input, batch, &mut workspace).to_vec();
                let output_gradient: Vec<f32> =
                    output.iter().zip(&target).map(|(o, t)| o - t).collect();
                let (pre, _) = reference(&network, &input, batch, &output_gradient);
                let margin = pre[..pre.len() - 1]
                    .iter()
                    .flatten()
                    .map(|z| z.abs())
                    .fold(f64::INFINITY, f64::min);
                (margin > 0.01).then(|| {
                    network.backward(&input, batch, &output_gradient, &mut workspace);
                    (network, input, target, workspace.gradient.clone())
                })
            })
            .expect("a draw without near-kink units");
        let mut worst = 0.0f64;
        #[allow(clippy::needless_range_loop)] // the index also addresses the parameters
        for index in 0..network.parameters().len() {
            let original = network.parameters()[index];
            network.parameters_mut()[index] = original + epsilon;
            let plus = loss(&network, &input, batch, &target);
            network.parameters_mut()[index] = original - epsilon;
            let minus = loss(&network, &input, batch, &target);
            network.parameters_mut()[index] = original;
            let numeric = (plus - minus) / (2.0 * f64::from(epsilon));
            let error = (numeric - f64::from(analytic[index])).abs()
                / (1e-2 + numeric.abs().max(f64::from(analytic[index]).abs()));
            worst = worst.max(error);
        }
        assert!(worst < 2e-2, "worst relative gradient error {worst}");
    }

    #[test]
    fn the_fused_step_matches_backward_then_step() {
        for kind in [OptimiserKind::Adam, OptimiserKind::Rmsprop] {
            let mut rng = Rng::new(12);
            let mut separate = Mlp::new(&[4, 9, 6, 3], &mut rng);
            let mut fused = separate.clone();
            let mut separate_optimiser = Optimiser::new(kind, 1e-2, &separate);
            let mut fused_optimiser = Optimiser::new(kind, 1e-2, &fused);
            let mut workspace = Workspace::new(&separate, 5);
            for _ in 0..3 {
                let input: Vec<f32> = (0..20).map(|_| rng.gaussian(0.0, 1.0) as f32).collect();
                let gradient: Vec<f32> = (0..15).map(|_| rng.gaussian(0.0, 1.0) as f32).collect();
                separate.forward(&input, 5, &mut workspace);
                separate.backward(&input, 5, &gradient, &mut workspace);
                let step = workspace.gradient.clone();
                separate_optimiser.step(&mut separate, &step);
                fused.forward(&input, 5, &mut workspace);
                fused.backward_and_step(&input, 5, &gradient, &mut workspace, &mut fused_optimiser);
                // Equal up to rounding: the vectorised Adam splits the buffer differently when
                // it runs layer by layer.
                for (a, b) in separate.parameters().iter().zip(fused.parameters()) {
                    assert!(
                        (a - b).abs() <= 4.0 * f32::EPSILON * a.abs().max(1e-3),
                        "{kind:?}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn adam_and_rmsprop_fit_a_linear_map() {
        for kind in [OptimiserKind::Adam, OptimiserKind::Rmsprop] {
            let mut rng = Rng::new(9);
            let mut network = Mlp::new(&[2, 16, 1], &mut rng);
            let mut optimiser = Optimiser::new(kind, 1e-2, &network);
            let batch = 32;
            let mut workspace = Workspace::new(&network, batch);
            let mut last_loss = f64::INFINITY;
            for _ in 0..2000 {
                let input: Vec<f32> =
                    (0..batch * 2).map(|_| rng.uniform_in(-1.0, 1.0) as f32).collect();
                let target: Vec<f32> = input.chunks(2).map(|x| 2.0 * x[0] - x[1] + 0.5).collect();
                let output = network.forward(&input, batch, &mut workspace).to_vec();
                let gradient: Vec<f32> =
                    output.iter().zip(&target).map(|(o, t)| (o - t) / batch as f32).collect();
                last_loss = output
                    .iter()
                    .zip(&target)
                    .map(|(o, t)| f64::from((o - t).powi(2)))
                    .sum::<f64>()
                    / batch as f64;
                network.backward(&input, batch, &gradient, &mut workspace);
                let gradient = workspace.gradient.clone();
                optimiser.step(&mut network, &gradient);
            }
            assert!(last_loss < 1e-2, "{kind:?}: loss {last_loss}");
        }
    }

    #[test]
    fn parameters_round_trip_and_shapes_are_checked() {
        let network = Mlp::new(&[6, 300, 300, 24], &mut Rng::new(1));
        assert_eq!(network.parameters().len(), 6 * 300 + 300 + 300 * 300 + 300 + 300 * 24 + 24);
        let copy = Mlp::from_parameters(network.sizes(), network.parameters().to_vec()).unwrap();
        assert_eq!(copy, network);
        assert!(Mlp::from_parameters(&[6, 300, 24], network.parameters().to_vec()).is_none());
    }
}
