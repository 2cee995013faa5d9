//! The synthetic demonstrator's skill levels, measured: each level's distance and radius errors
//! on every task, as ratios to its fixed-altitude figures beside the paper's human ratios
//! (docs/data.md, "Skill levels"), then the combined task under a range of divided attention
//! (how `human`'s was chosen).
//!
//! ```sh
//! cargo run --release -p abs-core --example skill -- [EPISODES] [SEED]   # 40, 1000
//! ```
//! The seeds are the demonstration seeds of the training half (validation), never a test case's.

use std::io::Write;

use abs_core::Task;
use abs_core::demonstrator::{DemonstratorConfig, GenerateOptions, Skill, generate};

/// The paper's human figures (Table II and III): distance px, radius error, per task.
const PAPER_HUMAN: [(Task, f64, f64); 4] = [
    (Task::FixedAltitude, 16.9, 5.1),
    (Task::Climb, 33.9, 3.0),
    (Task::Descend, 77.2, 3.8),
    (Task::Combined, 21.2, 6.1),
];

fn errors(task: Task, episodes: usize, seed: u64, pilot: DemonstratorConfig) -> (f64, f64, f64) {
    let mut options = GenerateOptions::new(task, episodes, seed);
    options.demonstrator = pilot;
    let statistics = generate(&options).statistics();
    (
        statistics.distance_error.map_or(f64::NAN, |s| s.mean),
        statistics.radius_error.map_or(f64::NAN, |s| s.mean),
        statistics.in_view_rate.unwrap_or(f64::NAN),
    )
}

fn main() -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    let mut args = std::env::args().skip(1);
    let episodes: usize = args.next().map_or(40, |a| a.parse().expect("EPISODES: a number"));
    let seed: u64 = args.next().map_or(1000, |a| a.parse().expect("SEED: a number"));
    writeln!(out, "{episodes} episodes a set, seed {seed}")?;
    writeln!(
        out,
        "level    task            distance  radius   in view  | distance/FA  radius/FA  | paper's human: distance/FA radius/FA"
    )?;
    let paper_vertical = (PAPER_HUMAN[1].2 + PAPER_HUMAN[2].2) / 2.0;
    let levels: Vec<(&str, DemonstratorConfig)> =
        std::iter::once(("default", DemonstratorConfig::default()))
            .chain(Skill::ALL.into_iter().map(|skill| (skill.name(), skill.config())))
            .collect();
    for (name, pilot) in &levels {
        let figures: Vec<(Task, (f64, f64, f64))> = PAPER_HUMAN
            .iter()
            .map(|(task, _, _)| (*task, errors(*task, episodes, seed, *pilot)))
            .collect();
        let (fa_distance, fa_radius, _) = figures[0].1;
        let vertical = (figures[1].1.1 + figures[2].1.1) / 2.0;
        for ((task, (distance, radius, in_view)), (_, paper_distance, paper_radius)) in
            figures.iter().zip(PAPER_HUMAN)
        {
            writeln!(
                out,
                "{name:<8} {:<15} {distance:>8.2} {radius:>8.2} {:>8.4}  | {:>11.2} {:>10.2}  | {:>11.2} {:>10.2}",
                task.name(),
                in_view,
                distance / fa_distance,
                radius / fa_radius,
                paper_distance / PAPER_HUMAN[0].1,
                paper_radius / PAPER_HUMAN[0].2,
            )?;
        }
        writeln!(
            out,
            "{name:<8} combined radius over climb's and descend's mean: {:.2} (paper's human {:.2})",
            figures[3].1.1 / vertical,
            PAPER_HUMAN[3].2 / paper_vertical
        )?;
    }
    let (fa_distance, _, _) =
        errors(Task::FixedAltitude, episodes, seed, DemonstratorConfig::default());
    let vertical = (errors(Task::Climb, episodes, seed, DemonstratorConfig::default()).1
        + errors(Task::Descend, episodes, seed, DemonstratorConfig::default()).1)
        / 2.0;
    writeln!(
        out,
        "\ncombined task, the default pilot's slips with divided attention d (paper's human: distance/FA {:.2}, radius over climb's and descend's {:.2})",
        PAPER_HUMAN[3].1 / PAPER_HUMAN[0].1,
        PAPER_HUMAN[3].2 / paper_vertical
    )?;
    writeln!(out, "d     distance  radius   in view  distance/FA  radius/vertical")?;
    for step in 0..=10 {
        let divided_attention = step as f64 / 10.0;
        let pilot = DemonstratorConfig { divided_attention, ..DemonstratorConfig::default() };
        let (distance, radius, in_view) = errors(Task::Combined, episodes, seed, pilot);
        writeln!(
            out,
            "{divided_attention:<4.1} {distance:>9.2} {radius:>8.2} {in_view:>8.4} {:>11.2} {:>10.2}",
            distance / fa_distance,
            radius / vertical
        )?;
    }
    Ok(())
}
