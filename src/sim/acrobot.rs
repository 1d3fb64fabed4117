//! Acrobot on rapier2d: two links on revolute joints below a fixed pivot, torque at the elbow, the task of Acrobot-v1.

use super::chain::Chain;
use super::{Action, ActionSpace, Color, Env, Scene, Shape, Transition, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;
use std::f32::consts::PI;

/// m/s² (gymnasium's `_dsdt`).
const GRAVITY: f32 = 9.8;
/// Metres (gymnasium `LINK_LENGTH_1`, `LINK_LENGTH_2`).
const LINK_LENGTH: f32 = 1.0;
/// kg (gymnasium `LINK_MASS_1`, `LINK_MASS_2`).
const LINK_MASS: f32 = 1.0;
/// Distance of each link's centre of mass from its joint, metres (`LINK_COM_POS_*`).
const LINK_COM: f32 = 0.5;
/// Each link's moment of inertia about its centre of mass, kg·m² (`LINK_MOI`).
const LINK_MOI: f32 = 1.0;
/// Seconds per step (gymnasium `dt`).
const DT: f32 = 0.2;
/// Rapier steps per env step: gymnasium integrates one RK4 step of `DT`; rapier's
/// semi-implicit Euler at `DT / SUBSTEPS` = 10 ms tracks it to ~1 % a step (see the
/// tests; 10 ms halves the error of 20 ms, being first order, and costs ~0.1 ms a step).
const SUBSTEPS: usize = 20;
/// rad/s, gymnasium's clip of each joint's speed after the step (`MAX_VEL_1`, `MAX_VEL_2`).
const MAX_VEL_1: f32 = 4.0 * PI;
const MAX_VEL_2: f32 = 9.0 * PI;
/// The elbow's torques, N·m (gymnasium `AVAIL_TORQUE`).
const AVAIL_TORQUE: [f32; 3] = [-1.0, 0.0, 1.0];
/// All four state values start uniform in `±START_SPREAD` (gymnasium `reset`).
const START_SPREAD: f32 = 0.1;
/// The tip must rise this far above the pivot, metres (gymnasium `_terminal`).
const BAR_HEIGHT: f32 = 1.0;
/// Acrobot-v1's time limit (gymnasium registration).
const MAX_EPISODE_STEPS: usize = 500;
/// Feedback episodes of 40 s: long enough to pump the swing up from rest and over the bar
/// (trained policies need 60–100 steps), short enough that every fourth segment starts near
/// rest, where the pumping is learnt.
const FEEDBACK_HORIZON: usize = 200;
/// Hidden reward per step while the tip is above the bar.
const ABOVE_BAR_REWARD: f32 = 1.0;

/// Height of the tip above the pivot, metres: `−cos θ1 − cos(θ1 + θ2)` for unit links.
fn tip_height(theta1: f32, theta2: f32) -> f32 {
    -LINK_LENGTH * theta1.cos() - LINK_LENGTH * (theta1 + theta2).cos()
}

/// gymnasium's Acrobot-v1 ("book" dynamics, no torque noise), integrated by rapier's
/// multibody solver.
pub struct Acrobot {
    world: PhysicsWorld,
    links: Chain<2>,
    /// `[θ1, θ2]` before the last step, drawn as a ghost.
    previous: [f32; 2],
    /// Last step's elbow torque, N·m.
    torque: f32,
}

impl Default for Acrobot {
    fn default() -> Self {
        Acrobot::new()
    }
}

impl Acrobot {
    /// The elbow torque an action applies.
    fn torque_of(action: &Action) -> f32 {
        match action {
            Action::Discrete(i) => AVAIL_TORQUE[(*i).min(AVAIL_TORQUE.len() - 1)],
            Action::Continuous(v) => super::clip_action(v.first().copied().unwrap_or(0.0), 1.0),
        }
    }

    pub fn new() -> Acrobot {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -GRAVITY);
        world.integration_parameters.dt = DT / SUBSTEPS as f32;
        // One solver substep per rapier step, so each is one semi-implicit Euler step.
        world.integration_parameters.num_solver_iterations = 1;
        let pivot = world.bodies.insert(RigidBodyBuilder::fixed());
        // Each link's origin is its upper joint; it hangs down at θ = 0.
        let link = || {
            RigidBodyBuilder::dynamic()
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(
                    Vector::new(0.0, -LINK_COM),
                    LINK_MASS,
                    LINK_MOI,
                ))
        };
        let upper = world.bodies.insert(link());
        let lower = world.bodies.insert(link());
        let shoulder = RevoluteJointBuilder::new();
        let elbow = RevoluteJointBuilder::new().local_anchor1(Vector::new(0.0, -LINK_LENGTH));
        let links = Chain::build(
            &mut world,
            pivot,
            [upper, lower],
            [shoulder.into(), elbow.into()],
        );
        let mut acrobot = Acrobot {
            world,
            links,
            previous: [0.0; 2],
            torque: 0.0,
        };
        acrobot.set_state([0.0; 4]);
        acrobot
    }

    /// Sets gymnasium's state `[θ1, θ2, θ̇1, θ̇2]`: θ1 from straight down, θ2 relative to
    /// the upper link, both counter-clockwise.
    pub fn set_state(&mut self, state: [f32; 4]) {
        let [theta1, theta2, omega1, omega2] = state;
        self.links
            .set_coordinates(&mut self.world, [[theta1, omega1], [theta2, omega2]]);
        self.previous = [theta1, theta2];
        self.torque = 0.0;
    }

    /// gymnasium's state `[θ1, θ2, θ̇1, θ̇2]`, the angles wrapped to `[-π, π)`.
    pub fn state(&self) -> [f32; 4] {
        let [[theta1, omega1], [theta2, omega2]] = self.links.coordinates(&self.world);
        [
            super::wrap_angle(theta1),
            super::wrap_angle(theta2),
            omega1,
            omega2,
        ]
    }

    fn observation(state: [f32; 4]) -> Vec<f32> {
        let [theta1, theta2, omega1, omega2] = state;
        vec![
            theta1.cos(),
            theta1.sin(),
            theta2.cos(),
            theta2.sin(),
            omega1,
            omega2,
        ]
    }
}

