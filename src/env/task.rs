//! The MuJoCo tasks, each exactly as Gymnasium 1.2.2 defines its `-v5`
//! version (`gymnasium/envs/mujoco/*_v5.py`): the same model XML, observation
//! layout, reward terms, `info` breakdown, health and termination rules, frame
//! skip, reset noise and 1000-step truncation.
//!
//! Where Gymnasium's docs and code differ, the code is followed:
//! - the control cost is computed on the action as given, before MuJoCo clamps
//!   it to the actuator's control range (Gymnasium passes the raw action to
//!   `control_cost`);
//! - InvertedPendulum pays `1` on every step that does not terminate and `0`
//!   on the terminating one (`reward = int(not terminated)`).
//!
//! Gymnasium also calls `mj_rnePostConstraint` after every step; it fills
//! `cacc`, `cfrc_int` and `cfrc_ext`, which none of these five tasks reads, so
//! it is skipped (it does not change the state).
//!
//! Randomness (reset noise) comes from a seeded ChaCha generator owned by the
//! task, so the same seed gives the same episodes bit for bit. It is not
//! NumPy's generator: a seed here does not give Gymnasium's start states.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::mujoco_c::mjtWarning;
use mujoco_rs::prelude::{MjData, MjModel};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::EnvError;

/// The tasks we build.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TaskKind {
    HalfCheetah,
    Walker2d,
    Hopper,
    InvertedPendulum,
    InvertedDoublePendulum,
}

impl TaskKind {
    pub const ALL: [TaskKind; 5] = [
        TaskKind::HalfCheetah,
        TaskKind::Walker2d,
        TaskKind::Hopper,
        TaskKind::InvertedPendulum,
        TaskKind::InvertedDoublePendulum,
    ];

    /// Gymnasium's id, e.g. `HalfCheetah-v5`.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::HalfCheetah => "HalfCheetah-v5",
            TaskKind::Walker2d => "Walker2d-v5",
            TaskKind::Hopper => "Hopper-v5",
            TaskKind::InvertedPendulum => "InvertedPendulum-v5",
            TaskKind::InvertedDoublePendulum => "InvertedDoublePendulum-v5",
        }
    }

    /// Parses a Gymnasium id; an unknown name is an error listing the known ones.
    pub fn from_name(name: &str) -> Result<Self, EnvError> {
        TaskKind::ALL.into_iter().find(|k| k.name().eq_ignore_ascii_case(name)).ok_or_else(|| EnvError::UnknownTask {
            name: name.to_string(),
            known: TaskKind::ALL.map(|k| k.name()).join(", "),
        })
    }

    /// The model file in Gymnasium's assets folder.
    pub fn xml_file(self) -> &'static str {
        match self {
            TaskKind::HalfCheetah => "half_cheetah.xml",
            TaskKind::Walker2d => "walker2d_v5.xml",
            TaskKind::Hopper => "hopper.xml",
            TaskKind::InvertedPendulum => "inverted_pendulum.xml",
            TaskKind::InvertedDoublePendulum => "inverted_double_pendulum.xml",
        }
    }

    /// Gymnasium's keyword-argument defaults for this task. Keys a task does
    /// not have are `None`, and setting them is an error.
    pub fn defaults(self) -> TaskParams {
        let locomotion = |frame_skip, ctrl_cost_weight, reset_noise_scale| TaskParams {
            frame_skip,
            max_episode_steps: 1000,
            reset_noise_scale,
            forward_reward_weight: Some(1.0),
            ctrl_cost_weight: Some(ctrl_cost_weight),
            healthy_reward: None,
            terminate_when_unhealthy: None,
            healthy_z_range: None,
            healthy_angle_range: None,
            healthy_state_range: None,
            exclude_current_positions_from_observation: Some(true),
            time_feature: false,
            xml_file: None,
        };
        match self {
            TaskKind::HalfCheetah => locomotion(5, 0.1, 0.1),
            TaskKind::Walker2d => TaskParams {
                healthy_reward: Some(1.0),
                terminate_when_unhealthy: Some(true),
                healthy_z_range: Some([0.8, 2.0]),
                healthy_angle_range: Some([-1.0, 1.0]),
                ..locomotion(4, 1e-3, 5e-3)
            },
            TaskKind::Hopper => TaskParams {
                healthy_reward: Some(1.0),
                terminate_when_unhealthy: Some(true),
                healthy_z_range: Some([0.7, f64::INFINITY]),
                healthy_angle_range: Some([-0.2, 0.2]),
                healthy_state_range: Some([-100.0, 100.0]),
                ..locomotion(4, 1e-3, 5e-3)
            },
            TaskKind::InvertedPendulum => TaskParams {
                forward_reward_weight: None,
                ctrl_cost_weight: None,
                exclude_current_positions_from_observation: None,
                ..locomotion(2, 0.0, 0.01)
            },
            TaskKind::InvertedDoublePendulum => TaskParams {
                forward_reward_weight: None,
                ctrl_cost_weight: None,
                exclude_current_positions_from_observation: None,
                healthy_reward: Some(10.0),
                ..locomotion(5, 0.0, 0.1)
            },
        }
    }
}

