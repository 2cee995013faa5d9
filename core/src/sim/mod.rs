//! The simulated world: camera, scenarios (the UGV manoeuvres) and the rapier world itself.

pub mod camera;
pub mod scenario;
pub mod world;

pub use camera::{Attitude, Camera, CameraConfig};
pub use scenario::{
    Pattern, Scenario, ScenarioChoice, ScenarioConfig, sequence_kinds, sequence_of_kind,
};
pub use world::{CameraReading, GroundTruth, GroupTruth, World, WorldConfig};
