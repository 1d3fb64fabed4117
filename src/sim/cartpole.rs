//! CartPole on rapier2d: a cart on a prismatic joint, a pole on a revolute joint, the task of CartPole-v1.

use super::{Action, ActionSpace, Color, Env, Scene, Shape, Transition, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

const GRAVITY: f32 = 9.8;
const CART_MASS: f32 = 1.0;
const POLE_MASS: f32 = 0.1;
/// Half the pole's length, as gymnasium's `length`.
const POLE_HALF_LENGTH: f32 = 0.5;
const FORCE_MAG: f32 = 10.0;
const TAU: f32 = 0.02;
const THETA_THRESHOLD: f32 = 12.0 * std::f32::consts::PI / 180.0;
const X_THRESHOLD: f32 = 2.4;
/// End stops of the track, just beyond the success region, so fixed-horizon rollouts stay
/// on screen and the camera can stay close enough for a phone.
const TRACK_LIMIT: f32 = 2.7;
const MAX_EPISODE_STEPS: usize = 500;
/// Feedback rollouts run 2 s episodes. Once the pole is down it stays down, so in 500-step
/// episodes a failing policy spends ~96 % of its steps hanging: nearly every pair of
/// segments ties, and PPO learns to exploit r̂ on hanging states instead of balancing.
/// With 100 steps every episode gives two segments, one from the start. Measured with the
/// oracle and 100 labels: seeds 0-4 all reach 500 at 100 steps; at 200 steps seed 2
/// stayed at 61; at 500 steps seeds 0 and 1 learnt to drop the pole (return 9).
const FEEDBACK_HORIZON: usize = 100;
/// Half-width of the feedback episodes' starting positions, in metres.
const FEEDBACK_X_SPREAD: f32 = 1.6;

/// gymnasium's CartPole-v1 dynamics simulated by rapier's reduced-coordinate multibody solver.
pub struct CartPole {
    world: PhysicsWorld,
    cart: RigidBodyHandle,
    pole: RigidBodyHandle,
    joint: MultibodyJointHandle,
}

impl Default for CartPole {
    fn default() -> Self {
        CartPole::new()
    }
}

impl CartPole {
    pub fn new() -> CartPole {
        let mut cartpole = CartPole::build();
        cartpole.set_state([0.0; 4]);
        cartpole
    }

    fn build() -> CartPole {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -GRAVITY);
        world.integration_parameters.dt = TAU;
        // One solver pass per step: gymnasium integrates one Euler step of TAU, and rapier's
        // default four substeps cost 4× the time (most of an env step) for no closer match.
        world.integration_parameters.num_solver_iterations = 1;
        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        // No colliders: the cart and pole never touch anything, so the mass is given directly.
        let cart = world.bodies.insert(
            RigidBodyBuilder::dynamic().additional_mass_properties(MassProperties::new(
                Vector::ZERO,
                CART_MASS,
                1.0,
            )),
        );
        let pole_length = 2.0 * POLE_HALF_LENGTH;
        // A uniform rod pivoting at its lower end; the body's origin is the pivot.
        let pole_inertia = POLE_MASS * pole_length * pole_length / 12.0;
        let pole = world
            .bodies
            .insert(
                RigidBodyBuilder::dynamic().additional_mass_properties(MassProperties::new(
                    Vector::new(0.0, POLE_HALF_LENGTH),
                    POLE_MASS,
                    pole_inertia,
                )),
            );
        let track = PrismaticJointBuilder::new(Vector::X).limits([-TRACK_LIMIT, TRACK_LIMIT]);
        let joint = world
            .multibody_joints
            .insert(ground, cart, track, true)
            .expect("the ground-cart joint forms a tree");
        world
            .multibody_joints
            .insert(cart, pole, RevoluteJointBuilder::new(), true)
            .expect("the cart-pole joint forms a tree");
        // Rapier damps revolute joints by default; CartPole-v1 has no friction at all.
        if let Some((multibody, _)) = world.multibody_joints.get_mut(joint) {
            multibody.damping_mut().fill(0.0);
        }
        CartPole {
            world,
            cart,
            pole,
            joint,
        }
    }

    /// Sets gymnasium's state `[x, x_dot, theta, theta_dot]` (theta > 0 leans right).
    pub fn set_state(&mut self, state: [f32; 4]) {
        let [x, x_dot, theta, theta_dot] = state;
        let joints = &mut self.world.multibody_joints;
        let (Some(cart_link), Some(pole_link)) = (
            joints.rigid_body_link(self.cart).copied(),
            joints.rigid_body_link(self.pole).copied(),
        ) else {
            return;
        };
        let Some((multibody, _)) = joints.get_mut(self.joint) else {
            return;
        };
        // Generalised coordinates: the cart's slide and the pole's counter-clockwise angle,
        // at each link's offset in the multibody's degrees of freedom.
        let slide = super::chain::link_dof(multibody, cart_link.id);
        let hinge = super::chain::link_dof(multibody, pole_link.id);
        let (Some((slide, slide_now)), Some((hinge, hinge_now))) = (slide, hinge) else {
            return;
        };
        let mut displacement = vec![0.0; multibody.ndofs()];
        displacement[slide] = x - slide_now;
        displacement[hinge] = -theta - hinge_now;
        multibody.apply_displacements(&displacement);
        let mut velocity = multibody.generalized_velocity_mut();
        velocity.fill(0.0);
        velocity[slide] = x_dot;
        velocity[hinge] = -theta_dot;
        multibody.forward_kinematics(&self.world.bodies, false);
        multibody.update_rigid_bodies(&mut self.world.bodies, false);
    }

    /// gymnasium's state `[x, x_dot, theta, theta_dot]`, read from the reduced coordinates.
    pub fn state(&self) -> [f32; 4] {
        let joints = &self.world.multibody_joints;
        let links = (
            joints.rigid_body_link(self.cart),
            joints.rigid_body_link(self.pole),
        );
        let (Some(cart_link), Some(pole_link)) = links else {
            return [0.0; 4];
        };
        let Some((multibody, _)) = joints.get(self.joint) else {
            return [0.0; 4];
        };
        let (Some((slide, x)), Some((hinge, angle))) = (
            super::chain::link_dof(multibody, cart_link.id),
            super::chain::link_dof(multibody, pole_link.id),
        ) else {
            return [0.0; 4];
        };
        let velocity = multibody.generalized_velocity();
        [
            x,
            velocity[slide],
            super::wrap_angle(-angle),
            -velocity[hinge],
        ]
    }

    fn in_success_region(state: &[f32; 4]) -> bool {
        state[0].abs() <= X_THRESHOLD && state[2].abs() <= THETA_THRESHOLD
    }
}

