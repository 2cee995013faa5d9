//! The four tasks of docs/method.md §3: their names, state layouts, action tables and horizons.
//!
//! The numbering of every action table is fixed here, once, and published through the API and
//! the docs: demonstrations refer to actions by index.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// One of the four manoeuvres. The UGV motion is scripted by the task; the UAV is the agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// The formation moves as a rigid group (forward, turn left, turn right); lateral tracking
    /// at a fixed altitude.
    FixedAltitude,
    /// Forward in formation, then UGV2 and UGV3 separate from UGV1, then forward again.
    Climb,
    /// As climb, but UGV2 and UGV3 converge on UGV1 in the second phase.
    Descend,
    /// Four periods, each one of the patterns 1–4 of docs/method.md §3.
    Combined,
}

impl Task {
    /// Every task, in the order used by the API and the benchmarks.
    pub const ALL: [Task; 4] = [Task::FixedAltitude, Task::Climb, Task::Descend, Task::Combined];

    /// The task's public name (`fixed-altitude`, `climb`, `descend`, `combined`).
    pub fn name(self) -> &'static str {
        match self {
            Task::FixedAltitude => "fixed-altitude",
            Task::Climb => "climb",
            Task::Descend => "descend",
            Task::Combined => "combined",
        }
    }

    /// The state variables this task's states carry, in order (Table I; docs/method.md §3).
    pub fn state_layout(self) -> &'static [StateVariable] {
        use StateVariable::*;
        match self {
            Task::FixedAltitude => &[Cx, Cy, UgvX, UgvY],
            Task::Climb | Task::Descend => &[RadiusIdeal, RadiusActual],
            Task::Combined => &[Cx, Cy, UgvX, UgvY, RadiusIdeal, RadiusActual],
        }
    }

    /// Number of values in one state row.
    pub fn state_width(self) -> usize {
        self.state_layout().len()
    }

    /// Number of actions in the task's table (8, 3, 3 and 24).
    pub fn action_count(self) -> usize {
        match self {
            Task::FixedAltitude => LATERAL_MOVES.len(),
            Task::Climb | Task::Descend => VERTICAL_MOVES.len(),
            Task::Combined => LATERAL_MOVES.len() * VERTICAL_MOVES.len(),
        }
    }

    /// The action with this index, or `None` outside the table.
    pub fn action(self, index: usize) -> Option<Action> {
        if index >= self.action_count() {
            return None;
        }
        Some(match self {
            Task::FixedAltitude => {
                let lateral = LATERAL_MOVES[index];
                Action {
                    index,
                    lateral: Some(lateral),
                    vertical: None,
                    velocity: lateral.velocity(0.0),
                }
            }
            Task::Climb | Task::Descend => {
                let vertical = VERTICAL_MOVES[index];
                let velocity = [FORWARD_SPEED, 0.0, vertical.climb_rate()];
                Action { index, lateral: None, vertical: Some(vertical), velocity }
            }
            Task::Combined => {
                let lateral = LATERAL_MOVES[index / VERTICAL_MOVES.len()];
                let vertical = VERTICAL_MOVES[index % VERTICAL_MOVES.len()];
                Action {
                    index,
                    lateral: Some(lateral),
                    vertical: Some(vertical),
                    velocity: lateral.velocity(vertical.climb_rate()),
                }
            }
        })
    }

    /// The whole action table, in index order.
    pub fn actions(self) -> impl Iterator<Item = Action> {
        (0..self.action_count()).filter_map(move |index| self.action(index))
    }

    /// The index of the combined-task action made of these two moves.
    pub fn combined_action_index(lateral: LateralMove, vertical: VerticalMove) -> usize {
        lateral as usize * VERTICAL_MOVES.len() + vertical as usize
    }

    /// The scenario length in control steps (docs/method.md §3 [choice]: a fixed horizon per task,
    /// chosen so that the paper's episode counts give the paper's instance counts, docs/method.md
    /// §3).
    pub fn horizon(self) -> usize {
        match self {
            Task::FixedAltitude => 293,
            Task::Climb => 120,
            Task::Descend => 132,
            Task::Combined => 131,
        }
    }

    /// Whether the task's altitude is held by the inner controller rather than commanded.
    pub fn holds_altitude(self) -> bool {
        self == Task::FixedAltitude
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The error for a task name that is none of the four.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown task {0:?}: expected one of fixed-altitude, climb, descend, combined")]
pub struct UnknownTask(pub String);

impl FromStr for Task {
    type Err = UnknownTask;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|task| task.name() == name)
            .ok_or_else(|| UnknownTask(name.to_owned()))
    }
}

/// One variable of Table I, in image pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum StateVariable {
    /// Image column of the UAV's centre (the point directly below it).
    Cx,
    /// Image row of the UAV's centre.
    Cy,
    /// Image column of the UGVs' centre of mass.
    UgvX,
    /// Image row of the UGVs' centre of mass.
    UgvY,
    /// The ideal radius of the UGV group in the image.
    RadiusIdeal,
    /// The actual radius: image distance from the centre of mass to the furthest UGV.
    RadiusActual,
}

