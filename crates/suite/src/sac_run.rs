//! Stable-baselines3 SAC baselines on exactly the environments TD-MPC sees: SB3 trains on
//! the Rust environment (the same factory, action repeat and training-episode seeds) through
//! python/tdmpc_bench/sac.py; evaluation, the CSV rows and checkpoints are this module's,
//! with the same protocol as TD-MPC.

use std::path::PathBuf;
use std::time::Instant;

use gym::{ActionRepeat, Env, PyEnv};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use serde_json::json;

use crate::protocol;
use crate::run_dir::{RunDir, RunId, TrainRow, write_atomic};
use crate::train::{self, TrainArgs, check_same_run, final_mean_return, progress_bar, unix_seconds};
use crate::{Result, SuiteError, py_err};

const MODULE: &str = "tdmpc_bench.sac";
const SOURCE: &str = include_str!("../../../python/tdmpc_bench/sac.py");
const SOURCE_PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../python/tdmpc_bench/sac.py");

fn sac_module(py: Python<'_>) -> Result<Bound<'_, PyModule>> {
    Ok(gym::python::load_module(py, MODULE, SOURCE_PATH, SOURCE)?)
}

/// A finished training episode, as the handle saw it.
#[derive(Debug, Clone, Copy)]
struct EpisodeEnd {
    episode: u64,
    ret: f64,
    length: u64,
    agent_step: u64,
}

/// The Rust environment as SB3 sees it (sac.py's RustEnv wraps it in a gymnasium.Env).
#[pyclass(unsendable)]
struct EnvHandle {
    env: ActionRepeat<PyEnv>,
    seed: u64,
    /// Training episodes started; the next one takes protocol::train_episode_seed(seed, episodes).
    episodes: u64,
    agent_step: u64,
    current: (f64, u64),
    finished: Vec<EpisodeEnd>,
}

#[pymethods]
impl EnvHandle {
    fn reset_next(&mut self) -> PyResult<Vec<f32>> {
        let seed = protocol::train_episode_seed(self.seed, self.episodes);
        self.episodes += 1;
        self.current = (0.0, 0);
        let (obs, _) = self.env.reset(seed).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok(obs)
    }

    fn step(&mut self, action: Vec<f32>) -> PyResult<(Vec<f32>, f64, bool, bool)> {
        let step = self.env.step(&action).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        self.agent_step += 1;
        self.current = (self.current.0 + step.reward, self.current.1 + 1);
        if step.done() {
            let (ret, length) = self.current;
            let episode = self.episodes - 1;
            self.finished.push(EpisodeEnd { episode, ret, length, agent_step: self.agent_step });
        }
        Ok((step.obs, step.reward, step.terminated, step.truncated))
    }
}

/// SAC's deterministic policy as the evaluation protocol's actor.
struct Deterministic<'py> {
    module: Bound<'py, PyModule>,
    model: Bound<'py, PyAny>,
}

impl protocol::Actor for Deterministic<'_> {
    fn start_episodes(&mut self, _seeds: &[u64]) {}

    fn act(&mut self, _active: &[usize], obs: &[&[f32]]) -> Result<Vec<Vec<f32>>> {
        let py = self.module.py();
        let obs: Vec<Vec<f32>> = obs.iter().map(|o| o.to_vec()).collect();
        self.module.call_method1("act", (&self.model, obs)).and_then(|a| a.extract()).map_err(py_err(py, "SAC predict"))
    }
}

/// What a SAC checkpoint records besides SB3's own files.
#[derive(Debug, Clone, Copy, Default)]
struct Progress {
    agent_step: u64,
    episodes: u64,
    evals_done: u64,
    eval_rows: usize,
    train_rows: usize,
    wall_s: f64,
}

