//! Pick-and-place in side view on rapier2d: a gripper carries a box across a table into a marked zone.

use super::{Action, ActionSpace, Color, Env, Scene, Shape, Transition, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

/// Height of the table's top surface, m.
const TABLE_TOP: f32 = 0.0;
/// Half the table's width, m.
const TABLE_HALF_WIDTH: f32 = 0.5;
/// Half the table top's thickness, m.
const TABLE_HALF_THICKNESS: f32 = 0.03;
/// Half the box's side, m.
const BOX_HALF: f32 = 0.04;
/// Mass of the box, kg.
const BOX_MASS: f32 = 0.2;
/// Friction coefficient of the box and the table.
const FRICTION: f32 = 0.8;
const GRAVITY: f32 = 9.81;
/// How far one action moves the gripper, m.
const MOVE_STEP: f32 = 0.05;
/// The gripper's horizontal range, m: the held box stays over the table.
const GRIPPER_X_LIMIT: f32 = 0.42;
/// The gripper's highest position, m.
const GRIPPER_Y_MAX: f32 = 0.55;
/// Fingers hang this far below the palm, m (less than the box's height).
const FINGER_LENGTH: f32 = 0.06;
/// Half a finger's width, m.
const FINGER_HALF_WIDTH: f32 = 0.01;
/// Distance of an open finger's centre from the palm's centre, m. The gap between the
/// fingers, 2·(0.08 − 0.01) = 0.14 m, takes the 0.08 m box with 3 cm to spare either side,
/// more than half a [`MOVE_STEP`], so the gripper can always line up with the box.
const FINGER_OPEN_OFFSET: f32 = 0.08;
/// Half the palm's width, m (spanning both open fingers).
const PALM_HALF_WIDTH: f32 = FINGER_OPEN_OFFSET + FINGER_HALF_WIDTH;
/// Half the palm's height, m.
const PALM_HALF_HEIGHT: f32 = 0.015;
/// Half the width of the target zone marked on the table, m.
const ZONE_HALF_WIDTH: f32 = 0.09;
/// Objects and targets are placed with centres within this distance of the table's middle, m.
const PLACE_RANGE: f32 = 0.4;
/// Smallest distance between the box's and the target's starting centres, m: the box starts
/// wholly outside the zone.
const MIN_START_SEPARATION: f32 = ZONE_HALF_WIDTH + BOX_HALF + 0.04;
/// Range of the gripper's starting height, m.
const START_HEIGHT: (f32, f32) = (0.2, 0.5);
/// Steps per second; one step is 0.1 s, so a 50-step segment is a 5 s clip.
const FPS: f32 = 10.0;
/// Physics steps per action.
const SUBSTEPS: usize = 6;
/// Evaluation time limit (brief: 200 steps).
const MAX_EPISODE_STEPS: usize = 200;
/// A box moving slower than this counts as resting, m/s.
const REST_SPEED: f32 = 0.05;
/// Distances are compared with this slack, m.
const EPS: f32 = 1e-4;
/// The seed's per-step cost and Goal reward (episode_reward).
const STEP_COST: f32 = -1.0;
const GOAL_REWARD: f32 = 100.0;
/// Hidden reward levels per step: an empty gripper pays `EMPTY_LEVEL − d(gripper, box top)
/// − d(box, place)`, a held box `HOLDING_LEVEL − d(box, place)`, a placed box 0. Each stage
/// pays more than every state of the one before at equal box-place distance, so progress
/// always shows in a segment's return and dropping the box on the way costs.
const EMPTY_LEVEL: f32 = -1.0;
const HOLDING_LEVEL: f32 = -0.5;
/// Paid on the first grasp of an episode (once, so re-grasping cannot farm it).
const GRASP_BONUS: f32 = 1.0;
/// Paid on the first success of an episode.
const SUCCESS_BONUS: f32 = 5.0;

/// Number of actions: up, down, left, right.
const ACTIONS: usize = 4;
const UP: usize = PickPlace::UP;
const DOWN: usize = PickPlace::DOWN;
const LEFT: usize = PickPlace::LEFT;
#[cfg(test)]
const RIGHT: usize = PickPlace::RIGHT;

/// The pick-and-place task of the seed "Teaching a Robot New Tasks through Imitation and
/// Feedback" (REFERENCE.md §2, "Graded words") in two dimensions: its action commands up,
/// down, left and right (front and back have no use in a side view) and its Goal reward.
///
/// A kinematic gripper moves over a fixed table; a dynamic box rests on it under gravity and
/// friction; a zone on the table is the target. Grasp and release are automatic, which keeps
/// the seed's four actions: lowering the open gripper onto the box (box between the fingers,
/// palm meeting its top) closes it; lowering the held box onto the table opens it. A held
/// box is made kinematic and carried at the offset it was grasped at.
pub struct PickPlace {
    world: PhysicsWorld,
    gripper: RigidBodyHandle,
    object: RigidBodyHandle,
    target_x: f32,
    /// The held box's offset from the gripper, or `None` when the gripper is open.
    held: Option<[f32; 2]>,
    /// The gripper's position before the last step, for its ghost.
    previous: [f32; 2],
    grasped_once: bool,
    succeeded_once: bool,
}

impl Default for PickPlace {
    fn default() -> Self {
        PickPlace::new()
    }
}

/// Whether a finger spanning `[x0, x1]` (swept, centres) overlaps a box centred at `ox`.
fn finger_hits(x0: f32, x1: f32, ox: f32) -> bool {
    let (lo, hi) = (x0.min(x1), x0.max(x1));
    lo - FINGER_HALF_WIDTH < ox + BOX_HALF - EPS && hi + FINGER_HALF_WIDTH > ox - BOX_HALF + EPS
}

impl PickPlace {
    /// Action index for moving up.
    pub const UP: usize = 0;
    /// Action index for moving down.
    pub const DOWN: usize = 1;
    /// Action index for moving left.
    pub const LEFT: usize = 2;
    /// Action index for moving right.
    pub const RIGHT: usize = 3;

    pub fn new() -> PickPlace {
        PickPlace::build([0.0, 0.3], -0.2, 0.2)
    }

    /// A fresh world with the gripper at `gripper`, the box resting at `object_x` and the
    /// zone centred at `target_x`.
    fn build(gripper: [f32; 2], object_x: f32, target_x: f32) -> PickPlace {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -GRAVITY);
        world.integration_parameters.dt = 1.0 / (FPS * SUBSTEPS as f32);
        let table = world.bodies.insert(
            RigidBodyBuilder::fixed()
                .translation(Vector::new(0.0, TABLE_TOP - TABLE_HALF_THICKNESS)),
        );
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(TABLE_HALF_WIDTH, TABLE_HALF_THICKNESS).friction(FRICTION),
            table,
            &mut world.bodies,
        );
        let object = world.bodies.insert(
            RigidBodyBuilder::dynamic().translation(Vector::new(object_x, TABLE_TOP + BOX_HALF)),
        );
        let side = 2.0 * BOX_HALF;
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(BOX_HALF, BOX_HALF)
                .density(BOX_MASS / (side * side))
                .friction(FRICTION),
            object,
            &mut world.bodies,
        );
        // The gripper has no colliders: its fingers' contacts with the box are the geometric
        // rules of `lowest_height` and `blocked`, so a kinematic finger never flings the box.
        let gripper_body = world.bodies.insert(
            RigidBodyBuilder::kinematic_position_based()
                .translation(Vector::new(gripper[0], gripper[1])),
        );
        PickPlace {
            world,
            gripper: gripper_body,
            object,
            target_x,
            held: None,
            previous: gripper,
            grasped_once: false,
            succeeded_once: false,
        }
    }

    /// Gripper position (palm bottom centre), m.
    pub fn gripper(&self) -> [f32; 2] {
        let p = self.world.bodies[self.gripper].translation();
        [p.x, p.y]
    }

    /// Box centre, m.
    pub fn object(&self) -> [f32; 2] {
        let p = self.world.bodies[self.object].translation();
        [p.x, p.y]
    }

    /// Centre of the target zone on the table, m.
    pub fn target_x(&self) -> f32 {
        self.target_x
    }

    /// Whether the gripper holds the box.
    pub fn holding(&self) -> bool {
        self.held.is_some()
    }

    /// The box rests on the table inside the zone, released: the task is done.
    pub fn placed(&self) -> bool {
        let [ox, oy] = self.object();
        let body = &self.world.bodies[self.object];
        self.held.is_none()
            && (ox - self.target_x).abs() <= ZONE_HALF_WIDTH - BOX_HALF
            && (oy - BOX_HALF - TABLE_TOP).abs() < 0.005
            && body.linvel().length() < REST_SPEED
    }

    /// The lowest the open gripper may go at `gx`: fingertips on the table, a finger on the
    /// box's top, or the palm on the box's top when the box is between the fingers.
    fn lowest_height(&self, gx: f32) -> f32 {
        let [ox, oy] = self.object();
        let top = oy + BOX_HALF;
        let finger_on_box = [-1.0, 1.0]
            .iter()
            .any(|s| finger_hits(gx + s * FINGER_OPEN_OFFSET, gx + s * FINGER_OPEN_OFFSET, ox));
        let mut lowest = TABLE_TOP + FINGER_LENGTH;
        if finger_on_box {
            lowest = lowest.max(top + FINGER_LENGTH);
        } else if (gx - ox).abs() < PALM_HALF_WIDTH + BOX_HALF {
            lowest = lowest.max(top);
        }
        lowest
    }

    /// Whether moving the open gripper sideways from `gx` to `to` at height `gy` would push a
    /// finger into the box's side.
    fn blocked(&self, gx: f32, to: f32, gy: f32) -> bool {
        let [ox, oy] = self.object();
        let beside = gy - FINGER_LENGTH < oy + BOX_HALF - EPS;
        beside
            && [-1.0, 1.0]
                .iter()
                .any(|s| finger_hits(gx + s * FINGER_OPEN_OFFSET, to + s * FINGER_OPEN_OFFSET, ox))
    }

    /// The gripper's position after `action`, and whether it ended a descent on its stop.
    fn target_position(&self, action: usize) -> ([f32; 2], bool) {
        let [gx, gy] = self.gripper();
        let lowest = match self.held {
            // The held box's bottom meets the table.
            Some(offset) => TABLE_TOP + BOX_HALF - offset[1],
            None => self.lowest_height(gx),
        };
        match action {
            UP => ([gx, (gy + MOVE_STEP).min(GRIPPER_Y_MAX)], false),
            DOWN => {
                let y = (gy - MOVE_STEP).max(lowest);
                // Contact is made by this descent, not by pressing on while already down.
                ([gx, y], y <= lowest + EPS && gy > lowest + EPS)
            }
            _ => {
                let dx = if action == LEFT {
                    -MOVE_STEP
                } else {
                    MOVE_STEP
                };
                let x = (gx + dx).clamp(-GRIPPER_X_LIMIT, GRIPPER_X_LIMIT);
                if self.held.is_none() && self.blocked(gx, x, gy) {
                    ([gx, gy], false)
                } else {
                    ([x, gy], false)
                }
            }
        }
    }

    fn distance(a: [f32; 2], b: [f32; 2]) -> f32 {
        (a[0] - b[0]).hypot(a[1] - b[1])
    }

    /// Where the box's centre rests when placed in the middle of the zone.
    fn place(&self) -> [f32; 2] {
        [self.target_x, TABLE_TOP + BOX_HALF]
    }

    /// `[gx, gy, ox, oy, target x, holding, ox − gx, box top − gy, target x − ox]`.
    fn observation(&self) -> Vec<f32> {
        let [gx, gy] = self.gripper();
        let [ox, oy] = self.object();
        vec![
            gx,
            gy,
            ox,
            oy,
            self.target_x,
            if self.holding() { 1.0 } else { 0.0 },
            ox - gx,
            oy + BOX_HALF - gy,
            self.target_x - ox,
        ]
    }
}

