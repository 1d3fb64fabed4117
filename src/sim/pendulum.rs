//! Pendulum on rapier2d: a rod on a revolute joint to a fixed pivot, driven by a torque, the task of Pendulum-v1.

use super::chain::Chain;
use super::{Action, ActionSpace, Color, Env, Scene, Shape, Transition, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;
use std::collections::VecDeque;
use std::f32::consts::PI;

/// m/s² (gymnasium `g`, Pendulum-v1's default).
const GRAVITY: f32 = 10.0;
/// kg (gymnasium `m`).
const ROD_MASS: f32 = 1.0;
/// Metres (gymnasium `l`); the rod is uniform, so gymnasium's `3g/(2l)` and `3/(ml²)`.
const ROD_LENGTH: f32 = 1.0;
/// Seconds per step (gymnasium `dt`).
const DT: f32 = 0.05;
/// N·m (gymnasium `max_torque`).
const MAX_TORQUE: f32 = 2.0;
/// rad/s, the clip gymnasium applies to the angular velocity each step (`max_speed`).
const MAX_SPEED: f32 = 8.0;
/// Start angle is uniform in `±START_ANGLE`, rad (gymnasium `DEFAULT_X`).
const START_ANGLE: f32 = PI;
/// Start angular velocity is uniform in `±START_SPEED`, rad/s (gymnasium `DEFAULT_Y`).
const START_SPEED: f32 = 1.0;
/// Weights of gymnasium's cost `θ² + 0.1·θ̇² + 0.001·u²`.
const SPEED_COST: f32 = 0.1;
const TORQUE_COST: f32 = 0.001;
/// Pendulum-v1's time limit (gymnasium registration).
const MAX_EPISODE_STEPS: usize = 200;
/// Steps back of the faint ghost of the rod.
const GHOST_STEPS: usize = 2;

/// gymnasium's Pendulum-v1, the rod integrated by rapier's multibody solver.
pub struct Pendulum {
    world: PhysicsWorld,
    rod: Chain<1>,
    /// The rod's angles of the last `GHOST_STEPS` steps, newest last.
    trail: VecDeque<f32>,
    /// Last step's clipped torque, N·m.
    torque: f32,
}

impl Default for Pendulum {
    fn default() -> Self {
        Pendulum::new()
    }
}

impl Pendulum {
    /// The torque an action applies.
    fn torque_of(action: &Action) -> f32 {
        match action {
            Action::Continuous(v) => {
                super::clip_action(v.first().copied().unwrap_or(0.0), MAX_TORQUE)
            }
            // Discrete actions as the extremes and the middle: 0 ⇒ −2, 1 ⇒ 0, 2 ⇒ +2.
            Action::Discrete(i) => ((*i).min(2) as f32 - 1.0) * MAX_TORQUE,
        }
    }

    pub fn new() -> Pendulum {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -GRAVITY);
        world.integration_parameters.dt = DT;
        // One solver substep: rapier then integrates `θ̇ += θ̈·dt; θ += θ̇·dt`, gymnasium's update.
        world.integration_parameters.num_solver_iterations = 1;
        let pivot = world.bodies.insert(RigidBodyBuilder::fixed());
        // A uniform rod, its origin at the pivot and pointing up at θ = 0; it may hang still
        // for a while, so it must not fall asleep.
        let inertia = ROD_MASS * ROD_LENGTH * ROD_LENGTH / 12.0;
        let body = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(
                    Vector::new(0.0, ROD_LENGTH / 2.0),
                    ROD_MASS,
                    inertia,
                )),
        );
        let rod = Chain::build(
            &mut world,
            pivot,
            [body],
            [RevoluteJointBuilder::new().into()],
        );
        let mut pendulum = Pendulum {
            world,
            rod,
            trail: VecDeque::with_capacity(GHOST_STEPS + 1),
            torque: 0.0,
        };
        pendulum.set_state([0.0, 0.0]);
        pendulum
    }

    /// Sets gymnasium's state `[θ, θ̇]`: θ = 0 upright, counter-clockwise positive.
    pub fn set_state(&mut self, state: [f32; 2]) {
        self.rod.set_coordinates(&mut self.world, [state]);
        self.trail.clear();
        self.trail.push_back(state[0]);
        self.torque = 0.0;
    }

    /// gymnasium's state `[θ, θ̇]`; θ counts whole turns, as gymnasium's does.
    pub fn state(&self) -> [f32; 2] {
        self.rod.coordinates(&self.world)[0]
    }

    fn observation(state: [f32; 2]) -> Vec<f32> {
        let (sin, cos) = state[0].sin_cos();
        vec![cos, sin, state[1]]
    }
}

