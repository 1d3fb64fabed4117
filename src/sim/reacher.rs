//! Reacher on rapier2d: a two-link arm seen from above, two hinge torques, the task of gymnasium's Reacher-v5.

use super::{Action, ActionSpace, Color, Env, Scene, Shape, Transition, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

/// Length of the upper link, root to elbow, in metres (reacher.xml: `link0` fromto 0 → 0.1).
const UPPER_LENGTH: f32 = 0.1;
/// Elbow to fingertip, in metres (reacher.xml: `fingertip` body at pos 0.11 on `body1`).
const LOWER_LENGTH: f32 = 0.11;
/// Length of the lower link's capsule, in metres (reacher.xml: `link1` fromto 0 → 0.1).
const LOWER_CAPSULE_LENGTH: f32 = 0.1;
/// Radius of both capsule links and of the fingertip sphere, in metres (reacher.xml: size .01).
const LINK_RADIUS: f32 = 0.01;
/// MuJoCo's default geom density, kg/m³ (reacher.xml uses `inertiafromgeom`).
const DENSITY: f32 = 1000.0;
/// Reflected rotor inertia of each hinge, kg·m² (reacher.xml: default `joint armature="1"`).
/// It dwarfs the links' own inertia (~4e-4 kg·m²), so the joints move nearly decoupled.
const ARMATURE: f32 = 1.0;
/// Viscous damping of each hinge, N·m·s/rad (reacher.xml: default `joint damping="1"`).
const DAMPING: f32 = 1.0;
/// Torque per unit of action, N·m (reacher.xml: `motor gear="200.0"`).
const GEAR: f32 = 200.0;
/// Range of the elbow hinge, rad (reacher.xml: `joint1 range="-3.0 3.0"`); the shoulder is free.
const ELBOW_LIMIT: f32 = 3.0;
/// MuJoCo timestep, s (reacher.xml: `option timestep="0.01"`).
const PHYSICS_DT: f32 = 0.01;
/// Physics steps per action (reacher_v5.py: `frame_skip=2`), so one step is 0.02 s.
const FRAME_SKIP: usize = 2;
/// Time limit (gymnasium registration: `max_episode_steps=50`).
const MAX_EPISODE_STEPS: usize = 50;
/// Half-width of the uniform noise on the starting joint angles, rad (reacher_v5.py `reset_model`).
const INIT_QPOS_NOISE: f32 = 0.1;
/// Half-width of the uniform noise on the starting joint velocities, rad/s (reacher_v5.py).
const INIT_QVEL_NOISE: f32 = 0.005;
/// Targets are drawn uniformly in the disc of this radius by rejection, m (reacher_v5.py).
const TARGET_RADIUS: f32 = 0.2;
/// Weight of the distance term (reacher_v5.py: `reward_dist_weight=1`).
const REWARD_DIST_WEIGHT: f32 = 1.0;
/// Weight of the control term (reacher_v5.py constructor: `reward_control_weight=1`; an
/// older docstring says 0.1, the code's default is 1).
const REWARD_CONTROL_WEIGHT: f32 = 1.0;
/// Half-side of the arena square as drawn, m. reacher.xml's walls stand at ±.3 and touch
/// nothing; drawn just outside the 0.21 m reach instead, the arm fills more of the frame.
const ARENA_HALF: f32 = 0.24;
/// Earlier fingertip positions kept for the trail, one per step.
const TRAIL_LEN: usize = 4;

/// gymnasium's Reacher-v5: a planar two-link arm simulated as a rapier multibody with
/// MuJoCo's armature and damping on its two hinges, driven by equal and opposite torques.
pub struct Reacher {
    world: PhysicsWorld,
    upper: RigidBodyHandle,
    lower: RigidBodyHandle,
    joint: MultibodyJointHandle,
    target: [f32; 2],
    /// Fingertip positions of the last [`TRAIL_LEN`] steps, newest first.
    trail: [[f32; 2]; TRAIL_LEN],
}

impl Default for Reacher {
    fn default() -> Self {
        Reacher::new()
    }
}

/// Mass, centre of mass along the link and rotational inertia about that centre of a
/// capsule of `length` between its end-cap centres lying on the x axis from the origin,
/// as MuJoCo's `inertiafromgeom` gives it (the caps counted as one sphere split in two).
fn capsule_mass(length: f32) -> (f32, f32, f32) {
    use std::f32::consts::PI;
    let r = LINK_RADIUS;
    let cylinder = DENSITY * PI * r * r * length;
    let sphere = DENSITY * 4.0 / 3.0 * PI * r * r * r;
    let inertia = cylinder * (length * length / 12.0 + r * r / 4.0)
        + sphere * (0.4 * r * r + length * length / 4.0);
    (cylinder + sphere, length / 2.0, inertia)
}

/// The mass properties of the upper link and of the lower link with its fingertip sphere,
/// in each link's frame (origin at its hinge).
fn link_mass_properties() -> (MassProperties, MassProperties) {
    let (m_upper, c_upper, i_upper) = capsule_mass(UPPER_LENGTH);
    let upper = MassProperties::new(Vector::new(c_upper, 0.0), m_upper, i_upper);
    let (m_capsule, c_capsule, i_capsule) = capsule_mass(LOWER_CAPSULE_LENGTH);
    let m_tip = DENSITY * 4.0 / 3.0 * std::f32::consts::PI * LINK_RADIUS.powi(3);
    let i_tip = 0.4 * m_tip * LINK_RADIUS * LINK_RADIUS;
    let mass = m_capsule + m_tip;
    let com = (m_capsule * c_capsule + m_tip * LOWER_LENGTH) / mass;
    // Parallel-axis theorem about the combined centre.
    let inertia = i_capsule
        + m_capsule * (c_capsule - com).powi(2)
        + i_tip
        + m_tip * (LOWER_LENGTH - com).powi(2);
    let lower = MassProperties::new(Vector::new(com, 0.0), mass, inertia);
    (upper, lower)
}

/// Fingertip position for joint angles `q` (shoulder, elbow), in metres.
fn fingertip(q: [f32; 2]) -> [f32; 2] {
    let elbow = [UPPER_LENGTH * q[0].cos(), UPPER_LENGTH * q[0].sin()];
    let a = q[0] + q[1];
    [
        elbow[0] + LOWER_LENGTH * a.cos(),
        elbow[1] + LOWER_LENGTH * a.sin(),
    ]
}

impl Reacher {
    pub fn new() -> Reacher {
        let mut reacher = Reacher::build();
        reacher.set_state([0.0; 2], [0.0; 2]);
        reacher.target = [0.1, -0.1];
        reacher
    }

    fn build() -> Reacher {
        let mut world = PhysicsWorld::new();
        // Top-down: MuJoCo's gravity points along −z, across the hinge axes, and does no work.
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = PHYSICS_DT;
        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        let (upper_mass, lower_mass) = link_mass_properties();
        // No colliders: reacher.xml sets `contype="0"`, the arm touches nothing.
        let upper = world
            .bodies
            .insert(RigidBodyBuilder::dynamic().additional_mass_properties(upper_mass));
        let lower = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(UPPER_LENGTH, 0.0))
                .additional_mass_properties(lower_mass),
        );
        let joint = world
            .multibody_joints
            .insert(ground, upper, RevoluteJointBuilder::new(), true)
            .expect("the root-shoulder joint forms a tree");
        let elbow = RevoluteJointBuilder::new()
            .local_anchor1(Vector::new(UPPER_LENGTH, 0.0))
            .limits([-ELBOW_LIMIT, ELBOW_LIMIT]);
        world
            .multibody_joints
            .insert(upper, lower, elbow, true)
            .expect("the shoulder-elbow joint forms a tree");
        if let Some((multibody, _)) = world.multibody_joints.get_mut(joint) {
            multibody.damping_mut().fill(DAMPING);
            multibody.armature_mut().fill(ARMATURE);
        }
        Reacher {
            world,
            upper,
            lower,
            joint,
            target: [0.0; 2],
            trail: [[UPPER_LENGTH + LOWER_LENGTH, 0.0]; TRAIL_LEN],
        }
    }

    /// Dof indices of the shoulder and elbow in the multibody and their current angles.
    fn dofs(&self) -> Option<([usize; 2], [f32; 2])> {
        let joints = &self.world.multibody_joints;
        let upper = joints.rigid_body_link(self.upper)?;
        let lower = joints.rigid_body_link(self.lower)?;
        let (multibody, _) = joints.get(self.joint)?;
        let angle = |id: usize| -> Option<(usize, f32)> {
            let link = multibody.link(id)?;
            // A revolute joint's one free coordinate is the angular one, after x and y.
            Some((link.assembly_id(), link.joint.coords()[2]))
        };
        let (shoulder, q1) = angle(upper.id)?;
        let (elbow, q2) = angle(lower.id)?;
        Some(([shoulder, elbow], [q1, q2]))
    }

    /// Sets joint angles `q` (shoulder, elbow; counter-clockwise, rad) and velocities `qdot`.
    pub fn set_state(&mut self, q: [f32; 2], qdot: [f32; 2]) {
        let Some((dofs, now)) = self.dofs() else {
            return;
        };
        let Some((multibody, _)) = self.world.multibody_joints.get_mut(self.joint) else {
            return;
        };
        let mut displacement = vec![0.0; multibody.ndofs()];
        let mut velocity = multibody.generalized_velocity_mut();
        velocity.fill(0.0);
        for i in 0..2 {
            displacement[dofs[i]] = q[i] - now[i];
            velocity[dofs[i]] = qdot[i];
        }
        multibody.apply_displacements(&displacement);
        multibody.forward_kinematics(&self.world.bodies, false);
        multibody.update_rigid_bodies(&mut self.world.bodies, false);
        self.trail = [fingertip(q); TRAIL_LEN];
    }

    /// Joint angles (shoulder, elbow) and their velocities, read from the multibody.
    pub fn joint_state(&self) -> ([f32; 2], [f32; 2]) {
        let Some((dofs, q)) = self.dofs() else {
            return ([0.0; 2], [0.0; 2]);
        };
        let Some((multibody, _)) = self.world.multibody_joints.get(self.joint) else {
            return ([0.0; 2], [0.0; 2]);
        };
        let v = multibody.generalized_velocity();
        (q, [v[dofs[0]], v[dofs[1]]])
    }

    /// The target's position, in metres.
    pub fn target(&self) -> [f32; 2] {
        self.target
    }

    /// The fingertip's position, in metres.
    pub fn fingertip(&self) -> [f32; 2] {
        fingertip(self.joint_state().0)
    }

    /// Reacher-v5's observation: cos q, sin q, target, q̇, fingertip − target.
    fn observation(&self) -> Vec<f32> {
        let (q, qdot) = self.joint_state();
        let tip = fingertip(q);
        vec![
            q[0].cos(),
            q[1].cos(),
            q[0].sin(),
            q[1].sin(),
            self.target[0],
            self.target[1],
            qdot[0],
            qdot[1],
            tip[0] - self.target[0],
            tip[1] - self.target[1],
        ]
    }
}

