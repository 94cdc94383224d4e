//! A BBRL-style Workspace: named tensors indexed [time, env, ...] that agents (environments,
//! policies) read and write during a rollout of a vector of envs.
//!
//! The axes are the point: time is axis 0 and the env (batch) is axis 1, everywhere. The
//! seed project confused the two; `Workspace::get(name, t)` is the only way to read a step.

use std::collections::BTreeMap;

use tch::{Kind, Tensor};

use crate::{Env, GymError, Result};

#[derive(Debug)]
pub struct Workspace {
    time: usize,
    n_envs: usize,
    vars: BTreeMap<String, Tensor>,
}

impl Workspace {
    /// Room for `time` steps of `n_envs` environments.
    pub fn new(time: usize, n_envs: usize) -> Self {
        Workspace { time, n_envs, vars: BTreeMap::new() }
    }

    pub fn time(&self) -> usize {
        self.time
    }

    pub fn n_envs(&self) -> usize {
        self.n_envs
    }

    /// Write `value` ([n_envs, ...]) as variable `name` at time `t`. The first write fixes the
    /// variable's per-step shape and kind.
    pub fn set(&mut self, name: &str, t: usize, value: &Tensor) -> Result<()> {
        let size = value.size();
        if size.first().copied() != Some(self.n_envs as i64) {
            return Err(GymError::Workspace(format!(
                "{name}: a step value must be [n_envs={}, ...], got {size:?}",
                self.n_envs
            )));
        }
        self.check_time(name, t)?;
        let (time, kind) = (self.time as i64, value.kind());
        let var = self
            .vars
            .entry(name.to_string())
            .or_insert_with(|| Tensor::zeros([&[time][..], &size[..]].concat(), (kind, value.device())));
        if var.size()[1..] != size[..] || var.kind() != kind {
            return Err(GymError::Workspace(format!(
                "{name}: step values are {:?} {:?}, got {size:?} {kind:?}",
                &var.size()[1..],
                var.kind()
            )));
        }
        var.get(t as i64).copy_(value);
        Ok(())
    }

    /// Variable `name` at time `t`: [n_envs, ...].
    pub fn get(&self, name: &str, t: usize) -> Result<Tensor> {
        self.check_time(name, t)?;
        Ok(self.all(name)?.get(t as i64))
    }

    /// Variable `name` over all time: [time, n_envs, ...].
    pub fn all(&self, name: &str) -> Result<&Tensor> {
        self.vars.get(name).ok_or_else(|| {
            GymError::Workspace(format!(
                "no variable {name:?}; the workspace holds {:?}",
                self.vars.keys().collect::<Vec<_>>()
            ))
        })
    }

    fn check_time(&self, name: &str, t: usize) -> Result<()> {
        if t >= self.time {
            return Err(GymError::Workspace(format!("{name}: time {t} is past the workspace's {} steps", self.time)));
        }
        Ok(())
    }
}

/// Anything that reads and writes a workspace at one time step.
pub trait Agent {
    fn forward(&mut self, workspace: &mut Workspace, t: usize) -> Result<()>;
}

/// Run `agents` in order at each step of `steps`.
pub fn rollout(workspace: &mut Workspace, agents: &mut [&mut dyn Agent], steps: std::ops::Range<usize>) -> Result<()> {
    for t in steps {
        for agent in agents.iter_mut() {
            agent.forward(workspace, t)?;
        }
    }
    Ok(())
}

/// A vector of envs as a workspace agent. At t = 0 it resets env i with seed `seeds[i]`; at
/// t > 0 it steps each unfinished env with `action` at t - 1. It writes, at t:
/// `env/obs` [n, obs_dim] f32, `env/reward` [n] f32 (the reward of the step into t),
/// `env/terminated`, `env/truncated` and `env/done` [n] bool. A finished env repeats its
/// last observation with reward 0 and done true.
#[derive(Debug)]
pub struct EnvAgent<E> {
    envs: Vec<E>,
    seeds: Vec<u64>,
    last_obs: Vec<Vec<f32>>,
    done: Vec<bool>,
}

impl<E: Env> EnvAgent<E> {
    pub fn new(envs: Vec<E>, seeds: Vec<u64>) -> Result<Self> {
        if envs.len() != seeds.len() || envs.is_empty() {
            return Err(GymError::Workspace(format!(
                "EnvAgent needs one seed per env, got {} envs and {} seeds",
                envs.len(),
                seeds.len()
            )));
        }
        let n = envs.len();
        Ok(EnvAgent { envs, seeds, last_obs: vec![Vec::new(); n], done: vec![false; n] })
    }

