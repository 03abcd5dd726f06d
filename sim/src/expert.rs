//! Scripted demonstrators for the Jaco stacking task, on privileged state.
//!
//! The controller is a resolved-rate one: a desired grip-site twist (linear
//! velocity towards a target point, angular velocity towards "hand pointing
//! down, fingers across the block's faces") is mapped to arm joint speeds
//! with damped least squares on the site Jacobian (`mj_jacSite`),
//! `qd = J^T (J J^T + lambda^2 I)^-1 twist`, then divided by each joint's
//! speed at command 1 and scaled uniformly into [-1, 1]. The fingers get +1
//! (close) or -1 (open). The script: move above the orange block, descend,
//! close, lift, carry over the pink block, lower, open, lift away; it retries
//! from the start if the block is dropped.
//!
//! [`Demonstrator::Secondary`] uses different gains, speeds, hover heights,
//! timing and command noise (the paper's "different demonstrator").
//! [`Demonstrator::NonExpert`] picks one behaviour from the seed: random arm
//! motions, lifting and dropping the orange block, placing it at a wrong
//! spot on the table, or stacking in the wrong order (pink onto orange).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::math::{column, cross, norm, scale, sub};
use crate::stack::{BLOCK_HALF, Block, MAX_JOINT_SPEED, StackEnv};

/// Who is demonstrating.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Demonstrator {
    /// The training-set expert.
    Primary,
    /// A second expert with other gains, timing and noise (validation set).
    Secondary,
    /// Behaviours other than stacking (CPC diagnostics).
    NonExpert,
}

/// What a non-expert episode does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NonExpertBehaviour {
    /// Moves the hand between random points with random finger commands.
    RandomMotion,
    /// Grasps the orange block, lifts it high and drops it.
    LiftAndDrop,
    /// Places the orange block on the table away from the pink one.
    WrongPlace,
    /// Stacks the pink block onto the orange one.
    WrongOrder,
}

/// Controller gains and timing of one demonstrator.
#[derive(Debug, Clone, Copy)]
struct Style {
    /// Position gain (1/s).
    kp: f64,
    /// Orientation gain (1/s).
    kr: f64,
    /// Cap on the grip site's speed (m/s).
    vmax: f64,
    /// Cap on the hand's angular speed (rad/s).
    wmax: f64,
    /// Height above the block to approach from (m).
    hover: f64,
    /// Height the block is carried at (m, block centre above the table).
    carry_height: f64,
    /// Control steps the fingers close before lifting.
    close_steps: u32,
    /// Control steps the fingers open before retreating.
    open_steps: u32,
    /// Standard deviation of Gaussian noise added to every command.
    noise: f64,
    /// Damping of the least-squares solve.
    damping: f64,
}

const PRIMARY: Style = Style {
    kp: 5.0,
    kr: 4.0,
    vmax: 0.35,
    wmax: 1.5,
    hover: 0.10,
    carry_height: 0.14,
    close_steps: 8,
    open_steps: 6,
    noise: 0.0,
    damping: 0.05,
};

const SECONDARY: Style = Style {
    kp: 3.5,
    kr: 3.0,
    vmax: 0.25,
    wmax: 1.0,
    hover: 0.13,
    carry_height: 0.17,
    close_steps: 12,
    open_steps: 10,
    noise: 0.04,
    damping: 0.08,
};

/// Where the picked block goes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Place {
    /// On top of a block.
    OnBlock(Block),
    /// On the table at (x, y).
    Table([f64; 2]),
    /// Let go at this height above the pick point.
    Drop(f64),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Approach,
    Descend,
    Grasp,
    Lift,
    Carry,
    Lower,
    Release,
    Retreat,
    Wander,
}

/// A scripted demonstrator producing 9-D joint-velocity commands.
pub struct ScriptedExpert {
    kind: Demonstrator,
    style: Style,
    behaviour: Option<NonExpertBehaviour>,
    rng: ChaCha8Rng,
    noise: Normal<f64>,
    pick: Block,
    place: Place,
    phase: Phase,
    phase_steps: u32,
    total_steps: u32,
    /// Yaw of the hand chosen at grasp time.
    grasp_yaw: f64,
    /// Hold point of the current phase (set on entry).
    anchor: [f64; 3],
    /// Random-motion target and finger command.
    wander_target: [f64; 3],
    wander_fingers: f64,
    jacp: Vec<f64>,
    jacr: Vec<f64>,
}

