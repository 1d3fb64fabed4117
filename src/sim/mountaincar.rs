//! MountainCar on rapier2d: a car sliding on a prismatic joint under the hill's tangential gravity, the tasks of MountainCar-v0 and MountainCarContinuous-v0.

use super::chain::Chain;
use super::{Action, ActionSpace, Color, Env, Scene, Shape, Transition, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;
use std::collections::VecDeque;

/// Push of MountainCar-v0's engine, in position units per step² (gymnasium `force`).
const FORCE: f32 = 0.001;
/// Push of MountainCarContinuous-v0's engine at full throttle (gymnasium `power`).
const POWER: f32 = 0.0015;
/// Strength of the hill's pull, in position units per step² (gymnasium `gravity`).
const GRAVITY: f32 = 0.0025;
/// Left wall of the valley (gymnasium `min_position`).
const MIN_POSITION: f32 = -1.2;
/// Right end of the track (gymnasium `max_position`).
const MAX_POSITION: f32 = 0.6;
/// Speed limit, position units per step (gymnasium `max_speed`).
const MAX_SPEED: f32 = 0.07;
/// The flag of MountainCar-v0 (gymnasium `goal_position`).
const GOAL_POSITION: f32 = 0.5;
/// The flag of MountainCarContinuous-v0 (gymnasium `goal_position`, 0.45 there).
const GOAL_POSITION_CONTINUOUS: f32 = 0.45;
/// Both tasks start at rest, the position uniform in this range (gymnasium `reset`).
const START_POSITION: std::ops::Range<f32> = -0.6..-0.4;
/// gymnasium's update `x += v` is one unit of time per step.
const DT: f32 = 1.0;
/// With unit mass the hill's pull and the push are accelerations, as gymnasium writes them.
const CAR_MASS: f32 = 1.0;
/// MountainCar-v0's time limit (gymnasium registration).
const MAX_EPISODE_STEPS: usize = 200;
/// MountainCarContinuous-v0's time limit (gymnasium registration).
const MAX_EPISODE_STEPS_CONTINUOUS: usize = 999;
/// MountainCarContinuous-v0's bonus for reaching the flag.
const GOAL_BONUS: f32 = 100.0;
/// MountainCarContinuous-v0's fuel cost per unit of squared throttle.
const ACTION_COST: f32 = 0.1;
/// Feedback episodes of both tasks: 200 steps (6.7 s at 30 fps) give four 50-step segments,
/// each long enough for a swing or two across the valley.
const FEEDBACK_HORIZON: usize = 200;
/// gymnasium renders MountainCar at 30 frames per second.
const FPS: f32 = 30.0;
/// Hidden reward per step while the car is at or past the flag.
const AT_GOAL_REWARD: f32 = 1.0;
/// Steps kept of the car's past positions, for the two ghosts drawn behind it.
const TRAIL_STEPS: usize = 10;

/// The car's height on the hill as gymnasium draws it, `sin(3x)·0.45 + 0.55`.
fn hill_height(x: f32) -> f32 {
    (3.0 * x).sin() * 0.45 + 0.55
}

/// Slope of [`hill_height`].
fn hill_slope(x: f32) -> f32 {
    1.35 * (3.0 * x).cos()
}

/// Potential energy per unit mass of gymnasium's dynamics: its pull `−g·cos(3x)` is `−dU/dx`.
fn potential(x: f32) -> f32 {
    GRAVITY * (3.0 * x).sin() / 3.0
}

/// The car's mechanical energy as a fraction of what it needs to stand at `goal`: 0 at rest
/// at the bottom of the valley, 1 for enough energy to reach the flag.
fn energy_fraction(x: f32, v: f32, goal: f32) -> f32 {
    let rest = -GRAVITY / 3.0;
    let energy = 0.5 * v * v + potential(x);
    ((energy - rest) / (potential(goal) - rest)).clamp(0.0, 1.0)
}

/// gymnasium's MountainCar-v0 (`continuous == false`) or MountainCarContinuous-v0, the car
/// integrated by rapier: one world step of `DT` per env step.
pub struct MountainCar {
    continuous: bool,
    world: PhysicsWorld,
    car: Chain<1>,
    /// The car's positions of the last `TRAIL_STEPS` steps, newest last.
    trail: VecDeque<f32>,
    /// Last step's throttle in `[-1, 1]`, drawn as the exhaust.
    throttle: f32,
}

impl MountainCar {
    /// MountainCar-v0: push left, coast, push right.
    pub fn discrete() -> MountainCar {
        MountainCar::build(false)
    }

    /// MountainCarContinuous-v0: a throttle in `[-1, 1]`.
    pub fn continuous() -> MountainCar {
        MountainCar::build(true)
    }

    fn build(continuous: bool) -> MountainCar {
        let mut world = PhysicsWorld::new();
        // The hill's pull is applied as a force along the track (see `step`).
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = DT;
        // One solver substep: rapier then integrates `v += a·dt; x += v·dt`, gymnasium's update.
        world.integration_parameters.num_solver_iterations = 1;
        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        // No colliders, so the mass is given directly; speeds of a few hundredths would put
        // the car to sleep at rapier's default thresholds.
        let body = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(Vector::ZERO, CAR_MASS, 1.0)),
        );
        // The track's ends are applied after each step (see `step`): rapier's joint limits
        // engage only once violated, which at these step sizes lets the car a step's travel
        // through the wall before pushing it back.
        let track = PrismaticJointBuilder::new(Vector::X);
        let car = Chain::build(&mut world, ground, [body], [track.into()]);
        let mut env = MountainCar {
            continuous,
            world,
            car,
            trail: VecDeque::with_capacity(TRAIL_STEPS + 1),
            throttle: 0.0,
        };
        env.set_state([START_POSITION.start, 0.0]);
        env
    }

    /// Puts the car at gymnasium's state `[position, velocity]`, forgetting its trail.
    pub fn set_state(&mut self, state: [f32; 2]) {
        self.car.set_coordinates(&mut self.world, [state]);
        self.trail.clear();
        self.trail.push_back(state[0]);
        self.throttle = 0.0;
    }

    /// gymnasium's state `[position, velocity]`.
    pub fn state(&self) -> [f32; 2] {
        self.car.coordinates(&self.world)[0]
    }

    fn goal(&self) -> f32 {
        if self.continuous {
            GOAL_POSITION_CONTINUOUS
        } else {
            GOAL_POSITION
        }
    }

    fn restart(&mut self, state: [f32; 2]) -> Vec<f32> {
        // Rebuilding keeps episodes independent of the solver's caches.
        *self = MountainCar::build(self.continuous);
        self.set_state(state);
        state.to_vec()
    }

    /// The action as a throttle in `[-1, 1]`.
    fn throttle(action: &Action) -> f32 {
        match action {
            Action::Discrete(i) => (*i).min(2) as f32 - 1.0,
            Action::Continuous(v) => super::clip_action(v.first().copied().unwrap_or(0.0), 1.0),
        }
    }

    /// The trail's position `steps_back` steps ago, or its oldest.
    fn past(&self, steps_back: usize) -> f32 {
        let i = self.trail.len().saturating_sub(1 + steps_back);
        self.trail.get(i).copied().unwrap_or(0.0)
    }
}