    pub fn all_done(&self) -> bool {
        self.done.iter().all(|&d| d)
    }
}

impl<E: Env> Agent for EnvAgent<E> {
    fn forward(&mut self, ws: &mut Workspace, t: usize) -> Result<()> {
        let n = self.envs.len();
        let mut reward = vec![0f32; n];
        let (mut terminated, mut truncated) = (vec![false; n], vec![false; n]);
        if t == 0 {
            for (i, env) in self.envs.iter_mut().enumerate() {
                self.last_obs[i] = env.reset(self.seeds[i])?.0;
                self.done[i] = false;
            }
        } else {
            let actions = ws.get("action", t - 1)?.to_kind(Kind::Float).contiguous();
            for (i, env) in self.envs.iter_mut().enumerate() {
                if self.done[i] {
                    continue;
                }
                let action = Vec::<f32>::try_from(actions.get(i as i64).reshape([-1]))?;
                let step = env.step(&action)?;
                (reward[i], terminated[i], truncated[i]) = (step.reward as f32, step.terminated, step.truncated);
                self.done[i] = step.done();
                self.last_obs[i] = step.obs;
            }
        }
        let obs: Vec<f32> = self.last_obs.concat();
        ws.set("env/obs", t, &Tensor::from_slice(&obs).reshape([n as i64, -1]))?;
        ws.set("env/reward", t, &Tensor::from_slice(&reward))?;
        ws.set("env/terminated", t, &Tensor::from_slice(&terminated))?;
        ws.set("env/truncated", t, &Tensor::from_slice(&truncated))?;
        ws.set("env/done", t, &Tensor::from_slice(&self.done))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::toy::LineWalk;

    /// Writes action = +1 for env 0, -1 for env 1, 0 for env 2, at every step.
    struct FixedPolicy;

    impl Agent for FixedPolicy {
        fn forward(&mut self, ws: &mut Workspace, t: usize) -> Result<()> {
            ws.set("action", t, &Tensor::from_slice(&[1.0f32, -1.0, 0.0]).reshape([3, 1]))
        }
    }

    #[test]
    fn rollout_indexes_time_then_env() {
        let envs = vec![LineWalk::new(0.0, 10.0, 4); 3];
        let mut env_agent = EnvAgent::new(envs, vec![1, 2, 3]).unwrap();
        let mut ws = Workspace::new(6, 3);
        rollout(&mut ws, &mut [&mut env_agent, &mut FixedPolicy], 0..6).unwrap();
        assert_eq!(ws.all("env/obs").unwrap().size(), vec![6, 3, 2]);
        assert_eq!(ws.all("action").unwrap().size(), vec![6, 3, 1]);

        // Env i stepped by hand must match column i, row t.
        for (i, a) in [1.0f32, -1.0, 0.0].into_iter().enumerate() {
            let mut env = LineWalk::new(0.0, 10.0, 4);
            let mut expected = vec![env.reset(i as u64 + 1).unwrap().0];
            for _ in 0..4 {
                expected.push(env.step(&[a]).unwrap().obs);
            }
            for t in 0..6 {
                let row = Vec::<f32>::try_from(ws.get("env/obs", t).unwrap().get(i as i64)).unwrap();
                assert_eq!(row, expected[t.min(4)], "env {i} at t {t}");
            }
        }
        let done = Vec::<bool>::try_from(ws.all("env/done").unwrap().select(1, 0)).unwrap();
        assert_eq!(done, vec![false, false, false, false, true, true], "truncated at t = 4, then stays done");
        let truncated = Vec::<bool>::try_from(ws.all("env/truncated").unwrap().select(1, 0)).unwrap();
        assert_eq!(truncated, vec![false, false, false, false, true, false], "the end is reported once");
        assert!(env_agent.all_done());
    }

    #[test]
    fn bad_writes_and_reads_are_errors() {
        let mut ws = Workspace::new(2, 3);
        assert!(ws.set("x", 0, &Tensor::zeros([2], (Kind::Float, tch::Device::Cpu))).is_err(), "wrong env count");
        assert!(ws.set("x", 2, &Tensor::zeros([3], (Kind::Float, tch::Device::Cpu))).is_err(), "past the end");
        ws.set("x", 0, &Tensor::zeros([3], (Kind::Float, tch::Device::Cpu))).unwrap();
        assert!(ws.set("x", 1, &Tensor::zeros([3, 2], (Kind::Float, tch::Device::Cpu))).is_err(), "shape changed");
        assert!(ws.get("y", 0).is_err());
        assert!(EnvAgent::new(vec![LineWalk::new(0.0, 1.0, 2)], vec![]).is_err());
    }
}
