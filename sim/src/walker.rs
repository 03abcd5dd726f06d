//! The planar walker (the paper's second environment): 6 hinge motors,
//! 40 Hz control, a camera tracking the torso's centre of mass.
//!
//! # Reward (dm_control `walker` style)
//!
//! With `h` the torso height, `zz` the z-component of the torso's z axis and
//! `vx` the torso's horizontal velocity:
//!
//! - `standing = tolerance(h, [1.2, inf), margin 0.6, gaussian, 0.1 at margin)`
//! - `upright = (1 + zz) / 2`
//! - `stand = (3 standing + upright) / 4`
//! - `move = tolerance(vx, [v*, inf), margin v*/2, linear, 0.5 at margin)`
//! - `reward = stand * (5 move + 1) / 6`, in [0, 1]
//!
//! `v*` is the target velocity ([`DEFAULT_TARGET_SPEED`] = 8 m/s, dm_control's
//! "run"; the run config's `env.target_speed` sets it). Both rewards of a [`StepResult`] carry this value; `success` is
//! "at or above the target speed while standing" (`move == 1` and
//! `standing >= 0.5`).
//!
//! # State (`env.observation = "state"`)
//!
//! [`Env::state`] gives dm_control's walker observation,
//! `protocol::config::WALKER_STATE_DIM` (24) values: the `xx` and `xz`
//! entries of the world-from-body rotation of each of the 7 bodies (torso,
//! right thigh, leg, foot, left thigh, leg, foot: 14), the torso height
//! (1, m), and the 9 generalised velocities (`rootz`, `rootx`, `rooty`,
//! then the six leg hinges in actuator order). The horizontal position is
//! left out, as in dm_control: the task does not depend on it.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::mujoco::{Data, Model, ObjKind};
use crate::scene::SceneBuilder;
use crate::stack::{render_into, write_ctrl};
use crate::{Env, PhysicalState, SimError, StepResult, check_image_size, check_state_len};

/// The walker's MJCF, embedded.
pub const WALKER_XML: &str = include_str!("../assets/walker.xml");
/// File name the embedded MJCF is compiled under.
pub const WALKER_FILE: &str = "walker.xml";
/// Physics steps per control step (2.5 ms each: 40 Hz control).
pub const SUBSTEPS: usize = 10;
/// Target horizontal speed (m/s) unless set otherwise.
pub const DEFAULT_TARGET_SPEED: f64 = protocol::config::DEFAULT_TARGET_SPEED;
/// Default frame side for the walker (the paper: 64x64).
pub const DEFAULT_IMAGE_SIZE: u32 = 64;
/// Torso height above which the walker counts as standing.
pub const STAND_HEIGHT: f64 = 1.2;

/// dm_control's `tolerance` with a Gaussian or linear falloff outside
/// `[lo, hi]`, equal to `value_at_margin` at distance `margin`.
pub fn tolerance(x: f64, lo: f64, hi: f64, margin: f64, value_at_margin: f64, linear: bool) -> f64 {
    if x >= lo && x <= hi {
        return 1.0;
    }
    if margin <= 0.0 {
        return 0.0;
    }
    let d = if x < lo { lo - x } else { x - hi } / margin;
    if linear {
        let s = d * (1.0 - value_at_margin);
        if s < 1.0 { 1.0 - s } else { 0.0 }
    } else {
        let scale = (-2.0 * value_at_margin.ln()).sqrt();
        (-0.5 * (d * scale).powi(2)).exp()
    }
}

/// The walker reward terms of one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WalkerReward {
    /// Torso height term in [0, 1].
    pub standing: f64,
    /// Uprightness term in [0, 1].
    pub upright: f64,
    /// Speed term in [0, 1].
    pub moving: f64,
    /// The combined reward in [0, 1].
    pub reward: f64,
}

/// Evaluates the reward for torso height, torso `zz` and speed.
pub fn walker_reward(
    torso_height: f64,
    torso_zz: f64,
    speed: f64,
    target_speed: f64,
) -> WalkerReward {
    let standing = tolerance(
        torso_height,
        STAND_HEIGHT,
        f64::INFINITY,
        STAND_HEIGHT / 2.0,
        0.1,
        false,
    );
    let upright = (1.0 + torso_zz) / 2.0;
    let stand = (3.0 * standing + upright) / 4.0;
    let moving = tolerance(
        speed,
        target_speed,
        f64::INFINITY,
        target_speed / 2.0,
        0.5,
        true,
    );
    WalkerReward {
        standing,
        upright,
        moving,
        reward: stand * (5.0 * moving + 1.0) / 6.0,
    }
}

/// Loads the embedded walker model.
pub fn load_model() -> Result<Model, SimError> {
    Model::from_xml_str(WALKER_FILE, WALKER_XML)
}

/// The planar walker environment (6-D actions in [-1, 1] at 40 Hz).
pub struct WalkerEnv {
    data: Data,
    torso: usize,
    rootx_dof: usize,
    leg_qpos: [usize; 6],
    rooty_qpos: usize,
    target_speed: f64,
    image_size: u32,
    steps: u32,
    scene: SceneBuilder,
    renderer: Option<render::Renderer>,
}

impl WalkerEnv {
    /// Builds the walker with frames of `image_size` pixels (the paper uses
    /// [`DEFAULT_IMAGE_SIZE`]), reset with seed 0.
    pub fn new(image_size: u32) -> Result<WalkerEnv, SimError> {
        WalkerEnv::from_model(load_model()?, image_size)
    }

