//! Inverse RL pieces of docs/method.md §6–7: discounted feature expectations, ABS fusion, the
//! projection method's updates and the final policy selection.

use serde::{Deserialize, Serialize};

use crate::demonstration::DemonstrationSet;
use crate::features::{Block, FeatureMap};
use crate::task::Task;

/// Σ_{t<T} γ^t: the discounted mass every trajectory of horizon `horizon` puts in a block.
pub fn horizon_mass(discount: f64, horizon: usize) -> f64 {
    (0..horizon).fold((0.0, 1.0), |(sum, weight), _| (sum + weight, weight * discount)).0
}

/// Accumulates one trajectory's discounted feature sum step by step.
#[derive(Debug, Clone)]
pub struct TrajectoryFeatures {
    discount: f64,
    weight: f64,
    sum: Vec<f64>,
    scratch: Vec<f64>,
}

impl TrajectoryFeatures {
    /// An empty sum over φ of `dimension` entries.
    pub fn new(dimension: usize, discount: f64) -> TrajectoryFeatures {
        TrajectoryFeatures {
            discount,
            weight: 1.0,
            sum: vec![0.0; dimension],
            scratch: vec![0.0; dimension],
        }
    }

    /// Start again.
    pub fn clear(&mut self) {
        self.weight = 1.0;
        self.sum.fill(0.0);
    }

    /// Add the next state's φ.
    pub fn push(&mut self, map: &FeatureMap, task: Task, state: &[f64], lost: bool) {
        map.write(task, state, lost, &mut self.scratch);
        for (sum, value) in self.sum.iter_mut().zip(&self.scratch) {
            *sum += self.weight * value;
        }
        self.weight *= self.discount;
    }

    /// Add the next state's φ, already computed.
    pub fn push_features(&mut self, phi: &[f64]) {
        for (sum, value) in self.sum.iter_mut().zip(phi) {
            *sum += self.weight * value;
        }
        self.weight *= self.discount;
    }

    /// Add `steps` steps of the absorbing lost state.
    pub fn push_lost(&mut self, map: &FeatureMap, task: Task, steps: usize) {
        map.write(task, &[0.0; 6][..task.state_width()], true, &mut self.scratch);
        for _ in 0..steps {
            for (sum, value) in self.sum.iter_mut().zip(&self.scratch) {
                *sum += self.weight * value;
            }
            self.weight *= self.discount;
        }
    }

    /// The sum so far.
    pub fn sum(&self) -> &[f64] {
        &self.sum
    }
}

/// A Monte-Carlo feature expectation: the mean over trajectories and each entry's spread.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureExpectation {
    /// μ: mean discounted feature sum.
    pub mean: Vec<f64>,
    /// Per-entry standard deviation over the trajectories (sample; 0 for one).
    pub std: Vec<f64>,
    /// Trajectories averaged.
    pub trajectories: usize,
}

impl FeatureExpectation {
    /// Mean and spread of per-trajectory sums.
    pub fn from_sums(sums: &[Vec<f64>], dimension: usize) -> FeatureExpectation {
        let n = sums.len();
        let mut mean = vec![0.0; dimension];
        for sum in sums {
            for (m, v) in mean.iter_mut().zip(sum) {
                *m += v / n.max(1) as f64;
            }
        }
        let mut std = vec![0.0; dimension];
        if n > 1 {
            for sum in sums {
                for ((s, v), m) in std.iter_mut().zip(sum).zip(&mean) {
                    *s += (v - m).powi(2) / (n - 1) as f64;
                }
            }
            std.iter_mut().for_each(|s| *s = s.sqrt());
        }
        FeatureExpectation { mean, std, trajectories: n }
    }

    /// The Monte-Carlo standard error of `mean` as a norm: √(Σ std² / trajectories); 0 with
    /// fewer than two trajectories.
    pub fn standard_error(&self) -> f64 {
        if self.trajectories < 2 {
            return 0.0;
        }
        (self.std.iter().map(|s| s * s).sum::<f64>() / self.trajectories as f64).sqrt()
    }
}