/// The hand frame the controller steers towards: z down, x at `yaw`.
fn target_frame(yaw: f64) -> [[f64; 3]; 3] {
    let (s, c) = yaw.sin_cos();
    [[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]
}

/// Yaw of a block's x axis.
fn block_yaw(quat: [f64; 4]) -> f64 {
    let m = crate::math::quat_to_mat(quat);
    m[3].atan2(m[0])
}

/// Wraps to [-pi/4, pi/4): the cube's symmetry.
fn wrap_quarter(a: f64) -> f64 {
    let q = std::f64::consts::FRAC_PI_2;
    a - q * (a / q).round()
}

/// Rotation error (axis times sine of the angle, roughly) from the current
/// frame `m` (row major world-from-hand) to the target axes.
fn rotation_error(m: &[f64; 9], target: &[[f64; 3]; 3]) -> [f64; 3] {
    let mut e = [0.0; 3];
    for (j, t) in target.iter().enumerate() {
        let c = cross(column(m, j), *t);
        e = crate::math::add(e, c);
    }
    scale(e, 0.5)
}

fn clamp_norm(v: [f64; 3], max: f64) -> [f64; 3] {
    let n = norm(v);
    if n > max { scale(v, max / n) } else { v }
}

/// Solves `(A) x = b` for a 6x6 symmetric positive definite `A` (Cholesky).
// Index loops read like the textbook algorithm.
#[allow(clippy::needless_range_loop)]
fn solve_spd6(a: &mut [[f64; 6]; 6], b: &mut [f64; 6]) {
    for j in 0..6 {
        let mut d = a[j][j];
        for k in 0..j {
            d -= a[j][k] * a[j][k];
        }
        let d = d.max(1e-12).sqrt();
        a[j][j] = d;
        for i in (j + 1)..6 {
            let mut s = a[i][j];
            for k in 0..j {
                s -= a[i][k] * a[j][k];
            }
            a[i][j] = s / d;
        }
    }
    for i in 0..6 {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i][k] * b[k];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..6).rev() {
        let mut s = b[i];
        for k in (i + 1)..6 {
            s -= a[k][i] * b[k];
        }
        b[i] = s / a[i][i];
    }
}

/// Arm joint speeds (rad/s) realising `twist` = [v; w] at the grip site by
/// damped least squares. `jacp`/`jacr` are scratch of length `3 * nv`.
pub fn arm_joint_speeds(
    env: &StackEnv,
    twist: [f64; 6],
    damping: f64,
    jacp: &mut [f64],
    jacr: &mut [f64],
) -> [f64; 6] {
    let data = env.data();
    let nv = data.model().nv();
    data.jac_site(env.grip_site(), jacp, jacr);
    let dofs = env.actuated_dof_adr();
    // J: 6 x 6 over the arm's dofs.
    let mut j = [[0.0; 6]; 6];
    for r in 0..3 {
        for (c, &d) in dofs.iter().take(6).enumerate() {
            j[r][c] = jacp[r * nv + d];
            j[r + 3][c] = jacr[r * nv + d];
        }
    }
    let mut a = [[0.0; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            a[r][c] = (0..6).map(|k| j[r][k] * j[c][k]).sum::<f64>();
        }
        a[r][r] += damping * damping;
    }
    let mut y = twist;
    solve_spd6(&mut a, &mut y);
    let mut qd = [0.0; 6];
    for (c, q) in qd.iter_mut().enumerate() {
        *q = (0..6).map(|r| j[r][c] * y[r]).sum::<f64>();
    }
    qd
}

/// Moves the arm kinematically (no dynamics) so that the grip site reaches
/// `target` with the hand pointing down at `yaw`; returns the final position
/// error. For building hand-placed test states and start poses.
pub fn place_hand(env: &mut StackEnv, target: [f64; 3], yaw: f64, iterations: usize) -> f64 {
    let nv = env.data().model().nv();
    let mut jacp = vec![0.0; 3 * nv];
    let mut jacr = vec![0.0; 3 * nv];
    let frame = target_frame(yaw);
    env.forward();
    for _ in 0..iterations {
        let p = env.grip_pos();
        let m = env.data().site_mat(env.grip_site());
        let e = sub(target, p);
        let r = rotation_error(&m, &frame);
        let qd = arm_joint_speeds(
            env,
            [e[0], e[1], e[2], r[0], r[1], r[2]],
            0.02,
            &mut jacp,
            &mut jacr,
        );
        let mut q = env.arm_qpos();
        for i in 0..6 {
            q[i] += 0.5 * qd[i];
        }
        env.set_arm_qpos(&q);
        env.forward();
    }
    norm(sub(target, env.grip_pos()))
}