impl Env for Pendulum {
    fn id(&self) -> &'static str {
        "pendulum"
    }

    fn observation_dim(&self) -> usize {
        3
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-MAX_TORQUE],
            high: vec![MAX_TORQUE],
        }
    }

    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }

    fn fps(&self) -> f32 {
        1.0 / DT
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Rebuilding keeps episodes independent of the solver's caches.
        *self = Pendulum::new();
        let state = [
            rng.gen_range(-START_ANGLE..START_ANGLE),
            rng.gen_range(-START_SPEED..START_SPEED),
        ];
        self.set_state(state);
        Pendulum::observation(state)
    }

    /// Pendulum-v1 never terminates; its cost is of the state the step starts from, and the
    /// hidden `reward` is the same, being already dense and free of ties.
    fn step(&mut self, action: &Action) -> Transition {
        let torque = Pendulum::torque_of(action);
        let [theta, theta_dot] = self.state();
        let cost = super::wrap_angle(theta).powi(2)
            + SPEED_COST * theta_dot * theta_dot
            + TORQUE_COST * torque * torque;
        let body = self
            .world
            .bodies
            .get_mut(self.rod.links()[0])
            .expect("the rod is in the world");
        body.reset_torques(true);
        body.add_torque(torque, true);
        self.world.step();
        let mut state = self.state();
        if state[1].abs() > MAX_SPEED {
            // gymnasium clips the speed before moving the rod by it.
            let speed = state[1].clamp(-MAX_SPEED, MAX_SPEED);
            state = [theta + speed * DT, speed];
            self.rod.set_coordinates(&mut self.world, [state]);
        }
        self.torque = torque;
        self.trail.push_back(state[0]);
        if self.trail.len() > GHOST_STEPS + 1 {
            self.trail.pop_front();
        }
        Transition {
            obs: Pendulum::observation(state),
            reward: -cost,
            episode_reward: -cost,
            terminated: false,
        }
    }

    /// `[θ, torque, θ GHOST_STEPS steps ago]`.
    fn render_state(&self) -> Vec<f32> {
        let ghost = self.trail.front().copied().unwrap_or(0.0);
        vec![self.state()[0], self.torque, ghost]
    }

    fn render_state_acting(&self, action: &Action) -> Vec<f32> {
        let mut state = self.render_state();
        state[1] = Pendulum::torque_of(action);
        state
    }

    fn scene(&self, render_state: &[f32]) -> Scene {
        let get = |i: usize| render_state.get(i).copied().unwrap_or(0.0);
        let (theta, torque, ghost) = (get(0), get(1), get(2));
        let mut shapes = vec![
            // The goal: straight up, faint.
            Shape::Line {
                from: [0.0, 0.0],
                to: [0.0, ROD_LENGTH],
                width: ROD_WIDTH,
                color: TARGET,
            },
            Shape::Line {
                from: [0.0, 0.0],
                to: rod_point(ghost, ROD_LENGTH),
                width: ROD_WIDTH,
                color: GHOST,
            },
            Shape::Line {
                from: [0.0, 0.0],
                to: rod_point(theta, ROD_LENGTH),
                width: ROD_WIDTH,
                color: ROD,
            },
        ];
        shapes.extend(torque_arrow(theta, torque));
        shapes.push(Shape::Circle {
            center: [0.0, 0.0],
            radius: 0.06,
            color: PIVOT,
        });
        Scene {
            view: View {
                x_min: -1.6,
                x_max: 1.6,
                y_min: -1.2,
                y_max: 1.2,
            },
            background: SKY,
            shapes,
        }
    }
}

const SKY: Color = [246, 247, 251];
const TARGET: Color = [214, 232, 214];
const GHOST: Color = [236, 196, 196];
/// gymnasium's rod colour.
const ROD: Color = [204, 77, 77];
const PIVOT: Color = [30, 30, 34];
const TORQUE: Color = [40, 70, 150];
/// Width of the rod as gymnasium draws it, metres.
const ROD_WIDTH: f32 = 0.2;
/// Radius of the torque arrow around the pivot, metres.
const ARROW_RADIUS: f32 = 0.45;
/// Arc of the torque arrow at full torque, rad.
const ARROW_SPAN: f32 = 1.4;
const ARROW_WIDTH: f32 = 0.06;

/// The point `distance` along a rod at angle `theta` from the pivot.
fn rod_point(theta: f32, distance: f32) -> [f32; 2] {
    [-distance * theta.sin(), distance * theta.cos()]
}

