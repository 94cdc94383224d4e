//! The hyperparameters, with the reference's names and defaults (docs/tdmpc.md, section 7).

use crate::TdmpcError;

/// TD-MPC's configuration. Step counts are agent steps (one decision) unless named `env_`.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub discount: f64,
    pub action_repeat: usize,
    /// Planner
    pub iterations: usize,
    pub num_samples: usize,
    pub num_elites: usize,
    pub mixture_coef: f64,
    pub min_std: f64,
    pub temperature: f64,
    pub momentum: f64,
    pub horizon: usize,
    /// Learning
    pub batch_size: usize,
    pub lr: f64,
    pub consistency_coef: f64,
    pub reward_coef: f64,
    pub value_coef: f64,
    pub rho: f64,
    pub grad_clip_norm: f64,
    pub std_schedule: Linear,
    pub horizon_schedule: Linear,
    pub per_alpha: f64,
    pub per_beta: f64,
    pub seed_steps: usize,
    pub update_freq: usize,
    pub tau: f64,
    /// Architecture
    pub enc_dim: i64,
    pub mlp_dim: i64,
    pub latent_dim: i64,
    /// Channels of each convolution of the pixel encoder.
    pub num_channels: i64,
    /// Products in planning (acting and evaluation).
    pub precision: Precision,
    /// Products in the update's forward and backward passes.
    pub update_precision: Precision,
}

/// The precision of matrix products. Master weights, optimiser state, losses and planner
/// statistics stay f32 in every mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    Fp32,
    Bf16,
    /// bf16 where the hardware has fast bf16 products (AMX or AVX512-BF16 on CPU, CUDA), else fp32.
    Auto,
}

impl Precision {
    pub fn parse(text: &str) -> Option<Self> {
        match text.trim() {
            "fp32" => Some(Precision::Fp32),
            "bf16" => Some(Precision::Bf16),
            "auto" => Some(Precision::Auto),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
            Precision::Auto => "auto",
        }
    }

    /// Whether `device` has fast bf16 products: AMX or AVX512-BF16 on a CPU (elsewhere they
    /// are emulated, slower than fp32), any CUDA device.
    pub fn fast_bf16(device: tch::Device) -> bool {
        match device {
            tch::Device::Cpu => std::fs::read_to_string("/proc/cpuinfo")
                .map(|info| info.contains(" amx_bf16") || info.contains(" avx512_bf16"))
                .unwrap_or(false),
            _ => true,
        }
    }

    /// The kind products run in on `device`.
    pub fn resolve(self, device: tch::Device) -> tch::Kind {
        let fast_bf16 = Self::fast_bf16(device);
        match self {
            Precision::Fp32 => tch::Kind::Float,
            Precision::Bf16 => tch::Kind::BFloat16,
            Precision::Auto if fast_bf16 => tch::Kind::BFloat16,
            Precision::Auto => tch::Kind::Float,
        }
    }
}

/// A linear schedule from `start` to `end` over `duration` agent steps, then flat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Linear {
    pub start: f64,
    pub end: f64,
    pub duration: usize,
}

impl Linear {
    pub fn at(&self, step: usize) -> f64 {
        let mix = (step as f64 / self.duration.max(1) as f64).clamp(0.0, 1.0);
        (1.0 - mix) * self.start + mix * self.end
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            discount: 0.99,
            action_repeat: 4,
            iterations: 6,
            num_samples: 512,
            num_elites: 64,
            mixture_coef: 0.05,
            min_std: 0.05,
            temperature: 0.5,
            momentum: 0.1,
            horizon: 5,
            batch_size: 512,
            lr: 1e-3,
            consistency_coef: 2.0,
            reward_coef: 0.5,
            value_coef: 0.1,
            rho: 0.5,
            grad_clip_norm: 10.0,
            std_schedule: Linear { start: 0.5, end: 0.05, duration: 25_000 },
            horizon_schedule: Linear { start: 1.0, end: 5.0, duration: 25_000 },
            per_alpha: 0.6,
            per_beta: 0.4,
            seed_steps: 5_000,
            update_freq: 2,
            tau: 0.01,
            enc_dim: 256,
            mlp_dim: 512,
            latent_dim: 50,
            num_channels: 32,
            // Not the reference's fp32: bf16 products where the hardware has them, which
            // learned the benchmark tasks as the published fp32 runs did, 2.7x as fast per
            // agent step here (results/tdmpc-100k, results/tdmpc-100k-fp32, results/perf).
            precision: Precision::Auto,
            update_precision: Precision::Auto,
        }
    }
}