/// μ_E of a demonstration set (eq. 5 and 7): each episode's discounted sum over its task's
/// horizon with its task's mask. A frame flagged not in view starts the absorbing lost state
/// for the rest of the horizon; an episode that stops early without a loss (truncation) has its
/// sum rescaled to the full horizon's mass, so it counts as a sample of the visitation
/// distribution rather than as a trajectory that went nowhere.
pub fn expert_feature_expectation(
    set: &DemonstrationSet,
    map: &FeatureMap,
    discount: f64,
) -> FeatureExpectation {
    let task = set.task;
    let horizon = task.horizon();
    let mut accumulator = TrajectoryFeatures::new(map.dimension(), discount);
    let mut sums = Vec::with_capacity(set.episodes.len());
    for episode in &set.episodes {
        accumulator.clear();
        let steps = episode.states.len().min(horizon);
        let mut lost_at = None;
        for (step, state) in episode.states.iter().take(steps).enumerate() {
            let in_view = episode.in_view.as_ref().and_then(|flags| flags.get(step)).copied();
            if in_view == Some(false) {
                lost_at = Some(step);
                break;
            }
            accumulator.push(map, task, state, false);
        }
        match lost_at {
            Some(step) => accumulator.push_lost(map, task, horizon - step),
            None if steps < horizon => {
                let scale = horizon_mass(discount, horizon) / horizon_mass(discount, steps);
                accumulator.sum.iter_mut().for_each(|v| *v *= scale);
            }
            None => {}
        }
        sums.push(accumulator.sum().to_vec());
    }
    FeatureExpectation::from_sums(&sums, map.dimension())
}

/// How ABS fuses the sub-tasks' expert feature expectations (docs/method.md §6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Fusion {
    /// The paper's eq. 8–10: the plain mean over the H sub-tasks.
    #[default]
    Mean,
    /// Per block, the mean over the sub-tasks that own it, rescaled to the composite task's
    /// horizon mass, so the target is reachable.
    Block,
}

impl Fusion {
    /// The fusion's name.
    pub fn name(self) -> &'static str {
        match self {
            Fusion::Mean => "mean",
            Fusion::Block => "block",
        }
    }
}

/// The error for sub-task demonstrations that cannot make an ABS target.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// No sub-task owns a block of the composite task.
    #[error(
        "no sub-task demonstration owns the {0} block: ABS needs fixed-altitude and climb or descend demonstrations"
    )]
    UncoveredBlock(&'static str),
    /// A combined-task set given as a sub-task.
    #[error("ABS fuses sub-task demonstrations (fixed-altitude, climb, descend), not {0}")]
    NotSubTask(Task),
}

/// μ_E^Primitive from the sub-tasks' expert feature expectations.
pub fn fuse(
    parts: &[(Task, FeatureExpectation)],
    map: &FeatureMap,
    fusion: Fusion,
    discount: f64,
) -> Result<Vec<f64>, FusionError> {
    if let Some((task, _)) = parts.iter().find(|(task, _)| *task == Task::Combined) {
        return Err(FusionError::NotSubTask(*task));
    }
    for block in Block::ALL {
        if !parts.iter().any(|(task, _)| Block::owned_by(*task).contains(&block)) {
            return Err(FusionError::UncoveredBlock(block.name()));
        }
    }
    let dimension = map.dimension();
    let mut fused = vec![0.0; dimension];
    match fusion {
        Fusion::Mean => {
            for (_, expectation) in parts {
                for (f, v) in fused.iter_mut().zip(&expectation.mean) {
                    *f += v / parts.len() as f64;
                }
            }
        }
        Fusion::Block => {
            let target_mass = horizon_mass(discount, Task::Combined.horizon());
            for block in Block::ALL {
                let range = map.block_range(block);
                let owners: Vec<&FeatureExpectation> = parts
                    .iter()
                    .filter(|(task, _)| Block::owned_by(*task).contains(&block))
                    .map(|(_, expectation)| expectation)
                    .collect();
                for owner in &owners {
                    let mass: f64 = owner.mean[range.clone()].iter().sum();
                    if mass <= 0.0 {
                        continue;
                    }
                    for index in range.clone() {
                        fused[index] +=
                            owner.mean[index] / mass * target_mass / owners.len() as f64;
                    }
                }
            }
        }
    }
    Ok(fused)
}

/// Euclidean norm.
pub fn norm(vector: &[f64]) -> f64 {
    vector.iter().map(|v| v * v).sum::<f64>().sqrt()
}