impl ScriptedExpert {
    /// A demonstrator for one episode; `seed` drives its noise and, for the
    /// non-expert, its behaviour.
    pub fn new(kind: Demonstrator, seed: u64) -> ScriptedExpert {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e4be_7000_0000);
        let (style, behaviour) = match kind {
            Demonstrator::Primary => (PRIMARY, None),
            Demonstrator::Secondary => {
                let mut s = SECONDARY;
                s.hover += rng.random_range(-0.02..0.02);
                s.carry_height += rng.random_range(-0.02..0.02);
                s.close_steps += rng.random_range(0..4);
                (s, None)
            }
            Demonstrator::NonExpert => {
                let b = match seed % 4 {
                    0 => NonExpertBehaviour::RandomMotion,
                    1 => NonExpertBehaviour::LiftAndDrop,
                    2 => NonExpertBehaviour::WrongPlace,
                    _ => NonExpertBehaviour::WrongOrder,
                };
                let mut s = PRIMARY;
                s.noise = 0.03;
                (s, Some(b))
            }
        };
        let noise = Normal::new(0.0, style.noise.max(1e-12)).expect("finite std");
        let (pick, place, phase) = match behaviour {
            None => (Block::Orange, Place::OnBlock(Block::Pink), Phase::Approach),
            Some(NonExpertBehaviour::RandomMotion) => {
                (Block::Orange, Place::Drop(0.0), Phase::Wander)
            }
            Some(NonExpertBehaviour::LiftAndDrop) => (
                Block::Orange,
                Place::Drop(rng.random_range(0.12..0.22)),
                Phase::Approach,
            ),
            Some(NonExpertBehaviour::WrongPlace) => (
                Block::Orange,
                Place::Table([rng.random_range(0.3..0.5), rng.random_range(-0.2..0.2)]),
                Phase::Approach,
            ),
            Some(NonExpertBehaviour::WrongOrder) => {
                (Block::Pink, Place::OnBlock(Block::Orange), Phase::Approach)
            }
        };
        ScriptedExpert {
            kind,
            style,
            behaviour,
            rng,
            noise,
            pick,
            place,
            phase,
            phase_steps: 0,
            total_steps: 0,
            grasp_yaw: 0.0,
            anchor: [0.0; 3],
            wander_target: [0.4, 0.0, 0.2],
            wander_fingers: -1.0,
            jacp: Vec::new(),
            jacr: Vec::new(),
        }
    }

    /// Which demonstrator this is.
    pub fn kind(&self) -> Demonstrator {
        self.kind
    }

    /// The non-expert behaviour, if any.
    pub fn behaviour(&self) -> Option<NonExpertBehaviour> {
        self.behaviour
    }

    fn enter(&mut self, phase: Phase, anchor: [f64; 3]) {
        tracing::trace!(?phase, step = self.total_steps, "expert phase");
        self.phase = phase;
        self.phase_steps = 0;
        self.anchor = anchor;
    }

    /// The hand yaw nearest to `current` that puts the fingers across the
    /// faces of a block with yaw `block`.
    fn grasp_yaw_for(block: f64, current: f64) -> f64 {
        current + wrap_quarter(block - current)
    }

    /// The next command for the current state of `env`.
    pub fn act(&mut self, env: &StackEnv) -> [f32; 9] {
        let nv = env.data().model().nv();
        if self.jacp.len() != 3 * nv {
            self.jacp = vec![0.0; 3 * nv];
            self.jacr = vec![0.0; 3 * nv];
        }
        if self.total_steps == 0
            && let Place::Table(xy) = self.place
        {
            // Keep the "wrong place" away from the pink block.
            let pink = env.block_pose(Block::Pink).pos;
            if ((xy[0] - pink[0]).powi(2) + (xy[1] - pink[1]).powi(2)).sqrt() < 0.1 {
                let y = if pink[1] > 0.0 {
                    pink[1] - 0.15
                } else {
                    pink[1] + 0.15
                };
                self.place = Place::Table([xy[0], y]);
            }
        }
        let s = self.style;
        let grip = env.grip_pos();
        let hand = env.data().site_mat(env.grip_site());
        let hand_yaw = hand[3].atan2(hand[0]);
        let picked = env.block_pose(self.pick);
        let other = match self.pick {
            Block::Orange => Block::Pink,
            Block::Pink => Block::Orange,
        };
        let picked_yaw = block_yaw(picked.quat);
        let offset = sub(grip, picked.pos);
        let held = env.hand_touches(self.pick) && picked.pos[2] > BLOCK_HALF + 0.01;
        self.phase_steps += 1;
        self.total_steps += 1;

        let pos_err = |t: [f64; 3]| norm(sub(t, grip));
        let mut fingers = -1.0;
        let mut yaw = Self::grasp_yaw_for(picked_yaw, hand_yaw);
        let target: [f64; 3];
        match self.phase {
            Phase::Approach => {
                target = [picked.pos[0], picked.pos[1], picked.pos[2] + s.hover];
                let rot = norm(rotation_error(&hand, &target_frame(yaw)));
                if (pos_err(target) < 0.015 && rot < 0.06) || self.phase_steps > 120 {
                    self.enter(Phase::Descend, target);
                }
            }
            Phase::Descend => {
                target = [picked.pos[0], picked.pos[1], picked.pos[2]];
                if pos_err(target) < 0.008 || self.phase_steps > 60 {
                    self.grasp_yaw = yaw;
                    self.enter(Phase::Grasp, target);
                }
            }
            Phase::Grasp => {
                target = self.anchor;
                yaw = self.grasp_yaw;
                fingers = 1.0;
                if self.phase_steps >= s.close_steps {
                    let lift = [grip[0], grip[1], s.carry_height + offset[2].max(0.0) + 0.02];
                    self.enter(Phase::Lift, lift);
                }
            }
            Phase::Lift => {
                target = self.anchor;
                yaw = self.grasp_yaw;
                fingers = 1.0;
                if !held && self.phase_steps > 10 {
                    self.enter(Phase::Approach, grip);
                } else if pos_err(target) < 0.03 || self.phase_steps > 60 {
                    match self.place {
                        Place::Drop(_) => self.enter(Phase::Release, grip),
                        _ => self.enter(Phase::Carry, grip),
                    }
                }
            }
            Phase::Carry | Phase::Lower => {
                let (dest, dest_yaw) = match self.place {
                    Place::OnBlock(b) => {
                        let p = env.block_pose(b);
                        (
                            [p.pos[0], p.pos[1], p.pos[2] + 2.0 * BLOCK_HALF],
                            block_yaw(p.quat),
                        )
                    }
                    Place::Table(xy) => ([xy[0], xy[1], BLOCK_HALF], picked_yaw),
                    Place::Drop(_) => (picked.pos, picked_yaw),
                };
                fingers = 1.0;
                yaw = hand_yaw + wrap_quarter(dest_yaw - picked_yaw);
                let lead = [offset[0], offset[1], offset[2]];
                if self.phase == Phase::Carry {
                    target = crate::math::add(
                        [dest[0], dest[1], s.carry_height.max(dest[2] + 0.06)],
                        lead,
                    );
                    let xy = ((target[0] - grip[0]).powi(2) + (target[1] - grip[1]).powi(2)).sqrt();
                    if !held {
                        self.enter(Phase::Approach, grip);
                    } else if (xy < 0.008 && pos_err(target) < 0.02) || self.phase_steps > 120 {
                        self.enter(Phase::Lower, grip);
                    }
                } else {
                    target = crate::math::add([dest[0], dest[1], dest[2] + 0.006], lead);
                    let dz = picked.pos[2] - dest[2];
                    let xy = ((target[0] - grip[0]).powi(2) + (target[1] - grip[1]).powi(2)).sqrt();
                    if !held && dz > 0.02 {
                        self.enter(Phase::Approach, grip);
                    } else if (dz < 0.009 && xy < 0.006) || self.phase_steps > 60 {
                        self.enter(Phase::Release, grip);
                    }
                }
            }
            Phase::Release => {
                // Rise 2 cm while opening: pads dragging down on one face
                // would tip the block (and the pink one under it) over.
                target = crate::math::add(self.anchor, [0.0, 0.0, 0.02]);
                yaw = hand_yaw;
                fingers = -1.0;
                if self.phase_steps >= s.open_steps {
                    let away = [grip[0], grip[1], grip[2] + 0.18];
                    self.enter(Phase::Retreat, away);
                }
            }
            Phase::Retreat => {
                target = self.anchor;
                yaw = hand_yaw;
                fingers = -1.0;
                if matches!(self.place, Place::Drop(_)) && self.phase_steps > 20 {
                    self.enter(Phase::Wander, grip);
                }
            }
            Phase::Wander => {
                if self.phase_steps == 1
                    || self.phase_steps > 30
                    || pos_err(self.wander_target) < 0.02
                {
                    self.phase_steps = 1;
                    self.wander_target = [
                        self.rng.random_range(0.25..0.6),
                        self.rng.random_range(-0.3..0.3),
                        self.rng.random_range(0.05..0.35),
                    ];
                    self.wander_fingers = self.rng.random_range(-1.0..1.0);
                }
                target = self.wander_target;
                yaw = hand_yaw + 0.3 * self.rng.random_range(-1.0..1.0);
                fingers = self.wander_fingers;
            }
        }
        let _ = other;

        let vmax = match self.phase {
            Phase::Descend | Phase::Lower => 0.4 * s.vmax,
            _ => s.vmax,
        };
        let v = clamp_norm(scale(sub(target, grip), s.kp), vmax);
        let w = clamp_norm(
            scale(rotation_error(&hand, &target_frame(yaw)), s.kr),
            s.wmax,
        );
        let qd = arm_joint_speeds(
            env,
            [v[0], v[1], v[2], w[0], w[1], w[2]],
            s.damping,
            &mut self.jacp,
            &mut self.jacr,
        );
        let mut cmd = [0.0f64; 9];
        for i in 0..6 {
            cmd[i] = qd[i] / MAX_JOINT_SPEED[i];
        }
        let peak = cmd.iter().take(6).fold(0.0f64, |a, c| a.max(c.abs()));
        if peak > 1.0 {
            for c in cmd.iter_mut().take(6) {
                *c /= peak;
            }
        }
        for c in cmd.iter_mut().skip(6) {
            *c = fingers;
        }

        let mut out = [0.0f32; 9];
        for (o, c) in out.iter_mut().zip(cmd) {
            let n = if s.noise > 0.0 {
                self.noise.sample(&mut self.rng)
            } else {
                0.0
            };
            *o = (c + n).clamp(-1.0, 1.0) as f32;
        }
        out
    }

    /// Name of the current phase of the script (for logs).
    pub fn phase_name(&self) -> &'static str {
        match self.phase {
            Phase::Approach => "approach",
            Phase::Descend => "descend",
            Phase::Grasp => "grasp",
            Phase::Lift => "lift",
            Phase::Carry => "carry",
            Phase::Lower => "lower",
            Phase::Release => "release",
            Phase::Retreat => "retreat",
            Phase::Wander => "wander",
        }
    }

    /// Whether the script has reached its final phase.
    pub fn finished(&self) -> bool {
        self.phase == Phase::Retreat && !matches!(self.place, Place::Drop(_))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_a_known_system() {
        let mut a = [[0.0; 6]; 6];
        for (i, row) in a.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = if i == j {
                    4.0
                } else {
                    1.0 / (1.0 + (i + j) as f64)
                };
            }
        }
        let x = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let mut b = [0.0; 6];
        for i in 0..6 {
            b[i] = (0..6).map(|k| a[i][k] * x[k]).sum();
        }
        let mut a2 = a;
        solve_spd6(&mut a2, &mut b);
        for i in 0..6 {
            assert!((b[i] - x[i]).abs() < 1e-10, "{b:?}");
        }
    }

    #[test]
    fn wrap_quarter_uses_cube_symmetry() {
        assert!((wrap_quarter(std::f64::consts::FRAC_PI_2 + 0.1) - 0.1).abs() < 1e-12);
        assert!((wrap_quarter(-0.3) + 0.3).abs() < 1e-12);
    }
}