impl Config {
    /// Keys added after runs had been recorded without them, each with the value that every
    /// run before it computed with: a manifest without the key is read as having that value,
    /// so that adding a key does not make the runs already made another run.
    pub const KEYS_ADDED_LATER: &'static [(&'static str, &'static str)] = &[("num_channels", "32")];

    /// The planning horizon of an episode that starts at agent step `step`:
    /// int(min(horizon, horizon_schedule(step))), at least 1.
    pub fn planning_horizon(&self, step: usize) -> usize {
        (self.horizon_schedule.at(step).min(self.horizon as f64) as usize).max(1)
    }

    /// The reference's overrides for a DMControl domain (humanoid, dog), over `self`; every
    /// other domain keeps `self`. Action repeat comes from the task (gym::TaskId).
    pub fn for_dmc_domain(self, domain: &str) -> Self {
        match domain {
            "humanoid" => Config { iterations: 12, latent_dim: 100, ..self },
            "dog" => Config { iterations: 8, latent_dim: 100, batch_size: 2048, lr: 3e-4, ..self },
            _ => self,
        }
    }

    /// TD-MPC on Meta-World as the published runs trained it (TD-MPC2 repository, whose
    /// results/ hold them): the discount of 100-step episodes, (T/5 - 1)/(T/5) = 0.95
    /// (tdmpc2/tdmpc2.py `_get_discount`, config.yaml `discount_min: 0.95`; the TD-MPC2 paper,
    /// Appendix H, applies it to TD-MPC too), and max(1000, 5T) = 1000 seed steps
    /// (tdmpc2/envs/__init__.py); the rest are TD-MPC's defaults ("the same hyperparameters for
    /// TD-MPC and SAC as in Hansen et al. (2022)", Appendix H). Action repeat 2 comes from the task.
    pub fn for_metaworld(self) -> Self {
        Config { discount: 0.95, seed_steps: 1_000, ..self }
    }

    /// The reference's changes for pixel observations (nicklashansen/tdmpc, cfgs/pixels.yaml:
    /// lr 3e-4, batch_size 256; num_channels 32 is the default; frame_stack and img_size are
    /// the task's, gym::Pixels).
    pub fn for_pixels(self) -> Self {
        Config { lr: 3e-4, batch_size: 256, ..self }
    }

    /// Trajectories drawn from the policy in each planning call (reference: int(coef * samples)).
    pub fn num_pi_trajs(&self) -> usize {
        (self.mixture_coef * self.num_samples as f64) as usize
    }

    /// Apply `key=value` overrides in order, then check the result as a whole (so that
    /// the order of the overrides never decides whether they are accepted).
    pub fn with_overrides<'a>(
        mut self,
        overrides: impl IntoIterator<Item = (&'a str, &'a str)>,
    ) -> Result<Self, TdmpcError> {
        for (key, value) in overrides {
            self.set(key, value)?;
        }
        self.validate()?;
        Ok(self)
    }

    /// Reject values outside each key's range and combinations the algorithm cannot run with.
    /// The upper bounds are far above any published setting; they stop a typo (an extra zero
    /// or three) from asking for terabytes or years before anything is built.
    pub fn validate(&self) -> Result<(), TdmpcError> {
        let counts = [
            ("action_repeat", self.action_repeat, 1, 1_000),
            ("iterations", self.iterations, 1, 100),
            ("num_samples", self.num_samples, 1, 100_000),
            ("horizon", self.horizon, 1, 100),
            ("batch_size", self.batch_size, 1, 100_000),
            ("seed_steps", self.seed_steps, 0, 1_000_000_000),
            ("update_freq", self.update_freq, 1, 1_000_000),
            ("std_schedule duration", self.std_schedule.duration, 0, 1_000_000_000),
            ("horizon_schedule duration", self.horizon_schedule.duration, 0, 1_000_000_000),
        ];
        for (key, value, low, high) in counts {
            if !(low..=high).contains(&value) {
                return Err(TdmpcError::Config(format!("{key}={value}: expected a whole number in {low}..={high}")));
            }
        }
        let widths = [
            ("enc_dim", self.enc_dim, 16_384),
            ("mlp_dim", self.mlp_dim, 16_384),
            ("latent_dim", self.latent_dim, 4_096),
            ("num_channels", self.num_channels, 1_024),
        ];
        for (key, value, high) in widths {
            if !(1..=high).contains(&value) {
                return Err(TdmpcError::Config(format!("{key}={value}: expected a whole number in 1..={high}")));
            }
        }
        // (key, value, low, high, whether low itself is allowed)
        let numbers = [
            ("discount", self.discount, 0.0, 1.0, true),
            ("mixture_coef", self.mixture_coef, 0.0, 1.0, true),
            ("min_std", self.min_std, 0.0, 10.0, false),
            ("temperature", self.temperature, 0.0, 1e6, false),
            ("momentum", self.momentum, 0.0, 1.0, true),
            ("lr", self.lr, 0.0, 1.0, false),
            ("consistency_coef", self.consistency_coef, 0.0, 1e6, true),
            ("reward_coef", self.reward_coef, 0.0, 1e6, true),
            ("value_coef", self.value_coef, 0.0, 1e6, true),
            ("rho", self.rho, 0.0, 1.0, false),
            ("grad_clip_norm", self.grad_clip_norm, 0.0, 1e12, false),
            ("std_schedule start", self.std_schedule.start, 0.0, 10.0, false),
            ("std_schedule end", self.std_schedule.end, 0.0, 10.0, false),
            ("horizon_schedule start", self.horizon_schedule.start, 0.0, 100.0, true),
            ("horizon_schedule end", self.horizon_schedule.end, 0.0, 100.0, true),
            ("per_alpha", self.per_alpha, 0.0, 10.0, true),
            ("per_beta", self.per_beta, 0.0, 1.0, true),
            ("tau", self.tau, 0.0, 1.0, true),
        ];
        for (key, value, low, high, closed) in numbers {
            let above_low = if closed { value >= low } else { value > low };
            if !(above_low && value <= high) {
                let open = if closed { '[' } else { '(' };
                return Err(TdmpcError::Config(format!("{key}={value}: expected a number in {open}{low}, {high}]")));
            }
        }
        if self.num_elites == 0 || self.num_elites > self.num_samples + self.num_pi_trajs() {
            return Err(TdmpcError::Config(format!(
                "num_elites ({}) must be in 1..={} (num_samples + policy trajectories)",
                self.num_elites,
                self.num_samples + self.num_pi_trajs()
            )));
        }
        Ok(())
    }
}

