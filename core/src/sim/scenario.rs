//! The UGV manoeuvres of docs/method.md §3 as scripted formation references.
//!
//! A scenario is a short list of segments. In each, the formation's reference frame moves
//! forward along its heading at the group speed, turns at a constant yaw rate, and its
//! half-spacing (how far UGV2 and UGV3 stand either side of UGV1) changes at a constant rate.
//! Each UGV then follows its slot in that frame with its own noisy (V, ω) drive.

use crate::math;
use serde::{Deserialize, Serialize};

use crate::random::Rng;
use crate::task::Task;

/// Most segments a scenario has (combined: four periods).
pub const MAX_SEGMENTS: usize = 4;

/// One stretch of a manoeuvre.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Segment {
    /// Length in control steps.
    pub steps: usize,
    /// Yaw rate of the formation, rad/s (+ turns left).
    pub yaw_rate: f64,
    /// Rate of change of the half-spacing, m/s (+ separates).
    pub spread_rate: f64,
}

/// The four patterns of the combined task (docs/method.md §3), numbered 1–4 as in the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Pattern {
    /// 1: UGV2 and UGV3 separate while the group turns left.
    SeparationLeft = 1,
    /// 2: they converge while the group turns right.
    CohesionRight = 2,
    /// 3: they separate while the group turns right.
    SeparationRight = 3,
    /// 4: they converge while the group turns left.
    CohesionLeft = 4,
}

impl Pattern {
    /// The patterns by number.
    pub const ALL: [Pattern; 4] = [
        Pattern::SeparationLeft,
        Pattern::CohesionRight,
        Pattern::SeparationRight,
        Pattern::CohesionLeft,
    ];

    /// The pattern with this number (1–4).
    pub fn from_number(number: u8) -> Option<Pattern> {
        Pattern::ALL.into_iter().find(|pattern| *pattern as u8 == number)
    }

    /// +1 for separation, −1 for cohesion.
    pub fn spread_sign(self) -> f64 {
        match self {
            Pattern::SeparationLeft | Pattern::SeparationRight => 1.0,
            Pattern::CohesionRight | Pattern::CohesionLeft => -1.0,
        }
    }

    /// +1 for a left turn, −1 for a right turn.
    pub fn turn_sign(self) -> f64 {
        match self {
            Pattern::SeparationLeft | Pattern::CohesionLeft => 1.0,
            Pattern::CohesionRight | Pattern::SeparationRight => -1.0,
        }
    }
}

/// How a scenario is chosen at reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ScenarioChoice {
    /// Drawn from the seed (for combined: a random valid 4-period sequence).
    #[default]
    Random,
    /// The combined task's four patterns, given explicitly.
    Sequence([Pattern; 4]),
}

/// Manoeuvre parameters; every setting has a documented default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioConfig {
    /// Speed of the formation along its heading, m/s. It equals the UAV's basic forward speed
    /// so that climb and descend, whose actions all fly forward at 0.5 m/s, can keep up.
    pub group_speed: f64,
    /// How far UGV1 leads the line of UGV2 and UGV3, m.
    pub lead: f64,
    /// Half-spacing bounds for the combined task, m ("keep the group radius within bounds").
    pub min_spread: f64,
    /// Upper half-spacing bound, m.
    pub max_spread: f64,
    /// Change of half-spacing over one combined period, m.
    pub combined_spread_step: f64,
    /// Heading change over one combined period, degrees: drawn from this range.
    pub combined_turn_degrees: [f64; 2],
    /// Heading change of each fixed-altitude turn, degrees: drawn from this range.
    pub fixed_altitude_turn_degrees: [f64; 2],
    /// Half-spacing of the fixed-altitude formation, m: drawn from this range.
    pub fixed_altitude_spread: [f64; 2],
    /// Half-spacing before climb's separation, m: drawn from this range.
    pub climb_start_spread: [f64; 2],
    /// Factor by which climb's separation (or descend's cohesion) changes the half-spacing.
    pub spread_factor: [f64; 2],
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        ScenarioConfig {
            group_speed: 0.5,
            lead: 0.8,
            min_spread: 2.0,
            max_spread: 5.0,
            combined_spread_step: 1.0,
            combined_turn_degrees: [20.0, 40.0],
            fixed_altitude_turn_degrees: [40.0, 70.0],
            fixed_altitude_spread: [2.5, 3.5],
            climb_start_spread: [2.2, 2.8],
            spread_factor: [1.7, 2.0],
        }
    }
}

