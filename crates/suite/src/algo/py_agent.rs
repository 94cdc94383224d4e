//! A user's agent in Python, `py:<module>:<Class>` (docs/agents.md), on exactly the loop and
//! protocol of the built-in agents: the suite makes the env, seeds the training episodes, runs
//! the evaluations and writes every row and checkpoint; the agent acts and learns through
//! python/tdmpc_bench/agents.py, which checks what crosses.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use gym::{ActionRepeat, Env, PyEnv, Space};
use pyo3::prelude::*;
use serde_json::{Map, Value, json};

use crate::algo::{Algorithm, EvaluationTiming, Stopped};
use crate::args::{Algo, TrainArgs};
use crate::protocol::{self, Actor};
use crate::run::{Progress, RunDir, TrainRow, seconds_since};
use crate::{Result, SuiteError, py_err};

const MODULE: &str = "tdmpc_bench.agents";
const SOURCE: &str = include_str!("../../../../python/tdmpc_bench/agents.py");
const SOURCE_PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../python/tdmpc_bench/agents.py");

/// Where in a checkpoint the agent's own `save` writes.
const AGENT_DIR: &str = "agent";

fn agents_module(py: Python<'_>) -> Result<Bound<'_, PyModule>> {
    Ok(gym::python::load_module(py, MODULE, SOURCE_PATH, SOURCE)?)
}

/// The module and class of a `py:` algorithm.
fn spec(args: &TrainArgs) -> (&str, &str) {
    match &args.algo {
        Algo::Py { module, class } => (module, class),
        _ => unreachable!("py_agent runs only py: algorithms"),
    }
}

/// The action repeat (`--set action_repeat=N`, else the task's) and the agent's config: every
/// other `--set` value typed as TOML reads it (3 an int, 0.3 a float, true a bool, else text).
fn split_overrides(args: &TrainArgs) -> Result<(usize, Map<String, Value>)> {
    let mut repeat = args.task.default_action_repeat();
    let mut config = Map::new();
    for (key, text) in &args.overrides {
        if key == "action_repeat" {
            repeat = text.parse().ok().filter(|r| (1..=1_000).contains(r)).ok_or_else(|| SuiteError::Setting {
                key: key.clone(),
                value: text.clone(),
                expected: "a whole number in 1..=1000".into(),
            })?;
            continue;
        }
        let typed = toml::from_str::<toml::Table>(&format!("v = {text}"))
            .ok()
            .and_then(|mut table| table.remove("v"))
            .and_then(|v| serde_json::to_value(v).ok())
            .unwrap_or_else(|| Value::String(text.clone()));
        config.insert(key.clone(), typed);
    }
    Ok((repeat, config))
}

/// The manifest's record of the agent: its class, module file and hash, package versions.
fn describe(args: &TrainArgs) -> Result<Value> {
    let (module, class) = spec(args);
    Python::attach(|py| {
        let described = agents_module(py)?
            .call_method1("describe", (module, class))
            .map_err(py_err(py, &format!("describing {}", args.algo.name())))?;
        let text: String = py
            .import("json")
            .and_then(|json| json.call_method1("dumps", (described,)))
            .and_then(|t| t.extract())
            .map_err(py_err(py, "recording the agent"))?;
        serde_json::from_str(&text)
            .map_err(|e| SuiteError::Manifest { path: "agents.py describe".into(), message: e.to_string() })
    })
}

/// The run's config: the agent's, its action repeat and its module's hash (so that a changed
/// agent is another run, and a grid's cell of it stale). Imports the module: a failure says why.
pub fn config(args: &TrainArgs) -> Result<Map<String, Value>> {
    config_of(args, &describe(args)?)
}

/// [`config`] with the agent's record (`describe`) already made.
fn config_of(args: &TrainArgs, described: &Value) -> Result<Map<String, Value>> {
    let (repeat, mut config) = split_overrides(args)?;
    config.insert("action_repeat".into(), json!(repeat.to_string()));
    config.insert("module_sha256".into(), described["module_sha256"].clone());
    Ok(config)
}

/// How agents.py describes a space: ("box", shape, low, high, pixels) or ("discrete", [n], ...).
type SpaceText = (&'static str, Vec<usize>, Vec<f32>, Vec<f32>, bool);

fn space_text(space: &Space, pixels: bool) -> SpaceText {
    match space {
        Space::Box { shape, low, high } => ("box", shape.clone(), low.clone(), high.clone(), pixels),
        Space::Discrete { n } => ("discrete", vec![*n], Vec::new(), Vec::new(), false),
    }
}

/// A `py:` run: the user's agent (wrapped by agents.py's Agent) and the env it trains on.
pub struct PyAgent {
    name: String,
    config: Map<String, Value>,
    described: Value,
    repeat: usize,
    seed: u64,
    env: ActionRepeat<PyEnv>,
    agent: Py<PyAny>,
    /// Env steps of training so far (what an evaluation's error names).
    env_step: u64,
}

impl PyAgent {
    pub fn new(args: &TrainArgs) -> Result<Self> {
        let (module, class) = spec(args);
        let (repeat, agent_config) = split_overrides(args)?;
        let env = gym::make(&args.task, args.seed, Some(repeat))?;
        let pixels = args.task.observation().pixels().is_some();
        let spaces = (space_text(env.observation_space(), pixels), space_text(env.action_space(), false));
        let name = args.algo.name();
        let agent = Python::attach(|py| {
            let config = py
                .import("json")
                .and_then(|json| json.call_method1("loads", (Value::Object(agent_config).to_string(),)))
                .map_err(py_err(py, "passing the config"))?;
            agents_module(py)?
                .getattr("Agent")
                .and_then(|agent| agent.call1((module, class, spaces.0, spaces.1, args.seed, config)))
                .map(Bound::unbind)
                .map_err(py_err(py, &format!("building {name}")))
        })?;
        let described = describe(args)?;
        Ok(PyAgent {
            config: config_of(args, &described)?,
            described,
            name,
            repeat,
            seed: args.seed,
            env,
            agent,
            env_step: 0,
        })
    }

    /// One training episode from `progress`, its train.csv row written: one call into Python
    /// per step (agents.py's `step`: observe the transition, act on the next observation).
    fn episode(&mut self, progress: &mut Progress, run: &mut RunDir) -> Result<()> {
        let repeat = self.repeat as u64;
        let started = Instant::now();
        let (obs, _) = self.env.reset(protocol::train_episode_seed(self.seed, progress.episodes))?;
        progress.wall.env_s += seconds_since(started);
        let started = Instant::now();
        let first = progress.agent_step * repeat;
        let mut action: Vec<f32> = self.call(|agent| agent.call_method1("begin", (obs, first))?.extract())?;
        progress.wall.act_s += seconds_since(started);
        let (mut ret, mut length) = (0.0, 0u64);
        // key -> (sum, calls that returned it)
        let mut metrics: BTreeMap<String, (f64, u64)> = BTreeMap::new();
        loop {
            let started = Instant::now();
            let step = self.env.step(&action)?;
            progress.wall.env_s += seconds_since(started);
            // The env steps of this transition's action and of the next one (what messages name).
            let (when, next_when) = (progress.agent_step * repeat, (progress.agent_step + 1) * repeat);
            progress.agent_step += 1;
            (ret, length) = (ret + step.reward, length + 1);
            let started = Instant::now();
            let transition = (step.reward, step.obs, step.terminated, step.truncated, when, next_when);
            let (returned, next): (BTreeMap<String, f64>, Option<Vec<f32>>) =
                self.call(|agent| agent.call_method1("step", transition)?.extract())?;
            // The agent's learning and its next action, in one call: counted as learning.
            progress.wall.update_s += seconds_since(started);
            for (key, value) in returned {
                let sum = metrics.entry(key).or_default();
                *sum = (sum.0 + value, sum.1 + 1);
            }
            match next {
                Some(next) => action = next,
                None => break,
            }
        }
        self.env_step = progress.agent_step * repeat;
        let means: Map<String, Value> = metrics.into_iter().map(|(k, (sum, n))| (k, json!(sum / n as f64))).collect();
        run.append_train(&TrainRow {
            episode: progress.episodes,
            env_step: self.env_step,
            agent_step: progress.agent_step,
            ret,
            length,
            metrics: (!means.is_empty()).then(|| Value::Object(means).to_string()),
            wall_s: run.wall_s(),
            ..TrainRow::of(run.key())
        })?;
        progress.episodes += 1;
        Ok(())
    }

    /// Call into the agent (what `call` does with agents.py's wrapper, its result read). An
    /// exception raised in the agent's own code is named with its method and when it ran (the
    /// wrapper's `doing_text`), with its traceback.
    fn call<T>(&self, call: impl for<'py> FnOnce(&Bound<'py, PyAny>) -> PyResult<T>) -> Result<T> {
        Python::attach(|py| {
            let agent = self.agent.bind(py);
            call(agent).map_err(|e| {
                let doing: Option<(String, String)> = agent.call_method0("doing_text").and_then(|d| d.extract()).ok();
                let (method, at) = doing.unwrap_or_else(|| ("?".into(), "?".into()));
                SuiteError::Gym(gym::python::to_error(py, e, &format!("{}.{method} at {at}", self.name)))
            })
        })
    }
}

impl Algorithm for PyAgent {
    fn config(&self) -> Map<String, Value> {
        self.config.clone()
    }

    fn sections(&self) -> Map<String, Value> {
        Map::from_iter([("agent".to_string(), self.described.clone())])
    }

    fn action_repeat(&self) -> usize {
        self.repeat
    }

    /// As TD-MPC's: after the episode in which the evaluation's step falls, so that every
    /// checkpoint comes at an episode's end and a resume is exact.
    fn evaluation_timing(&self) -> EvaluationTiming {
        EvaluationTiming::AfterEpisode
    }

    fn train_until(
        &mut self,
        until: u64,
        progress: &mut Progress,
        run: &mut RunDir,
        checkpoint_due: &dyn Fn() -> bool,
    ) -> Result<Stopped> {
        while progress.agent_step < until {
            self.episode(progress, run)?;
            if progress.agent_step < until && checkpoint_due() {
                return Ok(Stopped::ForCheckpoint);
            }
        }
        Ok(Stopped::Reached)
    }

    fn actor(&mut self) -> Box<dyn Actor + '_> {
        Box::new(Evaluating { agent: self, when: String::new() })
    }

    fn save(&mut self, dir: &Path) -> Result<()> {
        let dir = dir.join(AGENT_DIR);
        std::fs::create_dir_all(&dir).map_err(crate::run::io("creating", &dir))?;
        let path = dir.to_string_lossy().into_owned();
        self.call(|agent| agent.call_method1("save", (&path, self.env_step)).map(drop))
    }

    fn load(&mut self, dir: &Path, progress: &Progress) -> Result<()> {
        self.env_step = progress.agent_step * self.repeat as u64;
        let when = format!("the resume from env step {}", self.env_step);
        let path = dir.join(AGENT_DIR).to_string_lossy().into_owned();
        self.call(|agent| agent.call_method1("load", (&path, &when)).map(drop))
    }

    /// The agent's random streams are its own (docs/agents.md): nothing to reseed.
    fn reseed(&mut self, _seed: i64) -> Result<()> {
        Ok(())
    }
}

/// The agent acting with `explore=False`, one observation at a time.
struct Evaluating<'a> {
    agent: &'a PyAgent,
    when: String,
}

impl Actor for Evaluating<'_> {
    fn start_episodes(&mut self, _seeds: &[u64]) {
        self.when = format!("the evaluation at env step {}", self.agent.env_step);
    }

    fn act(&mut self, _active: &[usize], obs: &[&[f32]]) -> Result<Vec<Vec<f32>>> {
        let when = &self.when;
        obs.iter()
            .map(|o| self.agent.call(|agent| agent.call_method1("act", (o.to_vec(), false, when))?.extract()))
            .collect()
    }
}