fn difference(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// How the projection method moves μ̄ towards a new policy's μ⁽ⁱ⁾ (docs/method.md §7).
///
/// Abbeel & Ng project μ_E onto the line through μ̄⁽ⁱ⁻¹⁾ and μ⁽ⁱ⁾. Their analysis assumes an
/// exact RL step, whose policy is at least as good as the expert under w⁽ⁱ⁾; then the
/// projection falls between the two points. A DQN's step is not exact: when it returns a
/// policy worse than μ̄ under w (xᵀy < 0) the line's projection lies behind μ̄, outside the
/// hull of the policies found — a feature expectation no mixture of them has, with negative
/// mass on bins, the lost bits included. Its w then rewards losing the UGVs, every later DQN
/// learns to lose them, and t stalls for the rest of the run. The segment avoids that. On the
/// validation flights of docs/results.md "The tail" (seeds 1 and 5) it made ABS's seed 5 hold, but
/// left seed 1's worst case at 3.6× the demonstrator's and put the same loop aimed at the composite
/// μ_E outside the radius bound on seed 5, so the line stays the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ProjectionStep {
    /// Abbeel & Ng's step: onto the whole line (the default, docs/method.md §7).
    #[default]
    Line,
    /// Onto the segment between μ̄⁽ⁱ⁻¹⁾ and μ⁽ⁱ⁾ (the line's ratio clamped to [0, 1]): μ̄ stays
    /// the feature expectation of a mixture of the policies found, and a step that does not
    /// help leaves μ̄, w and t as they were.
    Segment,
}

/// The projection method's state (docs/method.md §7, Abbeel & Ng 2004).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Projection {
    /// μ_E.
    pub expert: Vec<f64>,
    /// μ̄⁽ⁱ⁾, the projection of μ_E onto the policies found so far.
    pub projected: Vec<f64>,
    /// w⁽ⁱ⁺¹⁾ = μ_E − μ̄⁽ⁱ⁾.
    pub weights: Vec<f64>,
    /// t⁽ⁱ⁺¹⁾ = ‖μ_E − μ̄⁽ⁱ⁾‖₂.
    pub margin: f64,
}

impl Projection {
    /// Step 3: from μ_E and the random policy's μ⁽⁰⁾.
    pub fn start(expert: Vec<f64>, initial: &[f64]) -> Projection {
        let weights = difference(&expert, initial);
        let margin = norm(&weights);
        Projection { projected: initial.to_vec(), weights, margin, expert }
    }

    /// Step 4's update with the new policy's μ⁽ⁱ⁾, by `step`.
    pub fn update(&mut self, policy: &[f64], step: ProjectionStep) {
        let x = difference(policy, &self.projected);
        let y = difference(&self.expert, &self.projected);
        let xx: f64 = x.iter().map(|v| v * v).sum();
        if xx > 0.0 {
            let mut ratio = x.iter().zip(&y).map(|(a, b)| a * b).sum::<f64>() / xx;
            if step == ProjectionStep::Segment {
                ratio = ratio.clamp(0.0, 1.0);
            }
            for (p, v) in self.projected.iter_mut().zip(&x) {
                *p += ratio * v;
            }
        }
        self.weights = difference(&self.expert, &self.projected);
        self.margin = norm(&self.weights);
    }

    /// The reward weights scaled to unit norm (‖w‖₂ ≤ 1 in Abbeel & Ng; the optimal policy does
    /// not depend on the scale, and unit rewards keep the DQN's values in a stable range).
    pub fn unit_weights(&self) -> Vec<f64> {
        let length = norm(&self.weights);
        if length > 0.0 {
            self.weights.iter().map(|w| w / length).collect()
        } else {
            self.weights.clone()
        }
    }
}

/// How the deployed policy is chosen from π⁽⁰…n⁾ (docs/method.md §7). Unset, a task takes
/// [`Selection::default_for`] it: `ensemble` on the combined task, `closest` on the others.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Selection {
    /// The policy whose μ is closest to μ_E in L1 (total variation between the occupancy
    /// measures), among those whose Monte-Carlo rollouts lost UGVs no more than the
    /// demonstrations did (see [`closest_in_view`]). docs/method.md §7's rule, and the primitive
    /// tasks' default.
    Closest,
    /// The same with L2, the loop's own norm (see [`Norm`] for why it is not the default).
    Euclidean,
    /// Abbeel & Ng's mixture: λ on the simplex minimising ‖μ_E − Σ λᵢ μ⁽ⁱ⁾‖.
    Mixture,
    /// On the combined task, the policy whose worst kind of sequence is closest to μ_E: every
    /// iteration's policy also flies rollouts stratified over the kinds of combined sequence
    /// (the spread's up-and-down pattern), and the pick minimises the largest L1 distance
    /// between a kind's μ and μ_E, among the policies whose stratified rollouts kept the UGVs
    /// in view (see [`worst_kind_in_view`]). A policy that fails on one kind of sequence cannot
    /// hide it in an average over random draws. On a primitive task, which has one kind of
    /// scenario, it is `closest`. Not the default: on the test cases of docs/results.md "The tail"
    /// it did not meet the goal the default must meet.
    #[serde(rename = "worst-kind")]
    WorstKind,
    /// The [`ENSEMBLE_MEMBERS`] policies `closest` ranks first — the closest in-view μ, then
    /// the closest in-view μ of the rest, and so on, the closest of the others when fewer are in
    /// view — deployed as one policy that acts on the sum of their Q-values. The combined task's
    /// default: on the test cases of docs/results.md "The tail" it met the bounds and the tail goal
    /// on every seed of 1–10, for ABS with block fusion and composite IRL, where `closest` missed
    /// ABS's seed 5. The deployed iteration it reports is the closest member's.
    Ensemble,
}