/// An arc across the rod, as long as the torque is strong, with its head where it turns the rod.
fn torque_arrow(theta: f32, torque: f32) -> Vec<Shape> {
    const SEGMENTS: usize = 8;
    let span = ARROW_SPAN * (torque / MAX_TORQUE).clamp(-1.0, 1.0);
    if span.abs() < 0.05 {
        return Vec::new();
    }
    let at = |k: f32| rod_point(theta + span * (k - 0.5), ARROW_RADIUS);
    let mut shapes: Vec<Shape> = (0..SEGMENTS)
        .map(|i| Shape::Line {
            from: at(i as f32 / SEGMENTS as f32),
            to: at((i + 1) as f32 / SEGMENTS as f32),
            width: ARROW_WIDTH,
            color: TORQUE,
        })
        .collect();
    // Two barbs at the head, swept back along the arc.
    let head = at(1.0);
    let back = theta + span * 0.5 - span.signum() * 0.35;
    for radius in [ARROW_RADIUS - 0.1, ARROW_RADIUS + 0.1] {
        shapes.push(Shape::Line {
            from: head,
            to: rod_point(back, radius),
            width: ARROW_WIDTH,
            color: TORQUE,
        });
    }
    shapes
}

#[cfg(test)]
mod tests {
    use super::*;

    /// gymnasium's Pendulum-v1 update.
    fn gymnasium_step(state: [f32; 2], torque: f32) -> [f32; 2] {
        let [th, thdot] = state;
        let u = torque.clamp(-MAX_TORQUE, MAX_TORQUE);
        let acc = 3.0 * GRAVITY / (2.0 * ROD_LENGTH) * th.sin()
            + 3.0 / (ROD_MASS * ROD_LENGTH * ROD_LENGTH) * u;
        let thdot = (thdot + acc * DT).clamp(-MAX_SPEED, MAX_SPEED);
        [th + thdot * DT, thdot]
    }

    /// Kinetic plus potential energy of the rod about its pivot, J.
    fn energy(state: [f32; 2]) -> f32 {
        let inertia = ROD_MASS * ROD_LENGTH * ROD_LENGTH / 3.0;
        0.5 * inertia * state[1] * state[1] + ROD_MASS * GRAVITY * ROD_LENGTH / 2.0 * state[0].cos()
    }

