//! The TD-MPC training loop as the reference runs it: seed episodes of uniform random
//! actions, then one planned episode at a time, each followed by as many updates as it had
//! agent steps (seed_steps updates at once when seeding ends); evaluation every
//! `eval_every` env steps with the planner and no exploration noise; a checkpoint after each
//! evaluation, from which the same command resumes.

use std::collections::HashMap;
use std::time::Instant;

use gym::{Env, Space, TaskId};
use serde_json::json;
use tch::{Device, Kind, Tensor};
use tdmpc::{Config, Episode, PlanState, Replay, TdMpc, UpdateStats};

use crate::protocol;
use crate::run_dir::{RunDir, RunId, TrainRow};
use crate::train::{self, TrainArgs, check_same_run, final_mean_return, progress_bar, unix_seconds};
use crate::{Result, SuiteError};

/// The reference's defaults for the task, then the overrides in order.
pub fn resolve_config(task: &TaskId, overrides: &[(String, String)]) -> Result<Config> {
    let defaults = match task.family() {
        gym::Family::Dmc => Config::for_dmc_domain(task.name().split('-').next().unwrap_or_default()),
        _ => Config::default(),
    };
    let mut cfg = Config { action_repeat: task.default_action_repeat(), ..defaults };
    for (key, value) in overrides {
        cfg.set(key, value)?;
    }
    Ok(cfg)
}

/// Counters that a checkpoint carries besides the tensors.
#[derive(Debug, Clone, Copy, Default)]
struct Progress {
    agent_step: u64,
    episode: u64,
    evals_done: u64,
    seeded: bool,
    eval_rows: usize,
    train_rows: usize,
    wall_s: f64,
}

/// Run (or resume) one TD-MPC training run; returns the final evaluation's mean return.
pub fn train(args: &TrainArgs) -> Result<f64> {
    let cfg = resolve_config(&args.task, &args.overrides)?;
    tch::set_num_threads(args.threads as i32);
    let repeat = cfg.action_repeat as u64;
    let mut env = gym::make(&args.task, args.seed, Some(cfg.action_repeat))?;
    let mut eval_envs = train::eval_envs(args, cfg.action_repeat)?;
    let action_dim = match env.action_space() {
        Space::Box { shape, .. } => shape.iter().product::<usize>(),
        other => {
            return Err(SuiteError::Invalid(format!("{}: TD-MPC needs a Box action space, not {other}", args.task)));
        }
    };
    let obs_dim = env.observation_space().flat_dim();
    let total_agent_steps = args.env_steps / repeat;
    let stored = total_agent_steps.min(1_000_000) as usize;

    let manifest = manifest(args, &cfg)?;
    let id = RunId { suite: args.suite.clone(), task: args.task.to_string(), algo: "tdmpc".into(), seed: args.seed };
    let checkpoint_path = RunDir::checkpoint_path(&args.out);
    let resuming = checkpoint_path.exists();
    if resuming || RunDir::done_path(&args.out).exists() {
        check_same_run(&args.out, &manifest)?;
    }
    if RunDir::done_path(&args.out).exists() {
        return final_mean_return(&args.out);
    }

    tch::manual_seed(protocol::rng_seed(args.seed, 0));
    let mut agent = TdMpc::new(obs_dim, action_dim, cfg.clone(), args.device)?;
    // T + 1 slots per episode: room for the steps plus one final observation per episode.
    let mut replay =
        Replay::new(stored + stored / 4 + 1_000, obs_dim, action_dim, cfg.horizon, cfg.per_alpha, cfg.per_beta);
    let mut progress = Progress::default();
    if resuming {
        progress = load_checkpoint(&checkpoint_path, &mut agent, &mut replay)?;
        tch::manual_seed(protocol::rng_seed(args.seed, progress.evals_done));
    }
    let mut run = RunDir::open(&args.out, id, resuming.then_some((progress.eval_rows, progress.train_rows)))?;
    let mut manifest = manifest;
    manifest["started_unix_s"] = json!(unix_seconds());
    run.write_manifest(&manifest)?;

    let bar = progress_bar(args, progress.agent_step * repeat);
    let clock = Instant::now();
    let wall = |p: &Progress| p.wall_s + clock.elapsed().as_secs_f64();
    let wall_at_start = progress.wall_s;
    let final_return = loop {
        let env_step = progress.agent_step * repeat;
        if env_step >= progress.evals_done * args.eval_every || progress.agent_step >= total_agent_steps {
            let point = protocol::EvalPoint {
                index: progress.evals_done,
                agent_step: progress.agent_step,
                repeat,
                wall_s: wall_at_start + clock.elapsed().as_secs_f64(),
            };
            let mut planner = Planner { agent: &mut agent, states: Vec::new(), step: progress.agent_step as usize };
            let mean =
                protocol::evaluate(&mut planner, &mut eval_envs, args.seed, args.eval_episodes, &point, &mut run)?;
            progress.evals_done = env_step / args.eval_every + 1;
            bar.set_message(format!("eval {mean:.1} at {env_step}"));
            if bar.is_hidden() {
                eprintln!(
                    "{} seed {}: env step {env_step}/{}: eval return {mean:.1}",
                    args.task, args.seed, args.env_steps
                );
            }
            if progress.agent_step >= total_agent_steps {
                break mean;
            }
            (progress.eval_rows, progress.train_rows) = run.rows();
            progress.wall_s = wall(&Progress { wall_s: wall_at_start, ..progress });
            save_checkpoint(&checkpoint_path, &agent, &replay, &progress)?;
            tch::manual_seed(protocol::rng_seed(args.seed, progress.evals_done));
        }
        let (episode, ret) = collect_episode(&mut agent, &mut env, &cfg, args.seed, &mut progress, total_agent_steps)?;
        replay.push(&episode);
        let updates = if progress.agent_step >= cfg.seed_steps as u64 && replay.can_sample() {
            // Seeding ends with seed_steps updates at once, then one per agent step.
            let n = if progress.seeded { episode.len() } else { progress.agent_step as usize };
            progress.seeded = true;
            n
        } else {
            0
        };
        let losses = mean_stats((0..updates).map(|_| agent.update(&mut replay)));
        if losses.iter().flatten().any(|x| !x.is_finite()) {
            return Err(SuiteError::Invalid(format!(
                "non-finite loss after episode {} (consistency, reward, value, pi, grad norm: {losses:?})",
                progress.episode
            )));
        }
        run.append_train(&TrainRow {
            episode: progress.episode,
            env_step: progress.agent_step * repeat,
            agent_step: progress.agent_step,
            ret,
            length: episode.len() as u64,
            updates,
            losses,
            wall_s: wall_at_start + clock.elapsed().as_secs_f64(),
        })?;
        progress.episode += 1;
        bar.set_position(progress.agent_step * repeat);
    };
    bar.finish();
    run.finish(&mut manifest, wall_at_start + clock.elapsed().as_secs_f64())?;
    // A finished run needs no checkpoint; its replay buffer is the bulk of the directory.
    let _ = std::fs::remove_file(&checkpoint_path);
    Ok(final_return)
}

