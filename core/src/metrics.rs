//! Per-step evaluation metrics (docs/method.md §9) and their summary statistics.
//!
//! Distance error `‖(cx, cy) − (UGVx, UGVy)‖` in px, radius error `(ra_i − ra_a)²` in px², and
//! whether every UGV is in view, all of the whole group as it truly is (the reading's
//! [`GroupTruth`](crate::sim::GroupTruth)), seen or not. These are for evaluation only: learners
//! never see them.
//!
//! The errors are the paper's tracking metrics, so by default ([`ErrorSteps::InView`]) they are
//! summarised over the steps with every UGV inside the image, and a step with a UGV outside it
//! (a lost step) is counted apart, as its own outcome. Once the group leaves the image its true
//! image runs off towards the horizon: a ground point nearly level with the camera projects
//! thousands of pixels out, so over every step ([`ErrorSteps::AllSteps`], the definition before)
//! one lost flight's errors, unbounded, swamp every mean they enter.

use crate::math;
use serde::{Deserialize, Serialize};

use crate::sim::CameraReading;

/// The distance error of one step, px.
pub fn distance_error(cx: f64, cy: f64, ugv_x: f64, ugv_y: f64) -> f64 {
    math::hypot(cx - ugv_x, cy - ugv_y)
}

/// The radius error of one step, px².
pub fn radius_error(ra_i: f64, ra_a: f64) -> f64 {
    (ra_i - ra_a).powi(2)
}

/// The metrics of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepMetrics {
    /// Distance error, px.
    pub distance_error: f64,
    /// Radius error, px².
    pub radius_error: f64,
    /// Whether all UGVs were in view.
    pub all_in_view: bool,
}

impl StepMetrics {
    /// The metrics of a camera reading, from its ground truth.
    pub fn of(reading: &CameraReading) -> StepMetrics {
        let truth = &reading.truth;
        StepMetrics {
            distance_error: distance_error(reading.cx, reading.cy, truth.ugv_x, truth.ugv_y),
            radius_error: radius_error(reading.ra_i, truth.ra_a),
            all_in_view: reading.all_in_view,
        }
    }
}

/// Which steps the errors are summarised over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorSteps {
    /// The steps with every UGV inside the image (the default); lost steps are counted apart.
    #[default]
    InView,
    /// Every step, wherever the group's true image falls (unbounded once it leaves the image).
    AllSteps,
}

impl ErrorSteps {
    /// Both rules.
    pub const ALL: [ErrorSteps; 2] = [ErrorSteps::InView, ErrorSteps::AllSteps];

    /// The rule's name: `in-view` or `all-steps`.
    pub fn name(self) -> &'static str {
        match self {
            ErrorSteps::InView => "in-view",
            ErrorSteps::AllSteps => "all-steps",
        }
    }

    /// The rule of a name, or an error that lists the names.
    pub fn parse(name: &str) -> Result<ErrorSteps, String> {
        ErrorSteps::ALL
            .into_iter()
            .find(|rule| rule.name() == name)
            .ok_or_else(|| format!("unknown error steps {name:?}: expected in-view or all-steps"))
    }

    /// Whether a step's errors count under this rule.
    pub fn counts(self, all_in_view: bool) -> bool {
        all_in_view || self == ErrorSteps::AllSteps
    }
}

impl std::str::FromStr for ErrorSteps {
    type Err = String;

    fn from_str(name: &str) -> Result<ErrorSteps, String> {
        ErrorSteps::parse(name)
    }
}

impl std::fmt::Display for ErrorSteps {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Mean and standard deviation of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// Sample mean.
    pub mean: f64,
    /// Sample standard deviation (n − 1 in the denominator; 0 for a single value).
    pub std: f64,
}

/// Running mean and variance (Welford), numerically stable over long runs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunningStats {
    count: u64,
    mean: f64,
    sum_squares: f64,
}

impl RunningStats {
    /// Add one value.
    pub fn push(&mut self, value: f64) {
        self.count += 1;
        let delta = value - self.mean;
        self.mean += delta / self.count as f64;
        self.sum_squares += delta * (value - self.mean);
    }