/// Check the overrides against SAC's hyperparameters, building nothing.
pub fn check_overrides(args: &TrainArgs) -> Result<()> {
    let (_, sb3) = split_overrides(args)?;
    Python::attach(|py| {
        sac_module(py)?.call_method1("parse_overrides", (sb3,)).map_err(py_err(py, "SAC overrides"))?;
        Ok(())
    })
}

/// Split `--set` pairs into the action repeat (ours) and SB3's hyperparameters.
fn split_overrides(args: &TrainArgs) -> Result<(usize, Vec<(String, String)>)> {
    let mut repeat = args.task.default_action_repeat();
    let mut sb3 = Vec::new();
    for (key, value) in &args.overrides {
        if key == "action_repeat" {
            repeat =
                value.parse().ok().filter(|&r| r > 0).ok_or_else(|| {
                    SuiteError::Invalid(format!("action_repeat={value:?}: expected a positive integer"))
                })?;
        } else {
            sb3.push((key.clone(), value.clone()));
        }
    }
    Ok((repeat, sb3))
}

/// Run (or resume) one SAC run; returns the final evaluation's mean return.
pub fn train(args: &TrainArgs) -> Result<f64> {
    if args.device != tch::Device::Cpu {
        return Err(SuiteError::Invalid("--device: the SAC baselines run SB3 on the CPU; drop --device".into()));
    }
    let (repeat, sb3_overrides) = split_overrides(args)?;
    let env = gym::make(&args.task, args.seed, Some(repeat))?;
    let mut eval_envs = train::eval_envs(args, repeat)?;
    let (obs_dim, action_dim) = (env.observation_space().flat_dim(), env.action_space().flat_dim());
    if !matches!(env.action_space(), gym::Space::Box { .. }) {
        return Err(SuiteError::Invalid(format!("{}: SAC needs a Box action space", args.task)));
    }
    let (repeat, total_agent_steps) = (repeat as u64, args.env_steps / repeat as u64);
    let progress_path = args.out.join("sac_progress.json");
    let done = RunDir::done_path(&args.out);

    Python::attach(|py| {
        let module = sac_module(py)?;
        let params: Vec<(String, String)> = module
            .call_method1("resolved", (sb3_overrides.clone(),))
            .and_then(|p| p.extract())
            .map_err(py_err(py, "SAC hyperparameters"))?;
        let mut config: serde_json::Map<String, serde_json::Value> =
            params.into_iter().map(|(k, v)| (k, json!(v))).collect();
        config.insert("action_repeat".into(), json!(repeat.to_string()));
        let mut manifest = train::base_manifest(args, config)?;
        let resuming = progress_path.exists();
        if resuming || done.exists() {
            check_same_run(&args.out, &manifest)?;
        }
        if done.exists() {
            return final_mean_return(&args.out);
        }
        let mut progress = if resuming { read_progress(&progress_path)? } else { Progress::default() };
        let handle = Py::new(
            py,
            EnvHandle {
                env,
                seed: args.seed,
                episodes: progress.episodes,
                agent_step: progress.agent_step,
                current: (0.0, 0),
                finished: Vec::new(),
            },
        )
        .map_err(py_err(py, "creating the env handle"))?;
        let rng_seed = protocol::rng_seed(args.seed, progress.evals_done);
        let model = if resuming {
            let (model_path, buffer_path) = checkpoint_paths(args, progress.evals_done);
            module.call_method1("load", (&handle, obs_dim, action_dim, rng_seed, args.threads, model_path, buffer_path))
        } else {
            module.call_method1("make", (&handle, obs_dim, action_dim, rng_seed, args.threads, sb3_overrides))
        }
        .map_err(py_err(py, "building the SAC model"))?;

        let id = RunId { suite: args.suite.clone(), task: args.task.to_string(), algo: "sac".into(), seed: args.seed };
        let mut run = RunDir::open(&args.out, id, resuming.then_some((progress.eval_rows, progress.train_rows)))?;
        manifest["started_unix_s"] = json!(unix_seconds());
        run.write_manifest(&manifest)?;
        let bar = progress_bar(args, progress.agent_step * repeat);
        let (clock, wall_at_start) = (Instant::now(), progress.wall_s);
        let mut updates_so_far: u64 = model.getattr("_n_updates").and_then(|n| n.extract()).unwrap_or(0);
        // A checkpoint is taken right after an evaluation, so a resumed run trains first.
        let mut just_resumed = resuming;
        let final_return = loop {
            if !std::mem::take(&mut just_resumed) {
                let point = protocol::EvalPoint {
                    index: progress.evals_done,
                    agent_step: progress.agent_step,
                    repeat,
                    wall_s: wall_at_start + clock.elapsed().as_secs_f64(),
                };
                let mut actor = Deterministic { module: module.clone(), model: model.clone() };
                let mean =
                    protocol::evaluate(&mut actor, &mut eval_envs, args.seed, args.eval_episodes, &point, &mut run)?;
                let env_step = progress.agent_step * repeat;
                progress.evals_done = env_step / args.eval_every + 1;
                if bar.is_hidden() {
                    eprintln!(
                        "{} sac seed {}: env step {env_step}/{}: eval return {mean:.1}",
                        args.task, args.seed, args.env_steps
                    );
                }
                bar.set_message(format!("eval {mean:.1} at {env_step}"));
                if progress.agent_step >= total_agent_steps {
                    break mean;
                }
                (progress.eval_rows, progress.train_rows) = run.rows();
                progress.wall_s = wall_at_start + clock.elapsed().as_secs_f64();
                progress.episodes = handle.borrow(py).episodes;
                save_checkpoint(py, &module, &model, args, &progress, &progress_path)?;
            }

            // Train up to the next evaluation point.
            let next = (progress.evals_done * args.eval_every).div_ceil(repeat).min(total_agent_steps);
            let losses: Vec<(Option<f64>, Option<f64>, u64)> = module
                .call_method1("learn", (&model, next - progress.agent_step))
                .and_then(|l| l.extract())
                .map_err(py_err(py, "SAC learn"))?;
            let finished: Vec<EpisodeEnd> = std::mem::take(&mut handle.borrow_mut(py).finished);
            for (i, end) in finished.iter().enumerate() {
                let (critic, actor, n_updates) = losses.get(i).copied().unwrap_or((None, None, updates_so_far));
                let updates = n_updates.saturating_sub(updates_so_far) as usize;
                updates_so_far = n_updates;
                run.append_train(&TrainRow {
                    episode: end.episode,
                    env_step: end.agent_step * repeat,
                    agent_step: end.agent_step,
                    ret: end.ret,
                    length: end.length,
                    updates,
                    losses: [None, None, critic, actor, None],
                    wall_s: wall_at_start + clock.elapsed().as_secs_f64(),
                })?;
            }
            progress.agent_step = next;
            bar.set_position(progress.agent_step * repeat);
        };
        bar.finish();
        run.finish(&mut manifest, wall_at_start + clock.elapsed().as_secs_f64())?;
        // A finished run needs no checkpoint; its replay buffer is the bulk of the directory.
        let (model_path, buffer_path) = checkpoint_paths(args, progress.evals_done.saturating_sub(1));
        for stale in [PathBuf::from(model_path), PathBuf::from(buffer_path), progress_path.clone()] {
            let _ = std::fs::remove_file(stale);
        }
        Ok(final_return)
    })
}

