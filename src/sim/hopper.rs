//! Hopper on rapier2d: gymnasium's Hopper-v5 one-legged hopper as a free-rooted multibody, and a backflip task on the same body.

// Conventions: gymnasium's (MuJoCo's) generalised coordinates are `qpos = [x, z, rooty,
// thigh, leg, foot]`. The xml's `rooty` hinge turns about +y, which points into the screen
// when x is right and z is up, so a positive torso angle leans the hopper forward
// (clockwise on screen); rapier's angles are counter-clockwise, so `rooty = −angle`. The
// three leg hinges turn about −y (out of the screen): their angles are rapier's
// counter-clockwise relative angles, child against parent, unchanged.

use super::{Action, ActionSpace, Color, Env, Scene, Shape, Transition, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;
use std::f32::consts::{PI, TAU};

/// m/s², MuJoCo's default `<option gravity="0 0 -9.81">`.
const GRAVITY: f32 = 9.81;
/// s, hopper.xml `<option timestep="0.002">`: one rapier step.
const TIMESTEP: f32 = 0.002;
/// Rapier steps per env step, Hopper-v5's `frame_skip=4`.
const FRAME_SKIP: usize = 4;
/// s per env step (0.008), gymnasium's `dt = timestep · frame_skip`.
const DT: f32 = TIMESTEP * FRAME_SKIP as f32;
/// Env steps per second, `1 / DT`, written out because `1.0 / 0.008f32` is not exactly 125.
const FPS: f32 = 125.0;
/// N·m per unit action, hopper.xml `<motor gear="200">` on each of the three hinges.
const GEAR: f32 = 200.0;
/// N·m·s/rad on each leg hinge, hopper.xml `<default><joint damping="1">`.
const JOINT_DAMPING: f32 = 1.0;
/// kg·m² of reflected rotor inertia on each leg hinge, hopper.xml `<joint armature="1">`.
/// It dominates the links' own inertia (0.07-0.1 kg·m² about their centres), so leaving it out would make the legs
/// swing several times faster than gymnasium's.
const JOINT_ARMATURE: f32 = 1.0;

// Geometry, hopper.xml (`coordinate="global"`, metres): capsules `fromto` along z, then x for the foot.
/// Top of the torso capsule.
const TORSO_TOP_Z: f32 = 1.45;
/// Hip: bottom of the torso, top of the thigh, the thigh hinge.
const HIP_Z: f32 = 1.05;
/// Knee: bottom of the thigh, top of the leg, the leg hinge.
const KNEE_Z: f32 = 0.6;
/// Ankle: bottom of the leg, the foot hinge and the foot capsule's axis.
const ANKLE_Z: f32 = 0.1;
/// Heel end of the foot capsule, x.
const HEEL_X: f32 = -0.13;
/// Toe end of the foot capsule, x.
const TOE_X: f32 = 0.26;
const TORSO_RADIUS: f32 = 0.05;
const THIGH_RADIUS: f32 = 0.05;
const LEG_RADIUS: f32 = 0.04;
const FOOT_RADIUS: f32 = 0.06;
/// Height of the torso's centre (its body frame, the root joints) when standing,
/// hopper.xml `<body name="torso" pos="0 0 1.25">`.
const TORSO_Z: f32 = 0.5 * (TORSO_TOP_Z + HIP_Z);

// Masses in kg: gymnasium's `model.body_mass` for Hopper-v5 (MuJoCo's inertia-from-geom at the
// default density 1000 kg/m³). A solid capsule of these sizes would weigh 3.67, 4.06, 2.78 and
// 5.32 kg; MuJoCo's figures are used so the dynamics match the namesake.
const TORSO_MASS: f32 = 3.534_291_7;
const THIGH_MASS: f32 = 3.926_990_8;
const LEG_MASS: f32 = 2.714_336;
const FOOT_MASS: f32 = 5.089_38;

/// hopper.xml geom friction of the torso, thigh and leg.
const BODY_FRICTION: f32 = 0.9;
/// hopper.xml `foot_geom friction="2.0"`.
const FOOT_FRICTION: f32 = 2.0;
/// The floor's MuJoCo default friction (1); MuJoCo takes the larger of two geoms' frictions,
/// hence `CoefficientCombineRule::Max` below.
const GROUND_FRICTION: f32 = 1.0;
/// Half-width of the ground box, m: far more than 1000 steps of hopping can cover.
const GROUND_HALF_WIDTH: f32 = 10_000.0;

/// Hinge ranges, rad: hopper.xml `range="-150 0"` (thigh, leg) and `range="-45 45"` (foot).
const THIGH_RANGE: [f32; 2] = [-150.0 * PI / 180.0, 0.0];
const LEG_RANGE: [f32; 2] = [-150.0 * PI / 180.0, 0.0];
const FOOT_RANGE: [f32; 2] = [-45.0 * PI / 180.0, 45.0 * PI / 180.0];

// Hopper-v5's defaults (gymnasium/envs/mujoco/hopper_v5.py).
const FORWARD_REWARD_WEIGHT: f32 = 1.0;
const HEALTHY_REWARD: f32 = 1.0;
const CTRL_COST_WEIGHT: f32 = 1e-3;
/// `healthy_z_range = (0.7, inf)`, m.
const HEALTHY_Z_MIN: f32 = 0.7;
/// `healthy_angle_range = (-0.2, 0.2)`, rad.
const HEALTHY_ANGLE: f32 = 0.2;
/// `healthy_state_range = (-100, 100)` for every qpos (but x, z) and qvel component.
const HEALTHY_STATE: f32 = 100.0;
/// `reset_noise_scale = 5e-3`: qpos and qvel start at standing plus U(−scale, scale).
const RESET_NOISE: f32 = 5e-3;
/// Observed velocities are clipped to ±10, Hopper-v5's `np.clip(qvel, -10, 10)`.
const OBS_VELOCITY_CLIP: f32 = 10.0;
/// Hopper-v5's `max_episode_steps=1000`.
const MAX_EPISODE_STEPS: usize = 1000;
/// Feedback rollouts run 4 s. A random policy falls within ~0.3 s and a fallen hopper earns
/// only its small control cost, so at 1000 steps nearly every early segment ties at ~0;
/// 500 steps keep the start (and the fall) in a fifth of the segments while leaving room
/// for many hops, so lunging and falling scores below hopping on. The backflip shares it:
/// 4 s hold two or three flips, and a crashed hopper lies still for the rest.
const FEEDBACK_HORIZON: usize = 500;

// hopper-backflip: the true reward of the Christiano et al. (2017) "novel behaviour".
/// Reward per rad/s of backward (counter-clockwise) torso rotation: one full turn summed over
/// its steps pays `0.25 · 2π / DT ≈ 196`, like Hopper's forward reward for 1.6 m.
const BACKFLIP_ROTATION_WEIGHT: f32 = 0.25;
/// Paid once per full backward turn when the hopper lands it upright on its foot. Five
/// times the turn's rotation reward, so one landed flip (~1200) beats tumbling through
/// several turns and crashing, and a 50-step segment with a landing beats any without.
const LANDING_BONUS: f32 = 1000.0;
/// A landing is within this much of a whole number of backward turns, rad (~29°).
const LANDING_ANGLE: f32 = 0.5;
/// A part touches the ground when its surface is within this of it, m (rapier lets contacts
/// sink a little).
const TOUCH_GAP: f32 = 0.02;
/// Backward rotation a turn must have made in flight (no part touching the ground), rad, to
/// earn the landing bonus: three quarters of it, a backflip, not a jump onto the back and a
/// roll over (an open-loop search found one with ~π in flight).
const FLIGHT_ROTATION: f32 = 1.5 * PI;
/// Rotation only pays while the torso is off the ground, m: rolling over on the ground is not
/// a backflip. An inverted torso mid-flip stays above ~0.3 m.
const AIRBORNE_TORSO_Z: f32 = 0.25;
/// An evaluation episode of the backflip ends once the torso has lain on the ground
/// (below `AIRBORNE_TORSO_Z`) for 1 s: a fallen hopper does not get up again.
const LYING_STEPS: usize = 125;

/// Which true reward the hopper body is trained for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Task {
    /// gymnasium Hopper-v5: hop forward without falling.
    Hop,
    /// Backward somersaults, landed on the foot.
    Backflip,
}