/// One training episode: uniform random actions until seed_steps, then the planner with
/// exploration noise. The reset observation is o_0 of the stored episode.
fn collect_episode(
    agent: &mut TdMpc,
    env: &mut impl Env,
    cfg: &Config,
    seed: u64,
    progress: &mut Progress,
    limit: u64,
) -> Result<(Episode, f64)> {
    let (obs, _) = env.reset(protocol::train_episode_seed(seed, progress.episode))?;
    let action_dim = env.action_space().flat_dim() as i64;
    let mut episode = Episode { obs, ..Episode::default() };
    let mut current = episode.obs.clone();
    let mut state = [PlanState::new(protocol::train_episode_seed(seed, progress.episode))];
    let mut ret = 0.0;
    loop {
        let action: Vec<f32> = if progress.agent_step < cfg.seed_steps as u64 {
            Vec::try_from(Tensor::rand([action_dim], (Kind::Float, Device::Cpu)) * 2.0 - 1.0)?
        } else {
            let obs = Tensor::from_slice(&current).unsqueeze(0);
            Vec::try_from(agent.act(&obs, &mut state, progress.agent_step as usize, true).action.reshape([-1]))?
        };
        let step = env.step(&action)?;
        progress.agent_step += 1;
        ret += step.reward;
        episode.actions.extend_from_slice(&action);
        episode.rewards.push(step.reward as f32);
        episode.obs.extend_from_slice(&step.obs);
        // The budget may end a run mid-episode: store what was seen (no bootstrap cut).
        if step.done() || progress.agent_step >= limit {
            episode.terminated = step.terminated;
            return Ok((episode, ret));
        }
        current = step.obs;
    }
}