    /// Builds the walker on another compiled MJCF with the same names.
    pub fn from_model(model: Model, image_size: u32) -> Result<WalkerEnv, SimError> {
        check_image_size(image_size)?;
        let model = Arc::new(model);
        for (what, expected, got) in [
            ("bodies (world included)", 8, model.nbody()),
            ("degrees of freedom", 9, model.nv()),
        ] {
            if got != expected {
                return Err(SimError::ModelShape {
                    scene: "walker",
                    what,
                    expected,
                    got,
                });
            }
        }
        let torso = model.id(ObjKind::Body, "torso")?;
        let rootx_dof = model.joint_dof_adr(model.id(ObjKind::Joint, "rootx")?);
        let rooty_qpos = model.joint_qpos_adr(model.id(ObjKind::Joint, "rooty")?);
        let mut leg_qpos = [0; 6];
        let legs = [
            "right_hip",
            "right_knee",
            "right_ankle",
            "left_hip",
            "left_knee",
            "left_ankle",
        ];
        for (slot, name) in leg_qpos.iter_mut().zip(legs) {
            *slot = model.joint_qpos_adr(model.id(ObjKind::Joint, name)?);
        }
        let scene = SceneBuilder::new(&model, "side")?;
        let data = Data::new(model)?;
        let mut env = WalkerEnv {
            data,
            torso,
            rootx_dof,
            leg_qpos,
            rooty_qpos,
            target_speed: DEFAULT_TARGET_SPEED,
            image_size,
            steps: 0,
            scene,
            renderer: None,
        };
        env.reset(0);
        Ok(env)
    }

    /// Changes the target speed (m/s) of the reward.
    pub fn set_target_speed(&mut self, speed: f64) {
        self.target_speed = speed;
    }

    /// The target speed (m/s) of the reward.
    pub fn target_speed(&self) -> f64 {
        self.target_speed
    }

    /// The simulation state (privileged).
    pub fn data(&self) -> &Data {
        &self.data
    }

    /// The reward terms in the current state.
    pub fn reward_terms(&self) -> WalkerReward {
        let height = self.data.body_pos(self.torso)[2];
        let zz = self.data.body_mat(self.torso)[8];
        let speed = self.data.qvel()[self.rootx_dof];
        walker_reward(height, zz, speed, self.target_speed)
    }

    /// Torso position in world coordinates.
    pub fn torso_pos(&self) -> [f64; 3] {
        self.data.body_pos(self.torso)
    }
}

impl Env for WalkerEnv {
    fn action_dim(&self) -> usize {
        6
    }

    fn image_size(&self) -> u32 {
        self.image_size
    }

    fn reset(&mut self, seed: u64) {
        self.steps = 0;
        self.data.reset();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Small random leg angles inside the joint limits, slight lean.
        let ranges = [(0.0, 0.3), (-0.3, 0.0), (-0.2, 0.2)];
        for (i, &adr) in self.leg_qpos.iter().enumerate() {
            let (lo, hi) = ranges[i % 3];
            self.data.qpos_mut()[adr] = rng.random_range(lo..hi);
        }
        self.data.qpos_mut()[self.rooty_qpos] = rng.random_range(-0.1..0.1);
        self.data.forward();
    }

    fn step(&mut self, action: &[f32]) -> StepResult {
        write_ctrl(&mut self.data, action);
        for _ in 0..SUBSTEPS {
            self.data.step();
        }
        self.steps += 1;
        let r = self.reward_terms();
        StepResult {
            sparse_reward: r.reward as f32,
            dense_reward: r.reward as f32,
            success: r.moving >= 1.0 && r.standing >= 0.5,
        }
    }

    fn state(&self, out: &mut [f32]) {
        check_state_len(protocol::config::Task::Walker, out);
        let bodies = self.data.model().nbody();
        for body in 1..bodies {
            let m = self.data.body_mat(body);
            out[2 * (body - 1)] = m[0] as f32;
            out[2 * (body - 1) + 1] = m[2] as f32;
        }
        let k = 2 * (bodies - 1);
        out[k] = self.data.body_pos(self.torso)[2] as f32;
        for (o, &v) in out[k + 1..].iter_mut().zip(self.data.qvel()) {
            *o = v as f32;
        }
    }

    fn forward_velocity(&self) -> Option<f64> {
        Some(self.data.qvel()[self.rootx_dof])
    }

    fn render(&mut self, out: &mut [u8]) -> Result<(), SimError> {
        render_into(
            &mut self.renderer,
            &mut self.scene,
            &mut self.data,
            self.image_size,
            out,
        )
    }

    fn physical_state(&self) -> PhysicalState {
        PhysicalState {
            qpos: self.data.qpos().to_vec(),
            qvel: self.data.qvel().to_vec(),
            block_poses: Vec::new(),
        }
    }

    fn steps(&self) -> u32 {
        self.steps
    }

    fn adapter_info(&self) -> Option<String> {
        self.renderer.as_ref().map(|r| r.adapter_info())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tolerance_matches_margin_values() {
        assert_eq!(tolerance(1.5, 1.2, f64::INFINITY, 0.6, 0.1, false), 1.0);
        assert!((tolerance(0.6, 1.2, f64::INFINITY, 0.6, 0.1, false) - 0.1).abs() < 1e-12);
        assert!((tolerance(4.0, 8.0, f64::INFINITY, 4.0, 0.5, true) - 0.5).abs() < 1e-12);
        assert_eq!(tolerance(-10.0, 8.0, f64::INFINITY, 4.0, 0.5, true), 0.0);
    }

    #[test]
    fn running_upright_at_target_speed_scores_one() {
        let r = walker_reward(1.3, 1.0, 8.5, 8.0);
        assert!((r.reward - 1.0).abs() < 1e-12);
        let fallen = walker_reward(0.2, 0.0, 8.5, 8.0);
        assert!(fallen.reward < 0.3);
        let still = walker_reward(1.3, 1.0, 0.0, 8.0);
        assert!((still.reward - 1.0 / 6.0).abs() < 1e-12);
    }
}