/// A task's settings: Gymnasium's keyword arguments plus the episode limit and
/// the optional time feature.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskParams {
    pub frame_skip: u32,
    pub max_episode_steps: u32,
    pub reset_noise_scale: f64,
    pub forward_reward_weight: Option<f64>,
    pub ctrl_cost_weight: Option<f64>,
    pub healthy_reward: Option<f64>,
    pub terminate_when_unhealthy: Option<bool>,
    pub healthy_z_range: Option<[f64; 2]>,
    pub healthy_angle_range: Option<[f64; 2]>,
    pub healthy_state_range: Option<[f64; 2]>,
    pub exclude_current_positions_from_observation: Option<bool>,
    /// Append `t / max_episode_steps` to the observation (the authors' VDFP code did).
    pub time_feature: bool,
    /// The model file (Gymnasium's `xml_file`); None: the task's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub xml_file: Option<String>,
}

/// What a config may change about a task: every field optional, unknown
/// keys rejected. Resolved against the task's defaults by [`TaskOverrides::apply`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskOverrides {
    /// Physics steps per env step (Gymnasium's frame_skip; at least 1).
    pub frame_skip: Option<u32>,
    /// Env steps before an episode is truncated (1000 on every task; at least 1).
    pub max_episode_steps: Option<u32>,
    /// Scale of the uniform (normal for HalfCheetah's velocities) noise on the start state.
    pub reset_noise_scale: Option<f64>,
    /// Weight of the forward velocity in the reward (locomotion tasks).
    pub forward_reward_weight: Option<f64>,
    /// Weight of the squared action in the control cost (locomotion tasks).
    pub ctrl_cost_weight: Option<f64>,
    /// Reward per step while healthy (Walker2d, Hopper).
    pub healthy_reward: Option<f64>,
    /// End the episode when the body leaves its healthy ranges (Walker2d, Hopper).
    pub terminate_when_unhealthy: Option<bool>,
    /// [min, max] torso height that counts as healthy (Walker2d, Hopper).
    pub healthy_z_range: Option<[f64; 2]>,
    /// [min, max] torso angle in radians that counts as healthy (Walker2d, Hopper).
    pub healthy_angle_range: Option<[f64; 2]>,
    /// [min, max] of every other state entry that counts as healthy (Hopper).
    pub healthy_state_range: Option<[f64; 2]>,
    /// Leave the x position (and y where there is one) out of the observation (Gymnasium's default:
    /// true).
    pub exclude_current_positions_from_observation: Option<bool>,
    /// Append t / max_episode_steps to the observation (the authors' VDFP code; on by default for VDFP
    /// only).
    pub time_feature: Option<bool>,
    /// The model file, as Gymnasium's `xml_file`: a file of its assets folder or a path (unset: the
    /// task's own; `walker2d.xml` is Walker2d's v4 model, whose left foot has friction 0.9 where
    /// v5's `walker2d_v5.xml` gives both feet 1.9).
    pub xml_file: Option<String>,
}

