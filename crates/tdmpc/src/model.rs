//! TOLD: the Task-Oriented Latent Dynamics model (encoder h, dynamics d, reward R, twin Q)
//! and the policy pi, with the reference's layer shapes and initialisation.
//!
//! Parameters are f32 masters. Every layer computes in the kind of its input: a bf16 input
//! casts the weights to bf16 on the way (autocast by hand), and gradients flow back through
//! the cast into the f32 masters. [`Told::cast`] makes a detached copy in one kind for
//! planning, where weights do not change between updates.

use tch::nn::{self, Init};
use tch::{Kind, Tensor};

use crate::Config;

/// y = x W^T + b, computed in the kind of x.
#[derive(Debug)]
struct Dense {
    w: Tensor,
    b: Tensor,
}

impl Dense {
    /// Orthogonal weights and zero bias (the reference's `orthogonal_init`), or all zeros
    /// for the last layers of R and Q, so that their predictions start at exactly 0.
    fn new(path: nn::Path, inputs: i64, outputs: i64, zero: bool) -> Self {
        let init = if zero { Init::Const(0.0) } else { Init::Orthogonal { gain: 1.0 } };
        Dense { w: path.var("weight", &[outputs, inputs], init), b: path.var("bias", &[outputs], Init::Const(0.0)) }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let kind = x.kind();
        if kind == self.w.kind() {
            x.linear(&self.w, Some(&self.b))
        } else {
            x.linear(&self.w.to_kind(kind), Some(&self.b.to_kind(kind)))
        }
    }

    fn cast(&self, kind: Kind) -> Self {
        Dense { w: self.w.detach().to_kind(kind), b: self.b.detach().to_kind(kind) }
    }
}

/// Linear -> ELU -> Linear -> ELU -> Linear: the shape of d, R and pi.
#[derive(Debug)]
struct Mlp([Dense; 3]);

impl Mlp {
    fn new(path: &nn::Path, inputs: i64, hidden: i64, outputs: i64, zero_last: bool) -> Self {
        Mlp([
            Dense::new(path / "0", inputs, hidden, false),
            Dense::new(path / "1", hidden, hidden, false),
            Dense::new(path / "2", hidden, outputs, zero_last),
        ])
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let [a, b, c] = &self.0;
        c.forward(&b.forward(&a.forward(x).elu()).elu())
    }

    fn cast(&self, kind: Kind) -> Self {
        let [a, b, c] = &self.0;
        Mlp([a.cast(kind), b.cast(kind), c.cast(kind)])
    }
}

/// Q(z, a): Linear -> LayerNorm -> tanh -> Linear -> ELU -> Linear(1), last layer zero.
#[derive(Debug)]
struct QHead {
    first: Dense,
    norm: (Tensor, Tensor),
    hidden: Dense,
    last: Dense,
}

impl QHead {
    fn new(path: &nn::Path, inputs: i64, hidden: i64) -> Self {
        let norm = path / "norm";
        QHead {
            first: Dense::new(path / "0", inputs, hidden, false),
            norm: (norm.var("weight", &[hidden], Init::Const(1.0)), norm.var("bias", &[hidden], Init::Const(0.0))),
            hidden: Dense::new(path / "1", hidden, hidden, false),
            last: Dense::new(path / "2", hidden, 1, true),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.first.forward(x);
        let (w, b) = (self.norm.0.to_kind(h.kind()), self.norm.1.to_kind(h.kind()));
        let h = h.layer_norm([h.size()[h.dim() - 1]], Some(&w), Some(&b), 1e-5, true).tanh();
        self.last.forward(&self.hidden.forward(&h).elu())
    }

    fn parameters(&self) -> Vec<Tensor> {
        let layers = [&self.first, &self.hidden, &self.last];
        let mut params: Vec<Tensor> = layers.iter().flat_map(|l| [l.w.shallow_clone(), l.b.shallow_clone()]).collect();
        params.extend([self.norm.0.shallow_clone(), self.norm.1.shallow_clone()]);
        params
    }

    fn cast(&self, kind: Kind) -> Self {
        QHead {
            first: self.first.cast(kind),
            norm: (self.norm.0.detach().to_kind(kind), self.norm.1.detach().to_kind(kind)),
            hidden: self.hidden.cast(kind),
            last: self.last.cast(kind),
        }
    }
}

/// The world model: everything trained by the model loss. pi lives in [`Policy`], its own
/// VarStore, so that its optimiser and the model's never share a parameter.
#[derive(Debug)]
pub struct Told {
    h: [Dense; 2],
    d: Mlp,
    r: Mlp,
    q1: QHead,
    q2: QHead,
}

impl Told {
    pub fn new(path: &nn::Path, obs_dim: i64, action_dim: i64, cfg: &Config) -> Self {
        let (latent, za) = (cfg.latent_dim, cfg.latent_dim + action_dim);
        let encoder = path / "h";
        Told {
            h: [
                Dense::new(&encoder / "0", obs_dim, cfg.enc_dim, false),
                Dense::new(&encoder / "1", cfg.enc_dim, latent, false),
            ],
            d: Mlp::new(&(path / "d"), za, cfg.mlp_dim, latent, false),
            r: Mlp::new(&(path / "r"), za, cfg.mlp_dim, 1, true),
            q1: QHead::new(&(path / "q1"), za, cfg.mlp_dim),
            q2: QHead::new(&(path / "q2"), za, cfg.mlp_dim),
        }
    }

    /// A detached copy computing in `kind`, for planning.
    pub fn cast(&self, kind: Kind) -> Self {
        Told {
            h: [self.h[0].cast(kind), self.h[1].cast(kind)],
            d: self.d.cast(kind),
            r: self.r.cast(kind),
            q1: self.q1.cast(kind),
            q2: self.q2.cast(kind),
        }
    }

    /// h: observation -> latent state.
    pub fn encode(&self, obs: &Tensor) -> Tensor {
        self.h[1].forward(&self.h[0].forward(obs).elu())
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

    /// Both Q heads' parameters (handles to the same storage).
    pub fn q_parameters(&self) -> Vec<Tensor> {
        self.q1.parameters().into_iter().chain(self.q2.parameters()).collect()
    }

    pub fn min_q(&self, z: &Tensor, a: &Tensor) -> Tensor {
        let (q1, q2) = self.q(z, a);
        q1.minimum(&q2)
    }
}

/// pi(z): a deterministic tanh policy; exploration adds clipped Gaussian noise.
#[derive(Debug)]
pub struct Policy {
    pi: Mlp,
    action_dim: i64,
}

impl Policy {
    pub fn new(path: &nn::Path, action_dim: i64, cfg: &Config) -> Self {
        Policy { pi: Mlp::new(&(path / "pi"), cfg.latent_dim, cfg.mlp_dim, action_dim, false), action_dim }
    }

    /// A detached copy computing in `kind`, for planning.
    pub fn cast(&self, kind: Kind) -> Self {
        Policy { pi: self.pi.cast(kind), action_dim: self.action_dim }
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