/// A config value as `--set` and manifests spell it.
trait Text: Sized {
    /// What a valid value looks like, for error messages.
    const EXPECTED: &'static str;
    fn parse(text: &str) -> Option<Self>;
    fn show(&self) -> String;
}

impl Text for f64 {
    const EXPECTED: &'static str = "a finite number";
    fn parse(text: &str) -> Option<Self> {
        text.trim().parse().ok().filter(|x: &f64| x.is_finite())
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

impl Text for usize {
    const EXPECTED: &'static str = "a non-negative integer";
    fn parse(text: &str) -> Option<Self> {
        text.trim().parse().ok()
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

impl Text for i64 {
    const EXPECTED: &'static str = "a non-negative integer";
    fn parse(text: &str) -> Option<Self> {
        text.trim().parse().ok().filter(|&n: &i64| n >= 0)
    }
    fn show(&self) -> String {
        self.to_string()
    }
}

impl Text for Linear {
    const EXPECTED: &'static str = "start,end,duration";
    fn parse(text: &str) -> Option<Self> {
        match text.split(',').map(str::trim).collect::<Vec<_>>()[..] {
            [s, e, d] => Some(Linear { start: f64::parse(s)?, end: f64::parse(e)?, duration: d.parse().ok()? }),
            _ => None,
        }
    }
    fn show(&self) -> String {
        format!("{},{},{}", self.start, self.end, self.duration)
    }
}

impl Text for Precision {
    const EXPECTED: &'static str = "fp32, bf16 or auto";
    fn parse(text: &str) -> Option<Self> {
        Precision::parse(text)
    }
    fn show(&self) -> String {
        self.name().to_string()
    }
}

/// The keys that `--set` and suite files take, each the name of a `Config` field: this list
/// is the only place they are named.
macro_rules! keys {
    ($($key:ident),* $(,)?) => {
        impl Config {
            pub const KEYS: &'static [&'static str] = &[$(stringify!($key)),*];

            /// Set one key from text, as `--set key=value` and suite files do. Schedules take
            /// `start,end,duration` (e.g. `std_schedule=0.5,0.05,25000`). Checks the value, not
            /// the whole config: [`Config::with_overrides`] does that.
            pub fn set(&mut self, key: &str, value: &str) -> Result<(), TdmpcError> {
                fn parsed<T: Text>(key: &str, value: &str) -> Result<T, TdmpcError> {
                    T::parse(value).ok_or_else(|| TdmpcError::Config(format!("{key}={value:?}: expected {}", T::EXPECTED)))
                }
                match key {
                    $(stringify!($key) => self.$key = parsed(key, value)?,)*
                    _ => return Err(unknown_key(key)),
                }
                Ok(())
            }

            /// Every key with its value, for manifests.
            pub fn entries(&self) -> Vec<(&'static str, String)> {
                vec![$((stringify!($key), Text::show(&self.$key))),*]
            }
        }
    };
}

keys!(
    discount,
    action_repeat,
    iterations,
    num_samples,
    num_elites,
    mixture_coef,
    min_std,
    temperature,
    momentum,
    horizon,
    batch_size,
    lr,
    consistency_coef,
    reward_coef,
    value_coef,
    rho,
    grad_clip_norm,
    std_schedule,
    horizon_schedule,
    per_alpha,
    per_beta,
    seed_steps,
    update_freq,
    tau,
    enc_dim,
    mlp_dim,
    latent_dim,
    num_channels,
    precision,
    update_precision,
);

fn unknown_key(key: &str) -> TdmpcError {
    let near: Vec<&str> = Config::KEYS.iter().copied().filter(|k| strsim_like(k, key)).collect();
    TdmpcError::Config(format!(
        "unknown key {key:?}{}; keys: {}",
        if near.is_empty() { String::new() } else { format!(" (did you mean {}?)", near.join(", ")) },
        Config::KEYS.join(", ")
    ))
}

fn strsim_like(known: &str, asked: &str) -> bool {
    strsim::normalized_damerau_levenshtein(known, asked) > 0.7
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_are_linear_then_flat() {
        let cfg = Config::default();
        assert_eq!(cfg.std_schedule.at(0), 0.5);
        assert!((cfg.std_schedule.at(12_500) - 0.275).abs() < 1e-12);
        assert!((cfg.std_schedule.at(25_000) - 0.05).abs() < 1e-12);
        assert!((cfg.std_schedule.at(90_000) - 0.05).abs() < 1e-12);
        assert_eq!(cfg.horizon_schedule.at(0), 1.0);
        assert_eq!(cfg.horizon_schedule.at(6_250), 2.0);
        assert_eq!(cfg.horizon_schedule.at(50_000), 5.0);
    }

    #[test]
    fn per_domain_defaults_follow_the_reference() {
        assert_eq!(Config::default().for_dmc_domain("cartpole"), Config::default());
        let dog = Config::default().for_dmc_domain("dog");
        assert_eq!((dog.iterations, dog.latent_dim, dog.batch_size, dog.lr), (8, 100, 2048, 3e-4));
        let humanoid = Config::default().for_dmc_domain("humanoid");
        assert_eq!((humanoid.iterations, humanoid.latent_dim), (12, 100));
        assert_eq!(Config::default().num_pi_trajs(), 25);
        let mw = Config::default().for_metaworld();
        assert_eq!((mw.discount, mw.seed_steps, mw.horizon), (0.95, 1_000, 5));
        let pixels = Config::default().for_pixels();
        assert_eq!((pixels.lr, pixels.batch_size, pixels.num_channels), (3e-4, 256, 32));
    }

    #[test]
    fn set_parses_values_and_rejects_bad_ones() {
        let mut cfg = Config::default();
        cfg.set("horizon", "3").unwrap();
        cfg.set("std_schedule", "0.4, 0.1, 1000").unwrap();
        assert_eq!(cfg.horizon, 3);
        assert_eq!(cfg.std_schedule, Linear { start: 0.4, end: 0.1, duration: 1000 });
        assert!(cfg.set("horizon", "three").unwrap_err().to_string().contains("non-negative integer"));
        let unknown = cfg.set("horizn", "3").unwrap_err().to_string();
        assert!(unknown.contains("did you mean horizon"), "{unknown}");
        assert!(cfg.set("lr", "nan").unwrap_err().to_string().contains("finite"));
        assert!(cfg.clone().with_overrides([("num_elites", "10000")]).is_err());
        assert_eq!(cfg.entries().len(), Config::KEYS.len());
        assert_eq!(cfg.entries()[18], ("horizon_schedule", "1,5,25000".to_string()));
    }

    #[test]
    fn overrides_are_checked_as_a_whole_whatever_their_order() {
        let pair = [("num_samples", "16"), ("num_elites", "4")];
        let forward = Config::default().with_overrides(pair).unwrap();
        let backward = Config::default().with_overrides(pair.into_iter().rev()).unwrap();
        assert_eq!((forward.num_samples, forward.num_elites), (16, 4));
        assert_eq!(forward, backward);
    }
}