impl TaskOverrides {
    /// The task's defaults with these overrides applied. Setting a key the
    /// task does not have, or a value out of range, is an error.
    pub fn apply(&self, kind: TaskKind) -> Result<TaskParams, EnvError> {
        let mut p = kind.defaults();
        let bad =
            |key: &str, why: &str| EnvError::BadParam { task: kind.name(), key: key.to_string(), why: why.to_string() };
        fn set<T: Clone>(
            slot: &mut Option<T>,
            value: &Option<T>,
            key: &str,
            bad: &dyn Fn(&str, &str) -> EnvError,
        ) -> Result<(), EnvError> {
            match (slot.is_some(), value) {
                (_, None) => Ok(()),
                (true, Some(v)) => {
                    *slot = Some(v.clone());
                    Ok(())
                }
                (false, Some(_)) => Err(bad(key, "this task has no such setting")),
            }
        }
        if let Some(v) = self.frame_skip {
            if v == 0 {
                return Err(bad("frame_skip", "must be at least 1"));
            }
            p.frame_skip = v;
        }
        if let Some(v) = self.max_episode_steps {
            if v == 0 {
                return Err(bad("max_episode_steps", "must be at least 1"));
            }
            p.max_episode_steps = v;
        }
        if let Some(v) = self.reset_noise_scale {
            // Noise is drawn from [-v, v] (and v times a normal): past 1e300
            // the range or the start state overflows to infinity.
            if !(v.is_finite() && (0.0..=MAX_RESET_NOISE_SCALE).contains(&v)) {
                return Err(bad(
                    "reset_noise_scale",
                    "must be a number from 0 to 1e300 (larger scales make the start state infinite)",
                ));
            }
            p.reset_noise_scale = v;
        }
        if let Some(v) = self.time_feature {
            p.time_feature = v;
        }
        if let Some(file) = &self.xml_file {
            if !file.ends_with(".xml") {
                return Err(bad("xml_file", "must name a MuJoCo model file (.xml)"));
            }
            p.xml_file = Some(file.clone());
        }
        set(&mut p.forward_reward_weight, &self.forward_reward_weight, "forward_reward_weight", &bad)?;
        set(&mut p.ctrl_cost_weight, &self.ctrl_cost_weight, "ctrl_cost_weight", &bad)?;
        set(&mut p.healthy_reward, &self.healthy_reward, "healthy_reward", &bad)?;
        set(&mut p.terminate_when_unhealthy, &self.terminate_when_unhealthy, "terminate_when_unhealthy", &bad)?;
        set(&mut p.healthy_z_range, &self.healthy_z_range, "healthy_z_range", &bad)?;
        set(&mut p.healthy_angle_range, &self.healthy_angle_range, "healthy_angle_range", &bad)?;
        set(&mut p.healthy_state_range, &self.healthy_state_range, "healthy_state_range", &bad)?;
        set(
            &mut p.exclude_current_positions_from_observation,
            &self.exclude_current_positions_from_observation,
            "exclude_current_positions_from_observation",
            &bad,
        )?;
        for (key, range) in [
            ("healthy_z_range", p.healthy_z_range),
            ("healthy_angle_range", p.healthy_angle_range),
            ("healthy_state_range", p.healthy_state_range),
        ] {
            if let Some([lo, hi]) = range
                && !(lo < hi)
            {
                return Err(bad(key, "needs low < high"));
            }
        }
        Ok(p)
    }
}

/// Where the Gymnasium model files are: `$VDFP_ASSETS_DIR`, else the folder
/// `scripts/setup.sh` fills next to this crate.
pub fn assets_dir() -> PathBuf {
    match std::env::var_os("VDFP_ASSETS_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/gymnasium-assets"),
    }
}

/// One step's outcome, as Gymnasium's `step` returns it.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// Gymnasium's `info` dictionary, in its key order.
    pub info: Vec<(&'static str, f64)>,
    /// Set when MuJoCo flagged the simulation as unstable (it then resets its
    /// state); the episode ends here, as truncated, with this reason.
    pub unstable: Option<String>,
}

impl Step {
    /// The episode is over (terminated, truncated or unstable).
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Uniform on [-scale, scale), as NumPy's `uniform(low, high)`; no draw when the scale is 0.
/// The largest reset noise scale whose start states stay finite.
const MAX_RESET_NOISE_SCALE: f64 = 1e300;

fn uniform_noise(rng: &mut StdRng, scale: f64) -> f64 {
    if scale > 0.0 { rng.random_range(-scale..scale) } else { 0.0 }
}

/// Warnings after which MuJoCo resets the simulation by itself.
const INSTABILITY_WARNINGS: [(mjtWarning, &str); 3] = [
    (mjtWarning::mjWARN_BADQPOS, "NaN, Inf or huge value in qpos"),
    (mjtWarning::mjWARN_BADQVEL, "NaN, Inf or huge value in qvel"),
    (mjtWarning::mjWARN_BADQACC, "NaN, Inf or huge value in qacc"),
];

/// One MuJoCo task instance: model, simulation state, episode clock and its
/// own reset-noise generator.
pub struct Task {
    kind: TaskKind,
    params: TaskParams,
    data: MjData<Arc<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    ctrl_range: Vec<[f64; 2]>,
    dt: f64,
    rng: StdRng,
    steps: u32,
    warnings_seen: [i32; 3],
}

impl Task {
    /// Loads the task's model from [`assets_dir`] with the given settings.
    pub fn new(kind: TaskKind, params: TaskParams, seed: u64) -> Result<Self, EnvError> {
        Task::load(kind, params, seed, None)
    }

