//! Stable-baselines3 on exactly the environments TD-MPC sees: the SAC baseline (`sac`, with
//! its named protocols) and any SB3 algorithm by class name (`sb3:TD3`, `sb3:PPO`, ...) train on
//! the Rust environment (the same factory, action repeat and training-episode seeds) through
//! python/tdmpc_bench/sb3.py, which only builds, trains, queries, saves and loads the model.

use std::path::Path;
use std::time::Instant;

use gym::{ActionRepeat, Env, PyEnv};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use serde_json::{Map, Value, json};

use crate::algo::{Algorithm, EvaluationTiming, Stopped, box_action_dim};
use crate::args::{Algo, TrainArgs};
use crate::protocol::{self, Actor};
use crate::run::{Progress, RunDir, TrainRow, seconds_since};
use crate::{Result, SuiteError, py_err};

const MODULE: &str = "tdmpc_bench.sb3";
const SOURCE: &str = include_str!("../../../../python/tdmpc_bench/sb3.py");
const SOURCE_PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../python/tdmpc_bench/sb3.py");

/// The files of a checkpoint: SB3's model and its replay buffer (off-policy algorithms), named
/// when SAC was the only SB3 algorithm here, so that older checkpoints resume.
const MODEL: &str = "sac_model.zip";
const BUFFER: &str = "sac_replay.pkl";
/// The updates counted into train.csv rows so far. SB3's own count can be one ahead at a
/// checkpoint (an update after the last finished episode, which the next row counts).
const COUNTED: &str = "sac_updates_counted.txt";

/// How messages name an algorithm: SAC for the baseline, `sb3:<Name>` for the others.
fn label(algo: &str) -> &str {
    if algo == "sac" { "SAC" } else { algo }
}

