//! Environments on rapier2d behind one `Env` trait, their spaces, a registry by id, and scenes to draw.

mod acrobot;
mod cartpole;
mod chain;
mod hopper;
mod mountaincar;
mod pendulum;
mod pickplace;
mod reacher;
mod scene;

pub use acrobot::Acrobot;
pub use cartpole::CartPole;
pub use hopper::Hopper;
pub use mountaincar::MountainCar;
pub use pendulum::Pendulum;
pub use pickplace::PickPlace;
pub use reacher::Reacher;
pub use scene::{Color, Scene, Shape, View};

/// What an agent may do in an environment.
#[derive(Debug, Clone, PartialEq)]
pub enum ActionSpace {
    /// `n` mutually exclusive actions, numbered `0..n`.
    Discrete(usize),
    /// A box of real vectors; each component clipped to `[low[i], high[i]]`.
    Continuous { low: Vec<f32>, high: Vec<f32> },
}

impl ActionSpace {
    /// Width of an action once encoded for a network (one-hot for discrete spaces).
    pub fn encoded_dim(&self) -> usize {
        match self {
            ActionSpace::Discrete(n) => *n,
            ActionSpace::Continuous { low, .. } => low.len(),
        }
    }

    /// A stored action (see [`Action::to_stored`]) as the environment applies it:
    /// continuous components clipped to the box (non-finite ones to 0).
    pub fn clip_stored(&self, stored: &[f32]) -> Vec<f32> {
        match self {
            ActionSpace::Continuous { low, high } => stored
                .iter()
                .zip(low.iter().zip(high))
                .map(|(x, (l, h))| if x.is_finite() { x.clamp(*l, *h) } else { 0.0 })
                .collect(),
            ActionSpace::Discrete(_) => stored.to_vec(),
        }
    }

    /// An action drawn uniformly from the space (a random policy).
    pub fn sample(&self, rng: &mut impl rand::Rng) -> Action {
        match self {
            ActionSpace::Discrete(n) => Action::Discrete(rng.gen_range(0..(*n).max(1))),
            ActionSpace::Continuous { low, high } => Action::Continuous(
                low.iter()
                    .zip(high)
                    .map(|(l, h)| if l < h { rng.gen_range(*l..=*h) } else { *l })
                    .collect(),
            ),
        }
    }

    /// Appends the network encoding of a stored action (see [`Action::to_stored`]) to `out`.
    pub fn encode_stored(&self, stored: &[f32], out: &mut Vec<f32>) {
        match self {
            ActionSpace::Discrete(n) => {
                let index = stored.first().copied().unwrap_or(0.0) as usize;
                out.extend((0..*n).map(|i| if i == index { 1.0 } else { 0.0 }));
            }
            ActionSpace::Continuous { .. } => out.extend_from_slice(stored),
        }
    }
}

/// One action, in the form of its space.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    Discrete(usize),
    Continuous(Vec<f32>),
}

impl Action {
    /// The action as a flat vector for storage: the index for discrete actions.
    pub fn to_stored(&self) -> Vec<f32> {
        match self {
            Action::Discrete(i) => vec![*i as f32],
            Action::Continuous(v) => v.clone(),
        }
    }
}

/// What one step of an environment produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// Observation after the step.
    pub obs: Vec<f32>,
    /// Hidden true reward of the fixed-horizon task that feedback rollouts run
    /// (CartPole: 1 while the state is in the success region). Never shown to learners.
    pub reward: f32,
    /// Reward of the gymnasium namesake, summed until `terminated` for evaluation returns.
    pub episode_reward: f32,
    /// The namesake's termination condition holds: evaluation episodes end here,
    /// feedback rollouts carry on to the fixed horizon.
    pub terminated: bool,
}

