//! A fused element-wise kernel where libtorch's CPU kernels cost more than the matrix
//! products around them: ELU in one pass over a bf16 tensor's memory, for tensors that need
//! no gradient (planning, targets). libtorch's elu goes through Sleef's expm1 and converts
//! bf16 to f32 and back on every pass; this is one read and one write per element, computed
//! in f32 with an exp accurate to a few f32 ulp, vectorised for the CPU it runs on.

use tch::{Device, Kind, Tensor};

/// ELU(x) = x for x > 0, e^x - 1 otherwise, computed in place when `x` is a contiguous bf16
/// CPU tensor that needs no gradient; otherwise handed back untouched as `Err`.
pub fn elu_in_place(x: Tensor) -> Result<Tensor, Tensor> {
    let fits = x.device() == Device::Cpu && !x.requires_grad() && x.is_contiguous();
    if !fits || x.kind() != Kind::BFloat16 {
        return Err(x);
    }
    // SAFETY: x is a contiguous CPU tensor of numel bf16 values (seen as their u16 bit
    // patterns) that we own, and nothing else touches it while the slice lives.
    let data = unsafe { std::slice::from_raw_parts_mut(x.data_ptr().cast::<u16>(), x.numel()) };
    dispatch_bf16(data);
    Ok(x)
}

/// `$name(data)` runs `$kernel` compiled for AVX-512 or AVX2 where the CPU has them (the
/// kernel is inlined into each target-feature function, so each copy is vectorised for its
/// instruction set), else for the baseline x86-64 the binary targets.
macro_rules! multiversioned {
    ($name:ident, $kernel:ident, $t:ty) => {
        fn $name(data: &mut [$t]) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw")]
                unsafe fn avx512(data: &mut [$t]) {
                    $kernel(data)
                }
                #[target_feature(enable = "avx2")]
                unsafe fn avx2(data: &mut [$t]) {
                    $kernel(data)
                }
                if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
                    // SAFETY: the CPU has AVX-512F and AVX-512BW (checked just above).
                    return unsafe { avx512(data) };
                }
                if is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2 (checked just above).
                    return unsafe { avx2(data) };
                }
            }
            $kernel(data)
        }
    };
}

multiversioned!(dispatch_bf16, elu_bf16, u16);

/// e^x for x in [-87, 0]: x = n ln 2 + r with |r| <= ln 2 / 2 (Cody-Waite: ln 2 in two
/// parts, the first exact in few bits, so n * LN2_HI is exact), e^r by its degree-6 Taylor
/// polynomial (error < 2e-7 relative), 2^n put straight into the exponent bits. Plain
/// multiply-adds: without FMA in the baseline target, mul_add would be a libm call.
#[inline(always)]
fn exp_non_positive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 355.0 / 512.0; // 0.693359375, exact in 9 bits
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to the nearest integer
    let x = x.max(-87.0);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = ((((r * (1.0 / 720.0) + 1.0 / 120.0) * r + 1.0 / 24.0) * r + 1.0 / 6.0) * r + 0.5) * r;
    let p = p * r + r + 1.0;
    // The low bits of `shifted` hold n (two's complement, offset by ROUND's mantissa).
    let n_int = (shifted.to_bits() as i32).wrapping_sub(0x4B40_0000);
    p * f32::from_bits(((n_int + 127) << 23) as u32)
}

/// max(x, e^min(x, 0) - 1): equal to ELU, since e^x - 1 >= x everywhere.
#[inline(always)]
fn elu_one(x: f32) -> f32 {
    x.max(exp_non_positive(x.min(0.0)) - 1.0)
}

/// bf16 is the upper half of an f32; back to bf16 by rounding to nearest, ties to even.
#[inline(always)]
fn elu_bf16(data: &mut [u16]) {
    for b in data {
        let y = elu_one(f32::from_bits(u32::from(*b) << 16)).to_bits();
        *b = ((y + 0x7FFF + ((y >> 16) & 1)) >> 16) as u16;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(kind: Kind) -> Tensor {
        Tensor::linspace(-100.0, 20.0, 240_001, (Kind::Float, Device::Cpu)).to_kind(kind)
    }

    #[test]
    fn the_exp_is_accurate_to_a_few_f32_ulp() {
        let worst = (0..=870_000)
            .map(|i| -(i as f32) * 1e-4)
            .map(|x| ((exp_non_positive(x) as f64 - (x as f64).exp()) / (x as f64).exp()).abs())
            .fold(0.0, f64::max);
        assert!(worst < 4.0 * f32::EPSILON as f64, "worst relative error {worst}");
    }

    #[test]
    fn bf16_elu_rounds_like_libtorch() {
        let x = grid(Kind::BFloat16);
        let want = x.elu().to_kind(Kind::Float);
        let got = elu_in_place(x.copy()).unwrap().to_kind(Kind::Float);
        // Both round an f32 result to bf16; they may differ by one bf16 ulp at a tie.
        let ulp = want.abs().clamp_min(1e-30) * 2f64.powi(-7);
        let excess = f64::try_from(((&got - &want).abs() - ulp).max()).unwrap();
        assert!(excess <= 0.0, "more than one bf16 ulp apart: {excess}");
    }

    #[test]
    fn what_does_not_fit_is_handed_back() {
        let strided = Tensor::ones([4, 4], (Kind::BFloat16, Device::Cpu)).transpose(0, 1);
        assert!(elu_in_place(strided).is_err(), "not contiguous");
        let graph = Tensor::ones([3], (Kind::BFloat16, Device::Cpu)).set_requires_grad(true);
        assert!(elu_in_place(graph).is_err(), "needs a gradient");
        assert!(elu_in_place(Tensor::ones([3], (Kind::Float, Device::Cpu))).is_err(), "f32");
    }
}