/// The error for a scenario that cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A pattern number outside 1–4.
    #[error(
        "pattern {0} is not one of 1 (separation-left), 2 (cohesion-right), 3 (separation-right), 4 (cohesion-left)"
    )]
    UnknownPattern(u8),
    /// A sequence that is not four patterns long.
    #[error("a combined sequence has 4 patterns, this one has {0}")]
    SequenceLength(usize),
    /// A sequence whose spread cannot stay within bounds from any starting spread.
    #[error(
        "sequence {sequence:?} cannot keep the group's half-spacing within [{min} m, {max} m]: it spans {span} m"
    )]
    SpreadOutOfBounds {
        /// The pattern numbers.
        sequence: [u8; 4],
        /// Lower bound, m.
        min: f64,
        /// Upper bound, m.
        max: f64,
        /// Range the sequence sweeps, m.
        span: f64,
    },
    /// A sequence given for a task other than combined.
    #[error("a pattern sequence applies to the combined task only, not to {0}")]
    NotCombined(Task),
}

/// The starting half-spacing of a combined sequence: the one closest to the middle of the
/// bounds that keeps every period's end within them; refused for a sequence that sweeps more
/// than the bounds allow (four separations, say).
pub fn sequence_start(patterns: &[Pattern; 4], config: &ScenarioConfig) -> Result<f64, Error> {
    let step = config.combined_spread_step;
    let middle = (config.min_spread + config.max_spread) / 2.0;
    let mut offset = 0.0f64;
    let (mut lowest, mut highest) = (0.0f64, 0.0f64);
    for pattern in patterns {
        offset += pattern.spread_sign() * step;
        lowest = lowest.min(offset);
        highest = highest.max(offset);
    }
    let low_start = config.min_spread - lowest;
    let high_start = config.max_spread - highest;
    if low_start > high_start + 1e-9 {
        return Err(Error::SpreadOutOfBounds {
            sequence: patterns.map(|pattern| pattern as u8),
            min: config.min_spread,
            max: config.max_spread,
            span: highest - lowest,
        });
    }
    Ok(middle.clamp(low_start, high_start))
}

/// Parse pattern numbers (e.g. `[1, 2, 3, 4]`) into a sequence.
pub fn parse_sequence(numbers: &[u8]) -> Result<[Pattern; 4], Error> {
    if numbers.len() != 4 {
        return Err(Error::SequenceLength(numbers.len()));
    }
    let mut sequence = [Pattern::SeparationLeft; 4];
    for (slot, &number) in sequence.iter_mut().zip(numbers) {
        *slot = Pattern::from_number(number).ok_or(Error::UnknownPattern(number))?;
    }
    Ok(sequence)
}

/// The kinds of combined sequence valid under `config`: the spread's direction in each of the
/// four periods (+1 separation, −1 cohesion) of every sequence a random draw can give — from
/// the middle half-spacing, every period's end within the bounds — separation first. Under the
/// default bounds there are four: + − + −, + − − +, − + + −, − + − +.
pub fn sequence_kinds(config: &ScenarioConfig) -> Vec<[i8; 4]> {
    let middle = (config.min_spread + config.max_spread) / 2.0;
    let step = config.combined_spread_step;
    let within =
        |spread: f64| spread >= config.min_spread - 1e-9 && spread <= config.max_spread + 1e-9;
    let mut kinds = Vec::new();
    for code in 0..16u8 {
        // Bit 3 − k clear: period k separates, so the kinds come separation first.
        let kind: [i8; 4] = std::array::from_fn(|k| if code >> (3 - k) & 1 == 0 { 1 } else { -1 });
        let mut spread = middle;
        let valid = kind.iter().all(|sign| {
            spread += f64::from(*sign) * step;
            within(spread)
        });
        if valid {
            kinds.push(kind);
        }
    }
    kinds
}

/// A combined sequence of `kind` (see [`sequence_kinds`]), each period's turn drawn from `rng`.
pub fn sequence_of_kind(kind: [i8; 4], rng: &mut Rng) -> [Pattern; 4] {
    kind.map(|spread| {
        let left = rng.below(2) == 0;
        match (spread > 0, left) {
            (true, true) => Pattern::SeparationLeft,
            (true, false) => Pattern::SeparationRight,
            (false, true) => Pattern::CohesionLeft,
            (false, false) => Pattern::CohesionRight,
        }
    })
}