/// gymnasium's Hopper-v5 body (torso, thigh, leg, foot) on rapier's reduced-coordinate
/// multibody solver, with the Hopper-v5 task or the backflip task.
pub struct Hopper {
    task: Task,
    world: PhysicsWorld,
    torso: RigidBodyHandle,
    thigh: RigidBodyHandle,
    leg: RigidBodyHandle,
    foot: RigidBodyHandle,
    /// Any joint of the multibody, to reach it.
    hip: MultibodyJointHandle,
    /// Backward turns already paid the landing bonus.
    turns_landed: i32,
    /// Backward rotation made in flight since the last landing bonus, rad.
    flight_rotation: f32,
    /// Consecutive steps the torso has spent on the ground (backflip termination).
    steps_lying: usize,
}

/// Moment of inertia about the hinge axis through the centre of a solid capsule (cylinder
/// of `length`, hemispherical caps of `radius`), scaled to `mass`. MuJoCo's inertia from geoms.
fn capsule_inertia(mass: f32, length: f32, radius: f32) -> f32 {
    let cylinder = PI * radius * radius * length;
    let cap = 2.0 / 3.0 * PI * radius.powi(3);
    let cylinder_inertia = cylinder * (length * length / 12.0 + radius * radius / 4.0);
    // Each cap about the capsule's centre: its own 83/320·m·r² plus the shift of its centre
    // of mass (L/2 + 3r/8) squared.
    let caps_inertia =
        2.0 * cap * (0.4 * radius * radius + length * length / 4.0 + 3.0 * length * radius / 8.0);
    mass * (cylinder_inertia + caps_inertia) / (cylinder + 2.0 * cap)
}

/// Gymnasium's state: `[x, z, rooty, thigh, leg, foot]` and their velocities, plus the
/// torso's cumulative counter-clockwise angle (whole turns kept) for the backflip.
#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    qpos: [f32; 6],
    qvel: [f32; 6],
    backward_angle: f32,
}

impl Default for Hopper {
    fn default() -> Self {
        Hopper::new()
    }
}

impl Hopper {
    /// The Hopper-v5 task, standing still (call [`Env::reset`] for a noisy start).
    pub fn new() -> Hopper {
        Hopper::build(Task::Hop)
    }

    /// The backflip task on the same body.
    pub fn backflip() -> Hopper {
        Hopper::build(Task::Backflip)
    }

