//! The UAV–UGV world of docs/method.md §2: a rapier3d rigid-body simulation of one UAV and three
//! UGVs.
//!
//! The UAV is a dynamic body whose inner velocity controller (like the AR.Drone's own) turns
//! the commanded velocity into thrust and tilt: to accelerate it tilts, with a first-order
//! lag, and stochastic gusts (an Ornstein–Uhlenbeck force) and command noise push it about.
//! The UGVs are velocity-driven bodies on the ground plane, each following its slot in the
//! scripted formation with its own noisy (V, ω) drive. The camera reads Table I off the
//! result. A world is deterministic for a seed, and a step allocates nothing.

use crate::math;
use rapier3d::prelude::{
    LockedAxes, PhysicsWorld, RigidBodyBuilder, RigidBodyHandle, Rotation, Vector,
};
use serde::{Deserialize, Serialize};

use super::camera::{Attitude, Camera, CameraConfig};
use super::scenario::{FormationReference, Scenario, ScenarioChoice, ScenarioConfig};
use crate::random::Rng;
use crate::task::Task;

const GRAVITY: f64 = 9.81;

/// The UAV's dynamics and its inner velocity controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UavConfig {
    /// Mass, kg (an AR.Drone 2.0 with its indoor hull is ≈ 0.42 kg).
    pub mass: f64,
    /// The velocity loop's time constant: desired acceleration = velocity error / this, s.
    pub velocity_time_constant: f64,
    /// The attitude lag: tilt follows its set-point with this time constant, s [choice].
    pub tilt_time_constant: f64,
    /// Largest tilt the controller commands, degrees.
    pub max_tilt_degrees: f64,
    /// The vertical loop's time constant, s.
    pub vertical_time_constant: f64,
    /// Lowest altitude, m: descending commands stop here.
    pub min_altitude: f64,
    /// Highest altitude, m: climbing commands stop here.
    pub max_altitude: f64,
    /// Standard deviation of the noise added to each commanded velocity component, m/s.
    pub command_noise: f64,
    /// Stationary standard deviation of the horizontal gust acceleration, m/s².
    pub gust_strength: f64,
    /// Correlation time of the gusts, s.
    pub gust_time_constant: f64,
    /// Gain of the altitude hold used by the fixed-altitude task, 1/s.
    pub altitude_hold_gain: f64,
}

impl Default for UavConfig {
    fn default() -> Self {
        UavConfig {
            mass: 0.42,
            velocity_time_constant: 0.5,
            tilt_time_constant: 0.3,
            max_tilt_degrees: 12.0,
            vertical_time_constant: 0.4,
            min_altitude: 2.0,
            max_altitude: 40.0,
            command_noise: 0.03,
            gust_strength: 0.12,
            gust_time_constant: 2.0,
            altitude_hold_gain: 0.8,
        }
    }
}

/// The UGVs' drive and their formation-keeping.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UgvConfig {
    /// Standard deviation of the noise on each UGV's linear-velocity command, m/s.
    pub speed_noise: f64,
    /// Standard deviation of the noise on each UGV's yaw-rate command, rad/s.
    pub yaw_rate_noise: f64,
    /// The drive's lag: actual (V, ω) follow the commands with this time constant, s.
    pub drive_time_constant: f64,
    /// Top speed, m/s.
    pub max_speed: f64,
    /// Top yaw rate, rad/s.
    pub max_yaw_rate: f64,
    /// Gain pulling a UGV onto its formation slot, 1/s.
    pub position_gain: f64,
    /// Gain turning a UGV onto its desired heading, 1/s.
    pub heading_gain: f64,
}

impl Default for UgvConfig {
    fn default() -> Self {
        UgvConfig {
            speed_noise: 0.05,
            yaw_rate_noise: 0.03,
            drive_time_constant: 0.3,
            max_speed: 1.2,
            max_yaw_rate: 0.8,
            position_gain: 0.6,
            heading_gain: 2.0,
        }
    }
}

/// Everything that shapes a world; every setting has a documented default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Control period and physics sub-steps.
    pub timing: TimingConfig,
    /// The down-facing camera.
    pub camera: CameraConfig,
    /// What the group should look like in the image.
    pub view: ViewConfig,
    /// UAV dynamics.
    pub uav: UavConfig,
    /// UGV dynamics.
    pub ugv: UgvConfig,
    /// Manoeuvre parameters.
    pub scenario: ScenarioConfig,
}