impl Env for MountainCar {
    fn id(&self) -> &'static str {
        if self.continuous {
            "mountaincar-continuous"
        } else {
            "mountaincar"
        }
    }

    fn observation_dim(&self) -> usize {
        2
    }

    fn action_space(&self) -> ActionSpace {
        if self.continuous {
            ActionSpace::Continuous {
                low: vec![-1.0],
                high: vec![1.0],
            }
        } else {
            ActionSpace::Discrete(3)
        }
    }

    fn max_episode_steps(&self) -> usize {
        if self.continuous {
            MAX_EPISODE_STEPS_CONTINUOUS
        } else {
            MAX_EPISODE_STEPS
        }
    }

    fn feedback_horizon(&self) -> usize {
        FEEDBACK_HORIZON
    }

    fn fps(&self) -> f32 {
        FPS
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.restart([rng.gen_range(START_POSITION), 0.0])
    }

    /// Feedback episodes start at rest anywhere left of the flag. From the namesake's start a
    /// 200-step episode of an untrained policy never nears the flag, so neither labels nor
    /// PPO would ever see the goal; from the left hill's top a push right reaches it.
    fn reset_feedback(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.restart([rng.gen_range(MIN_POSITION..self.goal()), 0.0])
    }

    /// Hidden `reward`: `AT_GOAL_REWARD` at or past the flag, else the car's mechanical energy
    /// as a fraction of the flag's, minus one (in `[-1, 0]`); the continuous task also pays
    /// its fuel cost. gymnasium's −1 per step would tie every pair of failing segments;
    /// energy rises as the car learns to swing (energy shaping, as for this task in the
    /// literature), is continuous, so segments rarely tie, and reaches its top only when the
    /// car can make the flag, where staying is worth more than any swing.
    fn step(&mut self, action: &Action) -> Transition {
        let throttle = MountainCar::throttle(action);
        let engine = if self.continuous { POWER } else { FORCE };
        let [x, v] = self.state();
        let pull = -(3.0 * x).cos() * GRAVITY;
        // gymnasium clips the velocity before moving the car: a governor that cuts the net
        // acceleration so the speed after this step is at most MAX_SPEED.
        let acceleration =
            (throttle * engine + pull).clamp((-MAX_SPEED - v) / DT, (MAX_SPEED - v) / DT);
        let body = self
            .world
            .bodies
            .get_mut(self.car_body())
            .expect("the car is in the world");
        body.reset_forces(true);
        body.add_force(Vector::new(acceleration * CAR_MASS, 0.0), true);
        self.world.step();
        let [mut x, mut v] = self.state();
        // gymnasium's ends of the track: clipped; the left one an inelastic wall.
        if x <= MIN_POSITION || x > MAX_POSITION {
            x = x.clamp(MIN_POSITION, MAX_POSITION);
            if x == MIN_POSITION && v < 0.0 {
                v = 0.0;
            }
            self.car.set_coordinates(&mut self.world, [[x, v]]);
        }
        self.throttle = throttle;
        self.trail.push_back(x);
        if self.trail.len() > TRAIL_STEPS + 1 {
            self.trail.pop_front();
        }
        let goal = self.goal();
        let terminated = x >= goal && v >= 0.0;
        let (episode_reward, fuel) = if self.continuous {
            let fuel = ACTION_COST * throttle * throttle;
            let bonus = if terminated { GOAL_BONUS } else { 0.0 };
            (bonus - fuel, fuel)
        } else {
            (-1.0, 0.0)
        };
        let shaped = if x >= goal {
            AT_GOAL_REWARD
        } else {
            energy_fraction(x, v, goal) - 1.0
        };
        Transition {
            obs: vec![x, v],
            reward: shaped - fuel,
            episode_reward,
            terminated,
        }
    }

    /// `[position, throttle, position 5 steps ago, position 10 steps ago]`.
    fn render_state(&self) -> Vec<f32> {
        vec![
            self.state()[0],
            self.throttle,
            self.past(TRAIL_STEPS / 2),
            self.past(TRAIL_STEPS),
        ]
    }

    fn render_state_acting(&self, action: &Action) -> Vec<f32> {
        let mut state = self.render_state();
        state[1] = MountainCar::throttle(action);
        state
    }

    fn scene(&self, render_state: &[f32]) -> Scene {
        let get = |i: usize| render_state.get(i).copied().unwrap_or(0.0);
        let (x, throttle) = (get(0), get(1));
        let mut shapes = hill_shapes();
        shapes.extend(flag_shapes(self.goal()));
        for ghost in [get(3), get(2)] {
            let (p, _, n) = surface_frame(ghost);
            shapes.push(Shape::Circle {
                center: offset(p, n, CAR_LIFT),
                radius: 0.03,
                color: GHOST,
            });
        }
        shapes.extend(car_shapes(x, throttle));
        Scene {
            view: VIEW,
            background: SKY,
            shapes,
        }
    }
}

