//! The Jaco block-stacking scene: orange block onto pink block.
//!
//! Control at 20 Hz: each [`Env::step`] writes the 9 velocity commands and
//! runs [`SUBSTEPS`] physics steps of 5 ms, with the arm's gravity
//! compensated (as the real arm's firmware does) so that a zero command
//! holds the pose.
//!
//! # Rewards (paper section 7.4)
//!
//! The dense staged reward is the highest stage that holds in the current
//! state:
//!
//! | stage | reward | predicate |
//! |---|---|---|
//! | initial | 0 | - |
//! | reaching | 0.125 | grip site within [`REACH_DISTANCE`] of the orange block's centre |
//! | lifting | 0.25 | a finger or the palm touches the orange block and its bottom is at least [`LIFT_HEIGHT`] above the table |
//! | stacked | 1.0 | [`stacked`]: orange centre within [`STACK_XY_TOLERANCE`] of the pink one horizontally and one block size (± [`STACK_Z_TOLERANCE`]) above it |
//! | released | 1.25 | stacked, nothing of the hand touches the orange block, and the grip site is at least [`AWAY_HEIGHT`] above the orange block |
//!
//! The sparse reward is 1 when stacked (held or not), else 0. The success
//! predicate used for evaluation is "stacked and released": the orange block
//! rests on the pink one without the hand touching it.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::mujoco::{Data, Model, ObjKind};
use crate::scene::SceneBuilder;
use crate::{Env, PhysicalState, SimError, StepResult, check_image_size, check_state_len};

/// The scene's MJCF, embedded.
pub const JACO_STACK_XML: &str = include_str!("../assets/jaco_stack.xml");
/// File name the embedded MJCF is compiled under.
pub const JACO_STACK_FILE: &str = "jaco_stack.xml";

/// Physics steps per control step (5 ms each: 20 Hz control).
pub const SUBSTEPS: usize = 10;
/// Control steps of an evaluation episode.
pub const EVAL_EPISODE_STEPS: u32 = 500;
/// Half the side of a block (m).
pub const BLOCK_HALF: f64 = 0.025;
/// Grip-site distance to the orange block's centre that counts as reaching.
pub const REACH_DISTANCE: f64 = 0.05;
/// Height of the orange block's bottom above the table that counts as lifted.
pub const LIFT_HEIGHT: f64 = 0.03;
/// Horizontal tolerance between the block centres for "stacked".
pub const STACK_XY_TOLERANCE: f64 = 0.025;
/// Vertical tolerance around one block size for "stacked".
pub const STACK_Z_TOLERANCE: f64 = 0.01;
/// Grip-site height above the orange block for "arm lifted away".
pub const AWAY_HEIGHT: f64 = 0.10;

/// Names of the 9 actuated joints, in action order.
pub const ACTUATED_JOINTS: [&str; 9] = [
    "joint_1",
    "joint_2",
    "joint_3",
    "joint_4",
    "joint_5",
    "joint_6",
    "finger_joint_1",
    "finger_joint_2",
    "finger_joint_3",
];

/// Joint speed (rad/s) a command of 1 asks for, per actuator (matches the
/// `gainprm / -biasprm[2]` ratio in the MJCF).
pub const MAX_JOINT_SPEED: [f64; 9] = [0.8, 0.8, 0.8, 1.2, 1.2, 1.2, 3.0, 3.0, 3.0];

/// The arm's start configuration (hand above the table, pointing down);
/// fingers open. Found with the expert's inverse kinematics.
pub const READY_POSE: [f64; 9] = [-0.025, 0.54, 1.86, 0.22, -0.86, 0.2, -0.3, -0.3, -0.3];

/// Block start positions are drawn uniformly in this rectangle (m).
pub const BLOCK_X_RANGE: [f64; 2] = [0.30, 0.58];
/// See [`BLOCK_X_RANGE`].
pub const BLOCK_Y_RANGE: [f64; 2] = [-0.22, 0.22];
/// Minimum distance between the two block centres at the start.
pub const BLOCK_MIN_SEPARATION: f64 = 0.12;

