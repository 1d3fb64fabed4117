//! `clicker render`: one episode of any task drawn to a clip file, under a random or an experiment's latest policy.

use crate::config::ExperimentConfig;
use crate::domain::ExperimentId;
use crate::learn::Ppo;
use crate::render::{self, MAX_FILMSTRIP_SIDE};
use crate::sim::{self, Action, Env};
use crate::store::{ModelKind, Store};
use anyhow::{bail, ensure, Context, Result};
use rand::SeedableRng;
use serde::Serialize;
use std::path::PathBuf;

/// Who acts in the rendered episode.
#[derive(Debug, Clone, PartialEq)]
pub enum RenderPolicy {
    /// Uniformly random actions.
    Random,
    /// The newest policy checkpoint of an experiment, acting greedily.
    Latest {
        data_dir: PathBuf,
        /// The experiment's id or name, as `clicker export` takes it.
        experiment: String,
    },
}

#[derive(Debug, Clone)]
pub struct RenderOptions {
    /// The task; `None`: cartpole for a random policy, the experiment's for its latest.
    pub env: Option<String>,
    pub seed: u64,
    pub policy: RenderPolicy,
    /// `.gif` for a looping GIF, `.png` for the player's filmstrip (its layout is written
    /// next to it as `FILE.json`).
    pub out: PathBuf,
    /// At most this many env steps; the episode's time limit when `None`.
    pub max_steps: Option<usize>,
    pub width: u32,
}

/// What `clicker render` prints.
#[derive(Debug, Clone, Serialize)]
pub struct RenderReport {
    pub out: PathBuf,
    pub env: String,
    pub policy: String,
    pub steps: usize,
    pub frames: u32,
    pub fps: f32,
    pub bytes: usize,
    /// The namesake's return of the episode shown.
    pub episode_return: f32,
    /// The episode ended by the namesake's termination (not the step limit).
    pub terminated: bool,
    /// A filmstrip could not hold the whole episode, so it (and `episode_return`) stops
    /// at `steps`, before the episode's end.
    pub truncated: bool,
}

/// Runs one evaluation episode from `seed` and writes it as a clip.
pub async fn render_episode(options: RenderOptions) -> Result<RenderReport> {
    let extension = options
        .out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let gif = match extension.as_deref() {
        Some("gif") => true,
        Some("png") => false,
        _ => bail!(
            "--out {} must end in .gif (download) or .png (player filmstrip)",
            options.out.display()
        ),
    };
    ensure!(
        (16..=1920).contains(&options.width),
        "--width must be between 16 and 1920 pixels"
    );
    ensure!(options.max_steps != Some(0), "--steps must be at least 1");
    let (mut env, policy, label) = match &options.policy {
        RenderPolicy::Random => (
            sim::try_make(options.env.as_deref().unwrap_or(crate::config::DEFAULT_ENV))?,
            None,
            "random".to_string(),
        ),
        RenderPolicy::Latest {
            data_dir,
            experiment,
        } => {
            let (env, ppo, version, id) =
                latest_policy(options.env.as_deref(), data_dir, experiment).await?;
            (env, Some(ppo), format!("experiment {id} policy v{version}"))
        }
    };
    let (width, height) = render::frame_size(&env.clip_view(&[env.render_state()]), options.width);
    // A filmstrip holds a bounded number of frames; longer episodes are cut there (and the
    // report says so). A GIF has no such bound.
    let max_frames = ((MAX_FILMSTRIP_SIDE / width) * (MAX_FILMSTRIP_SIDE / height)) as usize;
    let wanted = options.max_steps.unwrap_or(env.max_episode_steps()).max(1);
    let limit = if gif {
        wanted
    } else {
        // One frame is kept for the state the episode ends in (see below).
        wanted
            .min(max_frames.saturating_sub(1) * env.clip_stride().max(1))
            .max(1)
    };
    let space = env.action_space();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(options.seed);
    let mut obs = env.reset(options.seed);
    let mut states = Vec::with_capacity(limit + 1);
    let (mut episode_return, mut terminated) = (0.0, false);
    while states.len() < limit && !terminated {
        let action: Action = match &policy {
            Some(ppo) => ppo.greedy_action(&obs)?,
            None => space.sample(&mut rng),
        };
        states.push(env.render_state_acting(&action));
        let transition = env.step(&action);
        episode_return += transition.episode_reward;
        terminated = transition.terminated;
        obs = transition.obs;
    }
    let steps = states.len();
    let truncated = !terminated && steps < wanted;
    if truncated {
        tracing::warn!(
            steps,
            wanted,
            "the filmstrip holds {steps} steps at this size: the episode was cut there \
             (a .gif, or a smaller --width, shows it all)"
        );
    }
    // The last state shown is the one the episode ended in: a task drawn every k-th step
    // (hopper) holds it until the next frame, which would otherwise skip it and the fall.
    let last = env.render_state();
    let stride = env.clip_stride().max(1);
    while !states.len().is_multiple_of(stride) {
        states.push(last.clone());
    }
    states.push(last);
    let (bytes, meta) = if gif {
        let bytes = render::render_gif(env.as_ref(), &states, width, height)?;
        (
            bytes,
            render::gif_meta(env.as_ref(), &states, width, height),
        )
    } else {
        render::render_filmstrip(env.as_ref(), &states, width, height)?
    };
    std::fs::write(&options.out, &bytes)
        .with_context(|| format!("cannot write {}", options.out.display()))?;
    if !gif {
        let sidecar = PathBuf::from(format!("{}.json", options.out.display()));
        std::fs::write(&sidecar, serde_json::to_vec_pretty(&meta)?)
            .with_context(|| format!("cannot write {}", sidecar.display()))?;
    }
    Ok(RenderReport {
        out: options.out,
        env: env.id().to_string(),
        policy: label,
        steps,
        frames: meta.frames,
        fps: meta.fps,
        bytes: bytes.len(),
        episode_return,
        terminated,
        truncated,
    })
}