    /// Number of values seen.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Mean and sample standard deviation, or `None` with no values.
    pub fn summary(&self) -> Option<MeanStd> {
        match self.count {
            0 => None,
            1 => Some(MeanStd { mean: self.mean, std: 0.0 }),
            n => Some(MeanStd { mean: self.mean, std: (self.sum_squares / (n - 1) as f64).sqrt() }),
        }
    }
}

/// Accumulates step metrics into the summary of docs/method.md §9.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MetricsAccumulator {
    /// Distance errors seen.
    pub distance: RunningStats,
    /// Radius errors seen.
    pub radius: RunningStats,
    in_view_steps: u64,
    view_steps: u64,
}

impl MetricsAccumulator {
    /// Add one step: its in-view flag, and its errors where `over` counts them.
    pub fn push(&mut self, step: &StepMetrics, over: ErrorSteps) {
        if over.counts(step.all_in_view) {
            self.distance.push(step.distance_error);
            self.radius.push(step.radius_error);
        }
        self.push_in_view(step.all_in_view);
    }

    /// Add one step's in-view flag alone.
    pub fn push_in_view(&mut self, all_in_view: bool) {
        self.view_steps += 1;
        self.in_view_steps += u64::from(all_in_view);
    }

    /// Steps with an in-view flag, and of them those with a UGV out of view.
    pub fn lost_of(&self) -> (u64, u64) {
        (self.view_steps - self.in_view_steps, self.view_steps)
    }

    /// Fraction of steps with all UGVs in view, or `None` with no flags seen.
    pub fn in_view_rate(&self) -> Option<f64> {
        (self.view_steps > 0).then(|| self.in_view_steps as f64 / self.view_steps as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_match_their_definitions() {
        assert_eq!(distance_error(320.0, 180.0, 323.0, 184.0), 5.0);
        assert_eq!(radius_error(90.0, 80.0), 100.0);
    }

    #[test]
    fn running_stats_match_the_two_pass_formula() {
        let values = [3.0, 7.0, 7.0, 19.0, 24.5];
        let mut stats = RunningStats::default();
        values.iter().for_each(|v| stats.push(*v));
        let mean = values.iter().sum::<f64>() / 5.0;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
        let summary = stats.summary().unwrap();
        assert!((summary.mean - mean).abs() < 1e-12);
        assert!((summary.std - std).abs() < 1e-12);
        assert!(RunningStats::default().summary().is_none());
    }

    #[test]
    fn in_view_rate_counts_flags() {
        let mut accumulator = MetricsAccumulator::default();
        assert_eq!(accumulator.in_view_rate(), None);
        for flag in [true, true, false, true] {
            accumulator.push_in_view(flag);
        }
        assert_eq!(accumulator.in_view_rate(), Some(0.75));
        assert_eq!(accumulator.lost_of(), (1, 4));
    }

    #[test]
    fn errors_count_only_in_view_steps_unless_asked_for_every_step() {
        let step = |distance: f64, all_in_view: bool| StepMetrics {
            distance_error: distance,
            radius_error: distance * distance,
            all_in_view,
        };
        let steps = [step(2.0, true), step(4.0, true), step(1e9, false)];
        let mut in_view = MetricsAccumulator::default();
        let mut every = MetricsAccumulator::default();
        for s in &steps {
            in_view.push(s, ErrorSteps::InView);
            every.push(s, ErrorSteps::AllSteps);
        }
        assert_eq!(in_view.distance.summary().unwrap().mean, 3.0);
        assert_eq!(in_view.radius.summary().unwrap().mean, 10.0);
        assert_eq!(every.distance.count(), 3);
        assert_eq!(in_view.lost_of(), (1, 3));
        assert_eq!(every.lost_of(), (1, 3));
        for rule in ErrorSteps::ALL {
            assert_eq!(ErrorSteps::parse(rule.name()), Ok(rule));
        }
        assert!(ErrorSteps::parse("every").unwrap_err().contains("in-view or all-steps"));
        assert_eq!(ErrorSteps::default(), ErrorSteps::InView);
    }
}
