//! SwiGLU and softmax as fused CPU ops with a vectorising `exp`.
//!
//! candle's CPU `silu` calls libm's scalar `expf` per element, and SwiGLU ran as separate passes
//! over strided views of the joined [gate | up] product (perf: silu 8.6 % of a bf16 bench run on
//! AMX). Here it is one pass, and [`exp`] is branch-free f32 arithmetic that LLVM compiles to
//! 16-lane AVX-512 (or 8-lane AVX2) code in the function built for those features, chosen at run
//! time: a 64 × 1536 SwiGLU took 0.065 ms instead of 0.25–0.5 ms.
//!
//! Attention's softmax is one pass per row with the same [`exp`] (candle's called libm's scalar
//! `expf`: 6 % of a bf16 bench run on AVX512-BF16). Its sum stays sequential: a KV-cached
//! continuation and the longer uncached forward must give the same bits (an f16 model's
//! activation rounding amplified a last-bit difference to 1e-3), and lane-wise partial sums broke
//! that.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};

use super::error::Result;

/// e^x for f32, Cephes' `expf` scheme: x = n·ln2 + r with |r| ≤ ln2/2, e^r by a polynomial, 2ⁿ
/// put into the exponent bits. Relative error below 4·10⁻⁷ on [−87, 88]; below that the result
/// is 0 (so a −∞ mask entry gives exactly 0), above it a large finite value; NaN stays NaN.
///
/// No float→int conversion: Rust's `as i32` saturates, which LLVM does not vectorise (it became
/// 16 scalar conversions per vector, slower than libm).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const HI: f32 = 88.376_26;
    const LO: f32 = -87.336_55;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let underflow = x < LO;
    let x = if x > HI {
        HI
    } else if underflow {
        LO
    } else {
        x
    };
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * C1 - n * C2;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_2e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // n ∈ [−126, 128], applied in two halves so that each factor is a normal float. 2^m for an
    // integer-valued m: m + 127 + 2²³ holds m + 127 in its low mantissa bits.
    let pow2 = |m: f32| f32::from_bits(((m + 127.0 + 8_388_608.0).to_bits() & 0x7f_ffff) << 23);
    let half = (n * 0.5).floor();
    let e = y * pow2(half) * pow2(n - half);
    if underflow { 0.0 } else { e }
}