/// A fully drawn manoeuvre: segments, starting half-spacing and (for combined) its patterns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// The segments, `segment_count` of them used.
    pub segments: [Segment; MAX_SEGMENTS],
    /// How many of `segments` are used.
    pub segment_count: usize,
    /// Half-spacing at the start, m.
    pub initial_spread: f64,
    /// The combined task's patterns.
    pub patterns: Option<[Pattern; 4]>,
}

impl Scenario {
    /// Draw the scenario for `task` from `rng`, or build it from an explicit sequence.
    pub fn build(
        task: Task,
        choice: ScenarioChoice,
        config: &ScenarioConfig,
        control_period: f64,
        rng: &mut Rng,
    ) -> Result<Scenario, Error> {
        if let (ScenarioChoice::Sequence(_), false) = (choice, task == Task::Combined) {
            return Err(Error::NotCombined(task));
        }
        let horizon = task.horizon();
        let mut scenario = Scenario {
            segments: [Segment::default(); MAX_SEGMENTS],
            segment_count: 0,
            initial_spread: 0.0,
            patterns: None,
        };
        let seconds = |steps: usize| steps as f64 * control_period;
        let draw = |rng: &mut Rng, range: [f64; 2]| rng.uniform_in(range[0], range[1]);
        match task {
            Task::FixedAltitude => {
                // Forward, turn left, turn right.
                let forward = 80 + rng.below(31);
                let left = (horizon - forward) / 2 + rng.below(21) - 10;
                let right = horizon - forward - left;
                let left_turn = draw(rng, config.fixed_altitude_turn_degrees).to_radians();
                let right_turn = draw(rng, config.fixed_altitude_turn_degrees).to_radians();
                scenario.initial_spread = draw(rng, config.fixed_altitude_spread);
                scenario.push(Segment { steps: forward, yaw_rate: 0.0, spread_rate: 0.0 });
                scenario.push(Segment {
                    steps: left,
                    yaw_rate: left_turn / seconds(left),
                    spread_rate: 0.0,
                });
                scenario.push(Segment {
                    steps: right,
                    yaw_rate: -right_turn / seconds(right),
                    spread_rate: 0.0,
                });
            }
            Task::Climb | Task::Descend => {
                // Forward in formation, separation (climb) or cohesion (descend), forward.
                let first = horizon / 3 - 5 + rng.below(11);
                let second = (horizon * 5) / 12 - 5 + rng.below(11);
                let third = horizon - first - second;
                let narrow = draw(rng, config.climb_start_spread);
                let wide = narrow * draw(rng, config.spread_factor);
                let (from, to) = if task == Task::Climb { (narrow, wide) } else { (wide, narrow) };
                scenario.initial_spread = from;
                scenario.push(Segment { steps: first, yaw_rate: 0.0, spread_rate: 0.0 });
                scenario.push(Segment {
                    steps: second,
                    yaw_rate: 0.0,
                    spread_rate: (to - from) / seconds(second),
                });
                scenario.push(Segment { steps: third, yaw_rate: 0.0, spread_rate: 0.0 });
            }
            Task::Combined => {
                let step = config.combined_spread_step;
                let middle = (config.min_spread + config.max_spread) / 2.0;
                let patterns = match choice {
                    ScenarioChoice::Sequence(patterns) => patterns,
                    ScenarioChoice::Random => {
                        // Each period draws among the patterns that keep the spread in bounds.
                        let mut spread = middle;
                        let mut patterns = [Pattern::SeparationLeft; 4];
                        for slot in &mut patterns {
                            let mut allowed = [Pattern::SeparationLeft; 4];
                            let mut count = 0;
                            for pattern in Pattern::ALL {
                                let next = spread + pattern.spread_sign() * step;
                                if next >= config.min_spread - 1e-9
                                    && next <= config.max_spread + 1e-9
                                {
                                    allowed[count] = pattern;
                                    count += 1;
                                }
                            }
                            *slot = allowed[rng.below(count.max(1))];
                            spread += slot.spread_sign() * step;
                        }
                        patterns
                    }
                };
                scenario.initial_spread = sequence_start(&patterns, config)?;
                scenario.patterns = Some(patterns);
                let period = horizon / 4;
                for (index, pattern) in patterns.into_iter().enumerate() {
                    let steps = if index < 3 { period + 1 } else { horizon - 3 * (period + 1) };
                    let turn = draw(rng, config.combined_turn_degrees).to_radians();
                    scenario.push(Segment {
                        steps,
                        yaw_rate: pattern.turn_sign() * turn / seconds(steps),
                        spread_rate: pattern.spread_sign() * step / seconds(steps),
                    });
                }
            }
        }
        debug_assert_eq!(scenario.total_steps(), horizon);
        Ok(scenario)
    }