/// Which block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Block {
    /// The block to be stacked (on top).
    Orange,
    /// The block to stack on (bottom).
    Pink,
}

/// Pose of a block: position and quaternion (w, x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockPose {
    /// Centre in world coordinates (m).
    pub pos: [f64; 3],
    /// Orientation quaternion (w, x, y, z).
    pub quat: [f64; 4],
}

/// The reward-relevant facts of one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StackFacts {
    /// Orange block centre.
    pub orange: [f64; 3],
    /// Pink block centre.
    pub pink: [f64; 3],
    /// Grip site (between the finger pads).
    pub grip: [f64; 3],
    /// Some hand geom (palm, finger, pad) touches the orange block.
    pub hand_touches_orange: bool,
}

/// Orange block resting on the pink one (see the module docs).
pub fn stacked(orange: [f64; 3], pink: [f64; 3]) -> bool {
    let dx = orange[0] - pink[0];
    let dy = orange[1] - pink[1];
    let dz = orange[2] - pink[2];
    (dx * dx + dy * dy).sqrt() < STACK_XY_TOLERANCE
        && (dz - 2.0 * BLOCK_HALF).abs() < STACK_Z_TOLERANCE
}

impl StackFacts {
    /// Dense staged reward (0, 0.125, 0.25, 1.0 or 1.25).
    pub fn dense_reward(&self) -> f32 {
        let is_stacked = stacked(self.orange, self.pink);
        if is_stacked && self.released_and_away() {
            1.25
        } else if is_stacked {
            1.0
        } else if self.hand_touches_orange && self.orange[2] - BLOCK_HALF > LIFT_HEIGHT {
            0.25
        } else if crate::math::norm(crate::math::sub(self.grip, self.orange)) < REACH_DISTANCE {
            0.125
        } else {
            0.0
        }
    }

    /// Sparse reward: 1 when stacked.
    pub fn sparse_reward(&self) -> f32 {
        if stacked(self.orange, self.pink) {
            1.0
        } else {
            0.0
        }
    }

    /// The evaluation success predicate: stacked and not touched by the hand.
    pub fn success(&self) -> bool {
        stacked(self.orange, self.pink) && !self.hand_touches_orange
    }

    fn released_and_away(&self) -> bool {
        !self.hand_touches_orange && self.grip[2] - self.orange[2] >= AWAY_HEIGHT
    }
}

/// Ids the scene needs, looked up once.
#[derive(Debug, Clone)]
pub(crate) struct StackIds {
    pub arm_qpos: [usize; 9],
    pub arm_dof: [usize; 9],
    pub orange_qpos: usize,
    pub orange_dof: usize,
    pub pink_qpos: usize,
    pub pink_dof: usize,
    pub grip_site: usize,
    pub orange_geom: usize,
    pub pink_geom: usize,
    pub hand_geoms: Vec<usize>,
}

impl StackIds {
    fn new(model: &Model) -> Result<StackIds, SimError> {
        let mut arm_qpos = [0; 9];
        let mut arm_dof = [0; 9];
        for (i, name) in ACTUATED_JOINTS.iter().enumerate() {
            let j = model.id(ObjKind::Joint, name)?;
            arm_qpos[i] = model.joint_qpos_adr(j);
            arm_dof[i] = model.joint_dof_adr(j);
            let act = model.id(ObjKind::Actuator, &format!("act_{}", actuator_suffix(i)))?;
            debug_assert_eq!(model.actuator_joint(act), j);
        }
        let orange_joint = model.id(ObjKind::Joint, "orange_joint")?;
        let pink_joint = model.id(ObjKind::Joint, "pink_joint")?;
        let hand_bodies = [
            model.id(ObjKind::Body, "hand")?,
            model.id(ObjKind::Body, "finger_1")?,
            model.id(ObjKind::Body, "finger_2")?,
            model.id(ObjKind::Body, "finger_3")?,
        ];
        let hand_geoms = (0..model.ngeom())
            .filter(|&g| hand_bodies.contains(&model.geom_body(g)))
            .collect();
        Ok(StackIds {
            arm_qpos,
            arm_dof,
            orange_qpos: model.joint_qpos_adr(orange_joint),
            orange_dof: model.joint_dof_adr(orange_joint),
            pink_qpos: model.joint_qpos_adr(pink_joint),
            pink_dof: model.joint_dof_adr(pink_joint),
            grip_site: model.id(ObjKind::Site, "grip")?,
            orange_geom: model.id(ObjKind::Geom, "orange_geom")?,
            pink_geom: model.id(ObjKind::Geom, "pink_geom")?,
            hand_geoms,
        })
    }
}