impl Env for CartPole {
    fn id(&self) -> &'static str {
        "cartpole"
    }

    fn observation_dim(&self) -> usize {
        4
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete(2)
    }

    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }

    fn feedback_horizon(&self) -> usize {
        FEEDBACK_HORIZON
    }

    fn fps(&self) -> f32 {
        1.0 / TAU
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Rebuilding keeps episodes independent of the solver's warm-start caches.
        *self = CartPole::build();
        let state: [f32; 4] = std::array::from_fn(|_| rng.gen_range(-0.05..0.05));
        self.set_state(state);
        state.to_vec()
    }

    /// Feedback episodes start anywhere on the middle of the track (|x| ≤ FEEDBACK_X_SPREAD),
    /// the rest as CartPole-v1: in 2 s episodes from x ≈ 0 the cart never drifts far, so
    /// neither labels nor PPO would learn to keep it away from the track's ends.
    fn reset_feedback(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        *self = CartPole::build();
        let mut state: [f32; 4] = std::array::from_fn(|_| rng.gen_range(-0.05..0.05));
        state[0] = rng.gen_range(-FEEDBACK_X_SPREAD..FEEDBACK_X_SPREAD);
        self.set_state(state);
        state.to_vec()
    }

    fn step(&mut self, action: &Action) -> Transition {
        let push = match action {
            Action::Discrete(1) => FORCE_MAG,
            Action::Discrete(_) => -FORCE_MAG,
            Action::Continuous(v) => {
                super::clip_action(v.first().copied().unwrap_or(0.0), 1.0) * FORCE_MAG
            }
        };
        let cart = &mut self.world.bodies[self.cart];
        cart.reset_forces(true);
        cart.add_force(Vector::new(push, 0.0), true);
        self.world.step();
        let state = self.state();
        let in_region = CartPole::in_success_region(&state);
        Transition {
            obs: state.to_vec(),
            reward: if in_region { 1.0 } else { 0.0 },
            episode_reward: 1.0,
            terminated: !in_region,
        }
    }

    fn render_state(&self) -> Vec<f32> {
        let s = self.state();
        vec![s[0], s[2]]
    }

    fn scene(&self, render_state: &[f32]) -> Scene {
        const SKY: Color = [246, 247, 251];
        const TRACK: Color = [120, 126, 140];
        const LIMIT: Color = [214, 84, 84];
        const CART: Color = [40, 70, 140];
        const POLE: Color = [226, 150, 40];
        const AXLE: Color = [30, 30, 30];
        let x = render_state.first().copied().unwrap_or(0.0);
        let theta = render_state.get(1).copied().unwrap_or(0.0);
        let pole_length = 2.0 * POLE_HALF_LENGTH;
        let tip = [x + pole_length * theta.sin(), pole_length * theta.cos()];
        let mut shapes = vec![Shape::Line {
            from: [-TRACK_LIMIT - 0.2, -0.16],
            to: [TRACK_LIMIT + 0.2, -0.16],
            width: 0.04,
            color: TRACK,
        }];
        // Marks at the edges of the success region.
        for edge in [-X_THRESHOLD, X_THRESHOLD] {
            shapes.push(Shape::Line {
                from: [edge, -0.28],
                to: [edge, -0.04],
                width: 0.04,
                color: LIMIT,
            });
        }
        shapes.extend([
            Shape::Rect {
                center: [x, 0.0],
                half_extents: [0.25, 0.14],
                angle: 0.0,
                color: CART,
            },
            Shape::Line {
                from: [x, 0.0],
                to: tip,
                width: 0.08,
                color: POLE,
            },
            Shape::Circle {
                center: [x, 0.0],
                radius: 0.05,
                color: AXLE,
            },
        ]);
        Scene {
            view: View {
                x_min: -TRACK_LIMIT - 0.3,
                x_max: TRACK_LIMIT + 0.3,
                y_min: -1.2,
                y_max: 1.25,
            },
            background: SKY,
            shapes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// gymnasium's CartPole-v1 Euler step, for comparing the rapier simulation against.
    fn gymnasium_step(s: [f32; 4], force: f32) -> [f32; 4] {
        let [x, x_dot, theta, theta_dot] = s;
        let total_mass = CART_MASS + POLE_MASS;
        let polemass_length = POLE_MASS * POLE_HALF_LENGTH;
        let (sin, cos) = theta.sin_cos();
        let temp = (force + polemass_length * theta_dot * theta_dot * sin) / total_mass;
        let theta_acc = (GRAVITY * sin - cos * temp)
            / (POLE_HALF_LENGTH * (4.0 / 3.0 - POLE_MASS * cos * cos / total_mass));
        let x_acc = temp - polemass_length * theta_acc * cos / total_mass;
        // Semi-implicit Euler, as rapier integrates.
        let x_dot = x_dot + TAU * x_acc;
        let theta_dot = theta_dot + TAU * theta_acc;
        [x + TAU * x_dot, x_dot, theta + TAU * theta_dot, theta_dot]
    }

    #[test]
    fn same_seed_same_trajectory() {
        let run = |seed| {
            let mut env = CartPole::new();
            let mut obs = vec![env.reset(seed)];
            for t in 0..200 {
                obs.push(env.step(&Action::Discrete(t % 3 % 2)).obs);
            }
            obs
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn reset_state_is_read_back_exactly_enough() {
        let mut env = CartPole::new();
        let obs = env.reset(3);
        let state = env.state();
        for (a, b) in obs.iter().zip(state) {
            assert!((a - b).abs() < 1e-5, "{obs:?} vs {state:?}");
        }
    }

    #[test]
    /// 40 steps from a tilted, moving start with alternating pushes, until the pole is
    /// ~35° over: the integrators differ (rapier solves the multibody implicitly), so the
    /// states agree to a few per cent, not exactly.
    fn dynamics_match_gymnasium_equations() {
        let mut env = CartPole::new();
        let start = [0.1, -0.2, 0.05, 0.3];
        env.set_state(start);
        let mut reference = start;
        for t in 0..40 {
            let action = if t % 4 < 2 { 1 } else { 0 };
            let force = if action == 1 { FORCE_MAG } else { -FORCE_MAG };
            env.step(&Action::Discrete(action));
            reference = gymnasium_step(reference, force);
        }
        let got = env.state();
        for i in 0..4 {
            assert!(
                (got[i] - reference[i]).abs() < 0.02 + 0.05 * reference[i].abs(),
                "component {i}: rapier {got:?} vs equations {reference:?}"
            );
        }
    }

    #[test]
    fn unpushed_pole_falls_and_ends_the_episode() {
        let mut env = CartPole::new();
        env.set_state([0.0, 0.0, 0.05, 0.0]);
        let mut steps = 0;
        loop {
            // Alternate pushes so the cart stays near the middle while the pole falls.
            let t = env.step(&Action::Discrete(steps % 2));
            steps += 1;
            if t.terminated {
                assert_eq!(t.reward, 0.0);
                break;
            }
            assert_eq!(t.reward, 1.0);
            assert!(steps < 200, "the pole never fell");
        }
        assert!(env.state()[2] > THETA_THRESHOLD);
    }
}
