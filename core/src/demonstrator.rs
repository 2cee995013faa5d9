//! The synthetic demonstrator of docs/method.md §4: a seeded stand-in for the human pilot.
//!
//! It sees only what the camera view shows (the Table I quantities of past frames) and
//! remembers the keys it pressed; it never reads the world's ground truth. It flies with the
//! task's own action table and behaves like a person at a keyboard: it reacts to a frame that is
//! one or two control steps old, holds a key a little longer than needed, and now and then
//! presses late (keeps the previous key) or presses a wrong key. [`Skill`] names three levels
//! of those imperfections; `divided_attention` makes them grow on the task that asks for
//! lateral and vertical control at once.

use crate::math;
use serde::{Deserialize, Serialize};

use crate::demonstration::{DemonstrationSet, Episode};
use crate::random::{Rng, derive_seed};
use crate::sim::{CameraReading, ScenarioChoice, World, WorldConfig};
use crate::task::{LATERAL_MOVES, LateralMove, Task, VerticalMove};

/// How the demonstrator flies; every setting has a documented default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DemonstratorConfig {
    /// Reaction delay in control steps: the action at step t answers frame t − delay.
    pub reaction_delay: usize,
    /// Chance that a decision answers a frame one step older still.
    pub extra_delay_probability: f64,
    /// Chance of a late press: the previous key stays down for one more step.
    pub late_press_probability: f64,
    /// Chance of a wrong press: a random key of the task's table.
    pub wrong_press_probability: f64,
    /// How quickly the pilot wants a lateral offset gone, s.
    pub tracking_time_constant: f64,
    /// The group radius, m, that the pilot assumes when judging distances in the image.
    pub assumed_group_radius: f64,
    /// Smoothing of the pilot's estimate of the group's velocity (0: none, towards 1: heavy).
    pub velocity_smoothing: f64,
    /// Preference for the key already held, m/s of velocity mismatch it is worth.
    pub key_hold_preference: f64,
    /// How far ahead the pilot anticipates the radius error, s.
    pub radius_lead_time: f64,
    /// Relative radius error beyond which the pilot climbs or descends.
    pub radius_dead_band: f64,
    /// Divided attention, 0 to 1: on the combined task (lateral and vertical keys at once) each
    /// decision revises only one of the two controls with this chance — the lateral key
    /// ([`LATERAL_ATTENTION`] of the time; the climb or descend key is then let go) or the
    /// vertical one (the lateral key stays as it was) — and the chances of an older frame, a
    /// late press and a wrong press are each multiplied by 1 + this. No effect on the other
    /// tasks; 0 (the default): the pilot handles both controls as well as one.
    pub divided_attention: f64,
}

/// Named levels of the demonstrator's skill ([`Skill::config`]); each is a [`DemonstratorConfig`]
/// that differs from the default in its imperfections only (how the pilot judges the image and
/// picks keys is the same).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Skill {
    /// No slips: a one-step reaction delay, never an older frame, no late or wrong presses,
    /// full attention on both controls.
    Expert,
    /// The default pilot's slips (the bundled sets' demonstrator) with divided attention
    /// [`HUMAN_DIVIDED_ATTENTION`] on the combined task, chosen so that its combined-task
    /// distance error over its fixed-altitude one is the paper's human ratio, 1.25 (docs/data.md,
    /// "Skill levels").
    Human,
    /// Twice the default's chances of an older frame, a late press and a wrong press, a
    /// slower correction of lateral offsets, a wider dead band on the radius, and twice the
    /// human's divided attention.
    Novice,
}

/// The `human` level's divided attention (docs/data.md, "Skill levels", for how it was chosen).
pub const HUMAN_DIVIDED_ATTENTION: f64 = 0.6;

/// With divided attention, the share of one-control decisions that revise the lateral key: a
/// lateral key matched to the group's motion can stay down, a climb or descend key has to be
/// let go in time, so the vertical control is watched three times in four.
pub const LATERAL_ATTENTION: f64 = 0.25;

impl Skill {
    /// Every level, from the most skilled.
    pub const ALL: [Skill; 3] = [Skill::Expert, Skill::Human, Skill::Novice];