impl Env for Acrobot {
    fn id(&self) -> &'static str {
        "acrobot"
    }

    fn observation_dim(&self) -> usize {
        6
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete(AVAIL_TORQUE.len())
    }

    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }

    fn feedback_horizon(&self) -> usize {
        FEEDBACK_HORIZON
    }

    /// The true rate, 1/dt = 5 steps per second: slow for a clip, but any other rate would
    /// misstate how fast the links swing.
    fn fps(&self) -> f32 {
        1.0 / DT
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Rebuilding keeps episodes independent of the solver's caches.
        *self = Acrobot::new();
        let state: [f32; 4] = std::array::from_fn(|_| rng.gen_range(-START_SPREAD..START_SPREAD));
        self.set_state(state);
        Acrobot::observation(state)
    }

    /// Hidden `reward`: `ABOVE_BAR_REWARD` while the tip is above the bar, else the tip's
    /// height below it scaled to `[-1, 0)` (−1 hanging still). gymnasium's −1 per step would
    /// tie every pair of segments that miss the bar; the height grows as the swing is pumped
    /// up, and what a person sees is how high the tip gets.
    fn step(&mut self, action: &Action) -> Transition {
        let torque = Acrobot::torque_of(action);
        let before = self.state();
        let [upper, lower] = *self.links.links();
        for _ in 0..SUBSTEPS {
            // The elbow's motor turns the lower link against the upper one.
            for (body, sign) in [(upper, -1.0), (lower, 1.0)] {
                let body = self
                    .world
                    .bodies
                    .get_mut(body)
                    .expect("the links are in the world");
                body.reset_torques(true);
                body.add_torque(sign * torque, true);
            }
            self.world.step();
        }
        let [[theta1, omega1], [theta2, omega2]] = self.links.coordinates(&self.world);
        if omega1.abs() > MAX_VEL_1 || omega2.abs() > MAX_VEL_2 {
            let clipped = [
                [theta1, omega1.clamp(-MAX_VEL_1, MAX_VEL_1)],
                [theta2, omega2.clamp(-MAX_VEL_2, MAX_VEL_2)],
            ];
            self.links.set_coordinates(&mut self.world, clipped);
        }
        self.previous = [before[0], before[1]];
        self.torque = torque;
        let state = self.state();
        let height = tip_height(state[0], state[1]);
        let terminated = height > BAR_HEIGHT;
        let reward = if terminated {
            ABOVE_BAR_REWARD
        } else {
            (height - BAR_HEIGHT) / (BAR_HEIGHT + 2.0 * LINK_LENGTH)
        };
        Transition {
            obs: Acrobot::observation(state),
            reward,
            episode_reward: if terminated { 0.0 } else { -1.0 },
            terminated,
        }
    }

    /// `[θ1, θ2, torque, θ1 and θ2 a step ago]`.
    fn render_state(&self) -> Vec<f32> {
        let state = self.state();
        vec![
            state[0],
            state[1],
            self.torque,
            self.previous[0],
            self.previous[1],
        ]
    }

    fn render_state_acting(&self, action: &Action) -> Vec<f32> {
        let mut state = self.render_state();
        state[2] = Acrobot::torque_of(action);
        state
    }

    fn scene(&self, render_state: &[f32]) -> Scene {
        let get = |i: usize| render_state.get(i).copied().unwrap_or(0.0);
        let (theta1, theta2, torque) = (get(0), get(1), get(2));
        let mut shapes = vec![
            // Above the bar is the goal.
            Shape::Rect {
                center: [0.0, (BAR_HEIGHT + VIEW.y_max) / 2.0],
                half_extents: [VIEW.x_max + 1.0, (VIEW.y_max - BAR_HEIGHT) / 2.0],
                angle: 0.0,
                color: GOAL_ZONE,
            },
            Shape::Line {
                from: [VIEW.x_min - 1.0, BAR_HEIGHT],
                to: [VIEW.x_max + 1.0, BAR_HEIGHT],
                width: 0.06,
                color: BAR,
            },
        ];
        let [_, ghost_elbow, ghost_tip] = joint_points(get(3), get(4));
        shapes.extend([
            Shape::Line {
                from: [0.0, 0.0],
                to: ghost_elbow,
                width: LINK_WIDTH,
                color: GHOST,
            },
            Shape::Line {
                from: ghost_elbow,
                to: ghost_tip,
                width: LINK_WIDTH,
                color: GHOST,
            },
        ]);
        let [pivot, elbow, tip] = joint_points(theta1, theta2);
        shapes.extend([
            Shape::Line {
                from: pivot,
                to: elbow,
                width: LINK_WIDTH,
                color: UPPER,
            },
            Shape::Line {
                from: elbow,
                to: tip,
                width: LINK_WIDTH,
                color: LOWER,
            },
            Shape::Circle {
                center: pivot,
                radius: JOINT_RADIUS,
                color: JOINT,
            },
            Shape::Circle {
                center: elbow,
                radius: JOINT_RADIUS,
                color: if torque.abs() > 0.01 { MOTOR } else { JOINT },
            },
        ]);
        if torque.abs() > 0.01 {
            // A tick at the elbow on the side the lower link is pushed to.
            let along = [tip[0] - elbow[0], tip[1] - elbow[1]];
            let side = [-along[1] * torque.signum(), along[0] * torque.signum()];
            shapes.push(Shape::Line {
                from: elbow,
                to: [elbow[0] + 0.35 * side[0], elbow[1] + 0.35 * side[1]],
                width: 0.08,
                color: MOTOR,
            });
        }
        Scene {
            view: VIEW,
            background: SKY,
            shapes,
        }
    }
}