impl StateVariable {
    /// The full Table I state, in the order of a [`crate::sim::CameraReading`]'s `state()`.
    pub const ALL: [StateVariable; 6] = [
        StateVariable::Cx,
        StateVariable::Cy,
        StateVariable::UgvX,
        StateVariable::UgvY,
        StateVariable::RadiusIdeal,
        StateVariable::RadiusActual,
    ];

    /// The variable's public name, as used in CSV headers and `GET /tasks`.
    pub fn name(self) -> &'static str {
        match self {
            StateVariable::Cx => "cx",
            StateVariable::Cy => "cy",
            StateVariable::UgvX => "ugv_x",
            StateVariable::UgvY => "ugv_y",
            StateVariable::RadiusIdeal => "ra_i",
            StateVariable::RadiusActual => "ra_a",
        }
    }

    /// Position of the variable in the full Table I state.
    pub fn full_index(self) -> usize {
        self as usize
    }

    /// Unit of the variable (all of Table I is in image pixels).
    pub fn unit(self) -> &'static str {
        "px"
    }
}

/// Forward speed of the basic lateral moves, m/s (docs/method.md §3).
pub const FORWARD_SPEED: f64 = 0.5;
/// Speed of the "speed-up" lateral moves: 0.5 + 0.3 m/s (docs/method.md §3).
pub const FAST_SPEED: f64 = 0.8;
/// Vertical speed of climb and descend commands, m/s (docs/method.md §3).
pub const CLIMB_RATE: f64 = 1.0;

/// The eight lateral moves, numbered as in the fixed-altitude action table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LateralMove {
    /// +x at 0.5 m/s.
    Forward = 0,
    /// −x at 0.5 m/s.
    Backward = 1,
    /// +y at 0.5 m/s.
    Left = 2,
    /// −y at 0.5 m/s.
    Right = 3,
    /// +x at 0.8 m/s.
    ForwardFast = 4,
    /// −x at 0.8 m/s.
    BackwardFast = 5,
    /// +y at 0.8 m/s.
    LeftFast = 6,
    /// −y at 0.8 m/s.
    RightFast = 7,
}

/// The lateral moves in table order.
pub const LATERAL_MOVES: [LateralMove; 8] = [
    LateralMove::Forward,
    LateralMove::Backward,
    LateralMove::Left,
    LateralMove::Right,
    LateralMove::ForwardFast,
    LateralMove::BackwardFast,
    LateralMove::LeftFast,
    LateralMove::RightFast,
];

impl LateralMove {
    /// The move's name (`forward`, `left-fast`, ...).
    pub fn name(self) -> &'static str {
        match self {
            LateralMove::Forward => "forward",
            LateralMove::Backward => "backward",
            LateralMove::Left => "left",
            LateralMove::Right => "right",
            LateralMove::ForwardFast => "forward-fast",
            LateralMove::BackwardFast => "backward-fast",
            LateralMove::LeftFast => "left-fast",
            LateralMove::RightFast => "right-fast",
        }
    }

    /// The horizontal velocity `(p, r)` in m/s: p forward (+x), r lateral (+y is left).
    pub fn horizontal_velocity(self) -> [f64; 2] {
        match self {
            LateralMove::Forward => [FORWARD_SPEED, 0.0],
            LateralMove::Backward => [-FORWARD_SPEED, 0.0],
            LateralMove::Left => [0.0, FORWARD_SPEED],
            LateralMove::Right => [0.0, -FORWARD_SPEED],
            LateralMove::ForwardFast => [FAST_SPEED, 0.0],
            LateralMove::BackwardFast => [-FAST_SPEED, 0.0],
            LateralMove::LeftFast => [0.0, FAST_SPEED],
            LateralMove::RightFast => [0.0, -FAST_SPEED],
        }
    }

    fn velocity(self, climb_rate: f64) -> [f64; 3] {
        let [p, r] = self.horizontal_velocity();
        [p, r, climb_rate]
    }
}

/// The three vertical commands, numbered as in the climb and descend action tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum VerticalMove {
    /// +1 m/s.
    Climb = 0,
    /// −1 m/s.
    Descend = 1,
    /// 0 m/s.
    Hold = 2,
}

/// The vertical moves in table order.
pub const VERTICAL_MOVES: [VerticalMove; 3] =
    [VerticalMove::Climb, VerticalMove::Descend, VerticalMove::Hold];

impl VerticalMove {
    /// The command's name (`climb`, `descend`, `hold`).
    pub fn name(self) -> &'static str {
        match self {
            VerticalMove::Climb => "climb",
            VerticalMove::Descend => "descend",
            VerticalMove::Hold => "hold",
        }
    }

    /// Vertical velocity in m/s (+z is up).
    pub fn climb_rate(self) -> f64 {
        match self {
            VerticalMove::Climb => CLIMB_RATE,
            VerticalMove::Descend => -CLIMB_RATE,
            VerticalMove::Hold => 0.0,
        }
    }
}