    /// The level's name, as configs and the API write it.
    pub fn name(self) -> &'static str {
        match self {
            Skill::Expert => "expert",
            Skill::Human => "human",
            Skill::Novice => "novice",
        }
    }

    /// The pilot of this level.
    pub fn config(self) -> DemonstratorConfig {
        let base = DemonstratorConfig::default();
        match self {
            Skill::Expert => DemonstratorConfig {
                extra_delay_probability: 0.0,
                late_press_probability: 0.0,
                wrong_press_probability: 0.0,
                ..base
            },
            Skill::Human => {
                DemonstratorConfig { divided_attention: HUMAN_DIVIDED_ATTENTION, ..base }
            }
            Skill::Novice => DemonstratorConfig {
                extra_delay_probability: 2.0 * base.extra_delay_probability,
                late_press_probability: 2.0 * base.late_press_probability,
                wrong_press_probability: 2.0 * base.wrong_press_probability,
                tracking_time_constant: 1.5 * base.tracking_time_constant,
                radius_dead_band: 1.5 * base.radius_dead_band,
                divided_attention: (2.0 * HUMAN_DIVIDED_ATTENTION).min(1.0),
                ..base
            },
        }
    }
}

impl std::fmt::Display for Skill {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Skill {
    type Err = String;

    fn from_str(name: &str) -> Result<Skill, String> {
        Skill::ALL
            .into_iter()
            .find(|skill| skill.name() == name)
            .ok_or_else(|| format!("unknown skill level {name:?}: expert, human or novice"))
    }
}

impl DemonstratorConfig {
    /// The pilot of `skill` (the default pilot without one) with the settings of `overrides`
    /// (a JSON object of this struct's fields) in place of its own, checked.
    pub fn of(skill: Option<Skill>, overrides: Option<&serde_json::Value>) -> Result<Self, String> {
        let base = skill.map_or_else(DemonstratorConfig::default, Skill::config);
        let config = match overrides {
            None => base,
            Some(serde_json::Value::Object(fields)) => {
                let mut merged = match serde_json::to_value(base) {
                    Ok(serde_json::Value::Object(map)) => map,
                    _ => return Err("demonstrator: the settings do not serialise".to_owned()),
                };
                merged.extend(fields.iter().map(|(k, v)| (k.clone(), v.clone())));
                serde_json::from_value(serde_json::Value::Object(merged))
                    .map_err(|e| format!("demonstrator: {e}"))?
            }
            Some(other) => {
                return Err(format!("demonstrator: an object of settings, got {other}"));
            }
        };
        config.check()?;
        Ok(config)
    }