    fn build(task: Task) -> Hopper {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -GRAVITY);
        world.integration_parameters.dt = TIMESTEP;
        // The parts collide with the ground and with each other, but for the hinged pairs
        // (`contacts_enabled(false)` below), as MuJoCo skips parent-child contacts: a tight
        // tuck presses the leg against the torso.
        let body_groups = InteractionGroups::new(
            Group::GROUP_1,
            Group::GROUP_1 | Group::GROUP_2,
            Default::default(),
        );
        let ground_groups =
            InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, Default::default());
        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(GROUND_HALF_WIDTH, 1.0)
                .translation(Vector::new(0.0, -1.0))
                .friction(GROUND_FRICTION)
                .friction_combine_rule(CoefficientCombineRule::Max)
                .collision_groups(ground_groups),
            ground,
            &mut world.bodies,
        );
        // Each body's frame sits at its capsule's centre, which is its centre of mass; the
        // colliders carry no density, the masses are MuJoCo's.
        let mut segment = |centre: [f32; 2],
                           mass: f32,
                           length: f32,
                           radius: f32,
                           friction: f32,
                           along_x: bool| {
            let body = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .translation(Vector::new(centre[0], centre[1]))
                    .can_sleep(false)
                    .additional_mass_properties(MassProperties::new(
                        Vector::ZERO,
                        mass,
                        capsule_inertia(mass, length, radius),
                    )),
            );
            let shape = if along_x {
                ColliderBuilder::capsule_x(0.5 * length, radius)
            } else {
                ColliderBuilder::capsule_y(0.5 * length, radius)
            };
            world.colliders.insert_with_parent(
                shape
                    .density(0.0)
                    .friction(friction)
                    .friction_combine_rule(CoefficientCombineRule::Max)
                    .collision_groups(body_groups),
                body,
                &mut world.bodies,
            );
            body
        };
        let thigh_z = 0.5 * (HIP_Z + KNEE_Z);
        let leg_z = 0.5 * (KNEE_Z + ANKLE_Z);
        let foot_x = 0.5 * (HEEL_X + TOE_X);
        let torso = segment(
            [0.0, TORSO_Z],
            TORSO_MASS,
            TORSO_TOP_Z - HIP_Z,
            TORSO_RADIUS,
            BODY_FRICTION,
            false,
        );
        let thigh = segment(
            [0.0, thigh_z],
            THIGH_MASS,
            HIP_Z - KNEE_Z,
            THIGH_RADIUS,
            BODY_FRICTION,
            false,
        );
        let leg = segment(
            [0.0, leg_z],
            LEG_MASS,
            KNEE_Z - ANKLE_Z,
            LEG_RADIUS,
            BODY_FRICTION,
            false,
        );
        let foot = segment(
            [foot_x, ANKLE_Z],
            FOOT_MASS,
            TOE_X - HEEL_X,
            FOOT_RADIUS,
            FOOT_FRICTION,
            true,
        );
        let hinge = |parent: [f32; 2], child: [f32; 2], range: [f32; 2]| {
            RevoluteJointBuilder::new()
                .local_anchor1(Vector::new(parent[0], parent[1]))
                .local_anchor2(Vector::new(child[0], child[1]))
                .limits(range)
                .contacts_enabled(false)
        };
        // The torso has no joint to the world: it becomes the multibody's free root.
        let joints = &mut world.multibody_joints;
        let hip = joints
            .insert(
                torso,
                thigh,
                hinge([0.0, HIP_Z - TORSO_Z], [0.0, HIP_Z - thigh_z], THIGH_RANGE),
                true,
            )
            .expect("the torso-thigh joint forms a tree");
        joints
            .insert(
                thigh,
                leg,
                hinge([0.0, KNEE_Z - thigh_z], [0.0, KNEE_Z - leg_z], LEG_RANGE),
                true,
            )
            .expect("the thigh-leg joint forms a tree");
        joints
            .insert(
                leg,
                foot,
                hinge([0.0, ANKLE_Z - leg_z], [-foot_x, 0.0], FOOT_RANGE),
                true,
            )
            .expect("the leg-foot joint forms a tree");
        let mut hopper = Hopper {
            task,
            world,
            torso,
            thigh,
            leg,
            foot,
            hip,
            turns_landed: 0,
            flight_rotation: 0.0,
            steps_lying: 0,
        };
        let hinge_dofs = hopper.hinge_dofs();
        if let Some((multibody, _)) = hopper.world.multibody_joints.get_mut(hip) {
            // The root's three free dofs have neither (hopper.xml `rootx/rootz/rooty`
            // damping="0" armature="0"); rapier's default hinge damping is replaced.
            multibody.damping_mut().fill(0.0);
            multibody.armature_mut().fill(0.0);
            for dof in hinge_dofs.into_iter().flatten() {
                multibody.damping_mut()[dof] = JOINT_DAMPING;
                multibody.armature_mut()[dof] = JOINT_ARMATURE;
            }
        }
        hopper
    }

    /// The multibody's dof index of the thigh, leg and foot hinges.
    fn hinge_dofs(&self) -> [Option<usize>; 3] {
        let joints = &self.world.multibody_joints;
        let multibody = joints.get(self.hip).map(|(multibody, _)| multibody);
        [self.thigh, self.leg, self.foot].map(|body| {
            let link = joints.rigid_body_link(body)?;
            Some(multibody?.link(link.id)?.assembly_id())
        })
    }

    /// Reads gymnasium's generalised coordinates and velocities off the multibody.
    fn state(&self) -> State {
        let joints = &self.world.multibody_joints;
        let Some((multibody, _)) = joints.get(self.hip) else {
            return State {
                qpos: [0.0; 6],
                qvel: [0.0; 6],
                backward_angle: 0.0,
            };
        };
        let root = multibody.root();
        let coords = root.joint().coords();
        let velocity = multibody.generalized_velocity();
        // The root is a free joint: x, y and the accumulated angle; its velocity dofs are
        // the torso's world-frame linear velocity at its centre and its angular velocity.
        let root_dof = root.assembly_id();
        let mut qpos = [coords[0], coords[1], -coords[2], 0.0, 0.0, 0.0];
        let mut qvel = [
            velocity[root_dof],
            velocity[root_dof + 1],
            -velocity[root_dof + 2],
            0.0,
            0.0,
            0.0,
        ];
        for (i, body) in [self.thigh, self.leg, self.foot].into_iter().enumerate() {
            let Some(link) = joints
                .rigid_body_link(body)
                .and_then(|link| multibody.link(link.id))
            else {
                continue;
            };
            // A revolute joint's one coordinate is its angle, after the two locked slides.
            qpos[3 + i] = link.joint().coords()[2];
            qvel[3 + i] = velocity[link.assembly_id()];
        }
        State {
            qpos,
            qvel,
            backward_angle: coords[2],
        }
    }

    /// Moves the standing hopper by `dqpos` and sets its velocities to `qvel` (gymnasium's
    /// coordinates). Only valid on a freshly built hopper, whose root is at its build pose.
    fn perturb(&mut self, dqpos: [f32; 6], qvel: [f32; 6]) {
        let hinge_dofs = self.hinge_dofs();
        let Some((multibody, _)) = self.world.multibody_joints.get(self.hip) else {
            return;
        };
        let root_dof = multibody.root().assembly_id();
        let ndofs = multibody.ndofs();
        let mut displacement = vec![0.0; ndofs];
        let mut velocity = vec![0.0; ndofs];
        let signs = [1.0, 1.0, -1.0];
        for k in 0..3 {
            displacement[root_dof + k] = signs[k] * dqpos[k];
            velocity[root_dof + k] = signs[k] * qvel[k];
        }
        for (k, dof) in hinge_dofs.into_iter().enumerate() {
            if let Some(dof) = dof {
                displacement[dof] = dqpos[3 + k];
                velocity[dof] = qvel[3 + k];
            }
        }
        let Some((multibody, _)) = self.world.multibody_joints.get_mut(self.hip) else {
            return;
        };
        // The free root's coordinates start at zero until it reads its body's build pose.
        multibody.forward_kinematics(&self.world.bodies, true);
        multibody.apply_displacements(&displacement);
        multibody
            .generalized_velocity_mut()
            .copy_from_slice(&velocity);
        multibody.forward_kinematics(&self.world.bodies, false);
        multibody.update_rigid_bodies(&mut self.world.bodies, false);
    }

    /// Hopper-v5's `is_healthy`: height, torso angle and every state component but x and z.
    fn is_healthy(state: &State) -> bool {
        let z = state.qpos[1];
        let angle = state.qpos[2];
        let in_range = state.qpos[2..]
            .iter()
            .chain(&state.qvel)
            .all(|v| v.abs() < HEALTHY_STATE);
        in_range && z > HEALTHY_Z_MIN && angle.abs() < HEALTHY_ANGLE
    }

    /// Applies `torques` (N·m) to the three hinges as equal and opposite torques on the two
    /// bodies of each; rapier maps them onto the hinge's generalised force exactly.
    fn apply_torques(&mut self, torques: [f32; 3]) {
        let bodies = &mut self.world.bodies;
        for handle in [self.torso, self.thigh, self.leg, self.foot] {
            // Torques persist across steps in rapier; each step sets them afresh.
            bodies[handle].reset_torques(true);
        }
        let pairs = [
            (self.torso, self.thigh),
            (self.thigh, self.leg),
            (self.leg, self.foot),
        ];
        for ((parent, child), torque) in pairs.into_iter().zip(torques) {
            bodies[child].add_torque(torque, true);
            bodies[parent].add_torque(-torque, true);
        }
    }

    fn observe(&self, state: &State) -> Vec<f32> {
        let velocities = state
            .qvel
            .iter()
            .map(|v| v.clamp(-OBS_VELOCITY_CLIP, OBS_VELOCITY_CLIP));
        match self.task {
            Task::Hop => state.qpos[1..].iter().copied().chain(velocities).collect(),
            Task::Backflip => {
                let (sin, cos) = state.qpos[2].sin_cos();
                [state.qpos[1], sin, cos]
                    .into_iter()
                    .chain(state.qpos[3..].iter().copied())
                    .chain(velocities)
                    .collect()
            }
        }
    }

    /// The backflip's reward for a step from `before` to `after`, paying landings once.
    fn backflip_reward(&mut self, before: &State, after: &State) -> f32 {
        let torso_z = after.qpos[1];
        let turned = after.backward_angle - before.backward_angle;
        let rotation = if torso_z >= AIRBORNE_TORSO_Z {
            BACKFLIP_ROTATION_WEIGHT * turned / DT
        } else {
            0.0
        };
        let skeleton = Skeleton::of(&render_state_of(after));
        if skeleton.lowest_surface() > TOUCH_GAP {
            self.flight_rotation += turned;
        }
        let turns = (after.backward_angle / TAU).round();
        let upright = (after.backward_angle - turns * TAU).abs() < LANDING_ANGLE;
        let on_foot =
            skeleton.foot.iter().map(|p| p[1]).fold(f32::MAX, f32::min) - FOOT_RADIUS < TOUCH_GAP;
        let landed = upright && on_foot && torso_z > HEALTHY_Z_MIN;
        let turns = turns as i32;
        let mut bonus = 0.0;
        if landed && turns > self.turns_landed {
            if self.flight_rotation >= FLIGHT_ROTATION {
                bonus = LANDING_BONUS * (turns - self.turns_landed) as f32;
            }
            // A turn rolled over the ground is spent either way.
            self.turns_landed = turns;
            self.flight_rotation = 0.0;
        }
        rotation + bonus
    }
}