    fn push(&mut self, segment: Segment) {
        self.segments[self.segment_count] = segment;
        self.segment_count += 1;
    }

    /// The used segments.
    pub fn segments(&self) -> &[Segment] {
        &self.segments[..self.segment_count]
    }

    /// Total length in control steps (the task's horizon).
    pub fn total_steps(&self) -> usize {
        self.segments().iter().map(|segment| segment.steps).sum()
    }

    /// The segment that control step `step` falls in (the last one past the end).
    pub fn segment_at(&self, step: usize) -> Segment {
        let mut start = 0;
        for segment in self.segments() {
            if step < start + segment.steps {
                return *segment;
            }
            start += segment.steps;
        }
        self.segments[self.segment_count.saturating_sub(1)]
    }
}

/// The formation's reference frame as it moves.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FormationReference {
    /// Reference centre of the formation on the ground, m.
    pub centre: [f64; 2],
    /// Heading, rad (0 is +x).
    pub heading: f64,
    /// Half-spacing, m.
    pub spread: f64,
}

impl FormationReference {
    /// Advance by `dt` seconds under `segment` at `speed`.
    pub fn advance(&mut self, segment: &Segment, speed: f64, dt: f64) {
        let (sin, cos) = math::sin_cos(self.heading);
        self.centre[0] += speed * cos * dt;
        self.centre[1] += speed * sin * dt;
        self.heading += segment.yaw_rate * dt;
        self.spread += segment.spread_rate * dt;
    }

    /// Slot offsets of UGV1..UGV3 in the formation frame (forward, left), m. UGV1 leads on the
    /// centre line; UGV2 stands left and UGV3 right, `spread` either side. The offsets' centroid
    /// is the frame's origin.
    pub fn slot_offsets(spread: f64, lead: f64) -> [[f64; 2]; 3] {
        let forward = lead * 2.0 / 3.0;
        let back = -lead / 3.0;
        [[forward, 0.0], [back, spread], [back, -spread]]
    }

    /// The world position of slot `index` and its reference velocity under `segment`.
    pub fn slot(
        &self,
        index: usize,
        segment: &Segment,
        speed: f64,
        lead: f64,
    ) -> ([f64; 2], [f64; 2]) {
        let offsets = Self::slot_offsets(self.spread, lead);
        let [forward, left] = offsets[index];
        let (sin, cos) = math::sin_cos(self.heading);
        let position = [
            self.centre[0] + cos * forward - sin * left,
            self.centre[1] + sin * forward + cos * left,
        ];
        // d/dt of the slot: the centre's velocity, the frame's rotation and the spread's change.
        let lateral_rate = match index {
            1 => segment.spread_rate,
            2 => -segment.spread_rate,
            _ => 0.0,
        };
        let omega = segment.yaw_rate;
        let velocity = [
            speed * cos + omega * (-sin * forward - cos * left) - sin * lateral_rate,
            speed * sin + omega * (cos * forward - sin * left) + cos * lateral_rate,
        ];
        (position, velocity)
    }