    /// The task with an offscreen framebuffer of at least `width` x `height`
    /// pixels (MuJoCo renders no larger than the model's `offwidth` and `offheight`).
    pub fn for_rendering(kind: TaskKind, params: TaskParams, width: u32, height: u32) -> Result<Self, EnvError> {
        Task::load(kind, params, 0, Some((width, height)))
    }

    fn load(kind: TaskKind, params: TaskParams, seed: u64, offscreen: Option<(u32, u32)>) -> Result<Self, EnvError> {
        super::install_warning_handler();
        let path = assets_dir().join(params.xml_file.as_deref().unwrap_or(kind.xml_file()));
        if !path.is_file() {
            let message = if params.xml_file.is_some() {
                "file not found (env.params.xml_file names it: a file of Gymnasium's assets folder, or a path)"
            } else {
                "file not found; run scripts/setup.sh (or set VDFP_ASSETS_DIR to Gymnasium's mujoco/assets folder)"
            };
            return Err(EnvError::Model { path: path.clone(), message: message.into() });
        }
        let mut model =
            MjModel::from_xml(&path).map_err(|e| EnvError::Model { path: path.clone(), message: e.to_string() })?;
        if let Some((width, height)) = offscreen {
            // SAFETY: plain integers of the model's visual settings, written before anything reads them.
            let global = unsafe { &mut model.ffi_mut().vis.global };
            global.offwidth = global.offwidth.max(width as i32);
            global.offheight = global.offheight.max(height as i32);
        }
        let model = Arc::new(model);
        let data = MjData::new(model.clone());
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        let ctrl_range = model.actuator_ctrlrange().to_vec();
        let dt = model.opt().timestep * params.frame_skip as f64;
        let mut task = Task {
            kind,
            params,
            data,
            init_qpos,
            init_qvel,
            ctrl_range,
            dt,
            rng: StdRng::seed_from_u64(seed),
            steps: 0,
            warnings_seen: [0; 3],
        };
        task.sync_warnings();
        Ok(task)
    }

    /// The task with Gymnasium's default settings.
    pub fn with_defaults(kind: TaskKind, seed: u64) -> Result<Self, EnvError> {
        Task::new(kind, kind.defaults(), seed)
    }

    pub fn kind(&self) -> TaskKind {
        self.kind
    }

    pub fn params(&self) -> &TaskParams {
        &self.params
    }

    pub fn nq(&self) -> usize {
        self.init_qpos.len()
    }

    pub fn nv(&self) -> usize {
        self.init_qvel.len()
    }

    /// Length of the action vector.
    pub fn action_dim(&self) -> usize {
        self.ctrl_range.len()
    }

    /// The actuators' control ranges (Gymnasium's action space bounds).
    pub fn action_bounds(&self) -> &[[f64; 2]] {
        &self.ctrl_range
    }

    /// Length of the observation vector (including the time feature if on).
    pub fn obs_dim(&self) -> usize {
        let base = match self.kind {
            TaskKind::InvertedDoublePendulum => 1 + 2 * (self.nq() - 1) + self.nv() + 1,
            TaskKind::InvertedPendulum => self.nq() + self.nv(),
            _ => self.nq() + self.nv() - usize::from(self.exclude_x()),
        };
        base + usize::from(self.params.time_feature)
    }

    /// Simulated seconds per step (`timestep * frame_skip`).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Reseeds the reset-noise generator.
    pub fn seed(&mut self, seed: u64) {
        self.rng = StdRng::seed_from_u64(seed);
    }

    /// The generator's state, for checkpoints.
    pub fn rng_state(&self) -> StdRng {
        self.rng.clone()
    }

    pub fn set_rng_state(&mut self, rng: StdRng) {
        self.rng = rng;
    }