/// The render state of `state`: `[x, z, angle, thigh, leg, foot]`.
fn render_state_of(state: &State) -> [f32; 6] {
    [
        state.qpos[0],
        state.qpos[1],
        state.backward_angle,
        state.qpos[3],
        state.qpos[4],
        state.qpos[5],
    ]
}

/// The hopper's joints in the world, by forward kinematics from a render state.
struct Skeleton {
    torso_top: [f32; 2],
    hip: [f32; 2],
    knee: [f32; 2],
    ankle: [f32; 2],
    /// Heel and toe.
    foot: [[f32; 2]; 2],
}

impl Skeleton {
    fn of(render_state: &[f32]) -> Skeleton {
        let get = |i: usize| render_state.get(i).copied().unwrap_or(0.0);
        let z = if render_state.len() > 1 {
            get(1)
        } else {
            TORSO_Z
        };
        let (centre, angle) = ([get(0), z], get(2));
        let thigh_angle = angle + get(3);
        let leg_angle = thigh_angle + get(4);
        let foot_angle = leg_angle + get(5);
        let hip = offset(centre, angle, [0.0, HIP_Z - TORSO_Z]);
        let knee = offset(hip, thigh_angle, [0.0, KNEE_Z - HIP_Z]);
        let ankle = offset(knee, leg_angle, [0.0, ANKLE_Z - KNEE_Z]);
        Skeleton {
            torso_top: offset(centre, angle, [0.0, TORSO_TOP_Z - TORSO_Z]),
            hip,
            knee,
            ankle,
            foot: [
                offset(ankle, foot_angle, [HEEL_X, 0.0]),
                offset(ankle, foot_angle, [TOE_X, 0.0]),
            ],
        }
    }

    /// Height of the body's lowest surface above the ground, m.
    fn lowest_surface(&self) -> f32 {
        let capsule_ends = [
            (self.torso_top, TORSO_RADIUS),
            (self.hip, TORSO_RADIUS.min(THIGH_RADIUS)),
            (self.knee, LEG_RADIUS.min(THIGH_RADIUS)),
            (self.ankle, LEG_RADIUS),
            (self.foot[0], FOOT_RADIUS),
            (self.foot[1], FOOT_RADIUS),
        ];
        capsule_ends
            .iter()
            .map(|(p, radius)| p[1] - radius)
            .fold(f32::MAX, f32::min)
    }
}

/// Env steps per clip frame.
const CLIP_STRIDE: usize = 4;

