//! Q's LayerNorm followed by tanh, forward and backward, each one pass over a row (two for
//! the backward's row means), for bf16 or f32 rows. Composed of libtorch operations the pair
//! took about fifteen element-wise passes over [H * B, 512] per Q head in the update.

use tch::{Device, Kind, Tensor};

use super::{Element, Pointwise, Tanh, elements, elements_mut, madd};

/// LayerNorm's epsilon (PyTorch's default, the reference's nn.LayerNorm).
const EPS: f32 = 1e-5;

/// Whether `t` is a contiguous CPU tensor of `kind`.
fn fits(t: &Tensor, kind: Kind) -> bool {
    t.device() == Device::Cpu && t.kind() == kind && t.is_contiguous()
}

/// sum_i f(a_i, b_i), in 16 running sums (so that the loop vectorises) added at the end.
#[inline(always)]
fn sum_of(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut lanes = [0f32; 16];
    let (a_blocks, b_blocks) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = a_blocks.remainder().iter().zip(b_blocks.remainder()).map(|(a, b)| f(*a, *b)).sum();
    for (a, b) in a_blocks.zip(b_blocks) {
        for ((lane, a), b) in lanes.iter_mut().zip(a).zip(b) {
            *lane += f(*a, *b);
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// tanh(LayerNorm(h)) for h [N, D], and what its backward pass needs.
#[derive(Debug)]
pub struct NormTanh {
    /// tanh(gamma * n + beta), n = (h - mean) * rstd per row: h's kind, [N, D].
    pub value: Tensor,
    /// tanh's derivative at each element, h's kind.
    slope: Tensor,
    /// Each row's mean and 1 / sqrt(variance + eps), f32 [N].
    mean: Tensor,
    rstd: Tensor,
}

/// tanh(LayerNorm(h)) over the rows of `h` [N, D] (bf16 or f32), with `gamma` and `beta`
/// f32 [D]: by the kernels for a contiguous CPU tensor, else (a GPU) by libtorch.
pub fn layer_norm_tanh(h: &Tensor, gamma: &Tensor, beta: &Tensor) -> NormTanh {
    by_kernel(h, gamma, beta).unwrap_or_else(|| by_libtorch(h, gamma, beta))
}

fn by_kernel(h: &Tensor, gamma: &Tensor, beta: &Tensor) -> Option<NormTanh> {
    let width = *h.size().last()?;
    let ok = |t: &Tensor| fits(t, Kind::Float) && t.size() == [width];
    if h.dim() != 2 || !ok(gamma) || !ok(beta) || !(fits(h, Kind::BFloat16) || fits(h, Kind::Float)) {
        return None;
    }
    let rows = h.size()[0];
    let stats = || Tensor::empty([rows], (Kind::Float, Device::Cpu));
    let out = NormTanh { value: h.empty_like(), slope: h.empty_like(), mean: stats(), rstd: stats() };
    // SAFETY (and in both arms): every tensor fits its element type (checked here, or new
    // and contiguous); h, gamma and beta are only read, the four outputs are ours alone.
    let (gamma, beta) = unsafe { (elements::<f32>(gamma), elements::<f32>(beta)) };
    let (mean, rstd) = unsafe { (elements_mut::<f32>(&out.mean), elements_mut::<f32>(&out.rstd)) };
    if h.kind() == Kind::BFloat16 {
        let (x, value, slope) = unsafe { (elements(h), elements_mut(&out.value), elements_mut(&out.slope)) };
        forward::<u16>(x, gamma, beta, value, slope, mean, rstd);
    } else {
        let (x, value, slope) = unsafe { (elements(h), elements_mut(&out.value), elements_mut(&out.slope)) };
        forward::<f32>(x, gamma, beta, value, slope, mean, rstd);
    }
    Some(out)
}

/// The same through libtorch, in f32.
fn by_libtorch(h: &Tensor, gamma: &Tensor, beta: &Tensor) -> NormTanh {
    let (norm, mean, rstd) =
        h.to_kind(Kind::Float).native_layer_norm([h.size()[1]], Some(gamma), Some(beta), f64::from(EPS));
    let value = norm.tanh();
    let slope: Tensor = 1.0 - value.square();
    NormTanh {
        value: value.to_kind(h.kind()),
        slope: slope.to_kind(h.kind()),
        mean: mean.reshape([-1]),
        rstd: rstd.reshape([-1]),
    }
}

impl NormTanh {
    /// From dL/d(value) `dy` (h's kind and shape): dL/dh, and dL/dgamma and dL/dbeta (f32
    /// [D]), for the `h` and `gamma` of the forward pass.
    pub fn backward(&self, h: &Tensor, gamma: &Tensor, dy: &Tensor) -> (Tensor, Tensor, Tensor) {
        assert_eq!(dy.size(), h.size(), "dL/dy is shaped like h");
        let kernel = [h, dy, &self.slope].iter().all(|t| fits(t, Kind::BFloat16))
            || [h, dy, &self.slope].iter().all(|t| fits(t, Kind::Float));
        if !(kernel && fits(gamma, Kind::Float)) {
            return self.backward_by_libtorch(h, gamma, dy);
        }
        let width = gamma.size()[0];
        let dh = h.empty_like();
        let zeros = || Tensor::zeros([width], (Kind::Float, Device::Cpu));
        let (d_gamma, d_beta) = (zeros(), zeros());
        // SAFETY (and in both arms): every tensor fits its element type (checked here and in
        // the forward pass); the three outputs are new and ours alone, the rest only read.
        let (gamma, mean, rstd) =
            unsafe { (elements::<f32>(gamma), elements::<f32>(&self.mean), elements::<f32>(&self.rstd)) };
        let (d_gamma_s, d_beta_s) = unsafe { (elements_mut::<f32>(&d_gamma), elements_mut::<f32>(&d_beta)) };
        if h.kind() == Kind::BFloat16 {
            let (x, slope, dy, dx) = unsafe { (elements(h), elements(&self.slope), elements(dy), elements_mut(&dh)) };
            backward::<u16>(x, gamma, mean, rstd, slope, dy, dx, d_gamma_s, d_beta_s);
        } else {
            let (x, slope, dy, dx) = unsafe { (elements(h), elements(&self.slope), elements(dy), elements_mut(&dh)) };
            backward::<f32>(x, gamma, mean, rstd, slope, dy, dx, d_gamma_s, d_beta_s);
        }
        (dh, d_gamma, d_beta)
    }

    /// [`NormTanh::backward`] through libtorch, in f32 (the formula of [`backward_rows`]).
    fn backward_by_libtorch(&self, h: &Tensor, gamma: &Tensor, dy: &Tensor) -> (Tensor, Tensor, Tensor) {
        let (mean, rstd) = (self.mean.unsqueeze(1), self.rstd.unsqueeze(1));
        let n = (h.to_kind(Kind::Float) - mean) * &rstd;
        let gy = dy.to_kind(Kind::Float) * self.slope.to_kind(Kind::Float);
        let g = &gy * gamma;
        let mean_g = g.mean_dim(-1, true, Kind::Float);
        let mean_gn = (&g * &n).mean_dim(-1, true, Kind::Float);
        let dh = (g - mean_g - &n * mean_gn) * rstd;
        let d_gamma = (&gy * n).sum_dim_intlist(0, false, Kind::Float);
        (dh.to_kind(h.kind()), d_gamma, gy.sum_dim_intlist(0, false, Kind::Float))
    }
}

multiversioned!(forward, forward_rows, <E: Element>, (
    h: &[E], gamma: &[f32], beta: &[f32], value: &mut [E], slope: &mut [E], mean: &mut [f32], rstd: &mut [f32]
));

multiversioned!(backward, backward_rows, <E: Element>, (
    h: &[E], gamma: &[f32], mean: &[f32], rstd: &[f32], slope: &[E], dy: &[E], dh: &mut [E],
    d_gamma: &mut [f32], d_beta: &mut [f32]
));

#[inline(always)]
fn forward_rows<const FMA: bool, const BF16: bool, E: Element>(
    h: &[E],
    gamma: &[f32],
    beta: &[f32],
    value: &mut [E],
    slope: &mut [E],
    mean: &mut [f32],
    rstd: &mut [f32],
) {
    let width = gamma.len();
    let (mut x, mut t, mut dt) = (vec![0f32; width], vec![0f32; width], vec![0f32; width]);
    let rows = h.chunks_exact(width).zip(value.chunks_exact_mut(width)).zip(slope.chunks_exact_mut(width));
    for (((row, y), s), (m, inv)) in rows.zip(mean.iter_mut().zip(rstd.iter_mut())) {
        for (x, h) in x.iter_mut().zip(row) {
            *x = h.load();
        }
        *m = sum_of(&x, &x, |x, _| x) / width as f32;
        let variance = sum_of(&x, &x, |x, _| (x - *m) * (x - *m)) / width as f32;
        *inv = 1.0 / (variance + EPS).sqrt();
        for ((((x, g), b), t), dt) in x.iter().zip(gamma).zip(beta).zip(t.iter_mut()).zip(dt.iter_mut()) {
            (*t, *dt) = Tanh::with_derivative::<FMA>(madd::<FMA>((x - *m) * *inv, *g, *b));
        }
        E::narrow::<BF16>(&t, y);
        E::narrow::<BF16>(&dt, s);
    }
}

/// With gy = dL/dy * tanh' (the gradient at LayerNorm's output), g = gy * gamma and n the
/// normalised input: dL/dh = rstd * (g - mean(g) - n * mean(g * n)) per row;
/// dL/dgamma += gy * n and dL/dbeta += gy over the rows.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the kernel's inputs and outputs, as slices
fn backward_rows<const FMA: bool, const BF16: bool, E: Element>(
    h: &[E],
    gamma: &[f32],
    mean: &[f32],
    rstd: &[f32],
    slope: &[E],
    dy: &[E],
    dh: &mut [E],
    d_gamma: &mut [f32],
    d_beta: &mut [f32],
) {
    let width = gamma.len();
    let (mut g, mut n, mut dx_row) = (vec![0f32; width], vec![0f32; width], vec![0f32; width]);
    let rows = h
        .chunks_exact(width)
        .zip(slope.chunks_exact(width))
        .zip(dy.chunks_exact(width))
        .zip(dh.chunks_exact_mut(width));
    for ((((x, s), dy), dx), (m, inv)) in rows.zip(mean.iter().zip(rstd)) {
        let each = x.iter().zip(s).zip(dy).zip(gamma).zip(d_gamma.iter_mut()).zip(d_beta.iter_mut());
        for ((((((x, s), dy), gamma), d_gamma), d_beta), (g, n)) in each.zip(g.iter_mut().zip(n.iter_mut())) {
            *n = (x.load() - m) * inv;
            let gy = dy.load() * s.load();
            *d_beta += gy;
            *d_gamma = madd::<FMA>(gy, *n, *d_gamma);
            *g = gy * gamma;
        }
        let mean_g = sum_of(&g, &g, |g, _| g) / width as f32;
        let mean_gn = sum_of(&g, &n, |g, n| g * n) / width as f32;
        for ((d, g), n) in dx_row.iter_mut().zip(&g).zip(&n) {
            *d = inv * (g - mean_g - n * mean_gn);
        }
        E::narrow::<BF16>(&dx_row, dx);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// tanh(LayerNorm(h)) through libtorch autograd in f64: (value, dL/dh, dL/dgamma,
    /// dL/dbeta) for L = sum(value * w).
    fn reference(h: &Tensor, gamma: &Tensor, beta: &Tensor, w: &Tensor) -> [Tensor; 4] {
        let f64_leaf = |t: &Tensor| t.to_kind(Kind::Double).set_requires_grad(true);
        let (h, gamma, beta) = (f64_leaf(h), f64_leaf(gamma), f64_leaf(beta));
        let value = h.layer_norm([h.size()[1]], Some(&gamma), Some(&beta), f64::from(EPS), false).tanh();
        let loss = (&value * w.to_kind(Kind::Double)).sum(Kind::Double);
        let mut grads = Tensor::run_backward(&[loss], &[&h, &gamma, &beta], false, false);
        let db = grads.pop().unwrap();
        let dg = grads.pop().unwrap();
        [value.detach(), grads.pop().unwrap(), dg, db]
    }

    fn max_error(got: &Tensor, want: &Tensor) -> f64 {
        let scale = f64::try_from(want.abs().max()).unwrap();
        f64::try_from((got.to_kind(Kind::Double) - want).abs().max()).unwrap() / scale
    }

    #[test]
    fn forward_and_backward_match_libtorch_autograd() {
        tch::manual_seed(5);
        let opts = (Kind::Float, Device::Cpu);
        // 37 = two vectorised blocks of 16 and a tail.
        let h = Tensor::randn([300, 37], opts) * 3.0 + 1.0;
        let (gamma, beta) = (Tensor::randn([37], opts) + 1.0, Tensor::randn([37], opts) * 0.5);
        let w = Tensor::randn([300, 37], opts);
        let [value, dh, dgamma, dbeta] = reference(&h, &gamma, &beta, &w);
        // f32: rounding only. bf16: inputs, outputs and dL/dy each rounded to 2^-9.
        for (kind, tolerance) in [(Kind::Float, 1e-5), (Kind::BFloat16, 3e-2)] {
            let (hk, wk) = (h.to_kind(kind), w.to_kind(kind));
            let kernel = by_kernel(&hk, &gamma, &beta).unwrap();
            let libtorch = by_libtorch(&hk, &gamma, &beta);
            let results = [
                ("kernel", &kernel.value, kernel.backward(&hk, &gamma, &wk)),
                ("libtorch", &libtorch.value, libtorch.backward_by_libtorch(&hk, &gamma, &wk)),
            ];
            for (path, got_value, (d_h, d_gamma, d_beta)) in &results {
                for (name, got, want) in [
                    ("value", *got_value, &value),
                    ("dh", d_h, &dh),
                    ("dgamma", d_gamma, &dgamma),
                    ("dbeta", d_beta, &dbeta),
                ] {
                    let e = max_error(got, want);
                    assert!(e <= tolerance, "{kind:?} {path} {name}: relative error {e} > {tolerance}");
                }
            }
        }
    }

    #[test]
    fn what_does_not_fit_the_kernels_goes_to_libtorch() {
        let opts = (Kind::Float, Device::Cpu);
        let (gamma, beta) = (Tensor::ones([4], opts), Tensor::zeros([4], opts));
        assert!(by_kernel(&Tensor::ones([4, 4], opts).transpose(0, 1), &gamma, &beta).is_none(), "strided");
        assert!(by_kernel(&Tensor::ones([2, 5], opts), &gamma, &beta).is_none(), "width");
        assert!(by_kernel(&Tensor::ones([4], opts), &gamma, &beta).is_none(), "1-d");
        let double = Tensor::ones([2, 4], (Kind::Double, Device::Cpu));
        assert!(by_kernel(&double, &gamma, &beta).is_none(), "f64");
        assert_eq!(layer_norm_tanh(&double, &gamma, &beta).value.kind(), Kind::Double, "libtorch's, in h's kind");
    }
}