/// The planner without exploration noise, as the evaluation protocol's actor: one planning
/// call per step for all running episodes.
struct Planner<'a> {
    agent: &'a mut TdMpc,
    /// One per episode of the batch; None while lent to a planning call.
    states: Vec<Option<PlanState>>,
    step: usize,
}

impl protocol::Actor for Planner<'_> {
    fn start_episodes(&mut self, seeds: &[u64]) {
        self.states = seeds.iter().map(|&s| Some(PlanState::new(s))).collect();
    }

    fn act(&mut self, active: &[usize], obs: &[&[f32]]) -> Result<Vec<Vec<f32>>> {
        let mut running: Vec<PlanState> = active.iter().filter_map(|&i| self.states[i].take()).collect();
        let obs = Tensor::stack(&obs.iter().map(|o| Tensor::from_slice(o)).collect::<Vec<_>>(), 0);
        let plan = self.agent.act(&obs, &mut running, self.step, false);
        for (&i, state) in active.iter().zip(running) {
            self.states[i] = Some(state);
        }
        Ok(Vec::<Vec<f32>>::try_from(plan.action)?)
    }
}

fn mean_stats(stats: impl Iterator<Item = UpdateStats>) -> [Option<f64>; 5] {
    let (mut sum, mut n) = ([0.0; 5], 0usize);
    for s in stats {
        for (acc, x) in sum.iter_mut().zip([s.consistency, s.reward, s.value, s.pi, s.grad_norm]) {
            *acc += x;
        }
        n += 1;
    }
    sum.map(|x| (n > 0).then(|| x / n as f64))
}

fn save_checkpoint(path: &std::path::Path, agent: &TdMpc, replay: &Replay, p: &Progress) -> Result<()> {
    let mut named: Vec<(String, Tensor)> = agent.state().into_iter().map(|(k, v)| (format!("agent.{k}"), v)).collect();
    named.extend(replay.tensors().into_iter().map(|(k, v)| (format!("replay.{k}"), v.shallow_clone())));
    let (max_priority, cursor, written) = replay.counters();
    let counters = [
        p.agent_step as i64,
        p.episode as i64,
        p.evals_done as i64,
        i64::from(p.seeded),
        p.eval_rows as i64,
        p.train_rows as i64,
        cursor,
        written,
    ];
    named.push(("progress".into(), Tensor::from_slice(&counters)));
    named.push(("progress_f64".into(), Tensor::from_slice(&[p.wall_s, max_priority])));
    let tmp = path.with_extension("tmp");
    Tensor::save_multi(&named, &tmp)?;
    std::fs::rename(&tmp, path).map_err(|source| SuiteError::Io { path: path.to_path_buf(), source })
}

fn load_checkpoint(path: &std::path::Path, agent: &mut TdMpc, replay: &mut Replay) -> Result<Progress> {
    let named: HashMap<String, Tensor> = Tensor::load_multi(path)?.into_iter().collect();
    let get = |k: &str| named.get(k).map(Tensor::shallow_clone);
    agent.load_state(&|k| get(&format!("agent.{k}")))?;
    let bad = || SuiteError::Invalid(format!("{}: checkpoint lacks its progress counters", path.display()));
    let c = Vec::<i64>::try_from(get("progress").ok_or_else(bad)?)?;
    let f = Vec::<f64>::try_from(get("progress_f64").ok_or_else(bad)?)?;
    let replay_tensors: Vec<(String, Tensor)> = named
        .iter()
        .filter_map(|(k, v)| k.strip_prefix("replay.").map(|k| (k.to_string(), v.shallow_clone())))
        .collect();
    replay.restore(&replay_tensors, (f[1], c[6], c[7]));
    Ok(Progress {
        agent_step: c[0] as u64,
        episode: c[1] as u64,
        evals_done: c[2] as u64,
        seeded: c[3] != 0,
        eval_rows: c[4] as usize,
        train_rows: c[5] as usize,
        wall_s: f[0],
    })
}

fn manifest(args: &TrainArgs, cfg: &Config) -> Result<serde_json::Value> {
    let config = cfg.entries().into_iter().map(|(k, v)| (k.to_string(), json!(v))).collect();
    let mut manifest = train::base_manifest(args, config)?;
    manifest["precision"] = json!({
        "planning": kind_name(cfg.precision.resolve(args.device)),
        "update": kind_name(cfg.update_precision.resolve(args.device)),
    });
    Ok(manifest)
}

