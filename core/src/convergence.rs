//! How an apprenticeship run converges: whether each iteration's policy kept the UGVs in view,
//! how t and each policy's own distance to μ_E went, how often a policy that kept them in view
//! was followed by one that lost them, and whether the reward the learner trained for ever paid
//! for losing them. The loop ([`crate::experiment::Apprenticeship`]) computes each iteration's
//! figures as it records it and keeps the running [`Summary`] in its checkpoint, so a service
//! shows it without reading the iterations back.

use serde::{Deserialize, Serialize};

/// One learned iteration's figures (π⁽⁰⁾, the random policy, has none).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IterationConvergence {
    /// The iteration (1, 2, ...).
    pub index: usize,
    /// Its policy lost UGVs no more than the demonstrations did (selection's in-view test).
    pub in_view: bool,
    /// The projection's t after it (‖μ_E − μ̄‖₂, which never rises).
    pub t: f64,
    /// Its own policy's distance to the target, ‖μ_E − μ⁽ⁱ⁾‖₂.
    pub distance: f64,
    /// The lost state's reward per step of the horizon left, under the weights the learner
    /// trained for (w with the experiment's `lost_reward` applied).
    pub lost_reward: f64,
    /// The lowest reward a state in view has under the same weights: losing the UGVs pays
    /// better than flying on in such a state when `lost_reward` is above it.
    pub worst_in_view_reward: f64,
}

impl IterationConvergence {
    /// The learner was paid a positive reward for the lost state.
    pub fn lost_rewarded(&self) -> bool {
        self.lost_reward > 0.0
    }

    /// The learner was paid more for the lost state than for the worst state in view.
    pub fn losing_paid(&self) -> bool {
        self.lost_reward > self.worst_in_view_reward
    }
}

/// The running summary of a run's learned iterations.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Summary {
    /// Iterations learned (π⁽⁰⁾ not counted).
    pub iterations: usize,
    /// Of them, those whose policy kept the UGVs in view.
    pub in_view: usize,
    /// Iterations whose policy lost the UGVs after the one before kept them in view.
    pub collapses: usize,
    /// Iterations whose learner was paid a positive reward for the lost state.
    pub lost_rewarded: usize,
    /// Iterations whose learner was paid more for the lost state than for the worst state in
    /// view.
    pub losing_paid: usize,
    /// The lowest t (the projection's margin) over the learned iterations.
    pub t_best: Option<f64>,
    /// t after the last learned iteration.
    pub t_final: Option<f64>,
    /// The lowest distance of an iteration's policy to μ_E.
    pub distance_best: Option<f64>,
    /// The last iteration's policy's distance to μ_E.
    pub distance_final: Option<f64>,
    /// Whether the last iteration's policy kept the UGVs in view (none before any).
    pub last_in_view: Option<bool>,
}

impl Summary {
    /// The summary of `iterations` (in order).
    pub fn of<'a>(iterations: impl IntoIterator<Item = &'a IterationConvergence>) -> Summary {
        let mut summary = Summary::default();
        for iteration in iterations {
            summary.push(iteration);
        }
        summary
    }

    /// Count the next learned iteration in.
    pub fn push(&mut self, iteration: &IterationConvergence) {
        let lowest = |best: Option<f64>, value: f64| match best {
            _ if !value.is_finite() => best,
            Some(best) => Some(best.min(value)),
            None => Some(value),
        };
        self.iterations += 1;
        self.in_view += usize::from(iteration.in_view);
        self.collapses += usize::from(self.last_in_view == Some(true) && !iteration.in_view);
        self.lost_rewarded += usize::from(iteration.lost_rewarded());
        self.losing_paid += usize::from(iteration.losing_paid());
        self.t_best = lowest(self.t_best, iteration.t);
        self.t_final = Some(iteration.t).filter(|t| t.is_finite());
        self.distance_best = lowest(self.distance_best, iteration.distance);
        self.distance_final = Some(iteration.distance).filter(|d| d.is_finite());
        self.last_in_view = Some(iteration.in_view);
    }

    /// The share of learned iterations whose policy kept the UGVs in view (0 with none).
    pub fn in_view_share(&self) -> f64 {
        if self.iterations == 0 { 0.0 } else { self.in_view as f64 / self.iterations as f64 }
    }

    /// The last policy's distance to μ_E over the best one's: 1 when the loop ended on its
    /// best match, above when it moved away again.
    pub fn distance_ratio(&self) -> Option<f64> {
        match (self.distance_final, self.distance_best) {
            (Some(last), Some(best)) if best > 0.0 => Some(last / best),
            (Some(last), Some(_)) => Some(if last > 0.0 { f64::INFINITY } else { 1.0 }),
            _ => None,
        }
    }

    /// The summary as the service and the reports show it: its fields, with the in-view share
    /// and the final-over-best distance ratio.
    pub fn to_json(&self) -> serde_json::Value {
        let mut value = serde_json::to_value(self).unwrap_or_default();
        value["in_view_share"] = serde_json::json!(self.in_view_share());
        value["distance_ratio"] = serde_json::json!(self.distance_ratio());
        value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn iteration(index: usize, in_view: bool, t: f64, distance: f64) -> IterationConvergence {
        IterationConvergence {
            index,
            in_view,
            t,
            distance,
            lost_reward: if in_view { -0.5 } else { 0.25 },
            worst_in_view_reward: -0.4,
        }
    }

    /// Keep, keep, lose, keep, lose, lose: 3 of 6 in view and two collapses (a loss after a
    /// kept view; a loss after a loss is not one); t's and the distance's best and final; the
    /// lost state rewarded and paid on the three lost iterations.
    #[test]
    fn in_view_iterations_collapses_and_paid_losses_are_counted() {
        let pattern = [true, true, false, true, false, false];
        let distances = [5.0, 2.0, 9.0, 3.0, 8.0, 4.0];
        let iterations: Vec<IterationConvergence> = pattern
            .iter()
            .zip(distances)
            .enumerate()
            .map(|(i, (keeps, distance))| iteration(i + 1, *keeps, 8.0 - i as f64, distance))
            .collect();
        let summary = Summary::of(&iterations);
        assert_eq!((summary.iterations, summary.in_view, summary.collapses), (6, 3, 2));
        assert_eq!((summary.lost_rewarded, summary.losing_paid), (3, 3));
        assert!((summary.in_view_share() - 0.5).abs() < 1e-12);
        assert_eq!((summary.t_best, summary.t_final), (Some(3.0), Some(3.0)));
        assert_eq!((summary.distance_best, summary.distance_final), (Some(2.0), Some(4.0)));
        assert_eq!(summary.distance_ratio(), Some(2.0));
        assert_eq!(summary.last_in_view, Some(false));
        let json = summary.to_json();
        assert_eq!(json["in_view_share"], 0.5);
        assert_eq!(json["collapses"], 2);
        // Pushed one by one, the same summary.
        let mut running = Summary::default();
        iterations.iter().for_each(|i| running.push(i));
        assert_eq!(running, summary);
        // Nothing learned yet.
        let none = Summary::default();
        assert_eq!((none.in_view_share(), none.t_best, none.distance_ratio()), (0.0, None, None));
    }
}
