//! The TD-MPC agent: TOLD, its EMA target, the policy, two Adam optimisers, and the update
//! of the paper (shared/reference/TDMPC.md, "Update").

use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::model::{Policy, Told, mse_rows};
use crate::planner::{self, Learned, Plan, PlanParams, PlanState};
use crate::replay::Replay;
use crate::{Config, TdmpcError};

/// The losses and gradient norm of one update, for train.csv.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateStats {
    pub consistency: f64,
    pub reward: f64,
    pub value: f64,
    pub pi: f64,
    pub grad_norm: f64,
}

#[derive(Debug)]
pub struct TdMpc {
    pub cfg: Config,
    device: Device,
    model_vs: nn::VarStore,
    model: Told,
    target_vs: nn::VarStore,
    target: Told,
    pi_vs: nn::VarStore,
    policy: Policy,
    model_opt: Adam,
    pi_opt: Adam,
    updates: usize,
    /// The kinds matrix products run in when planning and when updating (Config::precision
    /// and Config::update_precision, resolved for the device).
    plan_kind: Kind,
    update_kind: Kind,
    /// A detached copy of TOLD and pi in `plan_kind`, made after the last update; None when
    /// stale or when planning in f32 (planning then uses the live model).
    planning_copy: Option<(Told, Policy)>,
}

impl TdMpc {
    pub fn new(obs_dim: usize, action_dim: usize, cfg: Config, device: Device) -> Result<Self, TdmpcError> {
        cfg.validate()?;
        let (obs_dim, action_dim) = (obs_dim as i64, action_dim as i64);
        let model_vs = nn::VarStore::new(device);
        let model = Told::new(&model_vs.root(), obs_dim, action_dim, &cfg);
        let mut target_vs = nn::VarStore::new(device);
        let target = Told::new(&target_vs.root(), obs_dim, action_dim, &cfg);
        target_vs.copy(&model_vs)?;
        target_vs.freeze();
        let pi_vs = nn::VarStore::new(device);
        let policy = Policy::new(&pi_vs.root(), action_dim, &cfg);
        let model_opt = Adam::new(&model_vs, cfg.lr);
        let pi_opt = Adam::new(&pi_vs, cfg.lr);
        let (plan_kind, update_kind) = (cfg.precision.resolve(device), cfg.update_precision.resolve(device));
        Ok(TdMpc {
            cfg,
            device,
            model_vs,
            model,
            target_vs,
            target,
            pi_vs,
            policy,
            model_opt,
            pi_opt,
            updates: 0,
            plan_kind,
            update_kind,
            planning_copy: None,
        })
    }

    /// Plan actions for a batch of observations [E, obs], one [`PlanState`] per row, at
    /// training step `step` (agent steps); `explore` adds the planner's exploration noise.
    pub fn act(&mut self, obs: &Tensor, states: &mut [PlanState], step: usize, explore: bool) -> Plan {
        let _guard = tch::no_grad_guard();
        if self.plan_kind != Kind::Float && self.planning_copy.is_none() {
            self.planning_copy = Some((self.model.detached(self.plan_kind), self.policy.detached(self.plan_kind)));
        }
        let (model, policy) = match &self.planning_copy {
            Some((model, policy)) => (model, policy),
            None => (&self.model, &self.policy),
        };
        let z = model.encode(&obs.to_device(self.device).to_kind(self.plan_kind));
        let params = PlanParams::at_step(&self.cfg, step, explore);
        planner::plan(&Learned { model, policy, min_std: self.cfg.min_std }, &self.cfg, &z, states, params)
    }

    /// The kinds matrix products run in: (planning, updates).
    pub fn kinds(&self) -> (Kind, Kind) {
        (self.plan_kind, self.update_kind)
    }