impl MountainCar {
    fn car_body(&self) -> RigidBodyHandle {
        self.car.links()[0]
    }
}

const SKY: Color = [236, 242, 250];
const GROUND: Color = [196, 222, 170];
const HILL: Color = [70, 110, 50];
const CAR: Color = [40, 70, 150];
const WHEEL: Color = [30, 30, 34];
const POLE: Color = [90, 90, 96];
const FLAG: Color = [240, 190, 30];
const GHOST: Color = [160, 178, 214];
const EXHAUST: Color = [232, 96, 40];
/// The valley from wall to track end with the flag's top, at 4:3.
const VIEW: View = View {
    x_min: -1.25,
    x_max: 0.65,
    y_min: -0.15,
    y_max: 1.275,
};
/// Points of the hill's polyline.
const HILL_POINTS: usize = 96;
/// Width of the hill's outline, metres (≈ 7 px at 320 px).
const HILL_WIDTH: f32 = 0.04;
const CAR_HALF_EXTENTS: [f32; 2] = [0.1, 0.04];
const WHEEL_RADIUS: f32 = 0.028;
/// Height of the car body's centre above the road.
const CAR_LIFT: f32 = HILL_WIDTH / 2.0 + WHEEL_RADIUS + 0.02;

/// The road point at `x`, the unit tangent and the unit normal there.
fn surface_frame(x: f32) -> ([f32; 2], [f32; 2], [f32; 2]) {
    let angle = hill_slope(x).atan();
    let (sin, cos) = angle.sin_cos();
    ([x, hill_height(x)], [cos, sin], [-sin, cos])
}