/// One entry of a task's action table: a velocity command `(p, r, a)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Action {
    /// The action's index in its task's table.
    pub index: usize,
    /// The lateral part, for fixed-altitude and combined.
    pub lateral: Option<LateralMove>,
    /// The vertical part, for climb, descend and combined.
    pub vertical: Option<VerticalMove>,
    /// `(p, r, a)` in m/s: longitudinal (+x forward), lateral (+y left), vertical (+z up).
    pub velocity: [f64; 3],
}

impl Action {
    /// The action's public name: `forward`, `climb-forward`, `left-fast-hold`, ...
    pub fn name(&self) -> String {
        match (self.lateral, self.vertical) {
            (Some(lateral), None) => lateral.name().to_owned(),
            (None, Some(vertical)) => format!("{}-forward", vertical.name()),
            (Some(lateral), Some(vertical)) => format!("{}-{}", lateral.name(), vertical.name()),
            (None, None) => String::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_tables_match_spec_section_3() {
        assert_eq!(Task::FixedAltitude.action_count(), 8);
        assert_eq!(Task::Climb.action_count(), 3);
        assert_eq!(Task::Descend.action_count(), 3);
        assert_eq!(Task::Combined.action_count(), 24);

        let table: Vec<(String, [f64; 3])> =
            Task::FixedAltitude.actions().map(|a| (a.name(), a.velocity)).collect();
        let expected = [
            ("forward", [0.5, 0.0, 0.0]),
            ("backward", [-0.5, 0.0, 0.0]),
            ("left", [0.0, 0.5, 0.0]),
            ("right", [0.0, -0.5, 0.0]),
            ("forward-fast", [0.8, 0.0, 0.0]),
            ("backward-fast", [-0.8, 0.0, 0.0]),
            ("left-fast", [0.0, 0.8, 0.0]),
            ("right-fast", [0.0, -0.8, 0.0]),
        ];
        for ((name, velocity), (expected_name, expected_velocity)) in table.iter().zip(expected) {
            assert_eq!(name, expected_name);
            for (got, want) in velocity.iter().zip(expected_velocity) {
                assert!((got - want).abs() < 1e-12, "{name}: {velocity:?}");
            }
        }

        for task in [Task::Climb, Task::Descend] {
            let table: Vec<(String, [f64; 3])> =
                task.actions().map(|a| (a.name(), a.velocity)).collect();
            assert_eq!(
                table,
                vec![
                    ("climb-forward".to_owned(), [0.5, 0.0, 1.0]),
                    ("descend-forward".to_owned(), [0.5, 0.0, -1.0]),
                    ("hold-forward".to_owned(), [0.5, 0.0, 0.0]),
                ]
            );
        }
    }

    #[test]
    fn combined_table_is_every_lateral_move_times_every_vertical_command() {
        let mut seen = std::collections::HashSet::new();
        for action in Task::Combined.actions() {
            let lateral = action.lateral.unwrap();
            let vertical = action.vertical.unwrap();
            assert_eq!(Task::combined_action_index(lateral, vertical), action.index);
            let [p, r] = lateral.horizontal_velocity();
            assert_eq!(action.velocity, [p, r, vertical.climb_rate()]);
            assert!(seen.insert((lateral as usize, vertical as usize)));
        }
        assert_eq!(seen.len(), 24);
        assert_eq!(Task::Combined.action(0).unwrap().name(), "forward-climb");
        assert_eq!(Task::Combined.action(23).unwrap().name(), "right-fast-hold");
        assert!(Task::Combined.action(24).is_none());
    }

    #[test]
    fn names_round_trip_and_unknown_names_are_rejected() {
        for task in Task::ALL {
            assert_eq!(task.name().parse::<Task>().unwrap(), task);
            assert_eq!(serde_json::to_string(&task).unwrap(), format!("\"{}\"", task.name()));
        }
        let error = "hover".parse::<Task>().unwrap_err();
        assert_eq!(
            error.to_string(),
            "unknown task \"hover\": expected one of fixed-altitude, climb, descend, combined"
        );
    }

    #[test]
    fn state_layouts_follow_table_one() {
        let names =
            |task: Task| -> Vec<&str> { task.state_layout().iter().map(|v| v.name()).collect() };
        assert_eq!(names(Task::FixedAltitude), ["cx", "cy", "ugv_x", "ugv_y"]);
        assert_eq!(names(Task::Climb), ["ra_i", "ra_a"]);
        assert_eq!(names(Task::Descend), ["ra_i", "ra_a"]);
        assert_eq!(names(Task::Combined), ["cx", "cy", "ugv_x", "ugv_y", "ra_i", "ra_a"]);
    }

    #[test]
    fn horizons_give_the_papers_instance_counts() {
        let paper = [(Task::FixedAltitude, 23, 6742), (Task::Climb, 21, 2520)];
        let more = [(Task::Descend, 24, 3164), (Task::Combined, 20, 2613)];
        for (task, episodes, instances) in paper.into_iter().chain(more) {
            let steps = (task.horizon() * episodes) as f64;
            assert!((steps / instances as f64 - 1.0).abs() < 0.01, "{task}: {steps}");
        }
    }
}