fn sb3_module(py: Python<'_>) -> Result<Bound<'_, PyModule>> {
    Ok(gym::python::load_module(py, MODULE, SOURCE_PATH, SOURCE)?)
}

/// Split `--set` pairs into the action repeat (ours: `--set action_repeat`, else the
/// protocol's, else the task's) and SB3's hyperparameters.
fn split_overrides(args: &TrainArgs) -> Result<(usize, Vec<(String, String)>)> {
    let mut repeat = protocol_action_repeat(args)?.unwrap_or_else(|| args.task.default_action_repeat());
    let mut sb3 = Vec::new();
    for (key, value) in &args.overrides {
        if key == "action_repeat" {
            repeat = value.parse().ok().filter(|&r| r > 0).ok_or_else(|| SuiteError::Setting {
                key: key.clone(),
                value: value.clone(),
                expected: "a positive integer".into(),
            })?;
        } else {
            sb3.push((key.clone(), value.clone()));
        }
    }
    Ok((repeat, sb3))
}

/// The action repeat the run's SAC protocol sets for DMControl and Meta-World tasks, if any
/// (`sb3:` algorithms have no protocols: they take the task's).
fn protocol_action_repeat(args: &TrainArgs) -> Result<Option<usize>> {
    if args.task.family() == gym::Family::Gym || args.algo != Algo::Sac {
        return Ok(None);
    }
    Python::attach(|py| {
        sb3_module(py)?
            .call_method1("protocol_action_repeat", (args.overrides.clone(),))
            .and_then(|r| r.extract())
            .map_err(py_err(py, "SAC protocol"))
    })
}

/// The domain a protocol's per-domain rows name: the DMControl domain, `metaworld`, or "".
fn domain(args: &TrainArgs) -> &str {
    match args.task.family() {
        gym::Family::Dmc => args.task.name().split('-').next().unwrap_or_default(),
        gym::Family::MetaWorld => "metaworld",
        gym::Family::Gym => "",
    }
}

/// The run's hyperparameters and action repeat: for `sac`, its SAC protocol (`--set
/// sac_protocol=NAME`, default sb3.py's DEFAULT_PROTOCOL) and SB3's arguments as resolved from
/// it and the overrides; for `sb3:<Name>`, the overrides. Checks them against the algorithm's
/// signature.
pub fn config(args: &TrainArgs) -> Result<Map<String, Value>> {
    if args.device != tch::Device::Cpu {
        return Err(SuiteError::Device(format!(
            "{} runs SB3 on the CPU: drop --device (in a suite, the device key of its cells)",
            label(&args.algo.name())
        )));
    }
    let (repeat, sb3) = split_overrides(args)?;
    let agent_steps = args.env_steps / repeat as u64;
    let params: Vec<(String, String)> = Python::attach(|py| {
        sb3_module(py)?
            .call_method1("resolved", (args.algo.name(), sb3, domain(args), agent_steps))
            .and_then(|p| p.extract())
            .map_err(py_err(py, &format!("{} hyperparameters", label(&args.algo.name()))))
    })?;
    let mut config: Map<String, Value> = params.into_iter().map(|(k, v)| (k, json!(v))).collect();
    config.insert("action_repeat".into(), json!(repeat.to_string()));
    Ok(config)
}

/// The losses sb3.py's `learn` notes at a finished episode: critic, actor (None before the
/// first update), and SB3's update count.
type EpisodeLosses = (Option<f64>, Option<f64>, u64);

/// A finished training episode, as the handle saw it.
#[derive(Debug, Clone, Copy)]
struct EpisodeEnd {
    episode: u64,
    ret: f64,
    length: u64,
    agent_step: u64,
}

/// The Rust environment as SB3 sees it (sb3.py's RustEnv wraps it in a gymnasium.Env).
#[pyclass(unsendable)]
struct EnvHandle {
    env: ActionRepeat<PyEnv>,
    seed: u64,
    /// Training episodes begun; the next one takes protocol::train_episode_seed(seed, episodes).
    episodes: u64,
    agent_step: u64,
    current: (f64, u64),
    finished: Vec<EpisodeEnd>,
    /// Seconds in the env's resets and steps since train_until last took them.
    env_s: f64,
}

impl EnvHandle {
    fn new(env: ActionRepeat<PyEnv>, seed: u64) -> Self {
        EnvHandle { env, seed, episodes: 0, agent_step: 0, current: (0.0, 0), finished: Vec::new(), env_s: 0.0 }
    }
}

#[pymethods]
impl EnvHandle {
    fn reset_next(&mut self) -> PyResult<Vec<f32>> {
        let seed = protocol::train_episode_seed(self.seed, self.episodes);
        self.episodes += 1;
        self.current = (0.0, 0);
        let started = Instant::now();
        let (obs, _) = self.env.reset(seed).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        self.env_s += seconds_since(started);
        Ok(obs)
    }

    fn step(&mut self, action: Vec<f32>) -> PyResult<(Vec<f32>, f64, bool, bool)> {
        let started = Instant::now();
        let step = self.env.step(&action).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        self.env_s += seconds_since(started);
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

/// An SB3 run: the model and the env handle it trains on.
#[derive(Debug)]
pub struct Sb3 {
    /// The algorithm's name as sb3.py takes it: `sac` or `sb3:<Name>`.
    algo: String,
    config: Map<String, Value>,
    /// The manifest's section on the model (sb3.py's describe): `sac_protocol` for the SAC
    /// baseline, `sb3` for the others.
    protocol: (&'static str, Value),
    repeat: usize,
    budget: u64,
    threads: usize,
    /// The observation's shape ([dim], or [channels, height, width] for images) and the
    /// action dimension.
    dims: (Vec<usize>, usize),
    handle: Py<EnvHandle>,
    model: Py<PyAny>,
    /// SB3's update count at the end of the last train.csv row.
    updates_so_far: u64,
}

impl Sb3 {
    pub fn new(args: &TrainArgs, seed: i64) -> Result<Self> {
        let config = config(args)?;
        let (repeat, sb3) = split_overrides(args)?;
        let env = gym::make(&args.task, args.seed, Some(repeat))?;
        let obs_shape = match env.observation_space() {
            gym::Space::Box { shape, .. } => shape.clone(),
            gym::Space::Discrete { .. } => vec![1],
        };
        let dims = (obs_shape, box_action_dim(&env, args)?);
        let budget = args.env_steps / repeat as u64;
        let algo = args.algo.name();
        Python::attach(|py| {
            let module = sb3_module(py)?;
            let handle = Py::new(py, EnvHandle::new(env, args.seed)).map_err(py_err(py, "creating the env handle"))?;
            let built = (&handle, &dims.0, dims.1, seed, args.threads, &algo, sb3, domain(args), budget);
            let model = module
                .call_method1("make", built)
                .map_err(py_err(py, &format!("building the {} model", label(&algo))))?;
            let (section, described) = match config.get("sac_protocol").and_then(Value::as_str) {
                Some(name) => ("sac_protocol", module.call_method1("describe", (&model, name, repeat, budget))),
                None => ("sb3", module.call_method1("describe_sb3", (&model, &algo))),
            };
            let text: String = described
                .and_then(|t| t.extract())
                .map_err(py_err(py, &format!("describing the {} model", label(&algo))))?;
            let protocol = serde_json::from_str(&text).map_err(|e| SuiteError::Manifest {
                path: format!("{section} (from sb3.py's describe)").into(),
                message: e.to_string(),
            })?;
            Ok(Sb3 {
                algo,
                config,
                protocol: (section, protocol),
                repeat,
                budget,
                threads: args.threads,
                dims,
                handle,
                model: model.unbind(),
                updates_so_far: 0,
            })
        })
    }
}

impl Algorithm for Sb3 {
    fn config(&self) -> Map<String, Value> {
        self.config.clone()
    }

    fn sections(&self) -> Map<String, Value> {
        Map::from_iter([(self.protocol.0.to_string(), self.protocol.1.clone())])
    }

    fn action_repeat(&self) -> usize {
        self.repeat
    }

    fn evaluation_timing(&self) -> EvaluationTiming {
        EvaluationTiming::AtStep
    }

    /// SB3 learns up to `until`, or up to `train_freq - 1` steps past it (it collects whole
    /// rollouts): the progress records the steps it took. An episode in progress goes on in
    /// the next call; a resume drops it. SB3 draws from its seeded streams across episodes,
    /// so these algorithms checkpoint only after evaluations.
    fn train_until(
        &mut self,
        until: u64,
        progress: &mut Progress,
        run: &mut RunDir,
        _checkpoint_due: &dyn Fn() -> bool,
    ) -> Result<Stopped> {
        let until = until.min(self.budget);
        Python::attach(|py| {
            let started = Instant::now();
            let (losses, update_s): (Vec<EpisodeLosses>, f64) = sb3_module(py)?
                .call_method1("learn", (self.model.bind(py), until.saturating_sub(progress.agent_step)))
                .and_then(|l| l.extract())
                .map_err(py_err(py, &format!("{} learn", label(&self.algo))))?;
            let mut handle = self.handle.borrow_mut(py);
            let env_s = std::mem::take(&mut handle.env_s);
            progress.wall.env_s += env_s;
            progress.wall.update_s += update_s;
            progress.wall.act_s += (seconds_since(started) - env_s - update_s).max(0.0);
            for (i, end) in std::mem::take(&mut handle.finished).iter().enumerate() {
                let (critic, actor, n_updates) = losses.get(i).copied().unwrap_or((None, None, self.updates_so_far));
                let updates = n_updates.saturating_sub(self.updates_so_far) as usize;
                self.updates_so_far = n_updates;
                run.append_train(&TrainRow {
                    episode: end.episode,
                    env_step: end.agent_step * self.repeat as u64,
                    agent_step: end.agent_step,
                    ret: end.ret,
                    length: end.length,
                    updates,
                    value_loss: critic,
                    pi_loss: actor,
                    wall_s: run.wall_s(),
                    ..TrainRow::of(run.key())
                })?;
            }
            progress.agent_step = handle.agent_step;
            // SB3 resets the env as soon as an episode ends, so an episode has begun that has
            // taken no step yet: it is the next one a resumed run begins (with the same seed).
            let unstarted = u64::from(handle.current.1 == 0 && handle.episodes > 0);
            progress.episodes = handle.episodes - unstarted;
            // SB3 learns to `until` or past it: it checkpoints only after evaluations.
            Ok(Stopped::Reached)
        })
    }

    fn actor(&mut self) -> Box<dyn Actor + '_> {
        Box::new(Deterministic { model: &self.model, algo: &self.algo })
    }

    fn save(&mut self, dir: &Path) -> Result<()> {
        Python::attach(|py| {
            sb3_module(py)?
                .call_method1("save", (self.model.bind(py), path_text(dir, MODEL), path_text(dir, BUFFER)))
                .map_err(py_err(py, &format!("saving the {} checkpoint", label(&self.algo))))?;
            Ok::<_, SuiteError>(())
        })?;
        let path = dir.join(COUNTED);
        std::fs::write(&path, self.updates_so_far.to_string()).map_err(|error| SuiteError::Io {
            op: "writing",
            path,
            error,
        })
    }

    fn load(&mut self, dir: &Path, progress: &Progress) -> Result<()> {
        Python::attach(|py| {
            let (model, buffer) = (path_text(dir, MODEL), path_text(dir, BUFFER));
            let model = sb3_module(py)?
                .call_method1(
                    "load",
                    (&self.handle, &self.dims.0, self.dims.1, self.threads, &self.algo, model, buffer),
                )
                .map_err(py_err(py, &format!("loading the {} checkpoint", label(&self.algo))))?;
            let sb3_count = model.getattr("_n_updates").and_then(|n| n.extract()).unwrap_or(0);
            self.updates_so_far = match std::fs::read_to_string(dir.join(COUNTED)) {
                Ok(text) => text.trim().parse().map_err(|_| SuiteError::Checkpoint {
                    path: dir.join(COUNTED),
                    message: format!("{text:?} is not a count"),
                    root: dir.into(),
                })?,
                Err(_) => sb3_count, // a checkpoint from before the file existed
            };
            self.model = model.unbind();
            let mut handle = self.handle.borrow_mut(py);
            (handle.episodes, handle.agent_step) = (progress.episodes, progress.agent_step);
            Ok(())
        })
    }

    fn reseed(&mut self, seed: i64) -> Result<()> {
        Python::attach(|py| {
            self.model
                .bind(py)
                .call_method1("set_random_seed", (seed,))
                .map_err(py_err(py, &format!("seeding {}", label(&self.algo))))?;
            Ok(())
        })
    }
}

fn path_text(dir: &Path, name: &str) -> String {
    dir.join(name).to_string_lossy().into_owned()
}

/// The model's deterministic policy as the evaluation protocol's actor.
struct Deterministic<'a> {
    model: &'a Py<PyAny>,
    algo: &'a str,
}

impl Actor for Deterministic<'_> {
    fn start_episodes(&mut self, _seeds: &[u64]) {}

    fn act(&mut self, _active: &[usize], obs: &[&[f32]]) -> Result<Vec<Vec<f32>>> {
        let obs: Vec<Vec<f32>> = obs.iter().map(|o| o.to_vec()).collect();
        Python::attach(|py| {
            sb3_module(py)?
                .call_method1("act", (self.model.bind(py), obs))
                .and_then(|a| a.extract())
                .map_err(py_err(py, &format!("{} predict", label(self.algo))))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gym::TaskId;

    /// What SB3 sees through sb3.py's RustEnv equals what TD-MPC's loop sees from the Rust env:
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
            let module = sb3_module(py).unwrap();
            let env = gym::make(&task, 5, None).unwrap();
            let (o, a) = (env.observation_space().flat_dim(), env.action_space().flat_dim());
            let handle = Py::new(py, EnvHandle::new(env, 5)).unwrap();
            let rust_env = module.getattr("RustEnv").unwrap().call1((handle, vec![o], a)).unwrap();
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