    /// Starts an episode from the initial state plus reset noise, as
    /// Gymnasium's `reset_model` draws it. Returns the first observation.
    pub fn reset(&mut self) -> Vec<f64> {
        let s = self.params.reset_noise_scale;
        let qpos: Vec<f64> = self.init_qpos.iter().map(|q| q + uniform_noise(&mut self.rng, s)).collect();
        let qvel: Vec<f64> = match self.kind {
            // These two draw velocity noise from a scaled standard normal.
            TaskKind::HalfCheetah | TaskKind::InvertedDoublePendulum => {
                self.init_qvel.iter().map(|v| v + s * crate::kernels::rng::host_normal(&mut self.rng)).collect()
            }
            _ => self.init_qvel.iter().map(|v| v + uniform_noise(&mut self.rng, s)).collect(),
        };
        self.data.reset();
        self.write_state(&qpos, &qvel);
        self.observation()
    }

    /// The simulation's positions and velocities.
    pub fn state(&self) -> (&[f64], &[f64]) {
        (self.data.qpos(), self.data.qvel())
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The model's spatial extent (MuJoCo's `stat.extent`), for placing a camera.
    pub fn extent(&self) -> f64 {
        self.data.model().ffi().stat.extent
    }

    /// The simulation itself (for the renderer).
    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// Starts an episode from the given state, without noise (for replays and
    /// tests). Returns the first observation.
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>, EnvError> {
        let check = |field: &'static str, v: &[f64], want: usize| -> Result<(), EnvError> {
            if v.len() != want {
                return Err(EnvError::BadState {
                    field,
                    message: format!("has {} values, the model needs {want}", v.len()),
                });
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(EnvError::BadState { field, message: format!("value {i} is {}", v[i]) });
            }
            Ok(())
        };
        check("qpos", qpos, self.nq())?;
        check("qvel", qvel, self.nv())?;
        self.data.reset();
        self.write_state(qpos, qvel);
        Ok(self.observation())
    }