fn actuator_suffix(i: usize) -> String {
    if i < 6 {
        format!("{}", i + 1)
    } else {
        format!("finger_{}", i - 5)
    }
}

/// Loads the embedded Jaco stacking model.
pub fn load_model() -> Result<Model, SimError> {
    Model::from_xml_str(JACO_STACK_FILE, JACO_STACK_XML)
}

/// The Jaco stacking environment (9-D actions in [-1, 1] at 20 Hz).
pub struct StackEnv {
    data: Data,
    ids: StackIds,
    image_size: u32,
    steps: u32,
    seed: u64,
    scene: SceneBuilder,
    renderer: Option<render::Renderer>,
}

impl StackEnv {
    /// Builds the scene with frames of `image_size` x `image_size` pixels and
    /// resets it with seed 0. The renderer is created on the first render.
    pub fn new(image_size: u32) -> Result<StackEnv, SimError> {
        StackEnv::from_model(load_model()?, image_size)
    }

    /// Builds the environment on another compiled MJCF (e.g. a variant
    /// loaded with [`Model::from_file`]); it must name the same joints,
    /// actuators, bodies, geoms, the `grip` site and the `agent` camera.
    pub fn from_model(model: Model, image_size: u32) -> Result<StackEnv, SimError> {
        check_image_size(image_size)?;
        let model = Arc::new(model);
        let ids = StackIds::new(&model)?;
        let scene = SceneBuilder::new(&model, "agent")?;
        let data = Data::new(model)?;
        let mut env = StackEnv {
            data,
            ids,
            image_size,
            steps: 0,
            seed: 0,
            scene,
            renderer: None,
        };
        env.reset(0);
        Ok(env)
    }

    /// The simulation state (privileged).
    pub fn data(&self) -> &Data {
        &self.data
    }

    /// The model.
    pub fn model(&self) -> &Arc<Model> {
        self.data.model()
    }

    /// Seed of the current episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// `qpos` addresses of the 9 actuated joints, in action order.
    pub fn actuated_qpos_adr(&self) -> [usize; 9] {
        self.ids.arm_qpos
    }

    /// `qvel` (dof) addresses of the 9 actuated joints, in action order.
    pub fn actuated_dof_adr(&self) -> [usize; 9] {
        self.ids.arm_dof
    }

    /// Id of the grip site (between the finger pads).
    pub fn grip_site(&self) -> usize {
        self.ids.grip_site
    }

    /// Current pose of a block.
    pub fn block_pose(&self, block: Block) -> BlockPose {
        let adr = match block {
            Block::Orange => self.ids.orange_qpos,
            Block::Pink => self.ids.pink_qpos,
        };
        let q = &self.data.qpos()[adr..adr + 7];
        BlockPose {
            pos: [q[0], q[1], q[2]],
            quat: [q[3], q[4], q[5], q[6]],
        }
    }

    /// Grip site position.
    pub fn grip_pos(&self) -> [f64; 3] {
        self.data.site_pos(self.ids.grip_site)
    }