const SKY: Color = [246, 247, 251];
const GOAL_ZONE: Color = [222, 240, 222];
const BAR: Color = [30, 30, 34];
const GHOST: Color = [200, 206, 222];
const UPPER: Color = [40, 70, 150];
const LOWER: Color = [0, 150, 160];
const JOINT: Color = [230, 180, 30];
const MOTOR: Color = [226, 90, 40];
/// Both links reach 2 m from the pivot; 4:3.
const VIEW: View = View {
    x_min: -2.94,
    x_max: 2.94,
    y_min: -2.2,
    y_max: 2.2,
};
/// Metres (≈ 9 px at 320 px).
const LINK_WIDTH: f32 = 0.16;
const JOINT_RADIUS: f32 = 0.1;

/// The pivot, the elbow and the tip for the two joint angles.
fn joint_points(theta1: f32, theta2: f32) -> [[f32; 2]; 3] {
    let elbow = [LINK_LENGTH * theta1.sin(), -LINK_LENGTH * theta1.cos()];
    let outer = theta1 + theta2;
    let tip = [
        elbow[0] + LINK_LENGTH * outer.sin(),
        elbow[1] - LINK_LENGTH * outer.cos(),
    ];
    [[0.0, 0.0], elbow, tip]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// gymnasium's `_dsdt` ("book" dynamics), in f64.
    fn dsdt(s: [f64; 4], a: f64) -> [f64; 4] {
        let (m1, m2, l1) = (LINK_MASS as f64, LINK_MASS as f64, LINK_LENGTH as f64);
        let (lc1, lc2) = (LINK_COM as f64, LINK_COM as f64);
        let (i1, i2) = (LINK_MOI as f64, LINK_MOI as f64);
        let g = GRAVITY as f64;
        let [theta1, theta2, dtheta1, dtheta2] = s;
        let pi = std::f64::consts::PI;
        let d1 =
            m1 * lc1 * lc1 + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * theta2.cos()) + i1 + i2;
        let d2 = m2 * (lc2 * lc2 + l1 * lc2 * theta2.cos()) + i2;
        let phi2 = m2 * lc2 * g * (theta1 + theta2 - pi / 2.0).cos();
        let phi1 = -m2 * l1 * lc2 * dtheta2 * dtheta2 * theta2.sin()
            - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * theta2.sin()
            + (m1 * lc1 + m2 * l1) * g * (theta1 - pi / 2.0).cos()
            + phi2;
        let ddtheta2 =
            (a + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1 * dtheta1 * theta2.sin() - phi2)
                / (m2 * lc2 * lc2 + i2 - d2 * d2 / d1);
        let ddtheta1 = -(d2 * ddtheta2 + phi1) / d1;
        [dtheta1, dtheta2, ddtheta1, ddtheta2]
    }

    /// gymnasium's step: one RK4 step of `DT`, then the speed bounds (angles unwrapped).
    fn gymnasium_step(s: [f64; 4], a: f64) -> [f64; 4] {
        let dt = DT as f64;
        let add = |y: [f64; 4], k: [f64; 4], h: f64| std::array::from_fn(|i| y[i] + h * k[i]);
        let k1 = dsdt(s, a);
        let k2 = dsdt(add(s, k1, dt / 2.0), a);
        let k3 = dsdt(add(s, k2, dt / 2.0), a);
        let k4 = dsdt(add(s, k3, dt), a);
        let mut next: [f64; 4] =
            std::array::from_fn(|i| s[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]));
        next[2] = next[2].clamp(-MAX_VEL_1 as f64, MAX_VEL_1 as f64);
        next[3] = next[3].clamp(-MAX_VEL_2 as f64, MAX_VEL_2 as f64);
        next
    }

    fn angle_gap(a: f32, b: f32) -> f32 {
        crate::sim::wrap_angle(a - b).abs()
    }

    /// Angles compared on the circle, speeds as they are.
    fn gap(got: [f32; 4], expected: [f64; 4]) -> f32 {
        (0..4)
            .map(|i| {
                let e = expected[i] as f32;
                if i < 2 {
                    angle_gap(got[i], e)
                } else {
                    (got[i] - e).abs()
                }
            })
            .fold(0.0, f32::max)
    }

    /// Kinetic plus potential energy of the two links, J.
    fn energy(s: [f32; 4]) -> f32 {
        let [theta1, theta2, omega1, omega2] = s;
        let (m, l, lc, i) = (LINK_MASS, LINK_LENGTH, LINK_COM, LINK_MOI);
        let d1 = m * lc * lc + m * (l * l + lc * lc + 2.0 * l * lc * theta2.cos()) + 2.0 * i;
        let d2 = m * (lc * lc + l * lc * theta2.cos()) + i;
        let d3 = m * lc * lc + i;
        let kinetic =
            0.5 * (d1 * omega1 * omega1 + 2.0 * d2 * omega1 * omega2 + d3 * omega2 * omega2);
        let potential = -m * GRAVITY * lc * theta1.cos()
            - m * GRAVITY * (l * theta1.cos() + lc * (theta1 + theta2).cos());
        kinetic + potential
    }

    #[test]
    fn same_seed_same_trajectory() {
        let run = |seed| {
            let mut env = Acrobot::new();
            let mut obs = vec![env.reset(seed)];
            for t in 0..100 {
                obs.push(env.step(&Action::Discrete(t / 4 % 3)).obs);
            }
            obs
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn starts_near_hanging_still() {
        let mut env = Acrobot::new();
        for seed in 0..50 {
            let obs = env.reset(seed);
            let state = env.state();
            assert!(state.iter().all(|v| v.abs() <= START_SPREAD), "{state:?}");
            assert!((obs[0] - state[0].cos()).abs() < 1e-6 && obs[5] == state[3]);
        }
    }

    /// Pushes both ways from a swinging start: from the same state each step lands within
    /// 0.04 (rad, rad/s) of gymnasium's RK4 step, and the trajectory stays within 0.04 for
    /// 5 s, after which the chaotic double pendulum lets rounding grow.
    #[test]
    fn dynamics_track_gymnasiums_rk4() {
        let mut env = Acrobot::new();
        let start = [0.3, -0.4, 0.5, -1.0];
        env.set_state(start);
        let mut reference = start.map(f64::from);
        for t in 0..60 {
            let action = [2usize, 2, 0, 0, 1][t / 3 % 5];
            let torque = f64::from(AVAIL_TORQUE[action]);
            let expected = gymnasium_step(env.state().map(f64::from), torque);
            reference = gymnasium_step(reference, torque);
            env.step(&Action::Discrete(action));
            let got = env.state();
            assert!(
                gap(got, expected) < 0.04,
                "step {t}: rapier {got:?} vs RK4 {expected:?}"
            );
            if t < 25 {
                assert!(
                    gap(got, reference) < 0.04,
                    "step {t}: rapier {got:?} vs RK4's trajectory {reference:?}"
                );
            }
        }
    }

    #[test]
    fn unpushed_links_keep_their_energy() {
        let mut env = Acrobot::new();
        let start = [1.0, -0.5, 0.0, 0.0];
        env.set_state(start);
        let (e0, bottom) = (energy(start), energy([0.0; 4]));
        for _ in 0..100 {
            env.step(&Action::Discrete(1));
            let drift = (energy(env.state()) - e0).abs();
            assert!(
                drift < 0.03 * (e0 - bottom),
                "drift {drift} J of {} J",
                e0 - bottom
            );
        }
    }

    #[test]
    fn speeds_are_clipped_as_gymnasium_bounds_them() {
        let mut env = Acrobot::new();
        env.set_state([0.0, 0.0, 20.0, -40.0]);
        env.step(&Action::Discrete(1));
        let [_, _, omega1, omega2] = env.state();
        assert_eq!((omega1, omega2), (MAX_VEL_1, -MAX_VEL_2));
    }

    /// Pumping, the elbow's torque along the elbow's motion, gets the tip over the bar in
    /// ~75 steps, as it does under gymnasium's equations.
    #[test]
    fn pumping_reaches_the_bar_and_ends_the_episode() {
        let mut env = Acrobot::new();
        env.reset(0);
        let mut rewards = Vec::new();
        let mut steps = 0;
        loop {
            let omega2 = env.state()[3];
            let t = env.step(&Action::Discrete(if omega2 > 0.0 { 2 } else { 0 }));
            steps += 1;
            rewards.push(t.reward);
            if t.terminated {
                assert_eq!((t.episode_reward, t.reward), (0.0, ABOVE_BAR_REWARD));
                break;
            }
            assert_eq!(t.episode_reward, -1.0);
            assert!((-1.0..0.0).contains(&t.reward), "{t:?}");
            assert!(steps < 150, "the tip never passed the bar");
        }
        let [theta1, theta2, ..] = env.state();
        assert!(tip_height(theta1, theta2) > BAR_HEIGHT);
        // The hidden reward rose with the swing.
        let early: f32 = rewards.iter().take(10).sum();
        let late: f32 = rewards.iter().rev().skip(1).take(10).sum();
        assert!(late > early, "{early} then {late}");
    }

    /// Segments of a random policy that miss the bar: their hidden returns all differ.
    #[test]
    fn failing_segments_do_not_tie() {
        use rand::Rng;
        let mut env = Acrobot::new();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut returns = Vec::new();
        for seed in 0..10 {
            env.reset(seed);
            for _ in 0..4 {
                let (mut segment, mut missed) = (0.0, true);
                for _ in 0..50 {
                    let t = env.step(&Action::Discrete(rng.gen_range(0..3)));
                    segment += t.reward;
                    missed &= !t.terminated;
                }
                if missed {
                    returns.push(segment);
                }
            }
        }
        assert!(returns.len() > 20);
        returns.sort_by(f32::total_cmp);
        assert!(returns.windows(2).all(|w| w[1] > w[0]), "{returns:?}");
    }

    #[test]
    fn the_links_are_drawn_at_their_angles() {
        use crate::render::rasterize;
        let env = Acrobot::new();
        let (w, h) = (320, 240);
        let scale = w as f32 / (VIEW.x_max - VIEW.x_min);
        let pixel = |p: [f32; 2]| {
            (
                (w as f32 / 2.0 + p[0] * scale) as u32,
                (h as f32 / 2.0 - p[1] * scale) as u32,
            )
        };
        // Hanging straight down.
        let frame = rasterize(&env.scene(&[0.0, 0.0, 0.0, 0.0, 0.0]), w, h, None);
        let upper = pixel([0.0, -0.5]);
        let lower = pixel([0.0, -1.5]);
        assert_eq!(frame.pixel(upper.0, upper.1), Some(UPPER));
        assert_eq!(frame.pixel(lower.0, lower.1), Some(LOWER));
        let bar = pixel([2.0, BAR_HEIGHT]);
        assert_eq!(frame.pixel(bar.0, bar.1), Some(BAR));
        let goal = pixel([2.0, 1.5]);
        assert_eq!(frame.pixel(goal.0, goal.1), Some(GOAL_ZONE));
        // Upper link out to the right, lower link up: the old pose stays as a ghost.
        let pi2 = PI / 2.0;
        let moved = rasterize(&env.scene(&[pi2, pi2, 1.0, 0.0, 0.0]), w, h, None);
        let upper_now = pixel([0.5, 0.0]);
        let lower_now = pixel([1.0, 0.5]);
        assert_eq!(moved.pixel(upper_now.0, upper_now.1), Some(UPPER));
        assert_eq!(moved.pixel(lower_now.0, lower_now.1), Some(LOWER));
        assert_eq!(moved.pixel(lower.0, lower.1), Some(GHOST));
        let elbow = pixel([1.0, 0.0]);
        assert_eq!(moved.pixel(elbow.0, elbow.1), Some(MOTOR));
    }

    #[test]
    #[ignore = "writes sample frames to /tmp for a look"]
    fn write_sample_frames() {
        let mut env = Acrobot::new();
        env.reset(3);
        let mut states = vec![env.render_state()];
        for _ in 0..90 {
            let omega2 = env.state()[3];
            env.step(&Action::Discrete(if omega2 > 0.0 { 2 } else { 0 }));
            states.push(env.render_state());
        }
        let some: Vec<Vec<f32>> = states.into_iter().step_by(9).collect();
        let png = crate::render::render_filmstrip(&env, &some, 320, 240).expect("renders");
        std::fs::write("/tmp/acrobot.png", png.0).expect("writes");
    }
}