/// Control period and physics sub-steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimingConfig {
    /// Seconds per action (docs/method.md §2 [choice]: 0.5 s).
    pub control_period: f64,
    /// Physics sub-steps per action (10: 50 ms each, well inside the 0.3 s attitude lag).
    pub substeps: usize,
}

impl Default for TimingConfig {
    fn default() -> Self {
        TimingConfig { control_period: 0.5, substeps: 10 }
    }
}

/// What "centred and at the right scale" means.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViewConfig {
    /// `ra_i` as a fraction of the half image height (docs/method.md §2 [choice]: 0.5, i.e. 90 px).
    pub ideal_radius_fraction: f64,
    /// Spread of the UAV's starting altitude around the one that makes `ra_a = ra_i`, as a
    /// fraction (the human starts "about right").
    pub start_altitude_jitter: f64,
    /// Spread of the UAV's starting horizontal offset from the group centre, m.
    pub start_offset: f64,
}

impl Default for ViewConfig {
    fn default() -> Self {
        ViewConfig { ideal_radius_fraction: 0.5, start_altitude_jitter: 0.05, start_offset: 0.4 }
    }
}

/// What the camera shows after a step: the Table I state and whether every UGV is in view,
/// and beside it the ground truth the evaluation measures.
///
/// The state holds only what the image shows (docs/method.md §2): `ugv_x, ugv_y` is the image of
/// the centre of mass of the UGVs whose image points are inside the image, and `ra_a` the distance
/// from it to the furthest of them. With a calibrated camera of known attitude over flat
/// ground each such image point gives its UGV's ground position, so that centre is read off
/// the image. A UGV outside the image gives nothing. With none inside, the reading holds the
/// last frame's `ugv_x, ugv_y, ra_a`, and `ugvs_seen` is 0.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraReading {
    /// The UAV's centre (nadir point) in the image, px.
    pub cx: f64,
    /// Row of the UAV's centre, px.
    pub cy: f64,
    /// The centre of mass of the UGVs in view, in the image, px.
    pub ugv_x: f64,
    /// Row of that centre of mass, px.
    pub ugv_y: f64,
    /// Ideal radius of the group in the image, px.
    pub ra_i: f64,
    /// Actual radius: distance from that centre of mass to the furthest UGV in view, px.
    pub ra_a: f64,
    /// How many UGVs are inside the image (0: `ugv_x, ugv_y, ra_a` are the last frame's).
    pub ugvs_seen: u8,
    /// Each UGV's image position (NaN for a UGV behind the camera; outside the image for one
    /// out of view). Ground truth: an agent reads the state, not this.
    pub ugv_pixels: [[f64; 2]; 3],
    /// Whether all three UGVs are inside the image.
    pub all_in_view: bool,
    /// The ground truth of the whole group, whatever the camera shows: the image of all three
    /// UGVs' centre of mass and the distance from it to the furthest. The evaluation's errors
    /// use it, as the paper's do; agents never read it.
    pub truth: GroupTruth,
}

/// Where the whole group is in the image plane, seen or not.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GroupTruth {
    /// The image of all three UGVs' centre of mass, px.
    pub ugv_x: f64,
    /// Its row, px.
    pub ugv_y: f64,
    /// Distance from it to the furthest UGV's image point, px.
    pub ra_a: f64,
}

impl CameraReading {
    /// The full Table I state `[cx, cy, ugv_x, ugv_y, ra_i, ra_a]`.
    pub fn state(&self) -> [f64; 6] {
        [self.cx, self.cy, self.ugv_x, self.ugv_y, self.ra_i, self.ra_a]
    }

    /// Write the state in `task`'s layout into `out` (which must be `task.state_width()` long).
    pub fn write_task_state(&self, task: Task, out: &mut [f64]) {
        let full = self.state();
        for (slot, variable) in out.iter_mut().zip(task.state_layout()) {
            *slot = full[variable.full_index()];
        }
    }
}

/// The ground truth behind a reading, for tests and plots (never shown to agents).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GroundTruth {
    /// UAV position, m.
    pub uav_position: [f64; 3],
    /// UAV velocity, m/s.
    pub uav_velocity: [f64; 3],
    /// UAV attitude.
    pub uav_attitude: Attitude,
    /// UGV positions on the ground, m.
    pub ugv_positions: [[f64; 2]; 3],
    /// UGV headings, rad.
    pub ugv_headings: [f64; 3],
    /// The formation reference.
    pub reference: FormationReference,
}