    /// One gradient update of the model and the policy from a batch of replayed sequences.
    pub fn update(&mut self, replay: &mut Replay) -> UpdateStats {
        self.planning_copy = None;
        let cfg = &self.cfg;
        let batch = replay.sample(cfg.batch_size);
        let to = |t: &Tensor| t.to_device(self.device);
        let (reward, terminal) = (to(&batch.reward), to(&batch.terminal));
        // Products run in the update kind; losses are taken in f32.
        let (obs, action) = (to(&batch.obs).to_kind(self.update_kind), to(&batch.action).to_kind(self.update_kind));
        let float = |t: Tensor| t.to_kind(Kind::Float);
        let horizon = cfg.horizon as i64;
        // Every weight cast to the update kind once, not once per use (a no-op in f32).
        let (model, target) = (self.model.cast(self.update_kind), self.target.detached(self.update_kind));

        let batch_size = cfg.batch_size as i64;
        // The targets depend only on the observed sequence, so all H steps are computed in
        // one batch: the latent targets from the target encoder, and the TD targets
        // r_t + gamma * min Q_target(h(o_t+1), pi(h(o_t+1))), with no bootstrap through a true
        // terminal state (truncations bootstrap).
        let (target_zs, td_targets) = tch::no_grad(|| {
            let next_obs = obs.narrow(0, 1, horizon).reshape([horizon * batch_size, -1]);
            let online_next = model.encode(&next_obs);
            let next_q = float(target.min_q(&online_next, &self.policy.act(&online_next, cfg.min_std)));
            let bootstrap: Tensor = (1.0 - &terminal) * cfg.discount;
            let td: Tensor = &reward + bootstrap * next_q.reshape([horizon, batch_size, 1]);
            (float(target.encode(&next_obs)).reshape([horizon, batch_size, -1]), td)
        });

        let mut z = model.encode(&obs.get(0));
        let mut zs = vec![z.detach()];
        let zeros = || Tensor::zeros([batch_size, 1], (Kind::Float, self.device));
        let (mut consistency, mut reward_loss, mut value_loss, mut priority) = (zeros(), zeros(), zeros(), zeros());
        for t in 0..horizon {
            let a = action.get(t);
            let (q1, q2) = model.q(&z, &a);
            let (q1, q2, td_target) = (float(q1), float(q2), td_targets.get(t));
            let (next_z, reward_hat) = model.next(&z, &a);
            z = next_z;
            zs.push(z.detach());
            let rho = cfg.rho.powi(t as i32);
            consistency += mse_rows(&float(z.shallow_clone()), &target_zs.get(t)) * rho;
            reward_loss += (float(reward_hat) - reward.get(t)).square() * rho;
            value_loss += ((&q1 - &td_target).square() + (&q2 - &td_target).square()) * rho;
            priority += ((&q1 - &td_target).abs() + (&q2 - &td_target).abs()) * rho;
        }
        let total = consistency.clamp_max(1e4) * cfg.consistency_coef
            + reward_loss.clamp_max(1e4) * cfg.reward_coef
            + value_loss.clamp_max(1e4) * cfg.value_coef;
        let weighted = (total.squeeze_dim(1) * to(&batch.weights)).mean(Kind::Float);
        self.model_opt.zero_grad();
        // The reference scales this gradient by 1/H with a hook; scaling the loss is the same.
        (&weighted / horizon as f64).backward();
        let grad_norm = self.model_opt.step(cfg.grad_clip_norm);
        replay.update_priorities(&batch.idxs, &priority.clamp_max(1e4).detach().to_device(Device::Cpu));

        let frozen = self.model.detached(self.update_kind);
        let pi = self.update_pi(&frozen, &zs);
        if self.plan_kind == self.update_kind && self.plan_kind != Kind::Float {
            // The snapshot is exactly what the next planning call would cast: keep it.
            self.planning_copy = Some((frozen, self.policy.detached(self.plan_kind)));
        }
        self.updates += 1;
        if self.updates.is_multiple_of(self.cfg.update_freq) {
            self.ema_target();
        }
        UpdateStats {
            consistency: consistency.mean(Kind::Float).double_value(&[]),
            reward: reward_loss.mean(Kind::Float).double_value(&[]),
            value: value_loss.mean(Kind::Float).double_value(&[]),
            pi,
            grad_norm,
        }
    }