    /// Check every setting's range; the error names the field.
    pub fn check(&self) -> Result<(), String> {
        let unit = [
            ("extra_delay_probability", self.extra_delay_probability),
            ("late_press_probability", self.late_press_probability),
            ("wrong_press_probability", self.wrong_press_probability),
            ("velocity_smoothing", self.velocity_smoothing),
            ("divided_attention", self.divided_attention),
        ];
        for (field, value) in unit {
            if !(value.is_finite() && (0.0..=1.0).contains(&value)) {
                return Err(format!("demonstrator.{field} must be 0 to 1, got {value}"));
            }
        }
        if self.reaction_delay > HISTORY - 2 {
            return Err(format!(
                "demonstrator.reaction_delay must be 0 to {}, got {}",
                HISTORY - 2,
                self.reaction_delay
            ));
        }
        let positive = [
            ("tracking_time_constant", self.tracking_time_constant, 100.0),
            ("assumed_group_radius", self.assumed_group_radius, 100.0),
            ("radius_lead_time", self.radius_lead_time, 100.0),
        ];
        for (field, value, most) in positive {
            if !(value.is_finite() && value > 0.0 && value <= most) {
                return Err(format!(
                    "demonstrator.{field} must be above 0 and at most {most}, got {value}"
                ));
            }
        }
        let non_negative = [
            ("key_hold_preference", self.key_hold_preference, 10.0),
            ("radius_dead_band", self.radius_dead_band, 10.0),
        ];
        for (field, value, most) in non_negative {
            if !(value.is_finite() && (0.0..=most).contains(&value)) {
                return Err(format!("demonstrator.{field} must be 0 to {most}, got {value}"));
            }
        }
        Ok(())
    }
}

impl Default for DemonstratorConfig {
    fn default() -> Self {
        DemonstratorConfig {
            reaction_delay: 1,
            extra_delay_probability: 0.2,
            late_press_probability: 0.04,
            wrong_press_probability: 0.015,
            tracking_time_constant: 2.5,
            assumed_group_radius: 3.0,
            velocity_smoothing: 0.5,
            key_hold_preference: 0.06,
            radius_lead_time: 1.0,
            radius_dead_band: 0.06,
            divided_attention: 0.0,
        }
    }
}

/// Frames kept: enough for the longest delay and one more for differences.
const HISTORY: usize = 4;

/// The name a generated set takes: `{task}-synthetic-seed{seed}`, with the pilot's level when
/// one was named (`{task}-synthetic-{skill}-seed{seed}`).
pub fn synthetic_name(task: Task, skill: Option<Skill>, seed: u64) -> String {
    match skill {
        Some(skill) => format!("{task}-synthetic-{skill}-seed{seed}"),
        None => format!("{task}-synthetic-seed{seed}"),
    }
}

/// A seeded synthetic pilot for one task.
#[derive(Debug, Clone)]
pub struct Demonstrator {
    task: Task,
    config: DemonstratorConfig,
    control_period: f64,
    rng: Rng,
    frames: [CameraReading; HISTORY],
    keys: [usize; HISTORY],
    seen: usize,
    group_velocity: [f64; 2],
    lateral: LateralMove,
    vertical: VerticalMove,
}

impl Demonstrator {
    /// A pilot for `task` flying at `control_period` seconds per key decision.
    pub fn new(task: Task, config: DemonstratorConfig, control_period: f64, seed: u64) -> Self {
        Demonstrator {
            task,
            config,
            control_period,
            rng: Rng::new(seed),
            frames: [CameraReading::default(); HISTORY],
            keys: [0; HISTORY],
            seen: 0,
            group_velocity: [0.0; 2],
            lateral: LateralMove::Forward,
            vertical: VerticalMove::Hold,
        }
    }

    /// Forget everything seen and start a new episode with a new seed.
    pub fn reset(&mut self, seed: u64) {
        *self = Demonstrator::new(self.task, self.config, self.control_period, seed);
    }

    /// See a new frame and press a key: the action index in the task's table.
    pub fn act(&mut self, frame: &CameraReading) -> usize {
        self.frames.rotate_right(1);
        self.frames[0] = *frame;
        self.seen += 1;

        // Divided attention scales every slip on the task with both controls (by exactly 1
        // elsewhere, so the other tasks' draws are unchanged).
        let divided = self.divided_attention();
        let slip = 1.0 + divided;
        let mut delay = self.config.reaction_delay;
        if self.rng.chance(self.config.extra_delay_probability * slip) {
            delay += 1;
        }
        let delay = delay.min(self.seen - 1).min(HISTORY - 2);
        let current = self.frames[delay];
        let previous = if self.seen > delay + 1 { self.frames[delay + 1] } else { current };
        // The key that was down while the image moved from `previous` to `current`.
        let key_then = self.keys[delay];

        let previous_key = self.keys[0];
        let key = if self.seen > 1 && self.rng.chance(self.config.late_press_probability * slip) {
            previous_key
        } else if self.rng.chance(self.config.wrong_press_probability * slip) {
            self.rng.below(self.task.action_count())
        } else {
            self.decide(&current, &previous, key_then)
        };
        self.keys.rotate_right(1);
        self.keys[0] = key;
        key
    }