#[derive(Debug, Clone, Copy, Default)]
struct UgvDrive {
    speed: f64,
    yaw_rate: f64,
    speed_command: f64,
    yaw_rate_command: f64,
}

/// The world: rapier bodies, controller states, the scenario and the seeded noise.
pub struct World {
    task: Task,
    config: WorldConfig,
    camera: Camera,
    physics: PhysicsWorld,
    uav: RigidBodyHandle,
    ugvs: [RigidBodyHandle; 3],
    attitude: Attitude,
    gust: [f64; 3],
    velocity_command: [f64; 3],
    hold_altitude: f64,
    drives: [UgvDrive; 3],
    scenario: Scenario,
    reference: FormationReference,
    step_index: usize,
    rng: Rng,
    reading: CameraReading,
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World")
            .field("task", &self.task)
            .field("step_index", &self.step_index)
            .field("reading", &self.reading)
            .finish_non_exhaustive()
    }
}

fn vector(value: [f64; 3]) -> Vector {
    Vector::new(value[0] as f32, value[1] as f32, value[2] as f32)
}

fn array(value: Vector) -> [f64; 3] {
    [value.x as f64, value.y as f64, value.z as f64]
}

fn heading_of(rotation: &Rotation) -> f64 {
    // A pure yaw rotation q = (0, 0, sin ψ/2, cos ψ/2).
    2.0 * math::atan2(rotation.z as f64, rotation.w as f64)
}

/// The body rotation `R_y(pitch) · R_x(roll)` as a quaternion, built with portable math.
fn attitude_rotation(attitude: Attitude) -> Rotation {
    let (sin_pitch, cos_pitch) = math::sin_cos(attitude.pitch / 2.0);
    let (sin_roll, cos_roll) = math::sin_cos(attitude.roll / 2.0);
    // q_y(pitch) · q_x(roll), with q = (x, y, z, w).
    Rotation::from_xyzw(
        (cos_pitch * sin_roll) as f32,
        (sin_pitch * cos_roll) as f32,
        (-sin_pitch * sin_roll) as f32,
        (cos_pitch * cos_roll) as f32,
    )
}

fn wrap_angle(angle: f64) -> f64 {
    let wrapped = (angle + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU);
    wrapped - std::f64::consts::PI
}

