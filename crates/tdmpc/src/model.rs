//! TOLD: the Task-Oriented Latent Dynamics model (encoder h, dynamics d, reward R, twin Q)
//! and the policy pi, with the reference's layer shapes and initialisation.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::Config;

/// Linear layer with orthogonal weights and zero bias (the reference's `orthogonal_init`).
fn linear(path: nn::Path, inputs: i64, outputs: i64) -> nn::Linear {
    let config = nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain: 1.0 },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    };
    nn::linear(path, inputs, outputs, config)
}

/// A last layer of all zeros, so reward and value predictions start at exactly 0.
fn zero_linear(path: nn::Path, inputs: i64, outputs: i64) -> nn::Linear {
    let config = nn::LinearConfig { ws_init: nn::Init::Const(0.0), bs_init: Some(nn::Init::Const(0.0)), bias: true };
    nn::linear(path, inputs, outputs, config)
}

/// Linear -> ELU -> Linear -> ELU -> Linear: the shape of d, R and pi.
fn mlp(path: &nn::Path, inputs: i64, hidden: i64, outputs: i64, zero_last: bool) -> nn::Sequential {
    let last = if zero_last { zero_linear(path / "2", hidden, outputs) } else { linear(path / "2", hidden, outputs) };
    nn::seq()
        .add(linear(path / "0", inputs, hidden))
        .add_fn(Tensor::elu)
        .add(linear(path / "1", hidden, hidden))
        .add_fn(Tensor::elu)
        .add(last)
}

/// Q(z, a): Linear -> LayerNorm -> tanh -> Linear -> ELU -> Linear(1), last layer zero.
fn q_head(path: &nn::Path, inputs: i64, hidden: i64) -> nn::Sequential {
    nn::seq()
        .add(linear(path / "0", inputs, hidden))
        .add(nn::layer_norm(path / "norm", vec![hidden], Default::default()))
        .add_fn(Tensor::tanh)
        .add(linear(path / "1", hidden, hidden))
        .add_fn(Tensor::elu)
        .add(zero_linear(path / "2", hidden, 1))
}

/// The world model: everything trained by the model loss. pi lives in [`Policy`], its own
/// VarStore, so that its optimiser and the model's never share a parameter.
#[derive(Debug)]
pub struct Told {
    h: nn::Sequential,
    d: nn::Sequential,
    r: nn::Sequential,
    q1: nn::Sequential,
    q2: nn::Sequential,
}

impl Told {
    pub fn new(path: &nn::Path, obs_dim: i64, action_dim: i64, cfg: &Config) -> Self {
        let (latent, za) = (cfg.latent_dim, cfg.latent_dim + action_dim);
        let encoder = path / "h";
        Told {
            h: nn::seq().add(linear(&encoder / "0", obs_dim, cfg.enc_dim)).add_fn(Tensor::elu).add(linear(
                &encoder / "1",
                cfg.enc_dim,
                latent,
            )),
            d: mlp(&(path / "d"), za, cfg.mlp_dim, latent, false),
            r: mlp(&(path / "r"), za, cfg.mlp_dim, 1, true),
            q1: q_head(&(path / "q1"), za, cfg.mlp_dim),
            q2: q_head(&(path / "q2"), za, cfg.mlp_dim),
        }
    }

    /// h: observation -> latent state.
    pub fn encode(&self, obs: &Tensor) -> Tensor {
        self.h.forward(obs)
    }

    /// (d, R): the next latent state and the predicted reward [.., 1].
    pub fn next(&self, z: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let za = Tensor::cat(&[z, a], -1);
        (self.d.forward(&za), self.r.forward(&za))
    }

    /// The twin Q values, each [.., 1].
    pub fn q(&self, z: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let za = Tensor::cat(&[z, a], -1);
        (self.q1.forward(&za), self.q2.forward(&za))
    }

    pub fn min_q(&self, z: &Tensor, a: &Tensor) -> Tensor {
        let (q1, q2) = self.q(z, a);
        q1.minimum(&q2)
    }
}

/// pi(z): a deterministic tanh policy; exploration adds clipped Gaussian noise.
#[derive(Debug)]
pub struct Policy {
    pi: nn::Sequential,
    action_dim: i64,
}

impl Policy {
    pub fn new(path: &nn::Path, action_dim: i64, cfg: &Config) -> Self {
        Policy { pi: mlp(&(path / "pi"), cfg.latent_dim, cfg.mlp_dim, action_dim, false), action_dim }
    }

    pub fn action_dim(&self) -> i64 {
        self.action_dim
    }

    /// tanh(pi(z)), plus N(0, std) noise clipped to +-0.3 when std > 0, kept inside [-1, 1]
    /// (the reference's TruncatedNormal sample).
    pub fn act(&self, z: &Tensor, std: f64) -> Tensor {
        let mu = self.pi.forward(z).tanh();
        if std <= 0.0 {
            return mu;
        }
        let eps = (mu.randn_like() * std).clamp(-0.3, 0.3);
        let bound = 1.0 - 1e-6;
        // Straight-through clamp, as the reference: the gradient flows as if unclamped.
        let x = &mu + eps;
        let clamped = x.clamp(-bound, bound);
        &x - x.detach() + clamped.detach()
    }
}

/// Mean-over-the-last-dim squared error per row, [.., 1].
pub fn mse_rows(a: &Tensor, b: &Tensor) -> Tensor {
    (a - b).square().mean_dim(-1, true, Kind::Float)
}