    /// Policy loss: sum_t rho^t mean(-min Q(z_t, pi(z_t))) over the detached latents. Q comes
    /// from `frozen`, a detached snapshot of the updated model, so Q's parameters take no
    /// gradient (the reference's track_q_grad(False)) and only pi's optimiser steps.
    fn update_pi(&mut self, frozen: &Told, zs: &[Tensor]) -> f64 {
        let cfg = &self.cfg;
        // All H + 1 latents in one batch: loss = -sum_t rho^t mean_b min Q(z_t, pi(z_t)).
        let (steps, batch) = (zs.len() as i64, zs[0].size()[0]);
        let z = Tensor::cat(zs, 0);
        let q = frozen.min_q(&z, &self.policy.act(&z, cfg.min_std)).to_kind(Kind::Float);
        let rho: Vec<f32> = (0..steps).map(|t| cfg.rho.powi(t as i32) as f32).collect();
        let per_step = q.reshape([steps, batch]).mean_dim(1, false, Kind::Float);
        let loss = -(per_step * Tensor::from_slice(&rho).to_device(self.device)).sum(Kind::Float);
        self.pi_opt.zero_grad();
        loss.backward();
        self.pi_opt.step(cfg.grad_clip_norm);
        loss.double_value(&[])
    }

    /// target <- (1 - tau) target + tau online, every parameter.
    fn ema_target(&mut self) {
        let tau = self.cfg.tau;
        let online = self.model_vs.variables();
        tch::no_grad(|| {
            for (name, mut target) in self.target_vs.variables() {
                if let Some(source) = online.get(&name) {
                    target.copy_(&(&target * (1.0 - tau) + source * tau));
                }
            }
        });
    }

    pub fn updates(&self) -> usize {
        self.updates
    }

