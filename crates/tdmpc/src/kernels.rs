//! A fused element-wise kernel where libtorch's CPU kernels cost more than the matrix
//! products around them: ELU in one pass over a bf16 tensor's memory, for tensors that need
//! no gradient (planning, targets). libtorch's elu goes through Sleef's expm1 and converts
//! bf16 to f32 and back on every pass; this is one read and one write per element, computed
//! in f32 with an e^x - 1 accurate to 1e-5 (relative), vectorised for the CPU it runs on.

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

/// `$name(data)` runs `$kernel` compiled for AVX-512 or AVX2 (both with FMA) where the CPU
/// has them (the kernel is inlined into each target-feature function, so each copy is
/// vectorised for its instruction set), else for the baseline x86-64 the binary targets.
/// The kernel takes `FMA`: whether `madd` may use a fused multiply-add, which without the
/// instruction would be a libm call.
macro_rules! multiversioned {
    ($name:ident, $kernel:ident, $t:ty) => {
        fn $name(data: &mut [$t]) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,fma")]
                unsafe fn avx512(data: &mut [$t]) {
                    $kernel::<true>(data)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2(data: &mut [$t]) {
                    $kernel::<true>(data)
                }
                if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
                    // SAFETY: the CPU has AVX-512F, AVX-512BW and FMA (AVX-512F implies it).
                    return unsafe { avx512(data) };
                }
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has AVX2 and FMA (checked just above).
                    return unsafe { avx2(data) };
                }
            }
            $kernel::<false>(data)
        }
    };
}

multiversioned!(dispatch_bf16, elu_bf16, u16);

/// a * b + c, fused where the instruction set has it.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// e^x - 1 for x <= 0. x = n ln 2 + r with |r| <= ln 2 / 2 (Cody-Waite: ln 2 in two parts,
/// the first exact in few bits, so n * LN2_HI is exact); e^r - 1 = q(r), its degree-5 Taylor
/// polynomial (relative error < 1e-5, far below bf16's 2^-9); then e^x - 1 = 2^n q + (2^n - 1),
/// which for n = 0 is q itself, so small |x| keep their relative accuracy (no cancellation
/// in e^x - 1). 2^n is put straight into the exponent bits. Comparisons are written as
/// selects (one instruction each, where f32::min/max also handle NaN) and ordered so that
/// a NaN input still comes out NaN.
#[inline(always)]
fn expm1_non_positive<const FMA: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 355.0 / 512.0; // 0.693359375, exact in 9 bits
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to the nearest integer
    let x = if x < -87.0 { -87.0 } else { x };
    let shifted = madd::<FMA>(x, LOG2E, ROUND);
    let n = shifted - ROUND;
    let r = madd::<FMA>(-n, LN2_LO, madd::<FMA>(-n, LN2_HI, x));
    let q = madd::<FMA>(r, 1.0 / 120.0, 1.0 / 24.0);
    let q = madd::<FMA>(q, r, 1.0 / 6.0);
    let q = madd::<FMA>(q, r, 0.5);
    let q = madd::<FMA>(q * r, r, r);
    // The low bits of `shifted` hold n (two's complement, offset by ROUND's mantissa).
    let n_int = (shifted.to_bits() as i32).wrapping_sub(0x4B40_0000);
    let scale = f32::from_bits(((n_int + 127) << 23) as u32);
    madd::<FMA>(scale, q, scale - 1.0)
}

/// ELU(x) = max(x, e^min(x, 0) - 1), since e^x - 1 >= x everywhere. A NaN x fails both
/// comparisons and comes out as itself.
#[inline(always)]
fn elu_one<const FMA: bool>(x: f32) -> f32 {
    let negative = if x < 0.0 { x } else { 0.0 };
    let y = expm1_non_positive::<FMA>(negative);
    if y > x { y } else { x }
}

/// bf16 is the upper half of an f32; back to bf16 by rounding to nearest, ties to even.
#[inline(always)]
fn elu_bf16<const FMA: bool>(data: &mut [u16]) {
    for b in data {
        let y = elu_one::<FMA>(f32::from_bits(u32::from(*b) << 16)).to_bits();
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
    fn the_expm1_is_accurate_down_to_tiny_arguments() {
        // A linear grid over the clamp's range and a geometric one towards 0, where e^x - 1
        // computed as e^x minus 1 would lose every digit.
        let linear = (0..=870_000).map(|i| -(i as f32) * 1e-4);
        let tiny = (0..=300).map(|i| -(10f32).powf(-(i as f32) / 10.0));
        for x in linear.chain(tiny) {
            let want = (x as f64).exp_m1();
            for got in [expm1_non_positive::<true>(x), expm1_non_positive::<false>(x)] {
                let rel = ((got as f64 - want) / want.abs().max(f64::MIN_POSITIVE)).abs();
                assert!(rel < 1e-5 || got as f64 == want, "x = {x}: {got} against {want}");
            }
        }
    }

    #[test]
    fn nan_stays_nan_and_infinities_saturate() {
        for fma in [true, false] {
            let elu = |x: f32| if fma { elu_one::<true>(x) } else { elu_one::<false>(x) };
            assert!(elu(f32::NAN).is_nan(), "a NaN must reach the run's NaN check");
            assert_eq!(elu(f32::INFINITY), f32::INFINITY);
            assert_eq!(elu(f32::NEG_INFINITY), -1.0);
            assert_eq!(elu(-0.0), 0.0);
        }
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
