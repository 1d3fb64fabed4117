//! The `clicker` command: parse the command line and call the library.

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use clicker::bench::{
    self, ClipBenchOptions, Credit, EvaluativeBench, LearnBenchOptions, RlBenchOptions, Rule,
};
use clicker::bench_serve::ServeBenchOptions;
use clicker::config::{Config, FileConfig};
use clicker::export::{run_export, ExportFormat, ExportOptions, ExportRecords};
use clicker::inspect::{render_episode, RenderOptions, RenderPolicy};
use clicker::learn::feedback_run::LatePresses;
use clicker::learn::Teacher;
use clicker::logging::LogFormat;
use clicker::oracle::{run_oracle, OracleOptions, OracleTeacher};
use clicker::App;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

// Training allocates and frees many mid-sized tensors; glibc's malloc hands those to mmap
// and back, and the page faults cost a fifth of a learning run's time. mimalloc reuses them.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "clicker",
    version = clicker::VERSION,
    about = "Train RL agents from crowdsourced human feedback",
    // `clicker --data-dir X serve` would otherwise drop the flags given before the
    // subcommand and serve (or export, or back up) ./data instead, silently.
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: ServeArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the labelling pages, the API and the workers (the default).
    Serve(ServeArgs),
    /// Print benchmark figures as JSON.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Run a simulated teacher that labels through the REST API.
    Oracle(OracleArgs),
    /// Draw one episode of a task to a clip file (GIF, or the player's PNG filmstrip).
    Render(RenderArgs),
    /// Write every label of an experiment, with both segments' true returns, as JSON Lines or
    /// CSV (or, with --presses, every good / bad press).
    Export(ExportArgs),
    /// Write a consistent copy of the database to a new file, while the server runs.
    Backup(BackupArgs),
}

#[derive(Args)]
struct BackupArgs {
    /// The file to write; it must not exist yet. Restore by putting it in an empty data
    /// directory as clicker.db, with the server stopped (or delete the old clicker.db-wal
    /// and clicker.db-shm first).
    #[arg(long)]
    out: PathBuf,
    /// Data directory of the database to copy.
    #[arg(long, env = "CLICKER_DATA_DIR", default_value = "data")]
    data_dir: PathBuf,
}