    /// Everything an update depends on, named for a checkpoint: the three variable stores,
    /// both optimisers' moments, and the update count.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut state = vec![("updates".to_string(), Tensor::from_slice(&[self.updates as i64]))];
        for (prefix, vs) in [("model", &self.model_vs), ("target", &self.target_vs), ("pi", &self.pi_vs)] {
            state.extend(vs.variables().into_iter().map(|(k, v)| (format!("{prefix}.{k}"), v)));
        }
        for (prefix, opt) in [("model_opt", &self.model_opt), ("pi_opt", &self.pi_opt)] {
            state.extend(opt.state().into_iter().map(|(k, v)| (format!("{prefix}.{k}"), v)));
        }
        state
    }

    /// Restore from [`TdMpc::state`].
    pub fn load_state(&mut self, lookup: &dyn Fn(&str) -> Option<Tensor>) -> Result<(), TdmpcError> {
        self.planning_copy = None;
        let missing = |k: &str| TdmpcError::Checkpoint(format!("no entry {k}"));
        self.updates = lookup("updates").ok_or_else(|| missing("updates"))?.int64_value(&[0]) as usize;
        tch::no_grad(|| -> Result<(), TdmpcError> {
            for (prefix, vs) in [("model", &self.model_vs), ("target", &self.target_vs), ("pi", &self.pi_vs)] {
                for (k, mut v) in vs.variables() {
                    let key = format!("{prefix}.{k}");
                    v.copy_(&lookup(&key).ok_or_else(|| missing(&key))?);
                }
            }
            Ok(())
        })?;
        for (prefix, opt) in [("model_opt", &mut self.model_opt), ("pi_opt", &mut self.pi_opt)] {
            opt.load_state(&|k| lookup(&format!("{prefix}.{k}"))).map_err(TdmpcError::Checkpoint)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Episode;

    fn small() -> Config {
        Config {
            enc_dim: 32,
            mlp_dim: 32,
            latent_dim: 8,
            batch_size: 16,
            num_samples: 32,
            num_elites: 4,
            ..Config::default()
        }
    }

    /// Overwrite every variable of `vs` with N(0, scale^2) noise, so gradients are non-trivial.
    fn randomise(vs: &nn::VarStore, scale: f64) {
        tch::no_grad(|| {
            for (_, mut v) in vs.variables() {
                v.copy_(&(v.randn_like() * scale));
            }
        });
    }

    fn snapshot(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(k, v)| (k, v.copy())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    #[test]
    fn the_reference_initialisation_is_applied() {
        tch::manual_seed(0);
        let agent = TdMpc::new(5, 2, Config::default(), Device::Cpu).unwrap();
        let z = Tensor::randn([7, 50], (Kind::Float, Device::Cpu));
        let a = Tensor::rand([7, 2], (Kind::Float, Device::Cpu));
        let (_, reward) = agent.model.next(&z, &a);
        let (q1, q2) = agent.model.q(&z, &a);
        for out in [reward, q1, q2] {
            assert_eq!(f64::try_from(out.abs().max()).unwrap(), 0.0, "zeroed last layers predict exactly 0");
        }
        let vars = agent.model_vs.variables();
        let w = &vars["h.0.weight"]; // [256, 5]: orthonormal columns
        assert!(w.transpose(0, 1).matmul(w).allclose(&Tensor::eye(5, (Kind::Float, Device::Cpu)), 1e-4, 1e-4, false));
        assert_eq!(f64::try_from(vars["d.1.bias"].abs().max()).unwrap(), 0.0);
        let target = agent.target_vs.variables();
        assert!(vars.iter().all(|(k, v)| target[k].equal(v)), "the target starts as a copy");
    }

    #[test]
    fn the_policy_loss_leaves_q_unchanged() {
        tch::manual_seed(1);
        let mut agent = TdMpc::new(3, 1, small(), Device::Cpu).unwrap();
        randomise(&agent.model_vs, 0.1);
        let before_model = snapshot(&agent.model_vs);
        let before_pi = snapshot(&agent.pi_vs);
        let zs: Vec<Tensor> = (0..3).map(|_| Tensor::randn([16, 8], (Kind::Float, Device::Cpu))).collect();
        agent.update_pi(&agent.model.detached(Kind::Float), &zs);
        let after_model = snapshot(&agent.model_vs);
        assert!(before_model.iter().zip(&after_model).all(|(a, b)| a.1.equal(&b.1)), "model (incl. Q) unchanged");
        let after_pi = snapshot(&agent.pi_vs);
        assert!(before_pi.iter().zip(&after_pi).any(|(a, b)| !a.1.equal(&b.1)), "pi moved");
    }

    #[test]
    fn the_target_is_an_exponential_moving_average() {
        tch::manual_seed(2);
        let mut agent = TdMpc::new(3, 1, small(), Device::Cpu).unwrap();
        randomise(&agent.model_vs, 1.0);
        let online = snapshot(&agent.model_vs);
        let target = snapshot(&agent.target_vs);
        agent.ema_target();
        for ((name, o), (_, t)) in online.iter().zip(&target) {
            let expected = t * 0.99 + o * 0.01;
            assert!(agent.target_vs.variables()[name].allclose(&expected, 1e-6, 1e-7, false), "{name}");
        }
    }

    #[test]
    fn updates_run_and_move_the_target_every_update_freq() {
        tch::manual_seed(3);
        let mut agent = TdMpc::new(2, 1, small(), Device::Cpu).unwrap();
        let mut replay = Replay::new(200, 2, 1, 5, 0.6, 0.4);
        for e in 0..4 {
            let len = 20;
            replay.push(&Episode {
                obs: (0..=len).flat_map(|t| [t as f32 / 20.0, e as f32]).collect(),
                actions: (0..len).map(|t| ((t * 7) % 5) as f32 / 5.0 - 0.5).collect(),
                rewards: (0..len).map(|t| t as f32 / 20.0).collect(),
                terminated: e % 2 == 0,
            });
        }
        let target = snapshot(&agent.target_vs);
        let first = agent.update(&mut replay);
        assert!(snapshot(&agent.target_vs).iter().zip(&target).all(|(a, b)| a.1.equal(&b.1)), "no EMA after 1 update");
        let mut last = first;
        for _ in 0..60 {
            last = agent.update(&mut replay);
        }
        assert!(snapshot(&agent.target_vs).iter().zip(&target).any(|(a, b)| !a.1.equal(&b.1)), "EMA after 2 updates");
        assert!([last.consistency, last.reward, last.value, last.pi, last.grad_norm].iter().all(|x| x.is_finite()));
        assert!(last.reward < first.reward, "reward loss falls: {} -> {}", first.reward, last.reward);
        assert_eq!(agent.updates(), 61);
    }
}