impl Env for Hopper {
    fn id(&self) -> &'static str {
        match self.task {
            Task::Hop => "hopper",
            Task::Backflip => "hopper-backflip",
        }
    }

    /// Hopper: z, torso angle, 3 hinge angles, 6 velocities. Backflip: the torso angle as
    /// its sine and cosine instead (12), so orientation reads the same after whole turns.
    fn observation_dim(&self) -> usize {
        match self.task {
            Task::Hop => 11,
            Task::Backflip => 12,
        }
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-1.0; 3],
            high: vec![1.0; 3],
        }
    }

    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }

    fn feedback_horizon(&self) -> usize {
        FEEDBACK_HORIZON
    }

    fn fps(&self) -> f32 {
        FPS
    }

    /// Clips show every 4th step: 31.25 frames/s in real time, as smooth as a person
    /// follows and a quarter of the frames to encode and send.
    fn clip_stride(&self) -> usize {
        CLIP_STRIDE
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Rebuilding keeps episodes independent of the solver's warm-start caches.
        *self = Hopper::build(self.task);
        let mut noise = || rng.gen_range(-RESET_NOISE..RESET_NOISE);
        let dqpos: [f32; 6] = std::array::from_fn(|_| noise());
        let qvel: [f32; 6] = std::array::from_fn(|_| noise());
        self.perturb(dqpos, qvel);
        let state = self.state();
        self.observe(&state)
    }

    fn step(&mut self, action: &Action) -> Transition {
        let mut a = [0.0f32; 3];
        if let Action::Continuous(v) = action {
            for (slot, value) in a.iter_mut().zip(v) {
                *slot = super::clip_action(*value, 1.0);
            }
        }
        let before = self.state();
        self.apply_torques(a.map(|u| GEAR * u));
        for _ in 0..FRAME_SKIP {
            self.world.step();
        }
        let after = self.state();
        let ctrl_cost = CTRL_COST_WEIGHT * a.iter().map(|u| u * u).sum::<f32>();
        let healthy = Hopper::is_healthy(&after);
        match self.task {
            Task::Hop => {
                let forward = FORWARD_REWARD_WEIGHT * (after.qpos[0] - before.qpos[0]) / DT;
                // v5 pays the alive bonus only while healthy (and then ends the episode).
                let alive = if healthy { HEALTHY_REWARD } else { 0.0 };
                let episode_reward = forward + alive - ctrl_cost;
                // Feedback rollouts do not end at a fall, so the hidden reward pays nothing
                // but the control cost until the hopper is healthy again: paying progress
                // made on the ground taught PPO (1M steps) to lunge, fall and crawl
                // (evaluation return 4.5).
                let reward = if healthy { episode_reward } else { -ctrl_cost };
                Transition {
                    obs: self.observe(&after),
                    reward,
                    episode_reward,
                    terminated: !healthy,
                }
            }
            Task::Backflip => {
                let reward = self.backflip_reward(&before, &after) - ctrl_cost;
                if after.qpos[1] < AIRBORNE_TORSO_Z {
                    self.steps_lying += 1;
                } else {
                    self.steps_lying = 0;
                }
                Transition {
                    obs: self.observe(&after),
                    reward,
                    episode_reward: reward,
                    terminated: self.steps_lying >= LYING_STEPS,
                }
            }
        }
    }

    /// `[x, z, angle, thigh, leg, foot]`: the torso centre, its counter-clockwise angle
    /// (rapier's, = −rooty) and the three hinge angles.
    fn render_state(&self) -> Vec<f32> {
        render_state_of(&self.state()).to_vec()
    }

    fn scene(&self, render_state: &[f32]) -> Scene {
        let x = render_state.first().copied().unwrap_or(0.0);
        Scene {
            view: view_at(x - 0.5 * VIEW_WIDTH),
            background: SKY,
            shapes: hopper_shapes(render_state),
        }
    }

    /// Anchored where the clip starts: the hopper a quarter in from the left with room to
    /// hop forward (the backflip: centred, as it may drift either way).
    fn clip_view(&self, render_states: &[Vec<f32>]) -> View {
        let x0 = render_states
            .first()
            .and_then(|s| s.first())
            .copied()
            .unwrap_or(0.0);
        match self.task {
            Task::Hop => view_at(x0 - CLIP_LEAD),
            Task::Backflip => view_at(x0 - 0.5 * VIEW_WIDTH),
        }
    }
}

const SKY: Color = [238, 243, 250];
const GROUND: Color = [58, 64, 78];
const TICK_LIGHT: Color = [226, 208, 150];
const TICK_DARK: Color = [120, 128, 146];
const TORSO: Color = [40, 84, 170];
const THIGH: Color = [232, 140, 40];
const LEG: Color = [206, 70, 70];
const FOOT: Color = [40, 40, 48];
const JOINT: Color = [250, 250, 250];
/// Width of the camera's view, m; 3 m tall for 4:3.
const VIEW_WIDTH: f32 = 4.0;
const VIEW_HEIGHT: f32 = 3.0;
/// Lowest point shown, m: the ground band lies between it and the ground.
const VIEW_BOTTOM: f32 = -0.25;
/// How far behind the first frame's torso a hopper clip's camera starts, m.
const CLIP_LEAD: f32 = 1.0;
/// Spacing of the ground's alternating ruler marks, m.
const TICK_SPACING: f32 = 0.5;
/// Ruler marks are drawn this far either side of the torso, m: beyond any clip's travel
/// within its fixed camera.
const TICK_REACH: f32 = 12.0;

fn view_at(x_min: f32) -> View {
    View {
        x_min,
        x_max: x_min + VIEW_WIDTH,
        y_min: VIEW_BOTTOM,
        y_max: VIEW_BOTTOM + VIEW_HEIGHT,
    }
}

/// Rotates the body-frame offset `v` by `angle` (counter-clockwise) and adds it to `p`.
fn offset(p: [f32; 2], angle: f32, v: [f32; 2]) -> [f32; 2] {
    let (sin, cos) = angle.sin_cos();
    [
        p[0] + cos * v[0] - sin * v[1],
        p[1] + sin * v[0] + cos * v[1],
    ]
}