/// `clicker backup`: `VACUUM INTO` through the store, then one JSON line of what the copy holds.
async fn backup(args: BackupArgs) -> anyhow::Result<()> {
    let db = args.data_dir.join(clicker::store::DB_FILE);
    anyhow::ensure!(
        db.exists(),
        "no database at {}: nothing to back up",
        db.display()
    );
    let store = clicker::store::Store::open_any_schema(&args.data_dir)
        .await
        .with_context(|| format!("cannot open the database in {}", args.data_dir.display()))?;
    let report = store.backup_to(&args.out).await;
    store.close().await;
    let report = report?;
    anyhow::ensure!(
        report.check == "ok",
        "the copy failed its check ({}), so nothing was written to {}",
        report.check,
        report.path.display()
    );
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

#[derive(Args)]
struct ExportArgs {
    /// The experiment's id or name.
    #[arg(long)]
    experiment: String,
    /// jsonl (one JSON object per line) | csv (with a header line)
    #[arg(long, default_value = "jsonl")]
    format: String,
    /// Data directory of the server whose labels to export.
    #[arg(long, env = "CLICKER_DATA_DIR", default_value = "data")]
    data_dir: PathBuf,
    /// Output file [default: standard output].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Export the good / bad presses given on /watch instead of the labels.
    #[arg(long, conflicts_with = "watch_clips")]
    presses: bool,
    /// Export the watch clips the presses were given on (policy and Ĥ versions, rate,
    /// segments) instead of the labels.
    #[arg(long)]
    watch_clips: bool,
}

#[derive(Args)]
struct RenderArgs {
    /// The task [default: cartpole; with `--policy latest`, the experiment's].
    #[arg(long)]
    env: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// random | latest (the newest checkpoint of --experiment in --data-dir)
    #[arg(long, default_value = "random")]
    policy: String,
    /// Output file: .gif, or .png for the player's filmstrip (layout in FILE.json).
    #[arg(long)]
    out: PathBuf,
    /// Data directory of the server whose policy `latest` reads.
    #[arg(long, env = "CLICKER_DATA_DIR", default_value = "data")]
    data_dir: PathBuf,
    /// The experiment whose policy `latest` draws: its id or name.
    #[arg(long, default_value = "1")]
    experiment: String,
    /// At most this many env steps [default: the episode's time limit].
    #[arg(long)]
    steps: Option<usize>,
    /// Frame width in pixels; the height follows the camera.
    #[arg(long, default_value_t = 320)]
    width: u32,
}

#[derive(Args, Clone, Default)]
struct ServeArgs {
    /// Address to listen on, IP:port or host:port [default: 127.0.0.1:3000].
    #[arg(long, env = "CLICKER_BIND", value_parser = clicker::config::parse_bind)]
    bind: Option<SocketAddr>,
    /// Directory of the SQLite file and clip cache [default: ./data].
    #[arg(long, env = "CLICKER_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// Admin token; generated and printed when unset.
    #[arg(long, env = "CLICKER_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: Option<String>,
    /// Environment of the default experiment made on first run [default: cartpole].
    #[arg(long, env = "CLICKER_ENV")]
    env: Option<String>,
    /// A TOML file of settings (flags and CLICKER_* variables override it).
    #[arg(long, env = "CLICKER_CONFIG")]
    config: Option<PathBuf>,
    /// Log lines as text (for people) or json (one object per line, for log collectors) [default: text].
    #[arg(long, env = "CLICKER_LOG_FORMAT", value_parser = ["text", "json"])]
    log_format: Option<String>,
    /// A file holding the admin token (read at start; e.g. systemd's LoadCredential=).
    #[arg(long, env = "CLICKER_ADMIN_TOKEN_FILE", conflicts_with = "admin_token")]
    admin_token_file: Option<PathBuf>,
    /// Where participants reach the server behind a reverse proxy, e.g.
    /// https://study.example.org: join URLs, the cross-origin check and Secure cookies use it.
    #[arg(long, env = "CLICKER_PUBLIC_URL", value_parser = clicker::config::parse_public_url)]
    public_url: Option<clicker::config::PublicUrl>,
    /// Reverse proxies whose X-Forwarded-For names the client (rate limits and logs then see
    /// each client's address; their connections are not capped per address), e.g.
    /// 127.0.0.1,::1 [default: none].
    #[arg(long, env = "CLICKER_TRUSTED_PROXIES")]
    trusted_proxies: Option<String>,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Learning from simulated feedback: pairs through HTTP (a simulated teacher labels, the
    /// worker learns); evaluative presses (and both) in memory with the worker's learner.
    Learn(LearnArgs),
    /// Drawing and encoding clips: time and size per clip.
    Clips {
        #[arg(long, default_value = "cartpole")]
        env: String,
        /// Clip length in seconds of simulated time.
        #[arg(long, default_value_t = 1.5)]
        seconds: f32,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        /// Different clips to render; figures are medians.
        #[arg(long, default_value_t = 30)]
        clips: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON line (the only output format; kept for scripts).
        #[arg(long)]
        json: bool,
    },
    /// Load: the server with the default experiment training, N simulated trainers over
    /// loopback HTTP (next task, label, repeat); throughput, latency, errors, lost labels.
    Serve {
        #[arg(long, default_value_t = 200)]
        trainers: usize,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        #[arg(long, default_value = "cartpole")]
        env: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Labels (with `--feedback evaluative`: batches of 4 presses) per second offered by
        /// all trainers together, each paced evenly; without it every trainer asks again as
        /// soon as it is answered (the server's ceiling).
        #[arg(long)]
        rate: Option<f64>,
        /// `pairs`: trainers label pairs; `evaluative`: the default experiment takes presses
        /// and trainers post batches of presses on /watch clips.
        #[arg(long, default_value = "pairs", value_parser = ["pairs", "evaluative"])]
        feedback: String,
        /// With `--feedback evaluative`: the default experiment's watch quota in seconds, so
        /// each request also counts the trainer's time watched (86400: never met in a run).
        #[arg(long)]
        watch_quota_seconds: Option<f64>,
        /// Print one JSON line (the only output format; kept for scripts).
        #[arg(long)]
        json: bool,
    },
    /// PPO alone on the environment's true reward: training speed and return.
    Rl {
        #[arg(long, default_value = "cartpole")]
        env: String,
        /// Which reward PPO trains on; only the true reward is a baseline.
        #[arg(long, default_value = "true", value_parser = ["true"])]
        reward: String,
        /// Env steps of training [default: the environment's PPO budget].
        #[arg(long)]
        steps: Option<usize>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Override a PPO setting, `name=value` with CleanRL's names; repeatable.
        #[arg(long = "set", value_name = "NAME=VALUE")]
        overrides: Vec<String>,
        /// Print one JSON line (the only output format; kept for scripts).
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct LearnArgs {
    #[arg(long, default_value = "cartpole")]
    env: String,
    /// pairs (through HTTP) | evaluative | both (in memory)
    #[arg(long, default_value = "pairs")]
    feedback: String,
    /// Pair labels (pairs, both) or presses (evaluative).
    #[arg(long, default_value_t = 100)]
    labels: usize,
    /// Presses, with --feedback both [default: --labels].
    #[arg(long)]
    presses: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// PPO budget in env steps [default: the environment's].
    #[arg(long)]
    timesteps: Option<u64>,
    /// Override a learned-reward PPO setting, `name=value` with CleanRL's names; repeatable.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    ppo: Vec<String>,
    /// Override a reward-model setting, `name=value` (e.g. `use_actions=false`); repeatable.
    #[arg(long = "reward-set", value_name = "NAME=VALUE")]
    reward: Vec<String>,
    /// The pair teacher: oracle | stochastic | myopic | mistake | skip | equal
    #[arg(long, default_value = "oracle")]
    teacher: String,
    /// How Ĥ is combined: tamer | reward_shaping | action_biasing | control_sharing |
    /// q_augmentation | policy_shaping [default: tamer for evaluative, reward_shaping for
    /// both].
    #[arg(long)]
    rule: Option<String>,
    /// How a press's credit spreads over 4.0-0.2 s before it: uniform | gamma [default: the
    /// env's, gamma on cartpole and mountaincar, uniform elsewhere].
    #[arg(long)]
    credit: Option<String>,
    /// Playback rate of watched clips [default: the env's, 1 on cartpole, else real time].
    #[arg(long, allow_negative_numbers = true)]
    watch_fps: Option<f32>,
    /// Seconds per watched clip [default: 8].
    #[arg(long, allow_negative_numbers = true)]
    watch_seconds: Option<f32>,
    /// β, the weight of Ĥ (constant, or its start with --beta-decay) [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    beta: Option<f32>,
    /// β falls linearly from --beta to 0 over PPO's budget instead of staying constant.
    #[arg(long)]
    beta_decay: bool,
    /// SABL: learn the trainer's feedback rates and read silence as a weak label.
    #[arg(long)]
    sabl: bool,
    /// TAMER+RL on the MDP reward: PPO trains on the env's reward plus β·Ĥ (evaluative only).
    #[arg(long)]
    env_reward: bool,
    /// With --feedback both: every press first (TAMER acting on Ĥ), then PPO starts from
    /// Ĥ's policy and learns from r̂ + β·Ĥ as the pairs come. Discrete actions only.
    #[arg(long)]
    presses_first: bool,
    /// The simulated trainer's presses after a clip's end: lost | spill (they land on the
    /// next clip and credit runs back into the clip before, as the server credits /watch's
    /// presses) | spill-cut (they land on the next clip, credit cut at its first frame)
    /// [default: lost].
    #[arg(long)]
    late_presses: Option<String>,
    /// Print one JSON line (the only output format; kept for scripts).
    #[arg(long)]
    json: bool,
}

impl LearnArgs {
    fn into_options(self) -> anyhow::Result<LearnBenchOptions> {
        let feedback = bench::parse_feedback(&self.feedback)?;
        let teacher = Teacher::parse(&self.teacher).map_err(|e| anyhow::anyhow!(e))?;
        let given = self.presses.is_some()
            || self.rule.is_some()
            || self.credit.is_some()
            || self.watch_fps.is_some()
            || self.watch_seconds.is_some()
            || self.beta.is_some()
            || self.beta_decay
            || self.sabl
            || self.env_reward
            || self.presses_first
            || self.late_presses.is_some();
        let evaluative = if feedback.wants_presses() || given {
            let defaults = EvaluativeBench::default();
            Some(EvaluativeBench {
                presses: self.presses,
                rule: self.rule.as_deref().map(Rule::parse).transpose()?,
                credit: self.credit.as_deref().map(Credit::parse).transpose()?,
                watch_fps: self.watch_fps,
                watch_seconds: self.watch_seconds.unwrap_or(defaults.watch_seconds),
                beta: self.beta.unwrap_or(defaults.beta),
                beta_decay: self.beta_decay,
                sabl: self.sabl,
                env_reward: self.env_reward,
                presses_first: self.presses_first,
                late_presses: self
                    .late_presses
                    .as_deref()
                    .map(LatePresses::parse)
                    .transpose()
                    .map_err(|e| anyhow::anyhow!(e))?
                    .unwrap_or_default(),
            })
        } else {
            None
        };
        Ok(LearnBenchOptions {
            env: self.env,
            labels: self.labels,
            seed: self.seed,
            total_timesteps: self.timesteps,
            ppo: self.ppo,
            reward: self.reward,
            teacher,
            feedback,
            evaluative,
        })
    }
}

#[derive(Args)]
struct OracleArgs {
    #[arg(long, default_value = "http://127.0.0.1:3000")]
    url: String,
    #[arg(long, env = "CLICKER_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: String,
    /// oracle | stochastic | myopic | mistake | skip | equal (pairs) | evaluative (good / bad
    /// presses on /watch clips, judged against an expert trained on the true reward)
    #[arg(long, default_value = "oracle")]
    teacher: String,
    /// Only label this experiment's tasks (or watch its clips).
    #[arg(long)]
    experiment: Option<i64>,
    /// Stop after this many labels (presses for evaluative).
    #[arg(long)]
    labels: Option<usize>,
    /// Stop after this many seconds without a task.
    #[arg(long)]
    idle_exit_s: Option<u64>,
    /// Pause before each answer, in milliseconds.
    #[arg(long, default_value_t = 0)]
    delay_ms: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluative: presses the reaction delay pushes past a clip's end land on the next
    /// clip (naming the clip before, as /watch does for a person) instead of being lost.
    #[arg(long)]
    spill: bool,
    /// Evaluative: watch each clip for as long as it plays, sending presses every second as
    /// /watch does (a person's pace: an 8 s clip takes 8 s), instead of as fast as it can.
    #[arg(long)]
    real_time: bool,
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            // The chain of causes on one line, without a backtrace: these are users' errors.
            eprintln!("error: {}", error_chain(&error));
            std::process::ExitCode::FAILURE
        }
    }
}

/// An error and its causes as `a: b: c`, a cause left out where the text before already
/// ends with it (sqlx's errors repeat their source: "disk I/O error: disk I/O error").
fn error_chain(error: &anyhow::Error) -> String {
    let mut text = error.to_string();
    for cause in error.chain().skip(1) {
        let cause = cause.to_string();
        if !text.ends_with(&cause) {
            text.push_str(": ");
            text.push_str(&cause);
        }
    }
    text
}

/// Keeps the server's memory in 4 KiB pages. With transparent huge pages (most distributions
/// enable them) the kernel backed mimalloc's heap with 2 MiB pages and kept refilling them:
/// a soak of the default experiment at 20,000 labels held a median 163 MB against 111 MB
/// without (137 against 85 MB idle after a restart). The benchmarks keep them.
fn no_transparent_huge_pages() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: prctl with PR_SET_THP_DISABLE takes plain integers and touches no memory.
        let done = unsafe { libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0) };
        if done != 0 {
            tracing::debug!("cannot turn transparent huge pages off");
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let quiet = matches!(
        cli.command,
        Some(Command::Bench(_) | Command::Render(_) | Command::Export(_))
    );
    let log_format = match &cli.command {
        Some(Command::Serve(args)) => args.log_format.as_ref(),
        _ => None,
    }
    .or(cli.serve.log_format.as_ref())
    .map(|f| LogFormat::parse(f))
    .transpose()
    .map_err(|e| anyhow::anyhow!(e))?
    .unwrap_or_default();
    clicker::logging::init(log_format, quiet);
    if matches!(cli.command, None | Some(Command::Serve(_))) {
        no_transparent_huge_pages();
    }
    clicker::learn::pin_compute_threads();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        match cli.command {
            None => serve(cli.serve).await,
            Some(Command::Serve(args)) => serve(args).await,
            Some(Command::Bench(BenchCommand::Learn(args))) => {
                let report = bench::learn(args.into_options()?).await?;
                println!("{}", serde_json::to_string(&report)?);
                Ok(())
            }
            Some(Command::Bench(BenchCommand::Rl {
                env,
                steps,
                seed,
                overrides,
                ..
            })) => {
                print_blocking(move || {
                    bench::rl(RlBenchOptions {
                        env,
                        steps,
                        seed,
                        overrides,
                    })
                })
                .await
            }
            Some(Command::Bench(BenchCommand::Clips {
                env,
                seconds,
                width,
                height,
                clips,
                seed,
                ..
            })) => {
                print_blocking(move || {
                    bench::clips(ClipBenchOptions {
                        env,
                        seconds,
                        width,
                        height,
                        clips,
                        seed,
                    })
                })
                .await
            }
            Some(Command::Bench(BenchCommand::Serve {
                trainers,
                seconds,
                env,
                seed,
                rate,
                feedback,
                watch_quota_seconds,
                ..
            })) => {
                let feedback = if feedback == "evaluative" {
                    clicker::config::FeedbackMode::Evaluative
                } else {
                    clicker::config::FeedbackMode::Pairs
                };
                let report = clicker::bench_serve::serve(ServeBenchOptions {
                    trainers,
                    seconds,
                    env,
                    seed,
                    rate,
                    feedback,
                    watch_quota_seconds,
                })
                .await?;
                println!("{}", serde_json::to_string(&report)?);
                Ok(())
            }
            Some(Command::Oracle(args)) => oracle(args).await,
            Some(Command::Export(args)) => export(args).await,
            Some(Command::Backup(args)) => backup(args).await,
            Some(Command::Render(args)) => {
                let policy = match args.policy.as_str() {
                    "random" => RenderPolicy::Random,
                    "latest" => RenderPolicy::Latest {
                        data_dir: args.data_dir,
                        experiment: args.experiment,
                    },
                    other => anyhow::bail!("--policy must be random or latest, not {other:?}"),
                };
                let report = render_episode(RenderOptions {
                    env: args.env,
                    seed: args.seed,
                    policy,
                    out: args.out,
                    max_steps: args.steps,
                    width: args.width,
                })
                .await?;
                println!("{}", serde_json::to_string(&report)?);
                Ok(())
            }
        }
    })
}