    /// The radius of the formation's slots about their centroid, m.
    pub fn slot_radius(spread: f64, lead: f64) -> f64 {
        Self::slot_offsets(spread, lead)
            .iter()
            .map(|[x, y]| math::hypot(*x, *y))
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_fills_its_horizon() {
        let config = ScenarioConfig::default();
        for task in Task::ALL {
            for seed in 0..50 {
                let mut rng = Rng::new(seed);
                let scenario =
                    Scenario::build(task, ScenarioChoice::Random, &config, 0.5, &mut rng).unwrap();
                assert_eq!(scenario.total_steps(), task.horizon(), "{task} seed {seed}");
                assert!(scenario.segments().iter().all(|s| s.steps > 0));
            }
        }
    }

    #[test]
    fn random_combined_sequences_keep_the_spread_in_bounds() {
        let config = ScenarioConfig::default();
        for seed in 0..200 {
            let mut rng = Rng::new(seed);
            let scenario =
                Scenario::build(Task::Combined, ScenarioChoice::Random, &config, 0.5, &mut rng)
                    .unwrap();
            let mut spread = scenario.initial_spread;
            for segment in scenario.segments() {
                spread += segment.spread_rate * segment.steps as f64 * 0.5;
                assert!(spread >= config.min_spread - 1e-9 && spread <= config.max_spread + 1e-9);
            }
        }
    }

    #[test]
    fn the_sequence_kinds_are_the_kinds_random_draws_give_and_each_builds() {
        let kind_of = |patterns: [Pattern; 4]| patterns.map(|p| p.spread_sign() as i8);
        for (min_spread, max_spread) in [(2.0, 5.0), (1.0, 6.0), (1.5, 7.5)] {
            let config = ScenarioConfig { min_spread, max_spread, ..ScenarioConfig::default() };
            let kinds = sequence_kinds(&config);
            let mut drawn = std::collections::BTreeSet::new();
            for seed in 0..400 {
                let mut rng = Rng::new(seed);
                let scenario =
                    Scenario::build(Task::Combined, ScenarioChoice::Random, &config, 0.5, &mut rng)
                        .unwrap();
                drawn.insert(kind_of(scenario.patterns.unwrap()));
            }
            let listed: std::collections::BTreeSet<_> = kinds.iter().copied().collect();
            assert_eq!(listed, drawn, "bounds [{min_spread}, {max_spread}]");
            assert_eq!(listed.len(), kinds.len());
            for (seed, kind) in kinds.iter().enumerate() {
                let mut rng = Rng::new(seed as u64);
                let patterns = sequence_of_kind(*kind, &mut rng);
                assert_eq!(kind_of(patterns), *kind);
                Scenario::build(
                    Task::Combined,
                    ScenarioChoice::Sequence(patterns),
                    &config,
                    0.5,
                    &mut rng,
                )
                .unwrap();
            }
        }
        let default = sequence_kinds(&ScenarioConfig::default());
        assert_eq!(default, [[1, -1, 1, -1], [1, -1, -1, 1], [-1, 1, 1, -1], [-1, 1, -1, 1]]);
    }

    #[test]
    fn explicit_sequences_are_checked() {
        let config = ScenarioConfig::default();
        let mut rng = Rng::new(1);
        let sequence = parse_sequence(&[1, 2, 3, 4]).unwrap();
        let scenario = Scenario::build(
            Task::Combined,
            ScenarioChoice::Sequence(sequence),
            &config,
            0.5,
            &mut rng,
        )
        .unwrap();
        assert_eq!(scenario.patterns, Some(sequence));
        let signs: Vec<(f64, f64)> = scenario
            .segments()
            .iter()
            .map(|s| (s.yaw_rate.signum(), s.spread_rate.signum()))
            .collect();
        assert_eq!(signs, [(1.0, 1.0), (-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0)]);

        assert_eq!(
            parse_sequence(&[1, 2, 5, 4]).unwrap_err().to_string(),
            "pattern 5 is not one of 1 (separation-left), 2 (cohesion-right), 3 (separation-right), 4 (cohesion-left)"
        );
        assert_eq!(
            parse_sequence(&[1, 2]).unwrap_err().to_string(),
            "a combined sequence has 4 patterns, this one has 2"
        );
        let four_separations = parse_sequence(&[1, 3, 1, 3]).unwrap();
        let error = Scenario::build(
            Task::Combined,
            ScenarioChoice::Sequence(four_separations),
            &config,
            0.5,
            &mut rng,
        )
        .unwrap_err();
        assert_eq!(
            error.to_string(),
            "sequence [1, 3, 1, 3] cannot keep the group's half-spacing within [2 m, 5 m]: it spans 4 m"
        );
        let error = Scenario::build(
            Task::Climb,
            ScenarioChoice::Sequence(sequence),
            &config,
            0.5,
            &mut rng,
        )
        .unwrap_err();
        assert_eq!(
            error.to_string(),
            "a pattern sequence applies to the combined task only, not to climb"
        );
    }

    #[test]
    fn slot_velocity_is_the_derivative_of_slot_position() {
        let segment = Segment { steps: 10, yaw_rate: 0.05, spread_rate: 0.04 };
        let mut reference = FormationReference { centre: [1.0, 2.0], heading: 0.3, spread: 3.0 };
        let dt = 1e-6;
        for index in 0..3 {
            let (before, velocity) = reference.slot(index, &segment, 0.5, 0.8);
            let mut after_reference = reference;
            after_reference.advance(&segment, 0.5, dt);
            let (after, _) = after_reference.slot(index, &segment, 0.5, 0.8);
            for axis in 0..2 {
                let numeric = (after[axis] - before[axis]) / dt;
                assert!(
                    (numeric - velocity[axis]).abs() < 1e-4,
                    "slot {index}: {numeric} vs {velocity:?}"
                );
            }
        }
        reference.advance(&segment, 0.5, 1.0);
    }
}