fn checkpoint_paths(args: &TrainArgs, evals_done: u64) -> (String, String) {
    let path = |name: &str| args.out.join(format!("{name}_{evals_done}")).to_string_lossy().into_owned();
    (path("sac_model") + ".zip", path("sac_replay") + ".pkl")
}

/// SB3's model and replay buffer under names of this evaluation, then the progress file that
/// points at them (written last, so a crash never leaves it naming half-written files), then
/// the previous evaluation's files are removed.
fn save_checkpoint(
    py: Python<'_>,
    module: &Bound<'_, PyModule>,
    model: &Bound<'_, PyAny>,
    args: &TrainArgs,
    p: &Progress,
    path: &std::path::Path,
) -> Result<()> {
    let (model_path, buffer_path) = checkpoint_paths(args, p.evals_done);
    module.call_method1("save", (model, &model_path, &buffer_path)).map_err(py_err(py, "saving the SAC checkpoint"))?;
    let text = json!({
        "agent_step": p.agent_step, "episodes": p.episodes, "evals_done": p.evals_done,
        "eval_rows": p.eval_rows, "train_rows": p.train_rows, "wall_s": p.wall_s,
    });
    write_atomic(path, text.to_string().as_bytes())?;
    if p.evals_done > 1 {
        let (old_model, old_buffer) = checkpoint_paths(args, p.evals_done - 1);
        let _ = std::fs::remove_file(old_model);
        let _ = std::fs::remove_file(old_buffer);
    }
    Ok(())
}