    fn write_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.steps = 0;
        self.sync_warnings();
    }

    fn sync_warnings(&mut self) {
        let w = &self.data.ffi().warning;
        for (seen, (kind, _)) in self.warnings_seen.iter_mut().zip(INSTABILITY_WARNINGS) {
            *seen = w[kind as usize].number;
        }
    }

    /// The first instability MuJoCo reported since the last check.
    fn new_instability(&mut self) -> Option<String> {
        let w = &self.data.ffi().warning;
        let mut found = None;
        for (seen, (kind, what)) in self.warnings_seen.iter_mut().zip(INSTABILITY_WARNINGS) {
            let now = w[kind as usize].number;
            if now != *seen && found.is_none() {
                found = Some(format!(
                    "MuJoCo reported {what} (at DOF {}); the simulation is unstable",
                    w[kind as usize].lastinfo
                ));
            }
            *seen = now;
        }
        found
    }

    fn exclude_x(&self) -> bool {
        self.params.exclude_current_positions_from_observation.unwrap_or(false)
    }

    /// Gymnasium's `_get_obs`, plus the time feature if on.
    pub fn observation(&self) -> Vec<f64> {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let mut obs = Vec::with_capacity(self.obs_dim());
        match self.kind {
            TaskKind::HalfCheetah => {
                obs.extend_from_slice(&qpos[usize::from(self.exclude_x())..]);
                obs.extend_from_slice(qvel);
            }
            TaskKind::Walker2d | TaskKind::Hopper => {
                obs.extend_from_slice(&qpos[usize::from(self.exclude_x())..]);
                obs.extend(qvel.iter().map(|v| v.clamp(-10.0, 10.0)));
            }
            TaskKind::InvertedPendulum => {
                obs.extend_from_slice(qpos);
                obs.extend_from_slice(qvel);
            }
            TaskKind::InvertedDoublePendulum => {
                obs.push(qpos[0]);
                obs.extend(qpos[1..].iter().map(|q| q.sin()));
                obs.extend(qpos[1..].iter().map(|q| q.cos()));
                obs.extend(qvel.iter().map(|v| v.clamp(-10.0, 10.0)));
                obs.push(self.data.qfrc_constraint()[0].clamp(-10.0, 10.0));
            }
        }
        if self.params.time_feature {
            obs.push(self.steps as f64 / self.params.max_episode_steps as f64);
        }
        obs
    }

    fn is_healthy(&self) -> bool {
        let qpos = self.data.qpos();
        let (z, angle) = (qpos[1], qpos[2]);
        let inside = |r: Option<[f64; 2]>, v: f64| r.is_none_or(|[lo, hi]| lo < v && v < hi);
        let state_ok = match self.params.healthy_state_range {
            // Hopper: state_vector()[2:] = qpos[2:] then qvel.
            Some([lo, hi]) => qpos[2..].iter().chain(self.data.qvel()).all(|&s| lo < s && s < hi),
            None => true,
        };
        state_ok && inside(self.params.healthy_z_range, z) && inside(self.params.healthy_angle_range, angle)
    }

    /// Checks an action before it reaches MuJoCo: right length, all finite.
    pub fn check_action(&self, action: &[f64]) -> Result<(), EnvError> {
        if action.len() != self.action_dim() {
            return Err(EnvError::BadAction {
                task: self.kind.name(),
                message: format!("has {} values, the task takes {}", action.len(), self.action_dim()),
            });
        }
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(EnvError::BadAction { task: self.kind.name(), message: format!("value {i} is {}", action[i]) });
        }
        Ok(())
    }

    /// Only the physics of a step (controls in, `mj_step` x frame skip), for
    /// measuring what the rest of [`Task::step`] costs. No checks, no reward.
    pub fn physics_only_step(&mut self, action: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.params.frame_skip {
            self.data.step();
        }
    }

    /// Gymnasium's `step`, with the 1000-step `TimeLimit` folded in. Actions
    /// outside the control range are clamped by MuJoCo, as in Gymnasium.
    pub fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        self.check_action(action)?;
        let x_before = self.data.qpos()[0];
        self.data.ctrl_mut().copy_from_slice(action);
        let mut unstable = None;
        for _ in 0..self.params.frame_skip {
            self.data.step();
            if let Some(why) = self.new_instability() {
                unstable = Some(why);
                break;
            }
        }
        self.steps += 1;
        let x_after = self.data.qpos()[0];
        let ctrl_cost = self.params.ctrl_cost_weight.unwrap_or(0.0) * action.iter().map(|a| a * a).sum::<f64>();
        let obs = self.observation();
        let (reward, terminated, info) = match self.kind {
            TaskKind::HalfCheetah => {
                let x_velocity = (x_after - x_before) / self.dt;
                let forward = self.params.forward_reward_weight.unwrap_or(1.0) * x_velocity;
                let info = vec![
                    ("x_position", x_after),
                    ("x_velocity", x_velocity),
                    ("reward_forward", forward),
                    ("reward_ctrl", -ctrl_cost),
                ];
                (forward - ctrl_cost, false, info)
            }
            TaskKind::Walker2d | TaskKind::Hopper => {
                let x_velocity = (x_after - x_before) / self.dt;
                let forward = self.params.forward_reward_weight.unwrap_or(1.0) * x_velocity;
                let healthy = self.is_healthy();
                let survive = if healthy { self.params.healthy_reward.unwrap_or(0.0) } else { 0.0 };
                let terminated = !healthy && self.params.terminate_when_unhealthy.unwrap_or(true);
                let z_distance = self.data.qpos()[1] - self.init_qpos[1];
                let info = vec![
                    ("x_position", x_after),
                    ("z_distance_from_origin", z_distance),
                    ("x_velocity", x_velocity),
                    ("reward_forward", forward),
                    ("reward_ctrl", -ctrl_cost),
                    ("reward_survive", survive),
                ];
                (forward + survive - ctrl_cost, terminated, info)
            }
            TaskKind::InvertedPendulum => {
                let terminated = obs.iter().any(|v| !v.is_finite()) || obs[1].abs() > 0.2;
                let reward = if terminated { 0.0 } else { 1.0 };
                (reward, terminated, vec![("reward_survive", reward)])
            }
            TaskKind::InvertedDoublePendulum => {
                let [x, _, y] = self.data.site_xpos()[0];
                let terminated = y <= 1.0;
                let qvel = self.data.qvel();
                let (v1, v2) = (qvel[1], qvel[2]);
                let dist_penalty = 0.01 * x * x + (y - 2.0) * (y - 2.0);
                let vel_penalty = 1e-3 * v1 * v1 + 5e-3 * v2 * v2;
                let alive = if terminated { 0.0 } else { self.params.healthy_reward.unwrap_or(10.0) };
                let info = vec![
                    ("reward_survive", alive),
                    ("distance_penalty", -dist_penalty),
                    ("velocity_penalty", -vel_penalty),
                ];
                (alive - dist_penalty - vel_penalty, terminated, info)
            }
        };
        let unstable = unstable
            .or_else(|| obs.iter().any(|v| !v.is_finite()).then(|| "the observation is not finite".to_string()));
        let truncated = self.steps >= self.params.max_episode_steps || unstable.is_some();
        Ok(Step { obs, reward, terminated, truncated, info, unstable })
    }
}