/// Runs CPU-bound work off the async threads and prints its report as one JSON line.
async fn print_blocking<T: serde::Serialize + Send + 'static>(
    work: impl FnOnce() -> anyhow::Result<T> + Send + 'static,
) -> anyhow::Result<()> {
    let report = tokio::task::spawn_blocking(work).await??;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

fn server_config(args: ServeArgs) -> anyhow::Result<Config> {
    let mut config = Config::default();
    if let Some(path) = &args.config {
        FileConfig::read(path)?.apply(&mut config)?;
    }
    FileConfig::from_env(|name| std::env::var(name).ok())?.apply(&mut config)?;
    // Flags and CLICKER_* variables are the last layer, laid on the same way as the file.
    FileConfig {
        bind: args.bind,
        data_dir: args.data_dir,
        admin_token: args.admin_token,
        default_env: args.env,
        admin_token_file: args.admin_token_file,
        public_url: args.public_url,
        trusted_proxies: args
            .trusted_proxies
            .as_deref()
            .map(clicker::config::parse_trusted_proxies)
            .transpose()
            .map_err(|e| anyhow::anyhow!("--trusted-proxies: {e}"))?,
        ..FileConfig::default()
    }
    .apply(&mut config)?;
    Ok(config)
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let app = App::start(server_config(args)?).await?;
    let url = app.url();
    // Behind a proxy the links to hand out are the public ones.
    let public = app
        .state
        .config
        .public_url
        .as_ref()
        .map_or_else(|| url.clone(), |u| u.origin());
    let reached = if public == url {
        String::new()
    } else {
        format!(" (reached at {public})")
    };
    clicker::logging::announce(
        &format!(
            "Clicker is serving on {url}{reached} — label at {public}/label, dashboard at \
             {public}/admin"
        ),
        serde_json::json!({"listening": url, "public_url": public}),
    );
    app.serve_until(shutdown_signal()).await
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    // A closed terminal or ssh session (and logrotate's `kill -HUP`) sends SIGHUP, whose
    // default kills at once like `kill -9`: shut down as cleanly as on SIGTERM instead.
    #[cfg(unix)]
    let hangup = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    #[cfg(not(unix))]
    let hangup = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = terminate => {}, _ = hangup => {} }
}