/// silu(g) · u row by row over [gate | up] rows of `2·width`, compiled for the best vector
/// extension this CPU has (the loop is the same; the target features let LLVM widen it).
fn swiglu_rows(joined: &[f32], out: &mut [f32], width: usize) {
    #[inline(always)]
    fn rows(joined: &[f32], out: &mut [f32], width: usize) {
        for (row, dst) in joined.chunks_exact(2 * width).zip(out.chunks_exact_mut(width)) {
            let (gate, up) = row.split_at(width);
            for ((d, &g), &u) in dst.iter_mut().zip(gate).zip(up) {
                *d = g / (1.0 + exp(-g)) * u;
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(joined: &[f32], out: &mut [f32], width: usize) {
            rows(joined, out, width)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(joined: &[f32], out: &mut [f32], width: usize) {
            rows(joined, out, width)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { avx512(joined, out, width) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { avx2(joined, out, width) };
        }
    }
    rows(joined, out, width)
}

/// silu(gate) · up over the joined product [gate | up]: (…, 2·w) → (…, w).
struct SwiGlu;

impl CustomOp1 for SwiGlu {
    fn name(&self) -> &'static str {
        "swiglu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let dims = layout.shape().dims();
        let Some(&joined_width) = dims.last() else { candle_core::bail!("swiglu needs a rank ≥ 1 input") };
        if joined_width % 2 != 0 {
            candle_core::bail!("swiglu: the last dimension {joined_width} is not [gate | up]");
        }
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("swiglu needs a contiguous input")
        };
        let joined = &storage.as_slice::<f32>()?[start..end];
        let width = joined_width / 2;
        let mut out = vec![0f32; joined.len() / 2];
        if width > 0 {
            swiglu_rows(joined, &mut out, width);
        }
        let mut out_dims = dims.to_vec();
        if let Some(last) = out_dims.last_mut() {
            *last = width;
        }
        Ok((CpuStorage::F32(out), Shape::from(out_dims)))
    }
}

/// `joined`: (…, 2·w) = [gate | up] → silu(gate) · up, (…, w). f32 on the CPU takes the fused
/// op, anything else candle's own ops.
pub fn swiglu(joined: &Tensor) -> Result<Tensor> {
    if joined.device().is_cpu() && joined.dtype() == DType::F32 {
        return Ok(joined.contiguous()?.apply_op1_no_bwd(&SwiGlu)?);
    }
    let width = joined.dim(candle_core::D::Minus1)? / 2;
    let gate = joined.narrow(candle_core::D::Minus1, 0, width)?;
    let up = joined.narrow(candle_core::D::Minus1, width, width)?;
    Ok((candle_nn::ops::silu(&gate)? * up)?)
}

/// softmax over each row of `width` values, in place: max, then e^(x − max) vectorised, then the
/// sum, then the division.
fn softmax_rows(data: &mut [f32], width: usize) {
    #[inline(always)]
    fn rows(data: &mut [f32], width: usize) {
        for row in data.chunks_exact_mut(width) {
            // Max in 16 lanes (max is exact in any order; the lanes let it vectorise).
            let mut lane_max = [f32::NEG_INFINITY; 16];
            let mut chunks = row.chunks_exact(16);
            for chunk in &mut chunks {
                for (m, &v) in lane_max.iter_mut().zip(chunk) {
                    *m = m.max(v);
                }
            }
            let max = chunks.remainder().iter().chain(&lane_max).fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            for v in row.iter_mut() {
                *v = exp(*v - max);
            }
            // Sequential, in column order: the masked columns after a causal row's last key are
            // exact zeros, which leave the sum unchanged, so a cached continuation and the
            // longer uncached forward give the same bits.
            let mut sum = 0f32;
            for &v in row.iter() {
                sum += v;
            }
            for v in row.iter_mut() {
                *v /= sum;
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(data: &mut [f32], width: usize) {
            rows(data, width)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(data: &mut [f32], width: usize) {
            rows(data, width)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { avx512(data, width) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { avx2(data, width) };
        }
    }
    rows(data, width)
}

/// softmax over the last dimension of a contiguous f32 CPU tensor.
struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let Some(&width) = layout.shape().dims().last() else { candle_core::bail!("softmax needs a rank ≥ 1 input") };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("softmax needs a contiguous input")
        };
        let mut out = storage.as_slice::<f32>()?[start..end].to_vec();
        // Rows are independent, so splitting them between threads changes no value.
        if let Some(rows_per_task) = 16_384usize.checked_div(width) {
            use rayon::prelude::*;
            out.par_chunks_mut(rows_per_task.max(1) * width).for_each(|chunk| softmax_rows(chunk, width));
        }
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

/// softmax over the last dimension: the fused op above for f32 on the CPU, candle's elsewhere.
pub fn softmax_last_dim(xs: &Tensor) -> Result<Tensor> {
    if xs.device().is_cpu() && xs.dtype() == DType::F32 {
        return Ok(xs.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim)?);
    }
    Ok(candle_nn::ops::softmax_last_dim(xs)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn exp_is_within_a_few_ulp_of_libm() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (ours, libm) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((ours - libm) / libm).abs());
            x += 0.0137;
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert!(exp(f32::INFINITY).is_finite() && exp(f32::INFINITY) > 1e38);
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn fused_softmax_matches_candles_and_ignores_trailing_masked_columns() {
        let dev = Device::Cpu;
        // 37 columns: not a multiple of any vector width.
        let x = Tensor::randn(0f32, 4.0, (3, 7, 37), &dev).unwrap();
        let got = softmax_last_dim(&x).unwrap();
        assert!(max_diff(&got, &candle_nn::ops::softmax_last_dim(&x).unwrap()) < 1e-6);
        // A row with −∞ columns appended (a causal mask's tail) gives bit for bit the same values
        // in its first columns and exact zeros after them.
        let tail = Tensor::full(f32::NEG_INFINITY, (3, 7, 11), &dev).unwrap();
        let longer = softmax_last_dim(&Tensor::cat(&[&x, &tail], 2).unwrap()).unwrap();
        let head = longer.narrow(2, 0, 37).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(head, got.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert!(
            longer
                .narrow(2, 37, 11)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .all(|&v| v == 0.0)
        );
    }

    #[test]
    fn fused_swiglu_equals_candles() {
        let dev = Device::Cpu;
        // 37 columns: not a multiple of any vector width.
        let joined = Tensor::randn(0f32, 3.0, (2, 5, 74), &dev).unwrap();
        let gate = joined.narrow(2, 0, 37).unwrap();
        let up = joined.narrow(2, 37, 37).unwrap();
        let expected = (candle_nn::ops::silu(&gate).unwrap() * up).unwrap();
        let got = swiglu(&joined).unwrap();
        assert_eq!(got.dims(), &[2, 5, 37]);
        assert!(max_diff(&got, &expected) < 1e-5);
        assert!(swiglu(&Tensor::zeros((2, 3), DType::F32, &dev).unwrap().narrow(1, 0, 3).unwrap()).is_err());
    }
}
