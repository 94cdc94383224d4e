//! The evaluation protocol and seeding that every algorithm shares, so that TD-MPC and SAC
//! cells see the same episodes.

use gym::Env;

use crate::Result;
use crate::run_dir::{EvalRow, RunDir};

/// Defaults: evaluate every 20,000 env steps (and at step 0 and at the end), 10 episodes.
pub const EVAL_EVERY_ENV_STEPS: u64 = 20_000;
pub const EVAL_EPISODES: usize = 10;

/// The env seed of training episode `episode` of a run with seed `seed`.
pub fn train_episode_seed(seed: u64, episode: u64) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(episode)
}

/// The env seed of evaluation episode `k` at the `eval_index`-th evaluation. Disjoint from
/// the training seeds for any run shorter than 500,000 episodes.
pub fn eval_episode_seed(seed: u64, eval_index: u64, k: usize) -> u64 {
    train_episode_seed(seed, 500_000 + eval_index * 1_000 + k as u64)
}

/// The RNG seed after the `eval_index`-th evaluation: runs reseed at every checkpoint, so a
/// resumed run draws exactly what an uninterrupted one does. 31 bits, which every library
/// takes (numpy's limit is 2^32 - 1).
pub fn rng_seed(seed: u64, eval_index: u64) -> i64 {
    (seed.wrapping_mul(0x9E37_79B9).wrapping_add(eval_index.wrapping_mul(0x85EB_CA6B)) & 0x7FFF_FFFF) as i64
}

/// A policy under evaluation: deterministic, with per-episode state where it has any.
pub trait Actor {
    fn start_episode(&mut self);
    fn act(&mut self, obs: &[f32]) -> Result<Vec<f32>>;
}

/// When an evaluation happens: its index, the training progress, and the run's clock.
#[derive(Debug, Clone, Copy)]
pub struct EvalPoint {
    pub index: u64,
    pub agent_step: u64,
    pub repeat: u64,
    pub wall_s: f64,
}

/// `episodes` evaluation episodes on their protocol seeds; one eval.csv row each. Returns the
/// mean return. Success counts as Meta-World v3 counts it: the flag was 1 at any step.
pub fn evaluate(
    actor: &mut dyn Actor,
    env: &mut dyn Env,
    seed: u64,
    episodes: usize,
    point: &EvalPoint,
    run: &mut RunDir,
) -> Result<f64> {
    let mut total = 0.0;
    for k in 0..episodes {
        let (mut obs, _) = env.reset(eval_episode_seed(seed, point.index, k))?;
        actor.start_episode();
        let (mut ret, mut length, mut success) = (0.0, 0u64, None);
        loop {
            let step = env.step(&actor.act(&obs)?)?;
            ret += step.reward;
            length += 1;
            if let Some(now) = step.info.success {
                success = Some(success == Some(true) || now);
            }
            if step.done() {
                break;
            }
            obs = step.obs;
        }
        total += ret;
        run.append_eval(&EvalRow {
            env_step: point.agent_step * point.repeat,
            agent_step: point.agent_step,
            episode: k,
            ret,
            success,
            length: length * point.repeat,
            wall_s: point.wall_s,
        })?;
    }
    Ok(total / episodes as f64)
}