/// Policies in a `selection = "ensemble"` policy (fewer only when fewer were learned).
pub const ENSEMBLE_MEMBERS: usize = 3;

impl Selection {
    /// The rule a run of `task` selects by when its config names none.
    pub fn default_for(task: Task) -> Selection {
        if task == Task::Combined { Selection::Ensemble } else { Selection::Closest }
    }
}

/// How the distance between two feature expectations is measured when a policy is selected.
///
/// The loop itself works in L2 (docs/method.md §7). For selection L1 is the better reading of
/// "closest": μ is the discounted occupancy of φ's bins, and ‖μ_E − μ‖₁ bounds the difference in
/// return for every reward with |wᵢ| ≤ 1 — each bin rewarded or penalised by at most one, the
/// natural box for one-hot bins — where L2 bounds it for the unit ball. L2 also rewards scattering:
/// a policy that spreads a little of its mass over many bins the expert never visits is
/// nearer in L2 than one that misplaces the same mass in one lump, though the first overlaps
/// the expert's visits less (a loosely tracking policy, whose offsets wander over the whole
/// distance grid, beats a tight tracker that way).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Norm {
    /// Σ |xᵢ|.
    L1,
    /// √Σ xᵢ².
    L2,
}

impl Norm {
    /// The distance between `a` and `b`.
    pub fn distance(self, a: &[f64], b: &[f64]) -> f64 {
        let pairs = a.iter().zip(b);
        match self {
            Norm::L1 => pairs.map(|(x, y)| (x - y).abs()).sum(),
            Norm::L2 => pairs.map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt(),
        }
    }
}

/// Index of the μ closest to `expert` in L2 (the first on ties).
pub fn closest(expert: &[f64], candidates: &[Vec<f64>]) -> Option<usize> {
    closest_by(Norm::L2, expert, candidates)
}

