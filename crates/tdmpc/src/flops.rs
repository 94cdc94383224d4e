//! Floating-point operations of a planning call and of an update, counted from the layer
//! shapes (2 per multiply-add; a backward pass costs twice its forward pass).

use crate::Config;

/// Multiply-adds per row of each network.
struct Macs {
    encoder: f64,
    dynamics: f64,
    reward: f64,
    pi: f64,
    q: f64,
}

fn macs(cfg: &Config, obs_dim: usize, action_dim: usize) -> Macs {
    let (o, a) = (obs_dim as f64, action_dim as f64);
    let (e, m, l) = (cfg.enc_dim as f64, cfg.mlp_dim as f64, cfg.latent_dim as f64);
    Macs {
        encoder: o * e + e * l,
        dynamics: (l + a) * m + m * m + m * l,
        reward: (l + a) * m + m * m + m,
        pi: l * m + m * m + m * a,
        q: (l + a) * m + m * m + m,
    }
}

/// One planning call at `horizon`, for one environment.
pub fn plan(cfg: &Config, obs_dim: usize, action_dim: usize, horizon: usize) -> f64 {
    let n = macs(cfg, obs_dim, action_dim);
    let (h, pi_trajs) = (horizon as f64, cfg.num_pi_trajs() as f64);
    let rows = cfg.num_samples as f64 + pi_trajs;
    let policy_rollout = h * pi_trajs * (n.pi + n.dynamics + n.reward);
    let iteration = rows * (h * (n.dynamics + n.reward) + n.pi + 2.0 * n.q);
    2.0 * (n.encoder + policy_rollout + cfg.iterations as f64 * iteration)
}

/// One update (model and policy) at the configured horizon and batch size.
pub fn update(cfg: &Config, obs_dim: usize, action_dim: usize) -> f64 {
    let n = macs(cfg, obs_dim, action_dim);
    let (h, b) = (cfg.horizon as f64, cfg.batch_size as f64);
    let with_grad = 3.0; // forward + backward
    let per_step = with_grad * (2.0 * n.q + n.dynamics + n.reward) + 2.0 * n.encoder + n.pi + 2.0 * n.q;
    let model = with_grad * n.encoder + h * per_step;
    // Q's weights take no gradient in the policy update: forward + input gradient only.
    let policy = (h + 1.0) * (with_grad * n.pi + 2.0 * 2.0 * n.q);
    2.0 * b * (model + policy)
}