fn read_progress(path: &std::path::Path) -> Result<Progress> {
    let text = std::fs::read_to_string(path).map_err(|source| SuiteError::Io { path: path.to_path_buf(), source })?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| SuiteError::Invalid(format!("{}: {e}", path.display())))?;
    let int = |k: &str| v[k].as_u64().ok_or_else(|| SuiteError::Invalid(format!("{}: no {k}", path.display())));
    Ok(Progress {
        agent_step: int("agent_step")?,
        episodes: int("episodes")?,
        evals_done: int("evals_done")?,
        eval_rows: int("eval_rows")? as usize,
        train_rows: int("train_rows")? as usize,
        wall_s: v["wall_s"].as_f64().unwrap_or(0.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use gym::TaskId;

    /// What SB3 sees through sac.py's RustEnv equals what TD-MPC's loop sees from the Rust env:
    /// the same reset observations (same training-episode seeds) and the same transitions.
    #[test]
    fn sac_and_tdmpc_see_identical_environments() {
        let task: TaskId = "dmc:cartpole-swingup".parse().unwrap();
        let actions: Vec<Vec<f32>> = (0..40).map(|t| vec![((t as f32) * 0.7).sin()]).collect();

        let mut direct = gym::make(&task, 5, None).unwrap();
        let mut expected = Vec::new();
        for episode in 0..2 {
            let (obs, _) = direct.reset(protocol::train_episode_seed(5, episode)).unwrap();
            expected.push((obs, 0.0));
            for a in &actions {
                let step = direct.step(a).unwrap();
                expected.push((step.obs, step.reward));
            }
        }

        let seen: Vec<(Vec<f32>, f64)> = Python::attach(|py| {
            let module = sac_module(py).unwrap();
            let env = gym::make(&task, 5, None).unwrap();
            let (o, a) = (env.observation_space().flat_dim(), env.action_space().flat_dim());
            let handle = Py::new(
                py,
                EnvHandle { env, seed: 5, episodes: 0, agent_step: 0, current: (0.0, 0), finished: Vec::new() },
            )
            .unwrap();
            let rust_env = module.getattr("RustEnv").unwrap().call1((handle, o, a)).unwrap();
            let mut seen = Vec::new();
            for _ in 0..2 {
                let (obs, _): (Bound<'_, PyAny>, Bound<'_, PyAny>) =
                    rust_env.call_method0("reset").unwrap().extract().unwrap();
                seen.push((obs.call_method0("tolist").unwrap().extract().unwrap(), 0.0));
                for action in &actions {
                    let out = rust_env.call_method1("step", (action.clone(),)).unwrap();
                    let obs: Vec<f32> = out.get_item(0).unwrap().call_method0("tolist").unwrap().extract().unwrap();
                    seen.push((obs, out.get_item(1).unwrap().extract().unwrap()));
                }
            }
            seen
        });
        assert_eq!(seen, expected);
    }
}