    fn decide(
        &mut self,
        current: &CameraReading,
        previous: &CameraReading,
        key_then: usize,
    ) -> usize {
        match self.task {
            Task::FixedAltitude => {
                self.lateral = self.decide_lateral(current, previous, key_then);
                self.lateral as usize
            }
            Task::Climb | Task::Descend => {
                self.vertical = self.decide_vertical(current, previous);
                self.vertical as usize
            }
            Task::Combined => {
                // With divided attention the pilot sometimes revises one control only; no
                // draw is made without it, so a pilot without it flies as before.
                let divided = self.divided_attention();
                let (lateral, vertical) = if divided > 0.0 && self.rng.chance(divided) {
                    let lateral = self.rng.chance(LATERAL_ATTENTION);
                    (lateral, !lateral)
                } else {
                    (true, true)
                };
                if lateral {
                    self.lateral = self.decide_lateral(current, previous, key_then);
                }
                if vertical {
                    self.vertical = self.decide_vertical(current, previous);
                } else {
                    // A pilot watching the group's position lets the climb or descend key go.
                    self.vertical = VerticalMove::Hold;
                }
                Task::combined_action_index(self.lateral, self.vertical)
            }
        }
    }

    /// The divided attention this pilot's task asks of it: its setting on the combined task,
    /// 0 on the others.
    fn divided_attention(&self) -> f64 {
        if self.task == Task::Combined { self.config.divided_attention } else { 0.0 }
    }

    /// Metres per pixel as the pilot judges it from the group's apparent size.
    fn metres_per_pixel(&self, frame: &CameraReading) -> f64 {
        self.config.assumed_group_radius / frame.ra_a.max(10.0)
    }

    fn decide_lateral(
        &mut self,
        current: &CameraReading,
        previous: &CameraReading,
        key_then: usize,
    ) -> LateralMove {
        let scale = self.metres_per_pixel(current);
        // Image offsets to ground offsets: image right is world −y, image down is world −x.
        let offset = [-(current.ugv_y - current.cy) * scale, -(current.ugv_x - current.cx) * scale];
        let drift = [
            -((current.ugv_y - current.cy) - (previous.ugv_y - previous.cy)) * scale
                / self.control_period,
            -((current.ugv_x - current.cx) - (previous.ugv_x - previous.cx)) * scale
                / self.control_period,
        ];
        let own = self.own_horizontal_velocity(key_then);
        let estimate = [own[0] + drift[0], own[1] + drift[1]];
        let smoothing = if self.seen > 2 { self.config.velocity_smoothing } else { 0.0 };
        for (velocity, estimate) in self.group_velocity.iter_mut().zip(estimate) {
            *velocity = smoothing * *velocity + (1.0 - smoothing) * estimate;
        }
        let wanted = [
            self.group_velocity[0] + offset[0] / self.config.tracking_time_constant,
            self.group_velocity[1] + offset[1] / self.config.tracking_time_constant,
        ];
        let mut best = self.lateral;
        let mut best_cost = f64::INFINITY;
        for lateral in LATERAL_MOVES {
            let [p, r] = lateral.horizontal_velocity();
            let mut cost = math::hypot(p - wanted[0], r - wanted[1]);
            if lateral == self.lateral {
                cost -= self.config.key_hold_preference;
            }
            if cost < best_cost {
                best_cost = cost;
                best = lateral;
            }
        }
        best
    }

    fn own_horizontal_velocity(&self, key: usize) -> [f64; 2] {
        match self.task.action(key) {
            Some(action) => [action.velocity[0], action.velocity[1]],
            None => [0.0, 0.0],
        }
    }

    fn decide_vertical(
        &mut self,
        current: &CameraReading,
        previous: &CameraReading,
    ) -> VerticalMove {
        let relative = |frame: &CameraReading| (frame.ra_a - frame.ra_i) / frame.ra_i;
        let error = relative(current);
        let rate = (error - relative(previous)) / self.control_period;
        let predicted = error + rate * self.config.radius_lead_time;
        let band = self.config.radius_dead_band;
        // Keep a key down until the error has mostly gone (a human overshoots a little).
        match self.vertical {
            VerticalMove::Climb if predicted > band / 3.0 => VerticalMove::Climb,
            VerticalMove::Descend if predicted < -band / 3.0 => VerticalMove::Descend,
            _ if predicted > band => VerticalMove::Climb,
            _ if predicted < -band => VerticalMove::Descend,
            _ => VerticalMove::Hold,
        }
    }
}

/// One recorded episode: every frame the pilot saw (one more than its actions), its keys and
/// the in-view flag of every frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedEpisode {
    /// Camera readings, `actions.len() + 1` of them.
    pub frames: Vec<CameraReading>,
    /// Action indices in the task's table.
    pub actions: Vec<usize>,
}