/// The task of `experiment` in the database under `data_dir` (which must be `env` when
/// named) and its newest policy checkpoint.
async fn latest_policy(
    env: Option<&str>,
    data_dir: &std::path::Path,
    id_or_name: &str,
) -> Result<(Box<dyn Env>, Ppo, i64, ExperimentId)> {
    ensure!(
        data_dir.join(crate::store::DB_FILE).exists(),
        "no database in {} (pass --data-dir of a server that has run)",
        data_dir.display()
    );
    let store = Store::open_existing(data_dir).await?;
    let row = crate::export::find_experiment(&store, id_or_name).await?;
    let experiment = row.id;
    if let Some(env) = env {
        sim::try_make(env)?;
        ensure!(
            row.env_id == env,
            "experiment {experiment} trains {:?}, not {env:?} (leave out --env to draw its own task)",
            row.env_id,
        );
    }
    let env = sim::try_make(&row.env_id)?;
    let config: ExperimentConfig = serde_json::from_str(&row.config_json)
        .with_context(|| format!("experiment {experiment} has an invalid config"))?;
    // The rule as the learner applies it (with both kinds, a stored `tamer` shapes r̂).
    let combination = config
        .applied_combination()
        .unwrap_or(config.evaluative.combination);
    ensure!(
        !(config.feedback.wants_presses() && combination.acts_on_h()),
        "experiment {experiment}'s agent acts on Ĥ (rule {}), not on PPO's policy alone, which \
         is all `render` draws: watch it act on /watch, and its evaluations on the dashboard",
        combination.name()
    );
    let checkpoint = store
        .latest_model(experiment, ModelKind::Checkpoint)
        .await?
        .with_context(|| format!("experiment {experiment} has no policy checkpoint yet"))?;
    store.close().await;
    let learner = crate::worker::learner_config(&row.env_id, &config)
        .map_err(|e| anyhow::anyhow!("experiment {experiment}: {e}"))?;
    let ppo = Ppo::from_bytes(
        env.observation_dim(),
        env.action_space(),
        learner.ppo,
        config.seed,
        &checkpoint.weights,
    )?;
    Ok((env, ppo, checkpoint.version, experiment))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::ClipMeta;

    fn options(out: PathBuf, policy: RenderPolicy) -> RenderOptions {
        RenderOptions {
            env: Some("pendulum".into()),
            seed: 4,
            policy,
            out,
            max_steps: Some(40),
            width: 160,
        }
    }

    #[tokio::test]
    async fn a_random_episode_is_written_as_a_filmstrip_with_its_layout_or_a_gif() {
        let dir = tempfile::tempdir().expect("temp dir");
        let png = dir.path().join("clip.png");
        let report = render_episode(options(png.clone(), RenderPolicy::Random))
            .await
            .expect("renders");
        assert_eq!((report.steps, report.frames), (40, 41));
        let meta: ClipMeta = serde_json::from_slice(
            &std::fs::read(dir.path().join("clip.png.json")).expect("layout written"),
        )
        .expect("layout parses");
        let image = image::open(&png).expect("png decodes");
        assert_eq!(
            (image.width(), image.height()),
            (meta.columns * meta.width, meta.rows * meta.height)
        );
        let gif = dir.path().join("clip.gif");
        render_episode(options(gif.clone(), RenderPolicy::Random))
            .await
            .expect("renders");
        assert!(std::fs::read(&gif)
            .expect("gif written")
            .starts_with(b"GIF89a"));
    }

    /// Hopper is drawn every 4th step: the state it fell in is still the last frame.
    #[tokio::test]
    async fn a_strided_clip_ends_on_the_state_the_episode_ended_in() {
        let dir = tempfile::tempdir().expect("temp dir");
        let mut hopper = options(dir.path().join("fall.gif"), RenderPolicy::Random);
        hopper.env = Some("hopper".into());
        hopper.seed = 1;
        hopper.max_steps = None;
        let report = render_episode(hopper).await.expect("renders");
        assert!(report.terminated, "{report:?}");
        assert_ne!(report.steps % 4, 0, "a fall between frames: {report:?}");
        assert_eq!(
            report.frames as usize,
            report.steps.div_ceil(4) + 1,
            "{report:?}"
        );
    }

    #[tokio::test]
    async fn bad_requests_say_what_is_wrong() {
        let dir = tempfile::tempdir().expect("temp dir");
        let err = render_episode(options(dir.path().join("x.mp4"), RenderPolicy::Random))
            .await
            .expect_err("mp4 is not written");
        assert!(err.to_string().contains(".gif"), "{err}");
        let latest = RenderPolicy::Latest {
            data_dir: dir.path().to_path_buf(),
            experiment: "1".into(),
        };
        let err = render_episode(options(dir.path().join("x.gif"), latest))
            .await
            .expect_err("no database");
        assert!(err.to_string().contains("no database"), "{err}");
        let mut unknown = options(dir.path().join("x.gif"), RenderPolicy::Random);
        unknown.env = Some("nope".into());
        let err = render_episode(unknown).await.expect_err("unknown env");
        assert!(err.to_string().contains("known:"), "{err}");
        // A filmstrip cut at its size still fits: the last frame was one too many.
        for (env, seed, width) in [("hopper", 2621, 1822), ("mountaincar", 0, 1920)] {
            let mut wide = options(dir.path().join("wide.png"), RenderPolicy::Random);
            wide.env = Some(env.into());
            wide.seed = seed;
            wide.width = width;
            wide.max_steps = None;
            render_episode(wide).await.expect(env);
        }
        let mut none = options(dir.path().join("x.gif"), RenderPolicy::Random);
        none.max_steps = Some(0);
        let err = render_episode(none).await.expect_err("no steps");
        assert!(err.to_string().contains("--steps"), "{err}");
    }

    #[tokio::test]
    async fn the_latest_policy_is_of_the_experiments_task_and_only_where_ppo_acts_alone() {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = Store::open(dir.path()).await.expect("store");
        let tamer = ExperimentConfig {
            feedback: crate::config::FeedbackMode::Evaluative,
            ..ExperimentConfig::default()
        };
        for (name, config) in [("pairs", ExperimentConfig::default()), ("presses", tamer)] {
            store
                .create_experiment(&crate::store::NewExperiment {
                    name: name.into(),
                    env_id: "mountaincar".into(),
                    config_json: serde_json::to_string(&config).expect("json"),
                })
                .await
                .expect("experiment");
        }
        store.close().await;
        let render = |experiment: &str, env: Option<&str>| {
            let mut options = options(
                dir.path().join("x.gif"),
                RenderPolicy::Latest {
                    data_dir: dir.path().to_path_buf(),
                    experiment: experiment.to_string(),
                },
            );
            options.env = env.map(str::to_string);
            render_episode(options)
        };
        // Without --env the experiment's own task is drawn: here it has no checkpoint yet.
        let err = render("1", None).await.expect_err("no checkpoint");
        assert!(
            err.to_string().contains("no policy checkpoint yet"),
            "{err}"
        );
        let err = render("1", Some("pendulum"))
            .await
            .expect_err("another task");
        assert!(
            err.to_string()
                .contains("trains \"mountaincar\", not \"pendulum\""),
            "{err}"
        );
        // A TAMER agent acts on Ĥ: its PPO weights (untrained) are not the agent. Named
        // by its name as `clicker export` takes it.
        let err = render("presses", None).await.expect_err("acts on Ĥ");
        assert!(
            err.to_string()
                .contains("experiment 2's agent acts on Ĥ (rule tamer)"),
            "{err}"
        );
        let err = render("nobody", None)
            .await
            .expect_err("no such experiment");
        assert!(err.to_string().contains("1 (pairs), 2 (presses)"), "{err}");
    }
}