impl Env for Reacher {
    fn id(&self) -> &'static str {
        "reacher"
    }

    fn observation_dim(&self) -> usize {
        10
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-1.0; 2],
            high: vec![1.0; 2],
        }
    }

    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }

    fn fps(&self) -> f32 {
        1.0 / (PHYSICS_DT * FRAME_SKIP as f32)
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Rebuilding keeps episodes independent of the solver's caches.
        *self = Reacher::build();
        let q: [f32; 2] = std::array::from_fn(|_| rng.gen_range(-INIT_QPOS_NOISE..INIT_QPOS_NOISE));
        let target = loop {
            let t: [f32; 2] = std::array::from_fn(|_| rng.gen_range(-TARGET_RADIUS..TARGET_RADIUS));
            if t[0].hypot(t[1]) < TARGET_RADIUS {
                break t;
            }
        };
        let qdot: [f32; 2] =
            std::array::from_fn(|_| rng.gen_range(-INIT_QVEL_NOISE..INIT_QVEL_NOISE));
        self.set_state(q, qdot);
        self.target = target;
        self.observation()
    }

    fn step(&mut self, action: &Action) -> Transition {
        let a: [f32; 2] = match action {
            Action::Continuous(v) => {
                std::array::from_fn(|i| super::clip_action(v.get(i).copied().unwrap_or(0.0), 1.0))
            }
            // Not part of Reacher's space; read as the sign of a torque on the shoulder.
            Action::Discrete(i) => [if *i == 0 { -1.0 } else { 1.0 }, 0.0],
        };
        let tau = [GEAR * a[0], GEAR * a[1]];
        // Hinge torques as equal and opposite body torques: the shoulder's acts between the
        // ground and the upper link, the elbow's between the upper and the lower link.
        let upper = &mut self.world.bodies[self.upper];
        upper.reset_torques(true);
        upper.add_torque(tau[0] - tau[1], true);
        let lower = &mut self.world.bodies[self.lower];
        lower.reset_torques(true);
        lower.add_torque(tau[1], true);
        let tip_before = self.fingertip();
        for _ in 0..FRAME_SKIP {
            self.world.step();
        }
        self.trail.rotate_right(1);
        self.trail[0] = tip_before;
        let obs = self.observation();
        let distance = obs[8].hypot(obs[9]);
        let control = a[0] * a[0] + a[1] * a[1];
        let reward = -REWARD_DIST_WEIGHT * distance - REWARD_CONTROL_WEIGHT * control;
        Transition {
            obs,
            reward,
            episode_reward: reward,
            terminated: false,
        }
    }

    /// `[q1, q2, target x, target y, trail x, y × TRAIL_LEN]`.
    fn render_state(&self) -> Vec<f32> {
        let (q, _) = self.joint_state();
        let mut state = vec![q[0], q[1], self.target[0], self.target[1]];
        state.extend(self.trail.iter().flatten());
        state
    }

    fn scene(&self, render_state: &[f32]) -> Scene {
        const OUTSIDE: Color = [52, 58, 72];
        const FLOOR: Color = [236, 238, 242];
        const WALL: Color = [214, 96, 140];
        const REACH: Color = [222, 226, 234];
        const LINK: Color = [24, 98, 158];
        const JOINT: Color = [28, 32, 44];
        const TIP: Color = [0, 178, 130];
        const TRAIL: Color = [150, 214, 196];
        const TARGET: Color = [222, 40, 40];
        let at = |i: usize| render_state.get(i).copied().unwrap_or(0.0);
        let q = [at(0), at(1)];
        let target = [at(2), at(3)];
        let elbow = [UPPER_LENGTH * q[0].cos(), UPPER_LENGTH * q[0].sin()];
        let tip = fingertip(q);
        let wall = 0.02;
        let mut shapes = vec![
            Shape::Rect {
                center: [0.0, 0.0],
                half_extents: [ARENA_HALF + wall / 2.0; 2],
                angle: 0.0,
                color: WALL,
            },
            Shape::Rect {
                center: [0.0, 0.0],
                half_extents: [ARENA_HALF - wall / 2.0; 2],
                angle: 0.0,
                color: FLOOR,
            },
            // The disc the fingertip can reach.
            Shape::Circle {
                center: [0.0, 0.0],
                radius: UPPER_LENGTH + LOWER_LENGTH,
                color: REACH,
            },
        ];
        let mut previous = tip;
        for k in 0..TRAIL_LEN {
            let point = [at(4 + 2 * k), at(5 + 2 * k)];
            shapes.push(Shape::Line {
                from: previous,
                to: point,
                width: 0.012,
                color: TRAIL,
            });
            previous = point;
        }
        shapes.extend([
            Shape::Circle {
                center: target,
                radius: 0.018,
                color: TARGET,
            },
            Shape::Line {
                from: [0.0, 0.0],
                to: elbow,
                width: 2.0 * LINK_RADIUS,
                color: LINK,
            },
            Shape::Line {
                from: elbow,
                to: tip,
                width: 2.0 * LINK_RADIUS,
                color: LINK,
            },
            Shape::Circle {
                center: [0.0, 0.0],
                radius: 0.016,
                color: JOINT,
            },
            Shape::Circle {
                center: elbow,
                radius: 0.012,
                color: JOINT,
            },
            Shape::Circle {
                center: tip,
                radius: 0.014,
                color: TIP,
            },
        ]);
        // 4:3 around the arena.
        let half_y = ARENA_HALF + 0.015;
        let half_x = half_y * 4.0 / 3.0;
        Scene {
            view: View {
                x_min: -half_x,
                x_max: half_x,
                y_min: -half_y,
                y_max: half_y,
            },
            background: OUTSIDE,
            shapes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{frame_size, rasterize};

    fn wrap(angle: f32) -> f32 {
        use std::f32::consts::PI;
        (angle + PI).rem_euclid(2.0 * PI) - PI
    }

    /// Joint angles putting the fingertip on `target` (elbow bent like `elbow_sign`),
    /// the shoulder taken nearest `q1_now`; the elbow kept inside its range.
    fn inverse_kinematics(target: [f32; 2], elbow_sign: f32, q1_now: f32) -> [f32; 2] {
        let r2 = target[0] * target[0] + target[1] * target[1];
        let (l1, l2) = (UPPER_LENGTH, LOWER_LENGTH);
        let cos_q2 = ((r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
        let q2 = (elbow_sign * cos_q2.acos()).clamp(-ELBOW_LIMIT, ELBOW_LIMIT);
        let q1 = target[1].atan2(target[0]) - (l2 * q2.sin()).atan2(l1 + l2 * q2.cos());
        [q1_now + wrap(q1 - q1_now), q2]
    }

    /// Runs a PD controller on the joints towards the IK solution for the env's target for
    /// 50 steps; returns the final fingertip-target distance and the first step within 1 cm.
    fn pd_reach(env: &mut Reacher) -> (f32, usize) {
        let (q, _) = env.joint_state();
        let sign = if q[1] >= 0.0 { 1.0 } else { -1.0 };
        let goal = inverse_kinematics(env.target(), sign, q[0]);
        // Critically damped about ω = 20 rad/s on the unit armature: kp = ω², kd = 2ω − damping.
        let (kp, kd) = (400.0 / GEAR, 39.0 / GEAR);
        let mut distance = f32::INFINITY;
        let mut arrival = MAX_EPISODE_STEPS;
        for step in 0..MAX_EPISODE_STEPS {
            let (q, qdot) = env.joint_state();
            let a: Vec<f32> = (0..2)
                .map(|i| kp * (goal[i] - q[i]) - kd * qdot[i])
                .collect();
            let t = env.step(&Action::Continuous(a));
            distance = t.obs[8].hypot(t.obs[9]);
            if distance < 0.01 {
                arrival = arrival.min(step + 1);
            }
        }
        (distance, arrival)
    }

    #[test]
    fn same_seed_same_trajectory() {
        let run = |seed| {
            let mut env = Reacher::new();
            let mut obs = vec![env.reset(seed)];
            for t in 0..50 {
                let a = vec![(t as f32 * 0.3).sin(), (t as f32 * 0.7).cos()];
                obs.push(env.step(&Action::Continuous(a)).obs);
            }
            obs
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn reset_follows_reacher_v5() {
        for seed in 0..200 {
            let mut env = Reacher::new();
            let obs = env.reset(seed);
            assert_eq!(obs.len(), env.observation_dim());
            let (q, qdot) = env.joint_state();
            for i in 0..2 {
                assert!(q[i].abs() <= INIT_QPOS_NOISE + 1e-6, "{q:?}");
                assert!(qdot[i].abs() <= INIT_QVEL_NOISE + 1e-6, "{qdot:?}");
            }
            let t = env.target();
            assert!(t[0].hypot(t[1]) < TARGET_RADIUS);
            assert!((obs[0] - q[0].cos()).abs() < 1e-6 && (obs[3] - q[1].sin()).abs() < 1e-6);
        }
    }

    /// With armature 1 and damping 1 dominating the links' ~1e-3 kg·m², MuJoCo's joints obey
    /// J·q̈ = 200·a − d·q̇ each, which its RK4 integrator follows closely: rapier's multibody
    /// must agree with the exact solution of that equation to 2 % (the links' coupling and
    /// rapier's implicit damping).
    #[test]
    fn joints_follow_armature_and_damping() {
        let start = [0.0f32, 0.5];
        let mut env = Reacher::new();
        env.set_state(start, [0.0, 0.0]);
        let a = [0.3f32, -0.2];
        let steps = 10;
        for _ in 0..steps {
            env.step(&Action::Continuous(a.to_vec()));
        }
        let t = steps as f32 * PHYSICS_DT * FRAME_SKIP as f32;
        let (q, qdot) = env.joint_state();
        for i in 0..2 {
            let terminal = GEAR * a[i] / DAMPING;
            let tc = ARMATURE / DAMPING;
            let decay = 1.0 - (-t / tc).exp();
            let v = terminal * decay;
            let x = start[i] + terminal * (t - tc * decay);
            assert!(
                (q[i] - x).abs() < 0.02 * (x - start[i]).abs(),
                "angle {i}: {q:?}, exact {x}"
            );
            assert!(
                (qdot[i] - v).abs() < 0.02 * v.abs(),
                "velocity {i}: {qdot:?}, exact {v}"
            );
        }
    }

    #[test]
    fn elbow_stays_within_its_limit() {
        let mut env = Reacher::new();
        env.reset(1);
        for _ in 0..50 {
            env.step(&Action::Continuous(vec![0.0, 1.0]));
        }
        let (q, _) = env.joint_state();
        assert!(q[1] <= ELBOW_LIMIT + 0.05 && q[1] > 2.5, "{q:?}");
    }

    #[test]
    fn reward_is_negative_distance_and_control() {
        let mut env = Reacher::new();
        env.reset(4);
        let t = env.step(&Action::Continuous(vec![0.5, -3.0]));
        let distance = t.obs[8].hypot(t.obs[9]);
        // The second torque is clipped to −1.
        let expected = -distance - (0.25 + 1.0);
        assert!(
            (t.reward - expected).abs() < 1e-6,
            "{} vs {expected}",
            t.reward
        );
        assert_eq!(t.reward, t.episode_reward);
        assert!(!t.terminated);
        let tip = env.fingertip();
        assert!((t.obs[8] - (tip[0] - env.target()[0])).abs() < 1e-6);
    }

    /// Every target in the disc lies within the arm's reach (MuJoCo's geometry leaves a hole
    /// of radius 1.8 cm about the root, where the elbow limit keeps the tip that far from a
    /// target at the centre), and a PD controller on the IK solution gets there in 50 steps.
    #[test]
    fn targets_are_reachable_within_an_episode() {
        let inner = {
            let (l1, l2) = (UPPER_LENGTH, LOWER_LENGTH);
            (l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * ELBOW_LIMIT.cos()).sqrt()
        };
        assert!(inner < 0.018 && UPPER_LENGTH + LOWER_LENGTH > TARGET_RADIUS);
        let mut env = Reacher::new();
        let mut worst: f32 = 0.0;
        let mut arrivals = Vec::new();
        for seed in 0..40 {
            env.reset(seed);
            let t = env.target();
            let allowed = 0.01f32.max(inner - t[0].hypot(t[1]) + 0.002);
            let (d, arrival) = pd_reach(&mut env);
            assert!(
                d < allowed,
                "seed {seed}: target {t:?}, tip ends {d} m away"
            );
            worst = worst.max(d);
            arrivals.push(arrival);
        }
        // As quick as gymnasium's arm: a good policy is there within 30 steps, not at once
        // (this controller takes 8-19).
        arrivals.sort_unstable();
        assert!(
            arrivals[0] >= 5 && arrivals[arrivals.len() - 1] <= 30,
            "{arrivals:?}"
        );
        // Targets on the rim and near the root, reached from the straight arm.
        for (r, angle) in [(0.199, 2.5), (0.199, -1.0), (0.03, 0.4), (0.1, 3.1)] {
            env.reset(0);
            env.target = [r * f32::cos(angle), r * f32::sin(angle)];
            let (d, _) = pd_reach(&mut env);
            assert!(
                d < 0.01,
                "target at r={r}, angle {angle}: tip ends {d} m away"
            );
        }
        assert!(worst < 0.01);
    }

    fn pixel_of(view: &View, width: u32, height: u32, p: [f32; 2]) -> (u32, u32) {
        let scale = (width as f32 / (view.x_max - view.x_min))
            .min(height as f32 / (view.y_max - view.y_min));
        let cx = (view.x_min + view.x_max) / 2.0;
        let cy = (view.y_min + view.y_max) / 2.0;
        let x = width as f32 / 2.0 + (p[0] - cx) * scale;
        let y = height as f32 / 2.0 - (p[1] - cy) * scale;
        (x as u32, y as u32)
    }

    #[test]
    fn target_and_fingertip_are_drawn_where_the_state_says() {
        const TIP: Color = [0, 178, 130];
        const TARGET: Color = [222, 40, 40];
        let mut env = Reacher::new();
        env.reset(0);
        env.target = [-0.12, 0.1];
        env.set_state([0.3, 0.8], [0.0, 0.0]);
        let state = env.render_state();
        let scene = env.scene(&state);
        let (w, h) = frame_size(&scene.view, 320);
        assert_eq!((w, h), (320, 240));
        let frame = rasterize(&scene, w, h, None);
        let tip = env.fingertip();
        let (x, y) = pixel_of(&scene.view, w, h, tip);
        assert_eq!(frame.pixel(x, y), Some(TIP));
        let (x, y) = pixel_of(&scene.view, w, h, env.target());
        assert_eq!(frame.pixel(x, y), Some(TARGET));
        // Moving the arm moves the fingertip's pixel.
        env.set_state([-1.5, 0.2], [0.0, 0.0]);
        let moved = rasterize(&env.scene(&env.render_state()), w, h, None);
        let (x, y) = pixel_of(&scene.view, w, h, tip);
        assert_ne!(moved.pixel(x, y), Some(TIP));
        let (x, y) = pixel_of(&scene.view, w, h, env.fingertip());
        assert_eq!(moved.pixel(x, y), Some(TIP));
    }
}