/// A simulated task. Same seed, same actions ⇒ same trajectory.
pub trait Env: Send {
    /// Registry id, e.g. `"cartpole"`.
    fn id(&self) -> &'static str;
    /// Length of an observation vector.
    fn observation_dim(&self) -> usize;
    fn action_space(&self) -> ActionSpace;
    /// Episode length of the namesake task: the evaluation time limit.
    fn max_episode_steps(&self) -> usize;
    /// Fixed length of the episodes that feedback and training rollouts run (no early
    /// termination). Defaults to the evaluation's length; a task whose failures are
    /// absorbing may choose shorter episodes so that most segments are not all failure.
    fn feedback_horizon(&self) -> usize {
        self.max_episode_steps()
    }
    /// Steps per second of simulated time.
    fn fps(&self) -> f32;
    /// Env steps per clip frame: a task simulated faster than a person can follow (hopper,
    /// 125 steps/s) shows every k-th step. Clips play in real time at `fps / clip_stride`.
    fn clip_stride(&self) -> usize {
        1
    }
    /// Starts a new episode from `seed`, as the namesake task does; returns the first observation.
    fn reset(&mut self, seed: u64) -> Vec<f32>;
    /// Starts a feedback episode: by default as [`Env::reset`]; a task whose short feedback
    /// episodes would never show some states may start them from a wider distribution.
    fn reset_feedback(&mut self, seed: u64) -> Vec<f32> {
        self.reset(seed)
    }
    /// Advances one step. Continuous actions are clipped to the space.
    fn step(&mut self, action: &Action) -> Transition;
    /// A compact vector from which [`Env::scene`] redraws the current frame.
    fn render_state(&self) -> Vec<f32>;
    /// The current frame's render state with `action`, the one about to be taken in it,
    /// drawn (an engine's exhaust, a torque arrow): a frame shows its state and the action
    /// chosen there, as a segment pairs them and a trainer's press judges them. By default
    /// the state alone; [`Env::render_state`] after a step draws the action just applied.
    fn render_state_acting(&self, action: &Action) -> Vec<f32> {
        let _ = action;
        self.render_state()
    }
    /// The shapes to draw for a stored render state, with the env's camera for that state.
    fn scene(&self, render_state: &[f32]) -> Scene;
    /// The one camera every frame of a clip is drawn with, so motion reads against a still
    /// background and both clips of a pair share a framing. Default: the first frame's view
    /// (a fixed camera); a task that travels (hopper) anchors it where the clip starts.
    fn clip_view(&self, render_states: &[Vec<f32>]) -> View {
        let first = render_states.first().map_or(&[][..], |s| &s[..]);
        self.scene(first).view
    }
}

/// A continuous action's component clipped to `[-limit, limit]`; a non-finite one (a
/// policy or a client that diverged) reads as 0, as `f32::clamp` would pass NaN through
/// and poison the physics for the rest of the episode.
pub(crate) fn clip_action(value: f32, limit: f32) -> f32 {
    if value.is_finite() {
        value.clamp(-limit, limit)
    } else {
        0.0
    }
}

/// `angle` in `[-π, π)` (gymnasium's `wrap` / `angle_normalize`): hinge coordinates
/// accumulate whole turns, and a pole or link is where it was after a full turn.
pub(crate) fn wrap_angle(angle: f32) -> f32 {
    use std::f32::consts::PI;
    (angle + PI).rem_euclid(2.0 * PI) - PI
}

/// Ids of every registered environment.
pub const ENV_IDS: &[&str] = &[
    "cartpole",
    "mountaincar",
    "mountaincar-continuous",
    "pendulum",
    "acrobot",
    "reacher",
    "pick-place",
    "hopper",
    "hopper-backflip",
];

/// An environment id that is not in the registry; the message lists the known ones.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown environment {0:?}; known: {known}", known = ENV_IDS.join(", "))]
pub struct UnknownEnv(pub String);

/// The environment id of experiments whose environment lives in the client: Clicker runs no
/// simulation or training for them, it queues the segments the client uploads.
pub const EXTERNAL_ENV: &str = "external";

/// Builds a fresh environment by registry id, or says which ids exist.
pub fn try_make(id: &str) -> Result<Box<dyn Env>, UnknownEnv> {
    make(id).ok_or_else(|| UnknownEnv(id.to_string()))
}

/// Builds a fresh environment by registry id, or `None` for an unknown id.
pub fn make(id: &str) -> Option<Box<dyn Env>> {
    match id {
        "cartpole" => Some(Box::new(CartPole::new())),
        "reacher" => Some(Box::new(Reacher::new())),
        "pick-place" => Some(Box::new(PickPlace::new())),
        "mountaincar" => Some(Box::new(MountainCar::discrete())),
        "mountaincar-continuous" => Some(Box::new(MountainCar::continuous())),
        "pendulum" => Some(Box::new(Pendulum::new())),
        "acrobot" => Some(Box::new(Acrobot::new())),
        "hopper" => Some(Box::new(Hopper::new())),
        "hopper-backflip" => Some(Box::new(Hopper::backflip())),
        _ => None,
    }
}

