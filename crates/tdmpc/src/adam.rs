//! Adam, as torch.optim.Adam computes it, with its state open for checkpoints
//! (tch's optimiser keeps its moments inside libtorch, out of reach of a resume).

use tch::{Kind, Tensor, nn};

#[derive(Debug)]
pub struct Adam {
    lr: f64,
    betas: (f64, f64),
    eps: f64,
    /// (name, parameter, first moment, second moment), sorted by name.
    params: Vec<(String, Tensor, Tensor, Tensor)>,
    steps: i64,
}

impl Adam {
    /// Adam over every trainable variable of `vs` (betas 0.9, 0.999; eps 1e-8).
    pub fn new(vs: &nn::VarStore, lr: f64) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, v)| v.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let params = vars
            .into_iter()
            .map(|(name, p)| {
                let (m, v) = (p.zeros_like(), p.zeros_like());
                (name, p, m, v)
            })
            .collect();
        Adam { lr, betas: (0.9, 0.999), eps: 1e-8, params, steps: 0 }
    }

    pub fn parameters(&self) -> Vec<Tensor> {
        self.params.iter().map(|(_, p, _, _)| p.shallow_clone()).collect()
    }

    pub fn zero_grad(&mut self) {
        for (_, p, _, _) in &mut self.params {
            p.zero_grad();
        }
    }

    pub fn step(&mut self) {
        self.steps += 1;
        let (b1, b2) = self.betas;
        let correction1 = 1.0 - b1.powi(self.steps as i32);
        let correction2_sqrt = (1.0 - b2.powi(self.steps as i32)).sqrt();
        tch::no_grad(|| {
            for (_, p, m, v) in &mut self.params {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2).g_add_(&(g.square() * (1.0 - b2)));
                let denom = v.sqrt() / correction2_sqrt + self.eps;
                let _ = p.g_sub_(&(&*m / denom * (self.lr / correction1)));
            }
        });
    }

    /// The moments and the step count, named for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut state = vec![("steps".to_string(), Tensor::from_slice(&[self.steps]))];
        for (name, _, m, v) in &self.params {
            state.push((format!("m.{name}"), m.shallow_clone()));
            state.push((format!("v.{name}"), v.shallow_clone()));
        }
        state
    }

    /// Restore from [`Adam::state`]; every moment must be present.
    pub fn load_state(&mut self, lookup: &dyn Fn(&str) -> Option<Tensor>) -> Result<(), String> {
        let missing = |k: &str| format!("checkpoint lacks optimiser entry {k}");
        self.steps = lookup("steps").ok_or_else(|| missing("steps"))?.int64_value(&[0]);
        tch::no_grad(|| {
            for (name, _, m, v) in &mut self.params {
                m.copy_(&lookup(&format!("m.{name}")).ok_or_else(|| missing(name))?.to_kind(Kind::Float));
                v.copy_(&lookup(&format!("v.{name}")).ok_or_else(|| missing(name))?.to_kind(Kind::Float));
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_torch_adam_on_a_quadratic() {
        // torch.optim.Adam([x], lr=0.1) on f(x) = sum(x^2) from x = [1, -2], three steps,
        // computed by hand: the first step moves each coordinate by lr against its sign.
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let x = vs.root().var_copy("x", &Tensor::from_slice(&[1.0f32, -2.0]));
        let mut adam = Adam::new(&vs, 0.1);
        adam.zero_grad();
        (&x * &x).sum(Kind::Float).backward();
        adam.step();
        let after = Vec::<f32>::try_from(&x).unwrap();
        assert!((after[0] - 0.9).abs() < 1e-5 && (after[1] + 1.9).abs() < 1e-5, "{after:?}");
        assert_eq!(adam.state().len(), 3);
    }
}