fn offset(p: [f32; 2], direction: [f32; 2], distance: f32) -> [f32; 2] {
    [
        p[0] + direction[0] * distance,
        p[1] + direction[1] * distance,
    ]
}

/// Ground filled below the hill by overlapping vertical strokes, the road on top, the wall.
fn hill_shapes() -> Vec<Shape> {
    let span = MAX_POSITION - MIN_POSITION;
    let xs: Vec<f32> = (0..HILL_POINTS)
        .map(|i| MIN_POSITION + span * i as f32 / (HILL_POINTS - 1) as f32)
        .collect();
    let spacing = span / (HILL_POINTS - 1) as f32;
    let mut shapes: Vec<Shape> = xs
        .iter()
        .map(|&x| Shape::Line {
            from: [x, VIEW.y_min],
            to: [x, hill_height(x)],
            width: spacing * 1.5,
            color: GROUND,
        })
        .collect();
    shapes.extend(xs.windows(2).map(|w| Shape::Line {
        from: [w[0], hill_height(w[0])],
        to: [w[1], hill_height(w[1])],
        width: HILL_WIDTH,
        color: HILL,
    }));
    shapes.push(Shape::Line {
        from: [MIN_POSITION - 0.02, VIEW.y_min],
        to: [MIN_POSITION - 0.02, hill_height(MIN_POSITION) + 0.15],
        width: HILL_WIDTH,
        color: HILL,
    });
    shapes
}

fn flag_shapes(goal: f32) -> [Shape; 2] {
    let base = hill_height(goal);
    let top = base + 0.2;
    [
        Shape::Line {
            from: [goal, base],
            to: [goal, top],
            width: 0.02,
            color: POLE,
        },
        Shape::Rect {
            center: [goal + 0.05, top - 0.03],
            half_extents: [0.05, 0.03],
            angle: 0.0,
            color: FLAG,
        },
    ]
}