/// The ground with its ruler, then the hopper drawn by forward kinematics from a render state.
fn hopper_shapes(render_state: &[f32]) -> Vec<Shape> {
    let x = render_state.first().copied().unwrap_or(0.0);
    let Skeleton {
        torso_top,
        hip,
        knee,
        ankle,
        foot: [heel, toe],
    } = Skeleton::of(render_state);

    let mut shapes = vec![Shape::Rect {
        center: [x, 0.5 * VIEW_BOTTOM],
        half_extents: [TICK_REACH + 2.0, -0.5 * VIEW_BOTTOM],
        angle: 0.0,
        color: GROUND,
    }];
    // Alternating blocks at fixed world positions: they stay put while the hopper moves.
    let first = ((x - TICK_REACH) / TICK_SPACING).floor() as i64;
    let last = ((x + TICK_REACH) / TICK_SPACING).ceil() as i64;
    for k in first..last {
        let left = k as f32 * TICK_SPACING;
        shapes.push(Shape::Rect {
            center: [left + 0.5 * TICK_SPACING, -0.09],
            half_extents: [0.5 * TICK_SPACING, 0.05],
            angle: 0.0,
            color: if k.rem_euclid(2) == 0 {
                TICK_LIGHT
            } else {
                TICK_DARK
            },
        });
    }
    let line = |from, to, radius: f32, color| Shape::Line {
        from,
        to,
        width: 2.0 * radius,
        color,
    };
    shapes.extend([
        line(heel, toe, FOOT_RADIUS, FOOT),
        line(knee, ankle, LEG_RADIUS, LEG),
        line(hip, knee, THIGH_RADIUS, THIGH),
        line(torso_top, hip, TORSO_RADIUS, TORSO),
    ]);
    for joint in [hip, knee, ankle] {
        shapes.push(Shape::Circle {
            center: joint,
            radius: 0.025,
            color: JOINT,
        });
    }
    shapes
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::rasterize;

    fn run(
        env: &mut Hopper,
        seed: u64,
        steps: usize,
        policy: impl Fn(usize) -> [f32; 3],
    ) -> Vec<Vec<f32>> {
        let mut obs = vec![env.reset(seed)];
        for t in 0..steps {
            obs.push(env.step(&Action::Continuous(policy(t).to_vec())).obs);
        }
        obs
    }

    fn wiggle(t: usize) -> [f32; 3] {
        let t = t as f32 * DT;
        [(5.0 * t).sin(), (7.0 * t).cos(), (3.0 * t).sin()]
    }

    #[test]
    fn same_seed_same_trajectory_other_seed_other() {
        let mut env = Hopper::new();
        let a = run(&mut env, 7, 200, wiggle);
        let b = run(&mut env, 7, 200, wiggle);
        let c = run(&mut env, 8, 200, wiggle);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn reset_is_standing_plus_small_noise() {
        let mut env = Hopper::new();
        let obs = env.reset(3);
        assert_eq!(obs.len(), 11);
        let standing = [TORSO_Z, 0.0, 0.0, 0.0, 0.0];
        for (o, s) in obs[..5].iter().zip(standing) {
            assert!((o - s).abs() <= RESET_NOISE + 1e-6, "{obs:?}");
        }
        for v in &obs[5..] {
            assert!(v.abs() <= RESET_NOISE + 1e-6, "{obs:?}");
        }
    }

    /// Largest distance, m, between where the two bodies of a hinge put its pivot.
    fn joint_gap(env: &Hopper) -> f32 {
        let thigh_z = 0.5 * (HIP_Z + KNEE_Z);
        let leg_z = 0.5 * (KNEE_Z + ANKLE_Z);
        let foot_x = 0.5 * (HEEL_X + TOE_X);
        let pivots = [
            (
                env.torso,
                [0.0, HIP_Z - TORSO_Z],
                env.thigh,
                [0.0, HIP_Z - thigh_z],
            ),
            (
                env.thigh,
                [0.0, KNEE_Z - thigh_z],
                env.leg,
                [0.0, KNEE_Z - leg_z],
            ),
            (env.leg, [0.0, ANKLE_Z - leg_z], env.foot, [-foot_x, 0.0]),
        ];
        let world_point = |body: RigidBodyHandle, p: [f32; 2]| {
            env.world.bodies[body]
                .position()
                .transform_point(Vector::new(p[0], p[1]))
        };
        pivots
            .iter()
            .map(|&(a, pa, b, pb)| (world_point(a, pa) - world_point(b, pb)).length())
            .fold(0.0, f32::max)
    }

    /// Steps until the unpowered hopper terminates, from `seed`.
    fn steps_to_fall(env: &mut Hopper, seed: u64) -> usize {
        env.reset(seed);
        (1..=MAX_EPISODE_STEPS)
            .find(|_| env.step(&Action::Continuous(vec![0.0; 3])).terminated)
            .unwrap_or(MAX_EPISODE_STEPS + 1)
    }

    #[test]
    fn backflip_same_seed_same_trajectory() {
        let mut env = Hopper::backflip();
        let a = run(&mut env, 3, 150, wiggle);
        assert_eq!(a, run(&mut env, 3, 150, wiggle));
        assert_ne!(a, run(&mut env, 4, 150, wiggle));
        assert_eq!(a[0].len(), 12);
    }

    #[test]
    fn full_random_torques_for_1000_steps_neither_explode_nor_tear_joints() {
        for mut env in [Hopper::new(), Hopper::backflip()] {
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            env.reset(5);
            for t in 0..MAX_EPISODE_STEPS {
                let a = (0..3).map(|_| if rng.gen_bool(0.5) { 1.0 } else { -1.0 });
                let tr = env.step(&Action::Continuous(a.collect()));
                assert!(tr.obs.iter().all(|v| v.is_finite()), "t={t}: {:?}", tr.obs);
                assert!(tr.reward.is_finite());
                let gap = joint_gap(&env);
                assert!(gap < 0.01, "t={t}: hinges {gap} m apart");
                let s = env.state();
                let limits = [THIGH_RANGE, LEG_RANGE, FOOT_RANGE];
                for (q, [lo, hi]) in s.qpos[3..].iter().zip(limits) {
                    assert!(*q > lo - 0.1 && *q < hi + 0.1, "t={t}: {:?}", s.qpos);
                }
                assert!(s.qpos[1] > 0.0 && s.qpos[1] < 5.0, "t={t}: {:?}", s.qpos);
                assert!(s.qvel.iter().all(|v| v.abs() < HEALTHY_STATE));
            }
        }
    }

    #[test]
    /// Measured: seeds 0-9 stand for 30-232 steps (0.2-1.9 s), knee buckling from the reset
    /// noise, then topple past |angle| 0.2 and end the episode.
    fn unpowered_hopper_stands_a_while_then_topples() {
        let mut env = Hopper::new();
        for seed in 0..5 {
            let steps = steps_to_fall(&mut env, seed);
            assert!(
                (20..400).contains(&steps),
                "seed {seed}: fell after {steps}"
            );
            assert!(!Hopper::is_healthy(&env.state()));
        }
        env.reset(0);
        for _ in 0..20 {
            let tr = env.step(&Action::Continuous(vec![0.0; 3]));
            assert!(!tr.terminated);
            assert!((tr.reward - HEALTHY_REWARD).abs() < 0.1, "{}", tr.reward);
        }
    }

    #[test]
    fn a_fallen_hopper_earns_no_alive_bonus_in_feedback_rollouts() {
        let mut env = Hopper::new();
        steps_to_fall(&mut env, 0);
        for _ in 0..300 {
            let x = env.state().qpos[0];
            let tr = env.step(&Action::Continuous(vec![0.0; 3]));
            assert!(!Hopper::is_healthy(&env.state()));
            // The feedback reward stops at the fall (no progress made on the ground pays);
            // the namesake's reward keeps only the forward term (falling forward moves on).
            assert_eq!(tr.reward, 0.0);
            let forward = (env.state().qpos[0] - x) / DT;
            assert!(
                (tr.episode_reward - forward).abs() < 1e-3,
                "{} vs {forward}",
                tr.episode_reward
            );
        }
    }

    #[test]
    fn free_fall_accelerates_at_gravity() {
        let mut env = Hopper::new();
        env.perturb([0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0; 6]);
        let steps = 25;
        for _ in 0..steps {
            env.step(&Action::Continuous(vec![0.0; 3]));
        }
        let expected = -GRAVITY * DT * steps as f32;
        let got = env.state().qvel[1];
        assert!(
            (got - expected).abs() < 0.02 * expected.abs(),
            "{got} vs {expected}"
        );
    }

    #[test]
    /// In the air without gravity the foot's hinge responds to its torque through its own
    /// inertia about the ankle (≤ 0.12 kg·m²) plus MuJoCo's armature of 1 kg·m².
    fn the_armature_sets_the_hinge_response_as_in_mujoco() {
        let mut env = Hopper::new();
        env.world.gravity = Vector::ZERO;
        env.perturb([0.0, 2.0, 0.0, 0.0, 0.0, 0.0], [0.0; 6]);
        env.step(&Action::Continuous(vec![0.0, 0.0, 1.0]));
        let speed = env.state().qvel[5];
        let impulse = GEAR * DT;
        let foot_about_ankle = capsule_inertia(FOOT_MASS, TOE_X - HEEL_X, FOOT_RADIUS)
            + FOOT_MASS * (0.5 * (HEEL_X + TOE_X)).powi(2);
        // Damping (1 N·m·s/rad) takes at most a per cent off.
        let slowest = 0.98 * impulse / (JOINT_ARMATURE + foot_about_ankle);
        let fastest = impulse / JOINT_ARMATURE;
        assert!(
            speed > slowest && speed < fastest,
            "{speed} not in {slowest}..{fastest}"
        );
    }

    #[test]
    /// Reachability: 0.32 s of crouching then full extension throws the hopper clear of the
    /// ground (measured: torso up to 1.89 m, foot to 0.72 m), as gymnasium's hopper can hop.
    fn crouching_then_extending_launches_the_hopper() {
        let mut env = Hopper::new();
        env.reset(0);
        let mut highest_foot = 0.0f32;
        for t in 0..150 {
            let a = if t < 40 {
                [-0.3, -1.0, 0.5]
            } else {
                [1.0, 1.0, -1.0]
            };
            env.step(&Action::Continuous(a.to_vec()));
            highest_foot = highest_foot.max(env.world.bodies[env.foot].translation().y);
        }
        assert!(highest_foot > 0.3, "the foot rose to {highest_foot} m only");
    }

    #[test]
    fn moving_forward_earns_forward_reward_and_backward_loses() {
        for (push, sign) in [(1.0, 1.0), (-1.0, -1.0)] {
            let mut env = Hopper::new();
            env.perturb(
                [0.0, 0.5, 0.0, 0.0, 0.0, 0.0],
                [push, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
            let tr = env.step(&Action::Continuous(vec![0.0; 3]));
            assert!(!tr.terminated);
            let forward = tr.episode_reward - HEALTHY_REWARD;
            assert!(
                (forward - sign).abs() < 0.05,
                "push {push}: forward reward {forward}"
            );
        }
        let mut env = Hopper::new();
        let tr = env.step(&Action::Continuous(vec![1.0, -1.0, 1.0]));
        let cost = 3.0 * CTRL_COST_WEIGHT;
        assert!(tr.reward < HEALTHY_REWARD - cost + 0.5, "{}", tr.reward);
    }

    #[test]
    fn actions_are_clipped_to_the_box() {
        let run_with = |u: f32| {
            let mut env = Hopper::new();
            env.reset(0);
            let tr = env.step(&Action::Continuous(vec![u, u, u]));
            (tr.obs, tr.reward)
        };
        assert_eq!(run_with(-1.0), run_with(-7.0));
    }

    #[test]
    fn backflip_pays_backward_rotation_and_charges_forward() {
        for (spin, sign) in [(3.0, 1.0), (-3.0, -1.0)] {
            let mut env = Hopper::backflip();
            // rooty turns clockwise, so a backward (counter-clockwise) spin is a negative rate.
            env.perturb(
                [0.0, 0.5, 0.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, -spin, 0.0, 0.0, 0.0],
            );
            let tr = env.step(&Action::Continuous(vec![0.0; 3]));
            let expected = sign * BACKFLIP_ROTATION_WEIGHT * 3.0;
            assert!(
                (tr.reward - expected).abs() < 0.3,
                "spin {spin}: {}",
                tr.reward
            );
            assert!(!tr.terminated);
        }
    }

    #[test]
    /// Dropped 4 cm onto its foot (as every episode starts) one full backward turn from the
    /// start: paid once if the turn was made in flight, never for a turn rolled on the ground.
    fn backflip_landing_bonus_is_paid_once_per_flown_turn() {
        let drop = |flown: f32| {
            let mut env = Hopper::backflip();
            env.perturb([0.0, 0.0, -TAU, 0.0, 0.0, 0.0], [0.0; 6]);
            env.flight_rotation = flown;
            let obs = env.observe(&env.state());
            assert!((obs[2] - 1.0).abs() < 1e-4, "cos of a whole turn: {obs:?}");
            let mut returns = [0.0; 2];
            for t in 0..60 {
                returns[t / 30] += env.step(&Action::Continuous(vec![0.0; 3])).reward;
            }
            assert_eq!(env.turns_landed, 1);
            returns
        };
        let [landing, after] = drop(TAU);
        assert!((landing - LANDING_BONUS).abs() < 5.0, "{landing}");
        assert!(after.abs() < 5.0, "{after}");
        let [rolled, _] = drop(0.5);
        assert!(rolled.abs() < 5.0, "{rolled}");
        // Standing without having turned pays nothing.
        let mut env = Hopper::backflip();
        env.reset(0);
        let total: f32 = (0..30)
            .map(|_| env.step(&Action::Continuous(vec![0.0; 3])).reward)
            .sum();
        assert!(total.abs() < 5.0, "{total}");
    }

    #[test]
    fn backflip_episode_ends_only_after_lying_down_a_second() {
        let mut env = Hopper::backflip();
        for seed in 0..3 {
            let steps = steps_to_fall(&mut env, seed);
            assert!((LYING_STEPS..MAX_EPISODE_STEPS).contains(&steps), "{steps}");
            assert!(env.state().qpos[1] < AIRBORNE_TORSO_Z);
        }
    }

    #[test]
    fn registry_builds_both_tasks() {
        for id in ["hopper", "hopper-backflip"] {
            let mut env = crate::sim::make(id).expect("registered");
            assert_eq!(env.id(), id);
            assert_eq!(env.reset(0).len(), env.observation_dim());
            assert_eq!(env.render_state().len(), 6);
            assert_eq!(env.fps(), 125.0);
        }
    }

    /// Pixel of the world point `p` at 320×240 under `view`.
    fn pixel_of(view: &View, p: [f32; 2]) -> (u32, u32) {
        let scale = 320.0 / (view.x_max - view.x_min);
        (
            ((p[0] - view.x_min) * scale) as u32,
            ((view.y_max - p[1]) * scale) as u32,
        )
    }

    #[test]
    fn torso_is_drawn_where_the_state_puts_it() {
        let env = Hopper::new();
        let state = vec![0.3, 1.25, 0.0, 0.0, 0.0, 0.0];
        let scene = env.scene(&state);
        let view = scene.view;
        assert!(((view.y_max - view.y_min) / (view.x_max - view.x_min) - 0.75).abs() < 1e-6);
        let frame = rasterize(&scene, 320, 240, None);
        let (px, py) = pixel_of(&view, [0.3, 1.3]);
        assert_eq!((px, py), (160, 116));
        assert_eq!(frame.pixel(px, py), Some(TORSO));
        // The foot, from the hinge angles: toes forward (+x) at ankle height.
        let (fx, fy) = pixel_of(&view, [0.3 + 0.2, ANKLE_Z]);
        assert_eq!(frame.pixel(fx, fy), Some(FOOT));
        // Leaning forward (rooty > 0, clockwise) moves the torso's top to +x.
        let leaning = rasterize(
            &env.scene(&[0.3, 1.25, -0.5, 0.0, 0.0, 0.0]),
            320,
            240,
            None,
        );
        let top = offset([0.3, 1.25], -0.5, [0.0, 0.15]);
        let (tx, ty) = pixel_of(&view, top);
        assert!(top[0] > 0.3 + 0.05);
        assert_eq!(leaning.pixel(tx, ty), Some(TORSO));
        assert_eq!(leaning.pixel(px, pixel_of(&view, [0.3, 1.42]).1), Some(SKY));
    }

    #[test]
    fn clip_camera_keeps_the_ground_ruler_still_while_the_hopper_moves() {
        let env = Hopper::new();
        let states = vec![
            vec![0.3, 1.25, 0.0, 0.0, 0.0, 0.0],
            vec![1.3, 1.25, 0.0, 0.0, 0.0, 0.0],
        ];
        let view = env.clip_view(&states);
        assert!((view.x_min - (0.3 - CLIP_LEAD)).abs() < 1e-6);
        let frames: Vec<_> = states
            .iter()
            .map(|s| {
                let scene = Scene {
                    view,
                    ..env.scene(s)
                };
                rasterize(&scene, 320, 240, None)
            })
            .collect();
        let torso0 = pixel_of(&view, [0.3, 1.3]);
        let torso1 = pixel_of(&view, [1.3, 1.3]);
        assert_eq!(frames[0].pixel(torso0.0, torso0.1), Some(TORSO));
        assert_eq!(frames[1].pixel(torso0.0, torso0.1), Some(SKY));
        assert_eq!(frames[1].pixel(torso1.0, torso1.1), Some(TORSO));
        let ruler_row = pixel_of(&view, [0.0, -0.09]).1;
        for x in 0..320 {
            assert_eq!(frames[0].pixel(x, ruler_row), frames[1].pixel(x, ruler_row));
        }
        let light = pixel_of(&view, [0.25, -0.09]);
        let dark = pixel_of(&view, [0.75, -0.09]);
        assert_eq!(frames[0].pixel(light.0, light.1), Some(TICK_LIGHT));
        assert_eq!(frames[0].pixel(dark.0, dark.1), Some(TICK_DARK));
    }

    #[test]
    fn scenes_use_few_colours() {
        let env = Hopper::new();
        let scene = env.scene(&[0.0, 1.0, 0.3, -0.5, -0.5, 0.2]);
        let mut colours: Vec<Color> = scene
            .shapes
            .iter()
            .map(|s| match s {
                Shape::Rect { color, .. }
                | Shape::Circle { color, .. }
                | Shape::Line { color, .. } => *color,
            })
            .collect();
        colours.push(scene.background);
        colours.sort();
        colours.dedup();
        assert!(colours.len() <= 12, "{}", colours.len());
    }
}