/// Index of the μ closest to `expert` in `norm` (the first on ties).
pub fn closest_by(norm: Norm, expert: &[f64], candidates: &[Vec<f64>]) -> Option<usize> {
    candidates
        .iter()
        .enumerate()
        .map(|(index, mu)| (index, norm.distance(expert, mu)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(index, _)| index)
}

/// The mass of μ on its `lost` entries: how much of the horizon its rollouts spent with a UGV
/// lost.
pub fn lost_mass(mu: &[f64], lost: &[usize]) -> f64 {
    lost.iter().filter_map(|i| mu.get(*i)).sum()
}

/// Index of the μ closest to `expert` in `norm` among the candidates that lost UGVs no more than
/// the expert did: whose mass on the `lost` entries of φ exceeds the expert's by at most
/// `tolerance`; the closest of all when none qualifies. Closeness alone can prefer a policy
/// that loses the UGVs in half its flights to ones that track more tightly than the
/// demonstrator, because concentrating the visits on a few bins costs more distance than
/// losing does: the lost entries are where φ records the task's failure, so a policy that fails
/// where the demonstrations never did is not deployed while one that does not is at hand.
pub fn closest_in_view(
    norm: Norm,
    expert: &[f64],
    candidates: &[Vec<f64>],
    lost: &[usize],
    tolerance: f64,
) -> Option<usize> {
    let allowed = lost_mass(expert, lost) + tolerance;
    let kept: Vec<usize> =
        (0..candidates.len()).filter(|i| lost_mass(&candidates[*i], lost) <= allowed).collect();
    if kept.is_empty() {
        return closest_by(norm, expert, candidates);
    }
    let subset: Vec<Vec<f64>> = kept.iter().map(|i| candidates[*i].clone()).collect();
    closest_by(norm, expert, &subset).map(|index| kept[index])
}

/// Index of the candidate whose worst kind is closest to `expert`: each candidate gives one μ
/// per kind of scenario, its score is the largest L1 distance from `expert` to one of them, and
/// the pick has the lowest score among the candidates whose kinds' mean μ lost UGVs no more
/// than the expert did (the in-view test of [`closest_in_view`], with `lost` and `tolerance`);
/// the lowest of all when none qualifies (the first on ties). `None` without candidates, or
/// when one has no kinds.
pub fn worst_kind_in_view(
    expert: &[f64],
    candidates: &[&[Vec<f64>]],
    lost: &[usize],
    tolerance: f64,
) -> Option<usize> {
    if candidates.iter().any(|kinds| kinds.is_empty()) {
        return None;
    }
    let allowed = lost_mass(expert, lost) + tolerance;
    let score = |kinds: &[Vec<f64>]| {
        kinds.iter().map(|mu| Norm::L1.distance(expert, mu)).fold(f64::NEG_INFINITY, f64::max)
    };
    let in_view = |kinds: &[Vec<f64>]| {
        let mass: f64 = kinds.iter().map(|mu| lost_mass(mu, lost)).sum();
        mass / kinds.len() as f64 <= allowed
    };
    let best = |keep: &dyn Fn(&[Vec<f64>]) -> bool| {
        candidates
            .iter()
            .enumerate()
            .filter(|(_, kinds)| keep(kinds))
            .map(|(index, kinds)| (index, score(kinds)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(index, _)| index)
    };
    best(&in_view).or_else(|| best(&|_| true))
}

/// Mixture weights λ on the simplex minimising ‖μ_E − Σ λᵢ μᵢ‖² (Frank–Wolfe with exact line
/// search: a small QP, solved to a fine tolerance in a few hundred iterations).
pub fn mixture(expert: &[f64], candidates: &[Vec<f64>]) -> Vec<f64> {
    let n = candidates.len();
    if n == 0 {
        return Vec::new();
    }
    let mut lambda = vec![0.0; n];
    lambda[closest(expert, candidates).unwrap_or(0)] = 1.0;
    let dimension = expert.len();
    let combine = |lambda: &[f64]| -> Vec<f64> {
        let mut point = vec![0.0; dimension];
        for (weight, mu) in lambda.iter().zip(candidates) {
            for (p, v) in point.iter_mut().zip(mu) {
                *p += weight * v;
            }
        }
        point
    };
    for _ in 0..2000 {
        let point = combine(&lambda);
        let residual = difference(&point, expert); // gradient / 2
        // The vertex with the steepest descent.
        let vertex = (0..n)
            .min_by(|&a, &b| {
                let ga: f64 = candidates[a].iter().zip(&residual).map(|(m, r)| m * r).sum();
                let gb: f64 = candidates[b].iter().zip(&residual).map(|(m, r)| m * r).sum();
                ga.total_cmp(&gb)
            })
            .unwrap_or(0);
        let direction = difference(&candidates[vertex], &point);
        let dd: f64 = direction.iter().map(|d| d * d).sum();
        if dd <= 1e-18 {
            break;
        }
        let step = (-direction.iter().zip(&residual).map(|(d, r)| d * r).sum::<f64>() / dd)
            .clamp(0.0, 1.0);
        if step <= 1e-12 {
            break;
        }
        for (index, weight) in lambda.iter_mut().enumerate() {
            *weight *= 1.0 - step;
            if index == vertex {
                *weight += step;
            }
        }
    }
    lambda
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_matches_a_hand_worked_example() {
        // μ_E = (1, 1), μ⁽⁰⁾ = (0, 0): w⁽¹⁾ = (1, 1), t⁽¹⁾ = √2.
        let mut projection = Projection::start(vec![1.0, 1.0], &[0.0, 0.0]);
        assert_eq!(projection.weights, [1.0, 1.0]);
        assert!((projection.margin - 2f64.sqrt()).abs() < 1e-12);
        // μ⁽¹⁾ = (2, 0): x = (2, 0), y = (1, 1), xᵀy/xᵀx = 2/4, μ̄⁽¹⁾ = (1, 0).
        projection.update(&[2.0, 0.0], ProjectionStep::Line);
        assert_eq!(projection.projected, [1.0, 0.0]);
        assert_eq!(projection.weights, [0.0, 1.0]);
        assert!((projection.margin - 1.0).abs() < 1e-12);
        // μ⁽²⁾ = (0, 2): x = (−1, 2), y = (0, 1), ratio 2/5, μ̄⁽²⁾ = (0.6, 0.8), t = √0.2.
        projection.update(&[0.0, 2.0], ProjectionStep::Line);
        assert!((projection.projected[0] - 0.6).abs() < 1e-12);
        assert!((projection.projected[1] - 0.8).abs() < 1e-12);
        assert!((projection.margin - 0.2f64.sqrt()).abs() < 1e-12);
        let unit = projection.unit_weights();
        assert!((norm(&unit) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_segment_step_keeps_the_projection_among_the_policies_found() {
        // Both steps agree where the line's projection falls on the segment (ratio 1/2).
        let mut line = Projection::start(vec![1.0, 1.0], &[0.0, 0.0]);
        let mut segment = line.clone();
        line.update(&[2.0, 0.0], ProjectionStep::Line);
        segment.update(&[2.0, 0.0], ProjectionStep::Segment);
        assert_eq!(line, segment);
        // μ = (0, −1) is worse than μ̄ = (1, 0) under w = (0, 1): xᵀy = −1 < 0. The line puts μ̄
        // behind the old one, at (1.5, 0.5) — a negative share of the new policy —, the segment
        // leaves μ̄, w and t as they were.
        line.update(&[0.0, -1.0], ProjectionStep::Line);
        assert!((line.projected[0] - 1.5).abs() < 1e-12 && (line.projected[1] - 0.5).abs() < 1e-12);
        let before = segment.clone();
        segment.update(&[0.0, -1.0], ProjectionStep::Segment);
        assert_eq!(segment, before);
        // A ratio above one (μ_E beyond the new point along the line) stops at the new point:
        // from μ̄ = (0, 0) towards μ = (0.5, 0.5) with μ_E = (1, 1), ratio 2.
        let mut line = Projection::start(vec![1.0, 1.0], &[0.0, 0.0]);
        let mut segment = line.clone();
        line.update(&[0.5, 0.5], ProjectionStep::Line);
        segment.update(&[0.5, 0.5], ProjectionStep::Segment);
        assert_eq!(line.projected, [1.0, 1.0]);
        assert_eq!(segment.projected, [0.5, 0.5]);
        assert!((segment.margin - 0.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(ProjectionStep::default(), ProjectionStep::Line);
    }

    #[test]
    fn mixture_finds_the_convex_combination_and_closest_the_nearest_vertex() {
        let candidates = vec![vec![2.0, 0.0], vec![0.0, 2.0], vec![5.0, 5.0]];
        let expert = [1.0, 1.0];
        let lambda = mixture(&expert, &candidates);
        assert!((lambda.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        assert!((lambda[0] - 0.5).abs() < 1e-3 && (lambda[1] - 0.5).abs() < 1e-3, "{lambda:?}");
        assert_eq!(closest(&expert, &candidates), Some(0));
    }

    #[test]
    fn closest_in_view_passes_over_a_policy_that_loses_where_the_expert_never_did() {
        // Entries: three bins and a lost bit. The expert spreads over the bins and never loses;
        // the first candidate loses a third of the time but is nearer in L2 than the second,
        // which stays in view on one bin.
        let expert = [3.0, 3.0, 3.0, 0.0];
        let losing = vec![2.0, 2.0, 2.0, 3.0];
        let tight = vec![0.0, 9.0, 0.0, 0.0];
        let far = vec![0.0, 0.0, 9.0, 0.0];
        let candidates = vec![losing.clone(), tight, far];
        for norm in [Norm::L1, Norm::L2] {
            assert_eq!(closest_by(norm, &expert, &candidates), Some(0));
            assert_eq!(closest_in_view(norm, &expert, &candidates, &[3], 0.5), Some(1));
            // A loss within the tolerance still counts as in view.
            assert_eq!(closest_in_view(norm, &expert, &candidates, &[3], 3.0), Some(0));
            // When every candidate loses, the closest of all.
            let every_one_loses = [losing.clone(), vec![0.0, 0.0, 5.0, 4.0]];
            assert_eq!(closest_in_view(norm, &expert, &every_one_loses, &[3], 0.5), Some(0));
        }
    }

    #[test]
    fn worst_kind_passes_over_a_policy_that_fails_one_kind_of_sequence_its_mean_hides() {
        // Entries: three bins and a lost bit; two kinds of scenario. The expert spreads over
        // bins 0 and 1. `uneven` sits on bin 0 in one kind and on bin 1 in the other: its
        // kinds' mean is μ_E itself, though neither kind is near it; `steady` is a little off
        // on both kinds.
        let expert = [2.0, 2.0, 0.0, 0.0];
        let uneven = vec![vec![4.0, 0.0, 0.0, 0.0], vec![0.0, 4.0, 0.0, 0.0]];
        let steady = vec![vec![2.0, 1.0, 1.0, 0.0], vec![2.0, 1.0, 1.0, 0.0]];
        let mean = |kinds: &[Vec<f64>]| FeatureExpectation::from_sums(kinds, 4).mean;
        assert_eq!(closest_by(Norm::L1, &expert, &[mean(&uneven), mean(&steady)]), Some(0));
        assert_eq!(worst_kind_in_view(&expert, &[&uneven, &steady], &[3], 0.1), Some(1));
        // A candidate that loses on one kind (0.25 on the kinds' mean) is passed over while one
        // in view is at hand, or kept when its loss is within the tolerance.
        let losing = vec![vec![2.0, 2.0, 0.0, 0.0], vec![2.0, 1.5, 0.0, 0.5]];
        assert_eq!(worst_kind_in_view(&expert, &[&losing, &steady], &[3], 0.1), Some(1));
        assert_eq!(worst_kind_in_view(&expert, &[&losing, &steady], &[3], 0.3), Some(0));
        // When every candidate loses, the best of all; without kinds, no pick.
        let far = vec![vec![0.0, 0.0, 3.0, 1.0], vec![0.0, 0.0, 3.0, 1.0]];
        assert_eq!(worst_kind_in_view(&expert, &[&far, &losing], &[3], 0.1), Some(1));
        assert_eq!(worst_kind_in_view(&expert, &[&steady, &[]], &[3], 0.1), None);
        assert_eq!(worst_kind_in_view(&expert, &[], &[3], 0.1), None);
    }

    #[test]
    fn l1_closeness_does_not_reward_visits_scattered_over_bins_the_expert_never_visits() {
        // Ten bins. The first candidate moves 3 of the expert's 12 units from bin 0 to bin 1
        // (L1 6, L2 √18 ≈ 4.24); the second moves one unit from each of bins 2–5 to bins 6–9,
        // which the expert never visits (L1 8, L2 √8 ≈ 2.83). L2 prefers the scattered one.
        let expert = [4.0, 4.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let lump = vec![1.0, 7.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let scattered = vec![4.0, 4.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0];
        assert!((Norm::L1.distance(&expert, &lump) - 6.0).abs() < 1e-12);
        assert!((Norm::L1.distance(&expert, &scattered) - 8.0).abs() < 1e-12);
        assert!((Norm::L2.distance(&expert, &lump) - 18f64.sqrt()).abs() < 1e-12);
        assert!((Norm::L2.distance(&expert, &scattered) - 8f64.sqrt()).abs() < 1e-12);
        let candidates = vec![scattered, lump];
        assert_eq!(closest_in_view(Norm::L1, &expert, &candidates, &[], 0.0), Some(1));
        assert_eq!(closest_in_view(Norm::L2, &expert, &candidates, &[], 0.0), Some(0));
    }

    #[test]
    fn fusion_means_and_blocks() {
        let map = FeatureMap::new(Default::default(), 360.0);
        let dimension = map.dimension();
        let distance = map.block_range(Block::Distance);
        let radius = map.block_range(Block::Radius);
        let mut fixed = vec![0.0; dimension];
        fixed[distance.start + 24] = 90.0;
        let mut climb = vec![0.0; dimension];
        climb[radius.start + 4] = 70.0;
        let mut descend = vec![0.0; dimension];
        descend[radius.start + 5] = 70.0;
        let expectation = |mean: Vec<f64>| FeatureExpectation {
            std: vec![0.0; mean.len()],
            mean,
            trajectories: 1,
        };
        let parts = vec![
            (Task::FixedAltitude, expectation(fixed)),
            (Task::Climb, expectation(climb)),
            (Task::Descend, expectation(descend)),
        ];
        let mean = fuse(&parts, &map, Fusion::Mean, 0.99).unwrap();
        assert!((mean[distance.start + 24] - 30.0).abs() < 1e-12);
        assert!((mean[radius.start + 4] - 70.0 / 3.0).abs() < 1e-12);
        let block = fuse(&parts, &map, Fusion::Block, 0.99).unwrap();
        let mass = horizon_mass(0.99, Task::Combined.horizon());
        assert!((block[distance].iter().sum::<f64>() - mass).abs() < 1e-9);
        assert!((block[radius.start + 4] - mass / 2.0).abs() < 1e-9);
        assert!((block[radius.start + 5] - mass / 2.0).abs() < 1e-9);
        let error = fuse(&parts[1..], &map, Fusion::Mean, 0.99).unwrap_err();
        assert_eq!(
            error.to_string(),
            "no sub-task demonstration owns the distance block: ABS needs fixed-altitude and climb or descend demonstrations"
        );
    }

    fn climb_set(episodes: Vec<crate::demonstration::Episode>) -> DemonstrationSet {
        DemonstrationSet { task: Task::Climb, name: "hand".into(), source: "test".into(), episodes }
    }

    fn constant_episode(steps: usize, in_view: Option<Vec<bool>>) -> crate::demonstration::Episode {
        crate::demonstration::Episode {
            states: vec![vec![90.0, 88.2]; steps],
            actions: vec![0; steps],
            camera: None,
            in_view,
        }
    }

    fn climb_map() -> (FeatureMap, Vec<f64>) {
        let map = FeatureMap::new(crate::features::FeatureConfig::default(), 360.0);
        let mut phi = vec![0.0; map.dimension()];
        map.write(Task::Climb, &[90.0, 88.2], false, &mut phi);
        (map, phi)
    }

    #[test]
    fn a_truncated_demonstration_is_rescaled_to_the_horizons_mass() {
        // Ten steps of one state, no loss, horizon H: μ = φ(s)·Σ_{t<H} γ^t, as if the state had
        // been held for the whole horizon (the closed form, not the code's own fold).
        let (map, phi) = climb_map();
        let (gamma, horizon) = (0.99f64, Task::Climb.horizon());
        assert!(horizon > 10);
        let mu =
            expert_feature_expectation(&climb_set(vec![constant_episode(10, None)]), &map, gamma);
        let mass = (1.0 - gamma.powi(horizon as i32)) / (1.0 - gamma);
        for (entry, (got, phi)) in mu.mean.iter().zip(&phi).enumerate() {
            assert!((got - phi * mass).abs() < 1e-9, "entry {entry}: {got} vs {}", phi * mass);
        }
        assert!(phi.iter().filter(|v| **v == 1.0).count() >= 1);
        assert_eq!(mu.trajectories, 1);
    }

    #[test]
    fn a_loss_at_step_k_gives_the_lost_bits_the_rest_of_the_horizons_mass() {
        // In view for steps 0..4, lost at step 4 (what follows is never read): μ = φ(s)·Σ_{t<4} γ^t
        // plus, on each lost bit of the task's blocks, Σ_{4≤t<H} γ^t = γ⁴(1 − γ^{H−4})/(1 − γ).
        let (map, phi) = climb_map();
        let (gamma, horizon) = (0.99f64, Task::Climb.horizon());
        let flags = (0..10).map(|step| step < 4).collect();
        let mu = expert_feature_expectation(
            &climb_set(vec![constant_episode(10, Some(flags))]),
            &map,
            gamma,
        );
        let seen = (1.0 - gamma.powi(4)) / (1.0 - gamma);
        let lost = gamma.powi(4) * (1.0 - gamma.powi(horizon as i32 - 4)) / (1.0 - gamma);
        let lost_entries: Vec<usize> = map.lost_entries(Task::Climb).collect();
        assert!(!lost_entries.is_empty());
        for (entry, (got, phi)) in mu.mean.iter().zip(&phi).enumerate() {
            let want = phi * seen + if lost_entries.contains(&entry) { lost } else { 0.0 };
            assert!((got - want).abs() < 1e-9, "entry {entry}: {got} vs {want}");
        }
        // The whole horizon's mass is accounted for, per block, seen or lost.
        let total: f64 = mu.mean.iter().sum();
        let blocks = Block::owned_by(Task::Climb).len() as f64;
        assert!((total - blocks * (seen + lost)).abs() < 1e-9);
    }

    #[test]
    fn the_expert_expectation_is_the_mean_over_episodes_with_its_spread() {
        // A full-horizon episode and one lost at its first step: the mean of the two sums.
        let (map, phi) = climb_map();
        let (gamma, horizon) = (0.9f64, Task::Climb.horizon());
        let lost_first = constant_episode(3, Some(vec![false, true, true]));
        let mu = expert_feature_expectation(
            &climb_set(vec![constant_episode(horizon, None), lost_first]),
            &map,
            gamma,
        );
        let mass = (1.0 - gamma.powi(horizon as i32)) / (1.0 - gamma);
        let lost_entries: Vec<usize> = map.lost_entries(Task::Climb).collect();
        for (entry, (got, phi)) in mu.mean.iter().zip(&phi).enumerate() {
            let lost = if lost_entries.contains(&entry) { mass } else { 0.0 };
            let want = (phi * mass + lost) / 2.0;
            assert!((got - want).abs() < 1e-9, "entry {entry}: {got} vs {want}");
            // The sample standard deviation of two values a, b is |a − b|/√2.
            let spread = (phi * mass - lost).abs() / 2f64.sqrt();
            assert!((mu.std[entry] - spread).abs() < 1e-9, "std {entry}");
        }
    }

    #[test]
    fn horizon_mass_is_the_geometric_sum() {
        let mass = horizon_mass(0.99, 131);
        assert!((mass - (1.0 - 0.99f64.powi(131)) / 0.01).abs() < 1e-9);
    }
}