/// The car along the slope at `x`: exhaust behind it while pushing, body, two wheels.
fn car_shapes(x: f32, throttle: f32) -> Vec<Shape> {
    let (p, t, n) = surface_frame(x);
    let angle = t[1].atan2(t[0]);
    let body = offset(p, n, CAR_LIFT);
    let mut shapes = Vec::with_capacity(4);
    if throttle.abs() > 0.05 {
        // Out of the back of the car, as long as the push is strong.
        let length = 0.07 * throttle.abs();
        let back = -throttle.signum() * (CAR_HALF_EXTENTS[0] + length / 2.0);
        shapes.push(Shape::Rect {
            center: offset(body, t, back),
            half_extents: [length / 2.0, 0.018],
            angle,
            color: EXHAUST,
        });
    }
    shapes.push(Shape::Rect {
        center: body,
        half_extents: CAR_HALF_EXTENTS,
        angle,
        color: CAR,
    });
    for side in [-1.0, 1.0] {
        let axle = offset(p, n, HILL_WIDTH / 2.0 + WHEEL_RADIUS);
        shapes.push(Shape::Circle {
            center: offset(axle, t, side * 0.06),
            radius: WHEEL_RADIUS,
            color: WHEEL,
        });
    }
    shapes
}

#[cfg(test)]
mod tests {
    use super::*;

    /// gymnasium's MountainCar update for a throttle in `[-1, 1]` and an engine's strength.
    fn gymnasium_step(state: [f32; 2], throttle: f32, engine: f32) -> [f32; 2] {
        let [x, v] = state;
        let v = (v + throttle * engine - (3.0 * x).cos() * GRAVITY).clamp(-MAX_SPEED, MAX_SPEED);
        let x = (x + v).clamp(MIN_POSITION, MAX_POSITION);
        let v = if x == MIN_POSITION && v < 0.0 { 0.0 } else { v };
        [x, v]
    }

    /// The pixel of world point `p` in a `width × height` frame of `view`.
    fn pixel_of(view: &View, width: u32, height: u32, p: [f32; 2]) -> (u32, u32) {
        let scale = (width as f32 / (view.x_max - view.x_min))
            .min(height as f32 / (view.y_max - view.y_min));
        let cx = (view.x_min + view.x_max) / 2.0;
        let cy = (view.y_min + view.y_max) / 2.0;
        let px = width as f32 / 2.0 + (p[0] - cx) * scale;
        let py = height as f32 / 2.0 - (p[1] - cy) * scale;
        (px as u32, py as u32)
    }

    fn run(env: &mut MountainCar, seed: u64, feedback: bool) -> Vec<Vec<f32>> {
        let mut obs = vec![if feedback {
            env.reset_feedback(seed)
        } else {
            env.reset(seed)
        }];
        for t in 0..150 {
            let action = if env.continuous {
                Action::Continuous(vec![((t as f32) * 0.1).sin() * 1.5])
            } else {
                Action::Discrete(t / 20 % 3)
            };
            obs.push(env.step(&action).obs);
        }
        obs
    }

    #[test]
    fn same_seed_same_trajectory() {
        for mut env in [MountainCar::discrete(), MountainCar::continuous()] {
            for feedback in [false, true] {
                let first = run(&mut env, 7, feedback);
                assert_eq!(first, run(&mut env, 7, feedback));
                assert_ne!(first, run(&mut env, 8, feedback));
            }
        }
    }

    #[test]
    fn starts_at_rest_in_the_valley_as_gymnasium() {
        let mut env = MountainCar::discrete();
        for seed in 0..50 {
            let obs = env.reset(seed);
            assert!(START_POSITION.contains(&obs[0]), "{obs:?}");
            assert_eq!(obs[1], 0.0);
            assert_eq!(env.state().to_vec(), obs);
        }
    }