/// Fly one episode of `task` with the demonstrator; `seed` fixes the scenario, the world's
/// noise and the pilot's slips.
pub fn fly_episode(
    task: Task,
    world_config: WorldConfig,
    demonstrator_config: DemonstratorConfig,
    seed: u64,
    choice: ScenarioChoice,
) -> Result<RecordedEpisode, crate::sim::scenario::Error> {
    let mut world = World::new(task, world_config);
    let mut frame = world.reset_with(crate::random::training_seed(derive_seed(seed, 0)), choice)?;
    let mut pilot = Demonstrator::new(
        task,
        demonstrator_config,
        world_config.timing.control_period,
        derive_seed(seed, 1),
    );
    let horizon = task.horizon();
    let mut episode = RecordedEpisode {
        frames: Vec::with_capacity(horizon + 1),
        actions: Vec::with_capacity(horizon),
    };
    episode.frames.push(frame);
    while !world.finished() {
        let action = pilot.act(&frame);
        frame = world.step(action);
        episode.actions.push(action);
        episode.frames.push(frame);
    }
    Ok(episode)
}

impl RecordedEpisode {
    /// The episode as stored in a demonstration set: states in `task`'s layout, with the full
    /// camera reading and in-view flag of every frame.
    pub fn to_episode(&self, task: Task) -> Episode {
        let width = task.state_width();
        Episode {
            states: self
                .frames
                .iter()
                .map(|frame| {
                    let mut state = vec![0.0; width];
                    frame.write_task_state(task, &mut state);
                    state
                })
                .collect(),
            actions: self.actions.iter().map(|a| *a as i64).collect(),
            camera: Some(self.frames.iter().map(|frame| frame.state().to_vec()).collect()),
            in_view: Some(self.frames.iter().map(|frame| frame.all_in_view).collect()),
        }
    }
}

/// What [`generate`] makes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GenerateOptions {
    /// The task.
    pub task: Task,
    /// Number of episodes.
    pub episodes: usize,
    /// The set's seed: episode i uses `derive_seed(seed, i)`, so the set does not depend on
    /// how many threads made it.
    pub seed: u64,
    /// Worker threads (1 or more).
    pub threads: usize,
    /// The world.
    pub world: WorldConfig,
    /// The pilot.
    pub demonstrator: DemonstratorConfig,
}

impl GenerateOptions {
    /// Defaults for everything but the task, size and seed; one thread per available core.
    pub fn new(task: Task, episodes: usize, seed: u64) -> Self {
        GenerateOptions {
            task,
            episodes,
            seed,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            world: WorldConfig::default(),
            demonstrator: DemonstratorConfig::default(),
        }
    }
}

/// Fly `options.episodes` demonstrator episodes and collect them as a demonstration set.
pub fn generate(options: &GenerateOptions) -> DemonstrationSet {
    let threads = options.threads.clamp(1, options.episodes.max(1));
    let fly = |index: usize| -> Episode {
        let seed = derive_seed(options.seed, index as u64);
        // A random scenario always builds, so this cannot fail.
        fly_episode(options.task, options.world, options.demonstrator, seed, ScenarioChoice::Random)
            .map(|episode| episode.to_episode(options.task))
            .unwrap_or_default()
    };
    let mut slots: Vec<Option<Episode>> = vec![None; options.episodes];
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|thread| {
                scope.spawn(move || {
                    (thread..options.episodes)
                        .step_by(threads)
                        .map(|index| (index, fly(index)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for handle in handles {
            if let Ok(results) = handle.join() {
                for (index, episode) in results {
                    slots[index] = Some(episode);
                }
            }
        }
    });
    DemonstrationSet {
        task: options.task,
        name: synthetic_name(options.task, None, options.seed),
        source: "synthetic".to_owned(),
        episodes: slots.into_iter().map(Option::unwrap_or_default).collect(),
    }
}