impl World {
    /// A world for `task`; call [`World::reset`] before stepping.
    pub fn new(task: Task, config: WorldConfig) -> World {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -GRAVITY as f32);
        physics.integration_parameters.dt =
            (config.timing.control_period / config.timing.substeps.max(1) as f64) as f32;
        // No colliders: nothing in this world touches anything (the UAV's altitude is bounded by
        // its controller, the UGVs drive on the plane z = 0), so mass comes from
        // `additional_mass` and the broad and narrow phases stay empty.
        let uav = physics.bodies.insert(
            RigidBodyBuilder::dynamic()
                .additional_mass(config.uav.mass as f32)
                .locked_axes(LockedAxes::ROTATION_LOCKED)
                .can_sleep(false),
        );
        let ugvs = [(); 3].map(|_| {
            physics.bodies.insert(RigidBodyBuilder::kinematic_velocity_based().can_sleep(false))
        });
        let camera = Camera::new(config.camera);
        let mut world = World {
            task,
            config,
            camera,
            physics,
            uav,
            ugvs,
            attitude: Attitude::default(),
            gust: [0.0; 3],
            velocity_command: [0.0; 3],
            hold_altitude: 0.0,
            drives: [UgvDrive::default(); 3],
            scenario: Scenario {
                segments: Default::default(),
                segment_count: 0,
                initial_spread: 0.0,
                patterns: None,
            },
            reference: FormationReference::default(),
            step_index: 0,
            rng: Rng::new(0),
            reading: CameraReading::default(),
        };
        // A usable state even before the first reset; the scenario for seed 0 always builds.
        let _ = world.reset_with(0, ScenarioChoice::Random);
        world
    }

    /// The task this world runs.
    pub fn task(&self) -> Task {
        self.task
    }

    /// The configuration in force.
    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The scenario drawn at the last reset.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Control steps taken since the last reset.
    pub fn step_index(&self) -> usize {
        self.step_index
    }

    /// Whether the scenario's horizon has been reached.
    pub fn finished(&self) -> bool {
        self.step_index >= self.task.horizon()
    }

    /// The latest camera reading.
    pub fn reading(&self) -> &CameraReading {
        &self.reading
    }

    /// The ideal radius of the group in the image, px.
    pub fn ideal_radius(&self) -> f64 {
        self.config.view.ideal_radius_fraction * self.camera.height() / 2.0
    }

    /// Start a new episode with a scenario drawn from `seed`.
    pub fn reset(&mut self, seed: u64) -> CameraReading {
        // A random scenario always builds.
        self.reset_with(seed, ScenarioChoice::Random).unwrap_or(self.reading)
    }

    /// Start a new episode with the given scenario choice (e.g. an explicit combined sequence).
    pub fn reset_with(
        &mut self,
        seed: u64,
        choice: ScenarioChoice,
    ) -> Result<CameraReading, super::scenario::Error> {
        let mut rng = Rng::new(seed);
        let scenario = Scenario::build(
            self.task,
            choice,
            &self.config.scenario,
            self.config.timing.control_period,
            &mut rng,
        )?;
        self.rng = rng;
        self.scenario = scenario;
        self.step_index = 0;
        self.reference = FormationReference {
            centre: [0.0, 0.0],
            heading: 0.0,
            spread: scenario.initial_spread,
        };
        let speed = self.config.scenario.group_speed;
        let lead = self.config.scenario.lead;
        let first = scenario.segment_at(0);
        for (index, handle) in self.ugvs.into_iter().enumerate() {
            let (position, _) = self.reference.slot(index, &first, speed, lead);
            let body = &mut self.physics.bodies[handle];
            body.set_translation(vector([position[0], position[1], 0.0]), true);
            body.set_rotation(Rotation::IDENTITY, true);
            body.set_linvel(vector([speed, 0.0, 0.0]), true);
            body.set_angvel(Vector::ZERO, true);
            self.drives[index] =
                UgvDrive { speed, yaw_rate: 0.0, speed_command: speed, yaw_rate_command: 0.0 };
        }
        // Start above the group at about the altitude where ra_a = ra_i, moving with it.
        let radius = FormationReference::slot_radius(scenario.initial_spread, lead);
        let jitter = self.config.view.start_altitude_jitter;
        let altitude = (self.camera.focal_pixels() * radius / self.ideal_radius())
            * self.rng.uniform_in(1.0 - jitter, 1.0 + jitter);
        let altitude = altitude.clamp(self.config.uav.min_altitude, self.config.uav.max_altitude);
        let offset = self.config.view.start_offset;
        let start =
            [self.rng.uniform_in(-offset, offset), self.rng.uniform_in(-offset, offset), altitude];
        self.hold_altitude = altitude;
        self.attitude = Attitude::default();
        self.gust = [0.0; 3];
        self.velocity_command = [speed, 0.0, 0.0];
        let body = &mut self.physics.bodies[self.uav];
        body.set_translation(vector(start), true);
        body.set_rotation(Rotation::IDENTITY, true);
        body.set_linvel(vector([speed, 0.0, 0.0]), true);
        body.reset_forces(true);
        // Nothing seen before this episode: were no UGV in view at the start, the agent would
        // read the image centre and no radius.
        let centre = [self.camera.width() / 2.0, self.camera.height() / 2.0];
        (self.reading.ugv_x, self.reading.ugv_y, self.reading.ra_a) = (centre[0], centre[1], 0.0);
        self.reading = self.observe();
        Ok(self.reading)
    }

    /// Apply action `action` of the task's table for one control period. Out-of-table actions
    /// are clamped to the last entry; the caller validates indices from outside.
    pub fn step(&mut self, action: usize) -> CameraReading {
        let task = self.task;
        let action = task
            .action(action.min(task.action_count() - 1))
            .map(|action| action.velocity)
            .unwrap_or([0.0; 3]);
        let noise = self.config.uav.command_noise;
        for (axis, command) in self.velocity_command.iter_mut().enumerate() {
            *command = action[axis] + noise * self.rng.normal();
        }
        self.advance_gusts();
        self.command_ugvs();

        let substeps = self.config.timing.substeps.max(1);
        let dt = self.config.timing.control_period / substeps as f64;
        let segment = self.scenario.segment_at(self.step_index);
        for _ in 0..substeps {
            self.control_uav(dt);
            self.drive_ugvs(dt);
            self.physics.step();
            self.reference.advance(&segment, self.config.scenario.group_speed, dt);
        }
        self.step_index += 1;
        self.reading = self.observe();
        self.reading
    }

    /// Fly `steps` random actions of `rng`, resetting on the next of `episode_seed` at every
    /// horizon (the loop `abs bench sim` times); returns a sum of the readings, so that an
    /// optimiser cannot drop the work.
    pub fn fly_random(&mut self, rng: &mut Rng, episode_seed: &mut u64, steps: usize) -> f64 {
        let mut checksum = 0.0;
        for _ in 0..steps {
            if self.finished() {
                *episode_seed += 1;
                self.reset(*episode_seed);
            }
            checksum += self.step(rng.below(self.task.action_count())).ra_a;
        }
        checksum
    }

    /// The ground truth of the current state.
    pub fn ground_truth(&self) -> GroundTruth {
        let uav = &self.physics.bodies[self.uav];
        let mut truth = GroundTruth {
            uav_position: array(uav.translation()),
            uav_velocity: array(uav.linvel()),
            uav_attitude: self.attitude,
            reference: self.reference,
            ..GroundTruth::default()
        };
        for (index, handle) in self.ugvs.into_iter().enumerate() {
            let body = &self.physics.bodies[handle];
            let position = array(body.translation());
            truth.ugv_positions[index] = [position[0], position[1]];
            truth.ugv_headings[index] = heading_of(body.rotation());
        }
        truth
    }

    fn advance_gusts(&mut self) {
        // Exact discretisation of an Ornstein–Uhlenbeck process over one control period.
        let uav = self.config.uav;
        let decay = math::exp(-self.config.timing.control_period / uav.gust_time_constant);
        let kick = (1.0 - decay * decay).sqrt();
        for (axis, gust) in self.gust.iter_mut().enumerate() {
            // Vertical gusts are weaker than horizontal ones.
            let strength = if axis == 2 { uav.gust_strength * 0.5 } else { uav.gust_strength };
            *gust = *gust * decay + strength * kick * self.rng.normal();
        }
    }

    fn control_uav(&mut self, dt: f64) {
        let uav = self.config.uav;
        let body = &self.physics.bodies[self.uav];
        let position = array(body.translation());
        let velocity = array(body.linvel());

        let mut vertical_command = if self.task.holds_altitude() {
            uav.altitude_hold_gain * (self.hold_altitude - position[2])
        } else {
            self.velocity_command[2]
        };
        if (position[2] >= uav.max_altitude && vertical_command > 0.0)
            || (position[2] <= uav.min_altitude && vertical_command < 0.0)
        {
            vertical_command = 0.0;
        }

        // Horizontal: desired acceleration from the velocity error, limited by the tilt.
        let max_acceleration = GRAVITY * math::tan(uav.max_tilt_degrees.to_radians());
        let mut acceleration = [
            (self.velocity_command[0] - velocity[0]) / uav.velocity_time_constant,
            (self.velocity_command[1] - velocity[1]) / uav.velocity_time_constant,
        ];
        let norm = math::hypot(acceleration[0], acceleration[1]);
        if norm > max_acceleration {
            acceleration[0] *= max_acceleration / norm;
            acceleration[1] *= max_acceleration / norm;
        }
        let pitch_target = math::atan(acceleration[0] / GRAVITY);
        let roll_target = math::atan(-acceleration[1] / GRAVITY);
        let blend = (dt / uav.tilt_time_constant).min(1.0);
        self.attitude.pitch += (pitch_target - self.attitude.pitch) * blend;
        self.attitude.roll += (roll_target - self.attitude.roll) * blend;

        // Vertical: thrust along the body axis sized to give the desired vertical acceleration.
        let vertical_acceleration =
            ((vertical_command - velocity[2]) / uav.vertical_time_constant).clamp(-4.0, 4.0);
        let direction = self.attitude.thrust_direction();
        let thrust = uav.mass * (GRAVITY + vertical_acceleration) / direction[2];
        let force = [
            thrust * direction[0] + uav.mass * self.gust[0],
            thrust * direction[1] + uav.mass * self.gust[1],
            thrust * direction[2] + uav.mass * self.gust[2],
        ];
        let rotation = attitude_rotation(self.attitude);
        let body = &mut self.physics.bodies[self.uav];
        body.reset_forces(false);
        body.add_force(vector(force), true);
        body.set_rotation(rotation, true);
    }

    fn command_ugvs(&mut self) {
        // Once per control period each UGV turns its slot in the formation into a (V, ω)
        // command, and the command picks up its own Gaussian noise.
        let ugv = self.config.ugv;
        let speed = self.config.scenario.group_speed;
        let lead = self.config.scenario.lead;
        let segment = self.scenario.segment_at(self.step_index);
        for (index, handle) in self.ugvs.into_iter().enumerate() {
            let body = &self.physics.bodies[handle];
            let position = array(body.translation());
            let heading = heading_of(body.rotation());
            let (slot, slot_velocity) = self.reference.slot(index, &segment, speed, lead);
            let desired = [
                slot_velocity[0] + ugv.position_gain * (slot[0] - position[0]),
                slot_velocity[1] + ugv.position_gain * (slot[1] - position[1]),
            ];
            let heading_error = wrap_angle(math::atan2(desired[1], desired[0]) - heading);
            let speed_command = (math::hypot(desired[0], desired[1]) * math::cos(heading_error))
                .clamp(0.0, ugv.max_speed);
            let yaw_rate_command =
                (ugv.heading_gain * heading_error).clamp(-ugv.max_yaw_rate, ugv.max_yaw_rate);
            let drive = &mut self.drives[index];
            drive.speed_command = speed_command + ugv.speed_noise * self.rng.normal();
            drive.yaw_rate_command = yaw_rate_command + ugv.yaw_rate_noise * self.rng.normal();
        }
    }

    fn drive_ugvs(&mut self, dt: f64) {
        let blend = (dt / self.config.ugv.drive_time_constant).min(1.0);
        for (index, handle) in self.ugvs.into_iter().enumerate() {
            let drive = &mut self.drives[index];
            drive.speed += (drive.speed_command - drive.speed) * blend;
            drive.yaw_rate += (drive.yaw_rate_command - drive.yaw_rate) * blend;
            let body = &mut self.physics.bodies[handle];
            let heading = heading_of(body.rotation());
            let (sin, cos) = math::sin_cos(heading);
            body.set_linvel(vector([drive.speed * cos, drive.speed * sin, 0.0]), true);
            body.set_angvel(vector([0.0, 0.0, drive.yaw_rate]), true);
        }
    }

    fn observe(&self) -> CameraReading {
        let uav = &self.physics.bodies[self.uav];
        let position = array(uav.translation());
        let camera = &self.camera;
        let below = [position[0], position[1], 0.0];
        let nadir = camera
            .project(position, self.attitude, below)
            .unwrap_or([camera.width() / 2.0, camera.height() / 2.0]);
        let mut reading = CameraReading {
            cx: nadir[0],
            cy: nadir[1],
            ra_i: self.ideal_radius(),
            all_in_view: true,
            ..CameraReading::default()
        };
        let mut centroid = [0.0; 3];
        let (mut seen, mut seen_sum) = (0u8, [0.0; 3]);
        for (index, handle) in self.ugvs.into_iter().enumerate() {
            let ground = array(self.physics.bodies[handle].translation());
            for axis in 0..3 {
                centroid[axis] += ground[axis] / 3.0;
            }
            match camera.project(position, self.attitude, ground) {
                Some(pixel) => {
                    reading.ugv_pixels[index] = pixel;
                    if camera.contains(pixel) {
                        seen += 1;
                        for axis in 0..3 {
                            seen_sum[axis] += ground[axis];
                        }
                    } else {
                        reading.all_in_view = false;
                    }
                }
                None => {
                    reading.ugv_pixels[index] = [f64::NAN; 2];
                    reading.all_in_view = false;
                }
            }
        }
        let furthest = |centre: [f64; 2], pixels: &mut dyn Iterator<Item = [f64; 2]>| {
            pixels
                .map(|pixel| math::hypot(pixel[0] - centre[0], pixel[1] - centre[1]))
                .fold(0.0, f64::max)
        };
        let centre = camera.project(position, self.attitude, centroid).unwrap_or(nadir);
        reading.truth = GroupTruth {
            ugv_x: centre[0],
            ugv_y: centre[1],
            ra_a: furthest(
                centre,
                &mut reading.ugv_pixels.into_iter().filter(|p| p[0].is_finite()),
            ),
        };
        reading.ugvs_seen = seen;
        if seen == 3 {
            // The same centre as the truth's, computed once.
            (reading.ugv_x, reading.ugv_y, reading.ra_a) =
                (centre[0], centre[1], reading.truth.ra_a);
        } else if seen > 0 {
            let mean = seen_sum.map(|sum| sum / f64::from(seen));
            let centre = camera.project(position, self.attitude, mean).unwrap_or(nadir);
            let mut visible =
                reading.ugv_pixels.into_iter().filter(|pixel| camera.contains(*pixel));
            reading.ra_a = furthest(centre, &mut visible);
            (reading.ugv_x, reading.ugv_y) = (centre[0], centre[1]);
        } else {
            // Nothing in view: the last frame's, which the agent last saw.
            let last = &self.reading;
            (reading.ugv_x, reading.ugv_y, reading.ra_a) = (last.ugv_x, last.ugv_y, last.ra_a);
        }
        reading
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn place_ugv(world: &mut World, index: usize, at: [f64; 2]) {
        let handle = world.ugvs[index];
        world.physics.bodies[handle].set_translation(vector([at[0], at[1], 0.0]), true);
        world.reading = world.observe();
    }

    fn agent_view(reading: &CameraReading) -> [u64; 6] {
        reading.state().map(f64::to_bits)
    }

    #[test]
    fn an_agent_reads_only_the_ugvs_inside_the_image() {
        let mut world = World::new(Task::FixedAltitude, WorldConfig::default());
        world.reset(7);
        let start = world.reading;
        assert_eq!(start.ugvs_seen, 3);
        assert!(start.all_in_view);
        // All in view: what the agent reads is the truth.
        assert_eq!(
            [start.ugv_x, start.ugv_y, start.ra_a],
            [start.truth.ugv_x, start.truth.ugv_y, start.truth.ra_a]
        );

        // UGV 0 driven far off: the agent reads the other two only.
        place_ugv(&mut world, 0, [400.0, 0.0]);
        let lost = world.reading;
        assert_eq!(lost.ugvs_seen, 2);
        assert!(!lost.all_in_view);
        assert_ne!([lost.ugv_x, lost.ugv_y], [lost.truth.ugv_x, lost.truth.ugv_y], "{lost:?}");
        // Moving the hidden UGV changes nothing the agent reads, only the truth.
        place_ugv(&mut world, 0, [-300.0, 250.0]);
        let moved = world.reading;
        assert_eq!(agent_view(&moved), agent_view(&lost));
        assert_ne!(moved.truth, lost.truth);
        // What it reads is where the two it sees are: their centre lies between them.
        let seen: Vec<[f64; 2]> = moved.ugv_pixels[1..].to_vec();
        for axis in 0..2 {
            let (low, high) = (seen[0][axis].min(seen[1][axis]), seen[0][axis].max(seen[1][axis]));
            let value = [moved.ugv_x, moved.ugv_y][axis];
            assert!((low - 1e-9..=high + 1e-9).contains(&value), "{value} not in {low}..{high}");
        }
        let furthest = seen
            .iter()
            .map(|p| math::hypot(p[0] - moved.ugv_x, p[1] - moved.ugv_y))
            .fold(0.0, f64::max);
        assert_eq!(moved.ra_a, furthest);

        // None in view: the last frame's values, flagged; moving them again changes nothing.
        place_ugv(&mut world, 1, [0.0, 500.0]);
        let one = world.reading;
        place_ugv(&mut world, 2, [0.0, -500.0]);
        let none = world.reading;
        assert_eq!(none.ugvs_seen, 0);
        assert_eq!(
            [none.ugv_x, none.ugv_y, none.ra_a].map(f64::to_bits),
            [one.ugv_x, one.ugv_y, one.ra_a].map(f64::to_bits)
        );
        place_ugv(&mut world, 1, [600.0, 600.0]);
        assert_eq!(agent_view(&world.reading), agent_view(&none));
        assert_ne!(world.reading.truth, none.truth);
    }
}