fn kind_name(kind: Kind) -> &'static str {
    if kind == Kind::BFloat16 { "bf16" } else { "fp32" }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gym::ActionRepeat;
    use gym::toy::LineWalk;

    #[test]
    fn episodes_store_the_reset_observation_and_every_repeated_step() {
        let cfg = Config { seed_steps: 1_000, ..Config::default() };
        let mut agent =
            TdMpc::new(2, 1, Config { enc_dim: 8, mlp_dim: 8, latent_dim: 4, ..cfg.clone() }, Device::Cpu).unwrap();
        let mut env = ActionRepeat::new(LineWalk::new(0.0, 100.0, 12), 3).unwrap();
        let mut progress = Progress::default();
        let (episode, ret) = collect_episode(&mut agent, &mut env, &cfg, 7, &mut progress, 1_000).unwrap();
        let (reset_obs, _) = env.reset(protocol::train_episode_seed(7, 0)).unwrap();
        assert_eq!(&episode.obs[..2], &reset_obs[..], "o_0 is the reset observation");
        assert_eq!(episode.len(), 4, "12 inner steps at action repeat 3");
        assert_eq!(episode.obs.len(), 2 * 5);
        assert_eq!(episode.actions.len(), 4);
        let inner_steps: Vec<f32> = episode.obs.chunks(2).map(|o| o[1] * 12.0).collect();
        assert_eq!(inner_steps, vec![0.0, 3.0, 6.0, 9.0, 12.0], "each agent step is 3 env steps");
        assert!((ret - episode.rewards.iter().map(|&r| f64::from(r)).sum::<f64>()).abs() < 1e-4);
        assert!(!episode.terminated, "a time limit is not a terminal state");
        assert_eq!(progress.agent_step, 4);
    }

    #[test]
    fn a_budget_that_ends_mid_episode_stops_there() {
        let cfg = Config { seed_steps: 1_000, ..Config::default() };
        let mut agent =
            TdMpc::new(2, 1, Config { enc_dim: 8, mlp_dim: 8, latent_dim: 4, ..cfg.clone() }, Device::Cpu).unwrap();
        let mut env = LineWalk::new(0.0, 100.0, 50);
        let mut progress = Progress { agent_step: 95, ..Progress::default() };
        let (episode, _) = collect_episode(&mut agent, &mut env, &cfg, 1, &mut progress, 100).unwrap();
        assert_eq!((episode.len(), progress.agent_step), (5, 100));
    }

    /// Every eval.csv row of one evaluation of `agent` on LineWalk with `width` envs side by side.
    fn evaluate_rows(agent: &mut TdMpc, width: usize, name: &str) -> Vec<String> {
        let dir = std::env::temp_dir().join(format!("tdmpc-bench-eval-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let id = RunId { suite: "test".into(), task: "toy:line-walk".into(), algo: "tdmpc".into(), seed: 3 };
        let mut run = RunDir::open(&dir, id, None).unwrap();
        // A narrow line (bound 0.4, starts within 0.2): some episodes leave it early.
        let mut envs: Vec<LineWalk> = (0..width).map(|_| LineWalk::new(0.8, 0.4, 30)).collect();
        let point = protocol::EvalPoint { index: 2, agent_step: 40, repeat: 1, wall_s: 0.0 };
        let mut planner = Planner { agent, states: Vec::new(), step: 40 };
        protocol::evaluate(&mut planner, &mut envs, 3, 5, &point, &mut run).unwrap();
        drop(run);
        let rows = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        rows.lines().skip(1).map(str::to_string).collect()
    }

    #[test]
    fn batched_evaluation_equals_sequential_evaluation() {
        tch::manual_seed(5);
        let cfg =
            Config { enc_dim: 16, mlp_dim: 32, latent_dim: 8, num_samples: 64, num_elites: 8, ..Config::default() };
        let mut agent = TdMpc::new(2, 1, cfg, Device::Cpu).unwrap();
        let sequential = evaluate_rows(&mut agent, 1, "sequential");
        let batched = evaluate_rows(&mut agent, 4, "batched"); // a batch of 4, then one of 1
        assert_eq!(sequential.len(), 5);
        let lengths: Vec<&str> = sequential.iter().map(|r| r.split(',').nth(10).unwrap()).collect();
        assert!(lengths.iter().any(|l| *l != "30"), "some episode ends early: {lengths:?}");
        assert_eq!(sequential, batched);
    }
}