    /// 600 steps that hit the right end, the speed limit and the left wall: rapier's integration with one substep is gymnasium's update to rounding.
    #[test]
    fn dynamics_match_gymnasium_formula() {
        for (mut env, engine) in [
            (MountainCar::discrete(), FORCE),
            (MountainCar::continuous(), POWER),
        ] {
            env.reset(1);
            let mut reference = env.state();
            let mut previous = env.state();
            let (mut hit_wall, mut hit_limit, mut hit_end) = (false, false, false);
            for t in 0..600 {
                // Push along the motion, swings that grow until the car reaches the right
                // end, then only left, down to the wall.
                let throttle: f32 = if t < 300 && previous[1] > 0.0 {
                    1.0
                } else {
                    -1.0
                };
                let action = if env.continuous {
                    Action::Continuous(vec![throttle])
                } else {
                    Action::Discrete((throttle + 1.0) as usize)
                };
                let obs = env.step(&action).obs;
                // One step from the same state agrees to rounding; the whole trajectory,
                // where rounding compounds over hundreds of steps, to 1e-3.
                let expected = gymnasium_step(previous, throttle, engine);
                reference = gymnasium_step(reference, throttle, engine);
                hit_wall |= expected[0] == MIN_POSITION;
                hit_limit |= expected[1].abs() == MAX_SPEED;
                hit_end |= expected[0] == MAX_POSITION;
                for i in 0..2 {
                    assert!(
                        (obs[i] - expected[i]).abs() < 1e-6,
                        "step {t}: rapier {obs:?} vs gymnasium {expected:?}"
                    );
                    assert!(
                        (obs[i] - reference[i]).abs() < 1e-3,
                        "step {t}: rapier {obs:?} vs gymnasium's trajectory {reference:?}"
                    );
                }
                previous = [obs[0], obs[1]];
            }
            assert!(
                hit_wall && hit_limit && hit_end,
                "the test left a case out: {hit_wall} {hit_limit} {hit_end}"
            );
        }
    }

    #[test]
    fn the_engine_alone_cannot_climb_the_hill() {
        let mut env = MountainCar::discrete();
        env.reset(0);
        for _ in 0..MAX_EPISODE_STEPS {
            assert!(!env.step(&Action::Discrete(2)).terminated);
        }
        assert!(env.state()[0] < 0.0, "{:?}", env.state());
    }

    #[test]
    fn reaching_the_flag_ends_the_episode_and_pays_the_bonus() {
        let mut env = MountainCar::continuous();
        env.set_state([0.44, 0.02]);
        let t = env.step(&Action::Continuous(vec![2.0]));
        assert!(t.terminated);
        assert!((t.episode_reward - (GOAL_BONUS - ACTION_COST)).abs() < 1e-4);
        assert!((t.reward - (AT_GOAL_REWARD - ACTION_COST)).abs() < 1e-4);
        let mut env = MountainCar::discrete();
        env.set_state([0.44, 0.03]);
        let t = env.step(&Action::Discrete(2));
        assert!(!t.terminated, "0.46 is short of MountainCar-v0's flag");
        assert_eq!(t.episode_reward, -1.0);
        let t = env.step(&Action::Discrete(2));
        assert!(t.terminated);
        assert_eq!((t.episode_reward, t.reward), (-1.0, AT_GOAL_REWARD));
    }

    #[test]
    fn hidden_reward_grows_with_the_swing_and_tops_at_the_flag() {
        let mut env = MountainCar::discrete();
        let mut reward_at = |state| {
            env.set_state(state);
            env.step(&Action::Discrete(1)).reward
        };
        let bottom = -std::f32::consts::PI / 6.0;
        let at_rest = reward_at([bottom, 0.0]);
        let swinging = reward_at([bottom, 0.03]);
        let high = reward_at([-1.1, 0.0]);
        let at_goal = reward_at([0.55, 0.0]);
        assert!(at_rest < -0.99, "{at_rest}");
        assert!(at_rest < swinging && swinging < high && high < 0.0);
        assert_eq!(at_goal, AT_GOAL_REWARD);
    }