impl Env for PickPlace {
    fn id(&self) -> &'static str {
        "pick-place"
    }

    fn observation_dim(&self) -> usize {
        9
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete(ACTIONS)
    }

    fn max_episode_steps(&self) -> usize {
        MAX_EPISODE_STEPS
    }

    fn fps(&self) -> f32 {
        FPS
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let object_x = rng.gen_range(-PLACE_RANGE..PLACE_RANGE);
        let target_x = loop {
            let x = rng.gen_range(-PLACE_RANGE..PLACE_RANGE);
            if (x - object_x).abs() >= MIN_START_SEPARATION {
                break x;
            }
        };
        let gripper = [
            rng.gen_range(-GRIPPER_X_LIMIT..GRIPPER_X_LIMIT),
            rng.gen_range(START_HEIGHT.0..START_HEIGHT.1),
        ];
        *self = PickPlace::build(gripper, object_x, target_x);
        self.observation()
    }

    fn step(&mut self, action: &Action) -> Transition {
        let action = match action {
            Action::Discrete(i) => (*i).min(ACTIONS - 1),
            // Not part of the space: the largest component picks the action.
            Action::Continuous(v) => v
                .iter()
                .enumerate()
                .take(ACTIONS)
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(UP, |(i, _)| i),
        };
        let was_placed = self.placed();
        let start = self.gripper();
        let (end, contact) = self.target_position(action);
        self.previous = start;
        for k in 1..=SUBSTEPS {
            let f = k as f32 / SUBSTEPS as f32;
            let p = Vector::new(
                start[0] + f * (end[0] - start[0]),
                start[1] + f * (end[1] - start[1]),
            );
            self.world.bodies[self.gripper].set_next_kinematic_translation(p);
            if let Some(offset) = self.held {
                let q = p + Vector::new(offset[0], offset[1]);
                self.world.bodies[self.object].set_next_kinematic_translation(q);
            }
            self.world.step();
        }
        let mut reward = 0.0;
        if contact && action == DOWN {
            let body = &mut self.world.bodies[self.object];
            if self.held.is_some() {
                // The held box is lowered onto the table: open and let it rest.
                body.set_body_type(RigidBodyType::Dynamic, true);
                body.set_linvel(Vector::ZERO, true);
                body.set_angvel(0.0, true);
                self.held = None;
            } else {
                let [gx, gy] = end;
                let o = body.translation();
                let between = (o.x - gx).abs() <= FINGER_OPEN_OFFSET - FINGER_HALF_WIDTH - BOX_HALF;
                if between && (o.y + BOX_HALF - gy).abs() < EPS + 1e-3 {
                    body.set_body_type(RigidBodyType::KinematicPositionBased, true);
                    self.held = Some([o.x - gx, o.y - gy]);
                    if !self.grasped_once {
                        self.grasped_once = true;
                        reward += GRASP_BONUS;
                    }
                }
            }
        }
        let placed = self.placed();
        let object = self.object();
        reward += if placed {
            if !self.succeeded_once {
                self.succeeded_once = true;
                SUCCESS_BONUS
            } else {
                0.0
            }
        } else if self.held.is_some() {
            HOLDING_LEVEL - PickPlace::distance(object, self.place())
        } else {
            let top = [object[0], object[1] + BOX_HALF];
            EMPTY_LEVEL
                - PickPlace::distance(self.gripper(), top)
                - PickPlace::distance(object, self.place())
        };
        Transition {
            obs: self.observation(),
            reward,
            episode_reward: if placed && !was_placed {
                GOAL_REWARD
            } else {
                STEP_COST
            },
            terminated: placed,
        }
    }

    /// `[gx, gy, ox, oy, box angle, target x, holding, previous gx, previous gy]`.
    fn render_state(&self) -> Vec<f32> {
        let [gx, gy] = self.gripper();
        let [ox, oy] = self.object();
        let angle = self.world.bodies[self.object].rotation().angle();
        vec![
            gx,
            gy,
            ox,
            oy,
            angle,
            self.target_x,
            if self.holding() { 1.0 } else { 0.0 },
            self.previous[0],
            self.previous[1],
        ]
    }

    fn scene(&self, render_state: &[f32]) -> Scene {
        const SKY: Color = [240, 243, 248];
        const TABLE: Color = [139, 94, 60];
        const ZONE_FILL: Color = [196, 232, 204];
        const ZONE: Color = [34, 150, 74];
        const BOX: Color = [236, 120, 24];
        const GRIPPER: Color = [46, 52, 66];
        const CLOSED: Color = [30, 100, 210];
        const ROD: Color = [140, 146, 160];
        const GHOST: Color = [206, 211, 222];
        let at = |i: usize| render_state.get(i).copied().unwrap_or(0.0);
        let (gx, gy, ox, oy, angle, tx) = (at(0), at(1), at(2), at(3), at(4), at(5));
        let holding = at(6) > 0.5;
        let previous = [at(7), at(8)];
        let view = View {
            x_min: -0.6,
            x_max: 0.6,
            y_min: -0.22,
            y_max: 0.68,
        };
        let mut shapes = Vec::new();
        // Legs, table top, zone: a pale column above the zone and a strong strip on the top.
        for x in [-TABLE_HALF_WIDTH + 0.05, TABLE_HALF_WIDTH - 0.05] {
            shapes.push(Shape::Rect {
                center: [x, (TABLE_TOP + view.y_min) / 2.0],
                half_extents: [0.025, (TABLE_TOP - view.y_min) / 2.0],
                angle: 0.0,
                color: TABLE,
            });
        }
        shapes.extend([
            Shape::Rect {
                center: [tx, TABLE_TOP + 0.1],
                half_extents: [ZONE_HALF_WIDTH, 0.1],
                angle: 0.0,
                color: ZONE_FILL,
            },
            Shape::Rect {
                center: [0.0, TABLE_TOP - TABLE_HALF_THICKNESS],
                half_extents: [TABLE_HALF_WIDTH, TABLE_HALF_THICKNESS],
                angle: 0.0,
                color: TABLE,
            },
            Shape::Rect {
                center: [tx, TABLE_TOP - 0.012],
                half_extents: [ZONE_HALF_WIDTH, 0.012],
                angle: 0.0,
                color: ZONE,
            },
            // The goal flag at the zone's edge.
            Shape::Line {
                from: [tx + ZONE_HALF_WIDTH - 0.008, TABLE_TOP],
                to: [tx + ZONE_HALF_WIDTH - 0.008, TABLE_TOP + 0.2],
                width: 0.016,
                color: ZONE,
            },
            Shape::Rect {
                center: [tx + ZONE_HALF_WIDTH - 0.05, TABLE_TOP + 0.17],
                half_extents: [0.045, 0.03],
                angle: 0.0,
                color: ZONE,
            },
        ]);
        let gripper_shapes = |x: f32, y: f32, finger_xs: [f32; 2], color: Color| {
            let mut parts = vec![
                Shape::Line {
                    from: [x, y + 2.0 * PALM_HALF_HEIGHT],
                    to: [x, view.y_max + 0.1],
                    width: 0.02,
                    color: if color == GHOST { GHOST } else { ROD },
                },
                Shape::Rect {
                    center: [x, y + PALM_HALF_HEIGHT],
                    half_extents: [PALM_HALF_WIDTH, PALM_HALF_HEIGHT],
                    angle: 0.0,
                    color,
                },
            ];
            for fx in finger_xs {
                parts.push(Shape::Rect {
                    center: [fx, y - FINGER_LENGTH / 2.0],
                    half_extents: [FINGER_HALF_WIDTH, FINGER_LENGTH / 2.0],
                    angle: 0.0,
                    color,
                });
            }
            parts
        };
        let open = |x: f32| [x - FINGER_OPEN_OFFSET, x + FINGER_OPEN_OFFSET];
        if (previous[0] - gx).abs() + (previous[1] - gy).abs() > EPS {
            shapes.extend(gripper_shapes(
                previous[0],
                previous[1],
                open(previous[0]),
                GHOST,
            ));
        }
        shapes.push(Shape::Rect {
            center: [ox, oy],
            half_extents: [BOX_HALF, BOX_HALF],
            angle,
            color: BOX,
        });
        let (fingers, color) = if holding {
            let grip = BOX_HALF + FINGER_HALF_WIDTH;
            ([ox - grip, ox + grip], CLOSED)
        } else {
            (open(gx), GRIPPER)
        };
        shapes.extend(gripper_shapes(gx, gy, fingers, color));
        Scene {
            view,
            background: SKY,
            shapes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{frame_size, rasterize};

    /// Above the box, down, grasp, up to clearance, over the zone, down, release.
    fn scripted(env: &PickPlace) -> usize {
        let [gx, gy] = env.gripper();
        let [ox, oy] = env.object();
        let align = MOVE_STEP / 2.0 + EPS;
        if !env.holding() {
            let dx = ox - gx;
            if dx.abs() <= align {
                return DOWN;
            }
            // Fingers clear of the box's top before moving sideways.
            if gy < oy + BOX_HALF + FINGER_LENGTH + EPS {
                return UP;
            }
            return if dx > 0.0 { RIGHT } else { LEFT };
        }
        let dx = env.target_x() - ox;
        if dx.abs() <= align {
            DOWN
        } else if oy - BOX_HALF < TABLE_TOP + 0.05 {
            UP
        } else if dx > 0.0 {
            RIGHT
        } else {
            LEFT
        }
    }

    #[test]
    fn same_seed_same_trajectory() {
        let run = |seed| {
            let mut env = PickPlace::new();
            let mut obs = vec![env.reset(seed)];
            for t in 0..120 {
                let a = if t < 60 {
                    scripted(&env)
                } else {
                    (t / 3) % ACTIONS
                };
                obs.push(env.step(&Action::Discrete(a)).obs);
            }
            obs
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn reset_places_box_and_zone_apart_on_the_table() {
        for seed in 0..100 {
            let mut env = PickPlace::new();
            let obs = env.reset(seed);
            assert_eq!(obs.len(), env.observation_dim());
            let [ox, oy] = env.object();
            assert!((env.target_x() - ox).abs() >= MIN_START_SEPARATION);
            assert!(ox.abs() <= PLACE_RANGE && env.target_x().abs() <= PLACE_RANGE);
            assert!((oy - BOX_HALF).abs() < 1e-6);
            let [_, gy] = env.gripper();
            assert!((START_HEIGHT.0..START_HEIGHT.1).contains(&gy));
            assert!(!env.placed() && !env.holding());
        }
    }

    #[test]
    fn box_rests_on_the_table_under_gravity() {
        let mut env = PickPlace::new();
        env.reset(2);
        let start = env.object();
        for _ in 0..30 {
            env.step(&Action::Discrete(UP));
        }
        let end = env.object();
        assert!((end[0] - start[0]).abs() < 1e-3 && (end[1] - start[1]).abs() < 2e-3);
        // A box let go in the air falls onto the table.
        let body = &mut env.world.bodies[env.object];
        body.set_translation(Vector::new(start[0], 0.3), true);
        for _ in 0..10 {
            env.step(&Action::Discrete(UP));
        }
        let landed = env.object();
        assert!((landed[1] - BOX_HALF).abs() < 3e-3, "{landed:?}");
    }

    #[test]
    fn scripted_policy_places_the_box() {
        for seed in 0..12 {
            let mut env = PickPlace::new();
            env.reset(seed);
            let mut total = 0.0;
            let mut grasped = false;
            let mut steps = 0;
            loop {
                let t = env.step(&Action::Discrete(scripted(&env)));
                steps += 1;
                total += t.episode_reward;
                grasped |= env.holding();
                if t.terminated {
                    assert_eq!(t.episode_reward, GOAL_REWARD);
                    break;
                }
                assert_eq!(t.episode_reward, STEP_COST);
                assert!(steps < MAX_EPISODE_STEPS, "seed {seed} did not finish");
            }
            assert!(grasped);
            assert_eq!(total, GOAL_REWARD + STEP_COST * (steps - 1) as f32);
            let [ox, _] = env.object();
            assert!((ox - env.target_x()).abs() <= ZONE_HALF_WIDTH - BOX_HALF);
            // Staying done pays 0 and stays terminated; the bonuses came once.
            for _ in 0..5 {
                let t = env.step(&Action::Discrete(UP));
                assert_eq!(t.reward, 0.0);
                assert!(t.terminated);
            }
        }
    }

    #[test]
    fn hidden_reward_rises_through_the_stages() {
        let mut env = PickPlace::new();
        env.reset(3);
        let mut rewards = Vec::new();
        let mut holding = Vec::new();
        loop {
            let t = env.step(&Action::Discrete(scripted(&env)));
            rewards.push(t.reward);
            holding.push(env.holding());
            if t.terminated {
                break;
            }
        }
        let grasp = holding.iter().position(|&h| h).expect("the script grasps");
        // Every carrying step pays more than every step before the grasp but the bonus.
        let before = rewards[..grasp].iter().cloned().fold(f32::MIN, f32::max);
        let carrying = &rewards[grasp + 1..rewards.len() - 1];
        assert!(carrying.iter().all(|&r| r > before), "{rewards:?}");
        assert!(rewards[grasp] > GRASP_BONUS - 2.0);
        assert_eq!(*rewards.last().expect("steps"), SUCCESS_BONUS);
        // Carrying pays more per step than reaching for the box.
        let mean = |r: &[f32]| r.iter().sum::<f32>() / r.len() as f32;
        assert!(mean(carrying) > mean(&rewards[..grasp]) + 0.4);
    }

    #[test]
    fn fingers_stop_on_the_box_and_block_sideways() {
        // A finger over the box: the gripper stops with the fingertip on the box's top.
        let mut env = PickPlace::build([0.1 - FINGER_OPEN_OFFSET, 0.3], 0.1, -0.3);
        for _ in 0..10 {
            env.step(&Action::Discrete(DOWN));
        }
        let [_, gy] = env.gripper();
        assert!((gy - (2.0 * BOX_HALF + FINGER_LENGTH)).abs() < 1e-4, "{gy}");
        assert!(!env.holding());
        // Beside the box at fingertip height, moving into it is blocked.
        let mut env = PickPlace::build([0.0, 0.3], 0.2, -0.3);
        for _ in 0..10 {
            env.step(&Action::Discrete(DOWN));
        }
        let [gx, gy] = env.gripper();
        assert!((gy - FINGER_LENGTH).abs() < 1e-4);
        for _ in 0..3 {
            env.step(&Action::Discrete(RIGHT));
        }
        let [gx_after, _] = env.gripper();
        assert!(gx_after - gx < 0.06, "{gx} → {gx_after}");
        assert!(gx_after + FINGER_OPEN_OFFSET + FINGER_HALF_WIDTH <= 0.2 - BOX_HALF + EPS);
        // Over the box, a descent grasps it; lowering it onto the table again releases it.
        let mut env = PickPlace::build([0.21, 0.3], 0.2, -0.3);
        for _ in 0..10 {
            env.step(&Action::Discrete(DOWN));
        }
        assert!(env.holding());
        env.step(&Action::Discrete(UP));
        env.step(&Action::Discrete(LEFT));
        assert!((env.object()[0] - 0.15).abs() < 1e-3 && env.object()[1] > BOX_HALF + 0.04);
        env.step(&Action::Discrete(DOWN));
        assert!(!env.holding());
        assert!(!env.placed());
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
    fn box_zone_and_gripper_are_drawn_where_the_state_says() {
        const BOX: Color = [236, 120, 24];
        const ZONE: Color = [34, 150, 74];
        const GRIPPER: Color = [46, 52, 66];
        const CLOSED: Color = [30, 100, 210];
        let mut env = PickPlace::build([-0.3, 0.4], 0.25, -0.1);
        env.step(&Action::Discrete(UP));
        let scene = env.scene(&env.render_state());
        let (w, h) = frame_size(&scene.view, 320);
        assert_eq!((w, h), (320, 240));
        let frame = rasterize(&scene, w, h, None);
        let [ox, oy] = env.object();
        let (x, y) = pixel_of(&scene.view, w, h, [ox, oy]);
        assert_eq!(frame.pixel(x, y), Some(BOX));
        let (x, y) = pixel_of(&scene.view, w, h, [-0.1, TABLE_TOP - 0.012]);
        assert_eq!(frame.pixel(x, y), Some(ZONE));
        let [gx, gy] = env.gripper();
        let (x, y) = pixel_of(&scene.view, w, h, [gx, gy + PALM_HALF_HEIGHT]);
        assert_eq!(frame.pixel(x, y), Some(GRIPPER));
        // Holding: the box moves with the closed gripper.
        let mut env = PickPlace::build([0.25, 0.3], 0.25, -0.1);
        for _ in 0..6 {
            env.step(&Action::Discrete(DOWN));
        }
        assert!(env.holding());
        for _ in 0..3 {
            env.step(&Action::Discrete(UP));
        }
        let frame = rasterize(&env.scene(&env.render_state()), w, h, None);
        let (x, y) = pixel_of(&scene.view, w, h, [ox, oy]);
        assert_ne!(frame.pixel(x, y), Some(BOX));
        let [ox, oy] = env.object();
        let (x, y) = pixel_of(&scene.view, w, h, [ox, oy]);
        assert_eq!(frame.pixel(x, y), Some(BOX));
        let [gx, gy] = env.gripper();
        let (x, y) = pixel_of(&scene.view, w, h, [gx, gy + PALM_HALF_HEIGHT]);
        assert_eq!(frame.pixel(x, y), Some(CLOSED));
    }
}
