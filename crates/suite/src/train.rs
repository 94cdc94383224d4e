//! What every training run shares, whatever the algorithm: its arguments, the manifest's
//! common fields, the resume checks, and the progress display.

use std::io::IsTerminal;
use std::path::PathBuf;

use gym::TaskId;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;

use crate::protocol::{EVAL_EPISODES, EVAL_EVERY_ENV_STEPS};
use crate::run_dir::read_manifest;
use crate::{Result, SuiteError};

/// The algorithms a run can train.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algo {
    Tdmpc,
    Sac,
}

impl Algo {
    pub const ALL: [Algo; 2] = [Algo::Tdmpc, Algo::Sac];

    pub fn name(self) -> &'static str {
        match self {
            Algo::Tdmpc => "tdmpc",
            Algo::Sac => "sac",
        }
    }

    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|a| a.name() == name)
            .ok_or_else(|| SuiteError::Invalid(format!("unknown algorithm {name:?}: use tdmpc or sac")))
    }
}

/// Run (or resume) one training run; returns the final evaluation's mean return.
pub fn train(args: &TrainArgs) -> Result<f64> {
    match args.algo {
        Algo::Tdmpc => crate::tdmpc_run::train(args),
        Algo::Sac => crate::sac_run::train(args),
    }
}

/// What one training run is.
#[derive(Debug, Clone)]
pub struct TrainArgs {
    pub suite: String,
    pub algo: Algo,
    pub task: TaskId,
    pub seed: u64,
    pub env_steps: u64,
    pub eval_every: u64,
    pub eval_episodes: usize,
    /// Evaluation episodes run side by side (1 = one after another; same results either way).
    pub eval_envs: usize,
    pub overrides: Vec<(String, String)>,
    pub threads: usize,
    /// Where TD-MPC's networks live (SAC runs SB3 on the CPU).
    pub device: tch::Device,
    pub out: PathBuf,
}

impl TrainArgs {
    pub fn new(algo: Algo, task: TaskId, seed: u64, env_steps: u64, out: PathBuf) -> Self {
        TrainArgs {
            suite: "train".into(),
            algo,
            task,
            seed,
            env_steps,
            eval_every: EVAL_EVERY_ENV_STEPS,
            eval_episodes: EVAL_EPISODES,
            eval_envs: EVAL_EPISODES,
            overrides: Vec::new(),
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            device: tch::Device::Cpu,
            out,
        }
    }
}

/// `cpu`, `cuda` or `cuda:N`, checked against what libtorch sees.
pub fn parse_device(text: &str) -> Result<tch::Device> {
    let device = match text.trim() {
        "cpu" => return Ok(tch::Device::Cpu),
        "cuda" => tch::Device::Cuda(0),
        other => match other.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
            Some(n) => tch::Device::Cuda(n),
            None => return Err(SuiteError::Invalid(format!("--device {other:?}: use cpu, cuda or cuda:N"))),
        },
    };
    let count = tch::Cuda::device_count();
    match device {
        tch::Device::Cuda(n) if (n as i64) < count => Ok(device),
        _ => Err(SuiteError::Invalid(format!(
            "--device {text}: libtorch sees {count} CUDA device(s) on this machine; use --device cpu{}",
            if count > 0 { format!(" or cuda:0..cuda:{}", count - 1) } else { String::new() }
        ))),
    }
}

pub fn device_name(device: tch::Device) -> String {
    match device {
        tch::Device::Cuda(n) => format!("cuda:{n}"),
        _ => "cpu".to_string(),
    }
}

/// The evaluation envs: min(eval_envs, eval_episodes) of them, reset to each episode's seed.
pub fn eval_envs(args: &TrainArgs, action_repeat: usize) -> Result<Vec<gym::ActionRepeat<gym::PyEnv>>> {
    (0..args.eval_envs.clamp(1, args.eval_episodes.max(1)))
        .map(|_| Ok(gym::make(&args.task, args.seed, Some(action_repeat))?))
        .collect()
}

/// The manifest fields every algorithm shares; `config` is the algorithm's resolved config.
pub fn base_manifest(
    args: &TrainArgs,
    config: serde_json::Map<String, serde_json::Value>,
) -> Result<serde_json::Value> {
    let versions: serde_json::Map<String, serde_json::Value> = gym::python::package_versions(&[
        "torch",
        "mujoco",
        "dm_control",
        "metaworld",
        "gymnasium",
        "stable_baselines3",
        "numpy",
    ])?
    .into_iter()
    .map(|(k, v)| (k, json!(v)))
    .collect();
    Ok(json!({
        "schema": crate::run_dir::SCHEMA_VERSION,
        "suite": args.suite,
        "task": args.task.to_string(),
        "algo": args.algo.name(),
        "seed": args.seed,
        "env_steps": args.env_steps,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "config": config,
        "config_hash": crate::grid::config_hash(args),
        "tdmpc_bench": env!("CARGO_PKG_VERSION"),
        "git_commit": option_env!("TDMPC_BENCH_GIT_COMMIT").unwrap_or("unknown"),
        "versions": versions,
        "host": std::fs::read_to_string("/etc/hostname").unwrap_or_default().trim(),
        "threads": args.threads,
        "device": device_name(args.device),
    }))
}

/// The fields that must match for a checkpoint to be resumed.
pub fn check_same_run(dir: &std::path::Path, manifest: &serde_json::Value) -> Result<()> {
    let Some(old) = read_manifest(dir)? else { return Ok(()) };
    for key in ["task", "algo", "seed", "env_steps", "eval_every", "eval_episodes", "config", "threads"] {
        if old[key] != manifest[key] {
            return Err(SuiteError::Invalid(format!(
                "{} holds a run with {key} = {}, but this command asks for {}: use another --out, or delete the directory",
                dir.display(),
                old[key],
                manifest[key]
            )));
        }
    }
    Ok(())
}

/// The mean return of the last evaluation recorded in a finished run's eval.csv.
pub fn final_mean_return(dir: &std::path::Path) -> Result<f64> {
    let path = dir.join("eval.csv");
    let text = std::fs::read_to_string(&path).map_err(|source| SuiteError::Io { path: path.clone(), source })?;
    // Columns: schema,suite,task,algo,seed,env_step,agent_step,episode,return,...
    let rows: Vec<(u64, f64)> = text
        .lines()
        .skip(1)
        .filter_map(|line| {
            let cols: Vec<&str> = line.split(',').collect();
            Some((cols.get(5)?.parse().ok()?, cols.get(8)?.parse().ok()?))
        })
        .collect();
    let last = rows
        .iter()
        .map(|r| r.0)
        .max()
        .ok_or_else(|| SuiteError::Invalid(format!("{}: no evaluations", path.display())))?;
    let returns: Vec<f64> = rows.iter().filter(|r| r.0 == last).map(|r| r.1).collect();
    Ok(returns.iter().sum::<f64>() / returns.len() as f64)
}

pub fn progress_bar(args: &TrainArgs, position: u64) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(args.env_steps).with_position(position);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} env steps {per_sec} eta {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(format!("{} seed {}", args.task, args.seed));
    bar
}

pub fn unix_seconds() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}