    /// Whether any hand geom touches the given block.
    pub fn hand_touches(&self, block: Block) -> bool {
        let target = match block {
            Block::Orange => self.ids.orange_geom,
            Block::Pink => self.ids.pink_geom,
        };
        (0..self.data.ncon()).any(|i| {
            let c = self.data.contact(i);
            (c.geom1 == target && self.ids.hand_geoms.contains(&c.geom2))
                || (c.geom2 == target && self.ids.hand_geoms.contains(&c.geom1))
        })
    }

    /// The reward-relevant facts of the current state.
    pub fn facts(&self) -> StackFacts {
        StackFacts {
            orange: self.block_pose(Block::Orange).pos,
            pink: self.block_pose(Block::Pink).pos,
            grip: self.grip_pos(),
            hand_touches_orange: self.hand_touches(Block::Orange),
        }
    }

    /// Rewards and success in the current state.
    pub fn evaluate(&self) -> StepResult {
        let f = self.facts();
        StepResult {
            sparse_reward: f.sparse_reward(),
            dense_reward: f.dense_reward(),
            success: f.success(),
        }
    }

    /// Places a block (zero velocity). Call [`StackEnv::forward`] after
    /// editing the state.
    pub fn set_block_pose(&mut self, block: Block, pose: BlockPose) {
        let (q, v) = match block {
            Block::Orange => (self.ids.orange_qpos, self.ids.orange_dof),
            Block::Pink => (self.ids.pink_qpos, self.ids.pink_dof),
        };
        let qpos = self.data.qpos_mut();
        qpos[q..q + 3].copy_from_slice(&pose.pos);
        qpos[q + 3..q + 7].copy_from_slice(&pose.quat);
        self.data.qvel_mut()[v..v + 6].fill(0.0);
    }

    /// Sets the 9 actuated joint angles (zero velocity). Call
    /// [`StackEnv::forward`] after editing the state.
    pub fn set_arm_qpos(&mut self, angles: &[f64; 9]) {
        for (i, &a) in angles.iter().enumerate() {
            self.data.qpos_mut()[self.ids.arm_qpos[i]] = a;
            self.data.qvel_mut()[self.ids.arm_dof[i]] = 0.0;
        }
    }

    /// Recomputes kinematics and contacts after the state was edited.
    pub fn forward(&mut self) {
        self.data.forward();
    }

    /// The 9 actuated joint angles.
    pub fn arm_qpos(&self) -> [f64; 9] {
        let mut out = [0.0; 9];
        for (o, &adr) in out.iter_mut().zip(&self.ids.arm_qpos) {
            *o = self.data.qpos()[adr];
        }
        out
    }

    /// The Jaco's firmware compensates gravity: each substep applies the
    /// arm's and fingers' bias forces (gravity and Coriolis, from the last
    /// forward pass) as joint torques, so a zero command holds the pose
    /// instead of sagging onto the table.
    fn compensate_gravity(&mut self) {
        for &dof in &self.ids.arm_dof {
            let bias = self.data.qfrc_bias()[dof];
            self.data.qfrc_applied_mut()[dof] = bias;
        }
    }

    /// Builds the abstract scene of the current state (what `render` draws).
    pub fn build_scene(&mut self) -> &render::Scene {
        self.scene.update(&mut self.data)
    }
}

/// Draws the two block positions for a seed.
pub(crate) fn sample_blocks(rng: &mut ChaCha8Rng) -> ([f64; 2], [f64; 2], f64, f64) {
    let draw = |rng: &mut ChaCha8Rng| {
        [
            rng.random_range(BLOCK_X_RANGE[0]..BLOCK_X_RANGE[1]),
            rng.random_range(BLOCK_Y_RANGE[0]..BLOCK_Y_RANGE[1]),
        ]
    };
    let orange = draw(rng);
    let mut pink = draw(rng);
    while ((pink[0] - orange[0]).powi(2) + (pink[1] - orange[1]).powi(2)).sqrt()
        < BLOCK_MIN_SEPARATION
    {
        pink = draw(rng);
    }
    let quarter = std::f64::consts::FRAC_PI_4;
    let orange_yaw = rng.random_range(-quarter..quarter);
    let pink_yaw = rng.random_range(-quarter..quarter);
    (orange, pink, orange_yaw, pink_yaw)
}