    #[test]
    fn same_seed_same_trajectory() {
        let run = |seed| {
            let mut env = Pendulum::new();
            let mut obs = vec![env.reset(seed)];
            for t in 0..100 {
                obs.push(
                    env.step(&Action::Continuous(vec![(t as f32 * 0.2).sin() * 3.0]))
                        .obs,
                );
            }
            obs
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn starts_anywhere_nearly_at_rest() {
        let mut env = Pendulum::new();
        let starts: Vec<[f32; 2]> = (0..100)
            .map(|seed| {
                env.reset(seed);
                env.state()
            })
            .collect();
        assert!(starts
            .iter()
            .all(|s| s[0].abs() <= START_ANGLE && s[1].abs() <= START_SPEED));
        assert!(starts.iter().any(|s| s[0] > 2.5) && starts.iter().any(|s| s[0] < -2.5));
    }

    /// Full torque both ways, the speed clip included: each step from the same state is
    /// gymnasium's update to rounding.
    #[test]
    fn dynamics_match_gymnasium_equation() {
        let mut env = Pendulum::new();
        env.set_state([2.5, -0.5]);
        let mut clipped = false;
        for t in 0..200 {
            // Pump along the motion until the speed clip bites, then brake.
            let before = env.state();
            let torque = if t < 150 {
                3.0 * before[1].signum()
            } else {
                -2.0 * before[1].signum()
            };
            let expected = gymnasium_step(before, torque);
            env.step(&Action::Continuous(vec![torque]));
            let got = env.state();
            clipped |= expected[1].abs() == MAX_SPEED;
            for i in 0..2 {
                assert!(
                    (got[i] - expected[i]).abs() < 1e-5,
                    "step {t}: rapier {got:?} vs gymnasium {expected:?}"
                );
            }
        }
        assert!(clipped, "the speed clip was never reached");
    }

    /// Semi-implicit Euler, gymnasium's integrator and rapier's, conserves energy up to a
    /// wobble of order ω·dt ≈ 0.2 of the swing within each swing, and does not drift.
    #[test]
    fn a_free_swing_keeps_its_energy() {
        let mut env = Pendulum::new();
        let start = [2.0, 0.0];
        env.set_state(start);
        // The swing's energy above the bottom, 5·(1 + cos 2) ≈ 2.9 J.
        let swing = energy(start) - energy([PI, 0.0]);
        let mut drift = Vec::new();
        for _ in 0..100 {
            env.step(&Action::Continuous(vec![0.0]));
            let state = env.state();
            assert!(state[1].abs() < MAX_SPEED);
            drift.push(energy(state) - energy(start));
        }
        let worst = drift.iter().fold(0.0f32, |m, d| m.max(d.abs()));
        assert!(worst < 0.12 * swing, "wobble {worst} J of {swing} J");
        // Three swings at the start and at the end: the same energy on average.
        let mean = |d: &[f32]| d.iter().sum::<f32>() / d.len() as f32;
        let (first, last) = (mean(&drift[..33]), mean(&drift[67..]));
        assert!(
            first.abs().max(last.abs()) < 0.02 * swing,
            "mean drift {first} J then {last} J of {swing} J"
        );
    }

    #[test]
    fn small_swings_have_the_rods_period() {
        let mut env = Pendulum::new();
        env.set_state([PI + 0.05, 0.0]);
        // Times the rod crosses the bottom going counter-clockwise, interpolated.
        let mut crossings = Vec::new();
        let mut previous = env.state()[0] - PI;
        for t in 1..=200 {
            env.step(&Action::Continuous(vec![0.0]));
            let now = env.state()[0] - PI;
            if previous < 0.0 && now >= 0.0 {
                crossings.push((t - 1) as f32 + previous / (previous - now));
            }
            previous = now;
        }
        let periods = (crossings.len() - 1) as f32;
        let measured = (crossings[crossings.len() - 1] - crossings[0]) / periods * DT;
        // A uniform rod about its end: ω² = 3g / 2l.
        let expected = 2.0 * PI / (1.5 * GRAVITY / ROD_LENGTH).sqrt();
        assert!(periods >= 4.0);
        assert!(
            (measured - expected).abs() < 0.01 * expected,
            "period {measured} s, expected {expected} s"
        );
    }

    #[test]
    fn reward_is_gymnasiums_cost_of_the_state_before_the_step() {
        let mut env = Pendulum::new();
        // Seven turns and a bit: the cost sees the wrapped angle.
        let theta = 14.0 * PI + 0.5;
        env.set_state([theta, 1.5]);
        let t = env.step(&Action::Continuous(vec![5.0]));
        let cost = 0.5f32.powi(2) + 0.1 * 1.5 * 1.5 + 0.001 * 4.0;
        assert!((t.episode_reward + cost).abs() < 1e-4, "{t:?}");
        assert_eq!(t.reward, t.episode_reward);
        assert!(!t.terminated);
        let upright = {
            env.set_state([0.0, 0.0]);
            env.step(&Action::Continuous(vec![0.0])).reward
        };
        assert_eq!(upright, 0.0);
    }

    #[test]
    fn the_rod_is_drawn_at_its_angle() {
        use crate::render::rasterize;
        let env = Pendulum::new();
        let scene = env.scene(&[0.7, 0.0, 0.7]);
        let view = scene.view;
        let (w, h) = (320, 240);
        let pixel = |p: [f32; 2]| {
            let scale = w as f32 / (view.x_max - view.x_min);
            (
                (w as f32 / 2.0 + p[0] * scale) as u32,
                (h as f32 / 2.0 - p[1] * scale) as u32,
            )
        };
        let frame = rasterize(&scene, w, h, None);
        let on_rod = pixel(rod_point(0.7, 0.7));
        assert_eq!(frame.pixel(on_rod.0, on_rod.1), Some(ROD));
        let target = pixel([0.0, 0.8]);
        assert_eq!(frame.pixel(target.0, target.1), Some(TARGET));
        let pivot = pixel([0.0, 0.0]);
        assert_eq!(frame.pixel(pivot.0, pivot.1), Some(PIVOT));
        // Turned down to the right, torque counter-clockwise, the old angle left as a ghost.
        let moved = rasterize(&env.scene(&[-2.0, 2.0, 0.7]), w, h, None);
        assert_eq!(moved.pixel(on_rod.0, on_rod.1), Some(GHOST));
        let now = pixel(rod_point(-2.0, 0.8));
        assert_eq!(moved.pixel(now.0, now.1), Some(ROD));
        let arrow = pixel(rod_point(-2.0 + 0.3, ARROW_RADIUS));
        assert_eq!(moved.pixel(arrow.0, arrow.1), Some(TORQUE));
    }

    #[test]
    #[ignore = "writes sample frames to /tmp for a look"]
    fn write_sample_frames() {
        let mut env = Pendulum::new();
        env.reset(3);
        let mut states = vec![env.render_state()];
        for t in 0..120 {
            let u = if t / 10 % 2 == 0 { 2.0 } else { -1.0 };
            env.step(&Action::Continuous(vec![u]));
            states.push(env.render_state());
        }
        let some: Vec<Vec<f32>> = states.into_iter().step_by(13).collect();
        let png = crate::render::render_filmstrip(&env, &some, 320, 240).expect("renders");
        std::fs::write("/tmp/pendulum.png", png.0).expect("writes");
    }
}