async fn export(args: ExportArgs) -> anyhow::Result<()> {
    let format = ExportFormat::parse(&args.format).map_err(|e| anyhow::anyhow!(e))?;
    let to_stdout = args.out.is_none();
    let report = run_export(ExportOptions {
        data_dir: args.data_dir,
        experiment: args.experiment,
        format,
        out: args.out,
        records: if args.presses {
            ExportRecords::Presses
        } else if args.watch_clips {
            ExportRecords::WatchClips
        } else {
            ExportRecords::Labels
        },
    })
    .await?;
    let line = serde_json::to_string(&report)?;
    // Standard output carries the labels themselves unless --out was given.
    if to_stdout {
        eprintln!("{line}");
    } else {
        println!("{line}");
    }
    Ok(())
}

async fn oracle(args: OracleArgs) -> anyhow::Result<()> {
    let teacher = OracleTeacher::parse(&args.teacher).map_err(|e| anyhow::anyhow!(e))?;
    // Ctrl-C or SIGTERM ends the run after the label in hand, and its report is printed;
    // a second one ends it at once.
    let stop = Arc::new(AtomicBool::new(false));
    tokio::spawn({
        let stop = stop.clone();
        async move {
            shutdown_signal().await;
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
            eprintln!("stopping after the label in hand (again to stop at once)");
            shutdown_signal().await;
            std::process::exit(130);
        }
    });
    let report = run_oracle(
        OracleOptions {
            url: args.url,
            admin_token: args.admin_token,
            teacher,
            experiment: args.experiment,
            max_labels: args.labels,
            idle_timeout: args.idle_exit_s.map(Duration::from_secs),
            delay: Duration::from_millis(args.delay_ms),
            seed: args.seed,
            expert: None,
            spill: args.spill,
            real_time: args.real_time,
        },
        stop,
    )
    .await
    .context("the oracle stopped")?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_error_chain_says_each_cause_once() {
        let io = std::io::Error::other("disk I/O error");
        let repeated = anyhow::Error::new(sqlx::Error::Io(io)).context("cannot open the database");
        assert_eq!(
            error_chain(&repeated),
            "cannot open the database: error communicating with database: disk I/O error"
        );
        let distinct = anyhow::anyhow!("no such file")
            .context("the config file")
            .context("start");
        assert_eq!(
            error_chain(&distinct),
            "start: the config file: no such file"
        );
    }
}