pub(crate) fn render_into(
    renderer: &mut Option<render::Renderer>,
    scene: &mut SceneBuilder,
    data: &mut Data,
    image_size: u32,
    out: &mut [u8],
) -> Result<(), SimError> {
    let expected = image_size as usize * image_size as usize * 3;
    if out.len() != expected {
        return Err(SimError::BufferSize {
            what: "frame",
            expected,
            got: out.len(),
        });
    }
    if renderer.is_none() {
        *renderer = Some(render::Renderer::new(image_size, image_size)?);
    }
    let r = renderer.as_mut().expect("renderer created above");
    let s = scene.update(data);
    r.render(s, out)?;
    Ok(())
}

pub(crate) fn write_ctrl(data: &mut Data, action: &[f32]) {
    let ctrl = data.ctrl_mut();
    for (i, c) in ctrl.iter_mut().enumerate() {
        let a = action.get(i).copied().unwrap_or(0.0);
        // NaN becomes 0 rather than poisoning the simulation.
        *c = if a.is_nan() {
            0.0
        } else {
            f64::from(a.clamp(-1.0, 1.0))
        };
    }
}

impl Env for StackEnv {
    fn action_dim(&self) -> usize {
        9
    }

    fn image_size(&self) -> u32 {
        self.image_size
    }

    fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.steps = 0;
        self.data.reset();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut arm = READY_POSE;
        for a in arm.iter_mut().take(6) {
            *a += rng.random_range(-0.03..0.03);
        }
        self.set_arm_qpos(&arm);
        let (orange, pink, orange_yaw, pink_yaw) = sample_blocks(&mut rng);
        self.set_block_pose(
            Block::Orange,
            BlockPose {
                pos: [orange[0], orange[1], BLOCK_HALF],
                quat: crate::math::yaw_quat(orange_yaw),
            },
        );
        self.set_block_pose(
            Block::Pink,
            BlockPose {
                pos: [pink[0], pink[1], BLOCK_HALF],
                quat: crate::math::yaw_quat(pink_yaw),
            },
        );
        self.data.forward();
    }

    fn step(&mut self, action: &[f32]) -> StepResult {
        write_ctrl(&mut self.data, action);
        for _ in 0..SUBSTEPS {
            self.compensate_gravity();
            self.data.step();
        }
        self.steps += 1;
        self.evaluate()
    }

    /// `protocol::config::STACK_STATE_DIM` (35) values: the 9 actuated
    /// joint positions (rad), their 9 velocities (rad/s), the grip site's
    /// position (3, m), then per block, orange first, its position (3, m)
    /// and quaternion (w, x, y, z).
    fn state(&self, out: &mut [f32]) {
        check_state_len(protocol::config::Task::Stack, out);
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let mut k = 0;
        let mut put = |v: f64| {
            out[k] = v as f32;
            k += 1;
        };
        self.ids.arm_qpos.iter().for_each(|&a| put(qpos[a]));
        self.ids.arm_dof.iter().for_each(|&a| put(qvel[a]));
        self.grip_pos().into_iter().for_each(&mut put);
        for block in [Block::Orange, Block::Pink] {
            let p = self.block_pose(block);
            p.pos.into_iter().chain(p.quat).for_each(&mut put);
        }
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
        let o = self.block_pose(Block::Orange);
        let p = self.block_pose(Block::Pink);
        let pose = |b: BlockPose| {
            [
                b.pos[0], b.pos[1], b.pos[2], b.quat[0], b.quat[1], b.quat[2], b.quat[3],
            ]
        };
        PhysicalState {
            qpos: self.data.qpos().to_vec(),
            qvel: self.data.qvel().to_vec(),
            block_poses: vec![pose(o), pose(p)],
        }
    }

    fn steps(&self) -> u32 {
        self.steps
    }

    fn adapter_info(&self) -> Option<String> {
        self.renderer.as_ref().map(|r| r.adapter_info())
    }
}