#[cfg(test)]
mod registry_tests {
    use super::*;

    /// Every registered id builds an env that reports that id, replays a seed exactly, and
    /// draws a scene for its first state.
    #[test]
    fn every_registered_env_is_deterministic_and_drawable() {
        for id in ENV_IDS {
            let run = |seed| {
                let mut env = make(id).expect("registered ids build");
                assert_eq!(env.id(), *id);
                let mut trace = vec![env.reset(seed)];
                let space = env.action_space();
                for t in 0..30 {
                    let action = match &space {
                        ActionSpace::Discrete(n) => Action::Discrete(t % n),
                        ActionSpace::Continuous { low, high } => Action::Continuous(
                            low.iter()
                                .zip(high)
                                .map(|(l, h)| if t % 3 == 0 { *l } else { *h })
                                .collect(),
                        ),
                    };
                    let tr = env.step(&action);
                    assert_eq!(tr.obs.len(), env.observation_dim(), "{id}");
                    assert!(tr.obs.iter().all(|x| x.is_finite()), "{id}: {:?}", tr.obs);
                    trace.push(tr.obs);
                }
                let scene = env.scene(&env.render_state());
                assert!(!scene.shapes.is_empty(), "{id} draws nothing");
                trace
            };
            assert_eq!(run(5), run(5), "{id} is not deterministic");
            assert_ne!(run(5), run(6), "{id} ignores its seed");
        }
        assert!(make("no-such-env").is_none());
    }

    /// A frame draws the action chosen in it (the exhaust, the torque arrow), the one its
    /// segment pairs with its state, not the one that led there; stepping applies it.
    #[test]
    fn a_frame_draws_the_action_taken_in_it() {
        for (id, action, slot, drawn) in [
            ("mountaincar", Action::Discrete(2), 1, 1.0),
            (
                "mountaincar-continuous",
                Action::Continuous(vec![0.5]),
                1,
                0.5,
            ),
            ("pendulum", Action::Continuous(vec![1.5]), 1, 1.5),
            ("acrobot", Action::Discrete(0), 2, -1.0),
        ] {
            let mut env = make(id).expect("registered ids build");
            env.reset(0);
            let before = env.render_state();
            let acting = env.render_state_acting(&action);
            assert_eq!(acting[slot], drawn, "{id}");
            for (i, (a, b)) in acting.iter().zip(&before).enumerate() {
                if i != slot {
                    assert_eq!(a, b, "{id}: slot {i} is the state's");
                }
            }
            env.step(&action);
            assert_eq!(env.render_state()[slot], drawn, "{id}: the action applied");
        }
    }

    /// A diverged policy's NaN or infinite action is no push at all: the episode goes on
    /// with finite states and rewards (`f32::clamp` passes NaN through).
    #[test]
    fn a_non_finite_action_is_applied_as_zero() {
        for id in ENV_IDS {
            let mut env = make(id).expect("registered ids build");
            let ActionSpace::Continuous { low, .. } = env.action_space() else {
                continue;
            };
            env.reset(1);
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let tr = env.step(&Action::Continuous(vec![bad; low.len()]));
                assert!(
                    tr.obs.iter().all(|x| x.is_finite()),
                    "{id} {bad}: {:?}",
                    tr.obs
                );
                assert!(
                    tr.reward.is_finite() && tr.episode_reward.is_finite(),
                    "{id} {bad}"
                );
            }
        }
    }

    #[test]
    fn stored_actions_are_clipped_to_the_box_as_applied() {
        let space = ActionSpace::Continuous {
            low: vec![-1.0, 0.0],
            high: vec![1.0, 2.0],
        };
        assert_eq!(space.clip_stored(&[3.0, -1.0]), vec![1.0, 0.0]);
        assert_eq!(space.clip_stored(&[f32::NAN, 1.5]), vec![0.0, 1.5]);
        assert_eq!(ActionSpace::Discrete(3).clip_stored(&[2.0]), vec![2.0]);
    }
}