    /// Segments of a random policy that all miss the flag: the hidden returns of 40 such
    /// 50-step segments are all different, so the oracle teacher never calls a tie.
    #[test]
    fn failing_segments_do_not_tie() {
        let mut env = MountainCar::discrete();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut returns = Vec::new();
        for seed in 0..10 {
            env.reset(seed);
            for _ in 0..4 {
                let segment: f32 = (0..50)
                    .map(|_| env.step(&Action::Discrete(rng.gen_range(0..3))).reward)
                    .sum();
                assert!(segment < 0.0, "a random segment reached the flag");
                returns.push(segment);
            }
        }
        returns.sort_by(f32::total_cmp);
        assert!(returns.windows(2).all(|w| w[1] > w[0]), "{returns:?}");
        // Spread over a few units, against −50 for each under gymnasium's reward.
        assert!(returns[returns.len() - 1] - returns[0] > 3.0, "{returns:?}");
    }

    #[test]
    fn feedback_episodes_start_anywhere_left_of_the_flag() {
        let mut env = MountainCar::discrete();
        let starts: Vec<f32> = (0..200).map(|s| env.reset_feedback(s)[0]).collect();
        assert!(starts
            .iter()
            .all(|x| (MIN_POSITION..GOAL_POSITION).contains(x)));
        assert!(starts.iter().any(|&x| x < -1.0) && starts.iter().any(|&x| x > 0.3));
    }

    #[test]
    fn the_car_is_drawn_where_it_is_on_the_hill() {
        use crate::render::rasterize;
        let env = MountainCar::discrete();
        let (w, h) = (320, 240);
        let car_pixel = |x: f32| {
            let (p, _, n) = surface_frame(x);
            pixel_of(&VIEW, w, h, offset(p, n, CAR_LIFT))
        };
        let bottom = -std::f32::consts::PI / 6.0;
        let frame = rasterize(&env.scene(&[bottom, 0.0, bottom, bottom]), w, h, None);
        let (px, py) = car_pixel(bottom);
        assert_eq!(frame.pixel(px, py), Some(CAR));
        let (fx, fy) = pixel_of(
            &VIEW,
            w,
            h,
            [GOAL_POSITION + 0.05, hill_height(GOAL_POSITION) + 0.17],
        );
        assert_eq!(frame.pixel(fx, fy), Some(FLAG));
        let (gx, gy) = pixel_of(&VIEW, w, h, [bottom, 0.02]);
        assert_eq!(frame.pixel(gx, gy), Some(GROUND));
        let moved = rasterize(&env.scene(&[-1.0, 1.0, bottom, bottom]), w, h, None);
        let (mx, my) = car_pixel(-1.0);
        assert_eq!(moved.pixel(mx, my), Some(CAR));
        assert_ne!(moved.pixel(px, py), Some(CAR));
        // The ghost stays at the bottom, and the exhaust shows the push to the right.
        let ghost = pixel_of(
            &VIEW,
            w,
            h,
            offset(surface_frame(bottom).0, [0.0, 1.0], CAR_LIFT),
        );
        assert_eq!(moved.pixel(ghost.0, ghost.1), Some(GHOST));
        let (p, t, n) = surface_frame(-1.0);
        let exhaust = offset(offset(p, n, CAR_LIFT), t, -CAR_HALF_EXTENTS[0] - 0.03);
        let (ex, ey) = pixel_of(&VIEW, w, h, exhaust);
        assert_eq!(moved.pixel(ex, ey), Some(EXHAUST));
    }

    #[test]
    #[ignore = "writes sample frames to /tmp for a look"]
    fn write_sample_frames() {
        let mut env = MountainCar::discrete();
        env.reset_feedback(3);
        let mut states = vec![env.render_state()];
        for t in 0..120 {
            env.step(&Action::Discrete(if t / 30 % 2 == 0 { 0 } else { 2 }));
            states.push(env.render_state());
        }
        let some: Vec<Vec<f32>> = states.into_iter().step_by(20).collect();
        let png = crate::render::render_filmstrip(&env, &some, 320, 240).expect("renders");
        std::fs::write("/tmp/mountaincar.png", png.0).expect("writes");
    }
}
