//! A bias-free projection y = x·Wᵀ with an f32 CPU path of its own.
//!
//! candle's CPU matmul hands the whole product to one `gemm` call with rayon parallelism. For the
//! short sequences of a feature refresh (tens of positions) that costs twice:
//! - W as stored, (out, in) row-major, is the operand `gemm` packs into column panels, a strided
//!   transpose of every weight on every call (a third of a 64-position refresh of the default
//!   model went into it). Kept as Wᵀ, (in, out) row-major, the panels are plain copies.
//! - `gemm` splits the work between threads so that each packs the *whole* weight, so a second
//!   thread reads the same matrix again instead of half of it and a refresh barely speeds up.
//!   Here each thread runs its own single-threaded `gemm` over a disjoint block of output
//!   features, the split llama.cpp uses.
//!
//! Weight mode `Bf16` replaces this path by bf16 products over packed tiles (`Linear::Tiles`:
//! AMX tiles in [`super::amx`], or AVX512-BF16 in [`super::dpbf16`]), which join [q | k | v] and
//! [gate | up] the same way.
//!
//! Measured in `model/benches/feature.rs` (see the README for the figures).

use candle_core::quantized::QMatMul;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Shape, Tensor};
use rayon::prelude::*;

use super::amx::{PackedBf16, TileMatmul};
use super::error::{LlmError, Result};
use std::sync::Arc;

/// Output features per thread block are a multiple of this (two AVX-512 registers of f32).
const BLOCK_ALIGN: usize = 32;

/// The weight of one projection.
#[derive(Debug, Clone)]
pub enum Linear {
    /// Wᵀ, (in, out) contiguous f32.
    Transposed(Tensor),
    /// W rounded to bf16 and packed in tiles ([`WeightMode::Bf16`](super::WeightMode::Bf16)).
    Tiles(Arc<PackedBf16>),
    /// Quantized or f16 weights keep candle's own kernels.
    Kernel(QMatMul),
}

impl Linear {
    /// Takes a loaded matrix (out, in); an f32 one is transposed once here.
    pub fn new(matrix: QMatMul) -> Result<Self> {
        Ok(match matrix {
            QMatMul::Tensor(w) if w.dtype() == DType::F32 && w.rank() == 2 => {
                always_pack_weight_panels();
                Self::Transposed(w.t()?.contiguous()?)
            }
            other => Self::Kernel(other),
        })
    }

    /// Takes a loaded f32 matrix (out, in) and packs it in bf16 tiles.
    pub fn tiles(matrix: QMatMul) -> Result<Self> {
        match matrix {
            QMatMul::Tensor(w) if w.dtype() == DType::F32 && w.rank() == 2 => {
                let (n, k) = w.dims2()?;
                let values = w.flatten_all()?.to_vec1::<f32>()?;
                Ok(Self::Tiles(Arc::new(PackedBf16::pack(&values, n, k)?)))
            }
            _ => Err(LlmError::Unsupported("bf16 tiles are packed from a dense f32 (out, in) matrix".into())),
        }
    }

    /// `x`: (…, in) → (…, out).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let _span = tracing::trace_span!("llm.linear").entered();
        match self {
            Self::Tiles(packed) => {
                let (x2, out_dims) = as_rows(x, packed.out_features())?;
                let x2 = x2.to_dtype(DType::F32)?;
                Ok(x2.apply_op1_no_bwd(&TileMatmul(packed))?.reshape(out_dims)?)
            }
            Self::Transposed(wt) => {
                let (x2, out_dims) = as_rows(x, wt.dim(1)?)?;
                let y = if x.device().is_cpu() && x.dtype() == DType::F32 {
                    x2.apply_op2_no_bwd(wt, &BlockedMatmul)?
                } else {
                    x2.matmul(wt)?
                };
                Ok(y.reshape(out_dims)?)
            }
            Self::Kernel(q) => Ok(q.forward(x)?),
        }
    }
}

/// `x` (…, in) as a contiguous (rows, in) matrix, and the dims of the (…, out) result.
fn as_rows(x: &Tensor, out_features: usize) -> Result<(Tensor, Vec<usize>)> {
    let dims = x.dims();
    let inner = dims.last().copied().unwrap_or(0);
    let rows = x.elem_count() / inner.max(1);
    let mut out_dims = dims.to_vec();
    if let Some(last) = out_dims.last_mut() {
        *last = out_features;
    }
    Ok((x.reshape((rows, inner))?.contiguous()?, out_dims))
}

/// Makes single-threaded `gemm` calls pack their left operand whenever it is reused for more than
/// one register block of columns (the default waits for 8 blocks, 48 columns).
///
/// Our calls hand `gemm` Wᵀ, which it reads as a column-major left operand; unpacked, its strided
/// panels are read straight from memory, and a 32- or 48-position refresh took about 1.5–1.9×
/// as long as with packing (64 positions already packed). The setting is process-wide; it only
/// changes calls whose left operand is column-major after `gemm`'s own transposition (here Wᵀ,
/// in candle e.g. the probs·v product of attention). candle's x·Wᵀ projections are packed either
/// way, and packing only moves data, so no result changes.
fn always_pack_weight_panels() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| gemm::set_lhs_packing_threshold_single_thread(1));
}

/// Projections of the same input that can run as one product: [q | k | v], [gate | up].
#[derive(Debug, Clone)]
pub enum Fused {
    /// The parts' Wᵀ side by side, (in, Σ outᵢ), and each part's width.
    Joined {
        /// The joined projection, (in, Σ outᵢ) as Wᵀ or one stack of bf16 tiles.
        linear: Linear,
        /// Output width of each part, in order.
        widths: Vec<usize>,
    },
    /// Parts that cannot be joined (quantized or f16 weights): one product each.
    Parts(Vec<Linear>),
}

impl Fused {
    /// Joins f32 or tile parts into one weight; anything else stays a list.
    pub fn new(parts: Vec<Linear>) -> Result<Self> {
        let tiles: Option<Vec<&PackedBf16>> = parts
            .iter()
            .map(|p| match p {
                Linear::Tiles(t) => Some(t.as_ref()),
                _ => None,
            })
            .collect();
        if let Some(tiles) = tiles.filter(|t| t.len() > 1)
            && let Some(stacked) = PackedBf16::stack(&tiles)
        {
            let widths = tiles.iter().map(|t| t.out_features()).collect();
            return Ok(Self::Joined { linear: Linear::Tiles(Arc::new(stacked)), widths });
        }
        let transposed: Option<Vec<&Tensor>> = parts
            .iter()
            .map(|p| match p {
                Linear::Transposed(wt) => Some(wt),
                Linear::Tiles(_) | Linear::Kernel(_) => None,
            })
            .collect();
        Ok(match transposed {
            Some(wts) if wts.len() > 1 => {
                let widths = wts.iter().map(|w| w.dim(1)).collect::<candle_core::Result<Vec<_>>>()?;
                Self::Joined { linear: Linear::Transposed(Tensor::cat(&wts, 1)?), widths }
            }
            _ => Self::Parts(parts),
        })
    }

    /// `x`: (…, in) → one (…, outᵢ) per part (views into one product when joined).
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        match self {
            Self::Joined { linear, widths } => {
                let y = linear.forward(x)?;
                let last = y.rank() - 1;
                let mut start = 0;
                let mut out = Vec::with_capacity(widths.len());
                for &w in widths {
                    out.push(y.narrow(last, start, w)?);
                    start += w;
                }
                Ok(out)
            }
            Self::Parts(parts) => parts.iter().map(|p| p.forward(x)).collect(),
        }
    }
}

/// x (m, k) · Wᵀ (k, n), both contiguous f32 → (m, n), output columns split between threads.
struct BlockedMatmul;

/// The output pointer shared by threads that write disjoint column blocks.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: each thread writes only its own columns [n0, n0 + nc) of every row.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The first element of column `n0` (a method, so closures capture the whole `Send` wrapper).
    ///
    /// # Safety
    /// `n0` must lie inside the output buffer.
    unsafe fn column(self, n0: usize) -> *mut f32 {
        // SAFETY: the caller keeps n0 inside the buffer.
        unsafe { self.0.add(n0) }
    }
}

impl CustomOp2 for BlockedMatmul {
    fn name(&self) -> &'static str {
        "blocked-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (m, k) = l1.shape().dims2()?;
        let (k2, n) = l2.shape().dims2()?;
        if k != k2 {
            candle_core::bail!("blocked-matmul: x has {k} columns, Wᵀ has {k2} rows");
        }
        let (Some((x0, x1)), Some((w0, w1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            candle_core::bail!("blocked-matmul needs contiguous operands");
        };
        let x = &s1.as_slice::<f32>()?[x0..x1];
        let wt = &s2.as_slice::<f32>()?[w0..w1];
        let mut out = vec![0f32; m * n];
        // One block of whole aligned groups per thread.
        let threads = rayon::current_num_threads().max(1);
        let per_block = n.div_ceil(BLOCK_ALIGN).div_ceil(threads).max(1) * BLOCK_ALIGN;
        let blocks: Vec<(usize, usize)> = (0..n).step_by(per_block).map(|n0| (n0, per_block.min(n - n0))).collect();
        let dst = OutPtr(out.as_mut_ptr());
        let run = |&(n0, nc): &(usize, usize)| {
            // SAFETY: `x` is m×k and `wt` k×n, both contiguous and in bounds for columns
            // n0..n0+nc; the destination block (m × nc at column n0, row stride n) lies inside
            // `out`, and no other block writes it.
            unsafe {
                gemm::gemm(
                    m,
                    nc,
                    k,
                    dst.column(n0),
                    1,
                    n as isize,
                    false,
                    x.as_ptr(),
                    1,
                    k as isize,
                    wt.as_ptr().add(n0),
                    1,
                    n as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        };
        if blocks.len() > 1 {
            blocks.par_iter().for_each(run);
        } else {
            blocks.iter().for_each(run);
        }
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// x·Wᵀ with W frozen, for training: the blocked product forward, and a backward that forms
/// the input's gradient only (grad·W). candle's own matmul backward also forms the weight's
/// gradient, a second product as large as the forward, wasted on a frozen weight.
struct FrozenMatmul {
    /// W, (out, in) contiguous: the right operand of grad·W.
    w: Tensor,
}

impl CustomOp2 for FrozenMatmul {
    fn name(&self) -> &'static str {
        "frozen-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        BlockedMatmul.cpu_fwd(s1, l1, s2, l2)
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _wt: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = grad.contiguous()?.apply_op2_no_bwd(&self.w, &BlockedMatmul)?;
        Ok((Some(dx), None))
    }
}

/// `x` (…, in) · Wᵀ with `wt` = Wᵀ (in, out) and `w` = W (out, in), both contiguous f32 on the
/// CPU: gradients flow to `x` only ([`FrozenMatmul`]). Elsewhere, candle's matmul.
pub(crate) fn frozen_projection(x: &Tensor, wt: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (x2, out_dims) = as_rows(x, wt.dim(1)?)?;
    let y = if x.device().is_cpu() && x.dtype() == DType::F32 {
        x2.apply_op2(wt, FrozenMatmul { w: w.clone() })?
    } else {
        x2.matmul(wt)?
    };
    Ok(y.reshape(out_dims)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, IndexOp};

    #[test]
    fn the_frozen_projection_has_candles_input_gradient_and_none_for_the_weight() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (70, 24), &dev).unwrap();
        let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 24), &dev).unwrap()).unwrap();
        let wt = w.t().unwrap().contiguous().unwrap();
        let y = frozen_projection(x.as_tensor(), &wt, &w).unwrap();
        let expected = x.as_tensor().broadcast_matmul(&wt).unwrap();
        assert!(max_diff(&y, &expected) < 1e-4);
        let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g_expected = expected.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let (a, b) = (g.get(x.as_tensor()).unwrap(), g_expected.get(x.as_tensor()).unwrap());
        assert!(max_diff(a, b) < 1e-3, "{}", max_diff(a, b));
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn blocked_matmul_equals_candles_product() {
        let dev = Device::Cpu;
        // 100 outputs: not a multiple of the block alignment, so the last block is short.
        let w = Tensor::randn(0f32, 1.0, (100, 48), &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 5, 48), &dev).unwrap();
        let expected = QMatMul::Tensor(w.clone()).forward(&x).unwrap();
        let linear = Linear::new(QMatMul::Tensor(w.clone())).unwrap();
        assert!(matches!(linear, Linear::Transposed(_)));
        let got = linear.forward(&x).unwrap();
        assert_eq!(got.dims(), &[2, 5, 100]);
        assert!(max_diff(&got, &expected) < 1e-4);
        // One entry by hand.
        let row: Vec<f32> = x.i((1, 3)).unwrap().to_vec1().unwrap();
        let w97: Vec<f32> = w.i(97).unwrap().to_vec1().unwrap();
        let dot: f32 = row.iter().zip(&w97).map(|(a, b)| a * b).sum();
        assert!((dot - got.i((1, 3, 97)).unwrap().to_scalar::<f32>().unwrap()).abs() < 1e-4);
        // A single position (the decode case) from a strided view.
        let one = x.i((.., 4..5, ..)).unwrap();
        let expected = QMatMul::Tensor(w).forward(&one.contiguous().unwrap()).unwrap();
        assert!(max_diff(&linear.forward(&one).unwrap(), &expected) < 1e-4);
    }

    #[test]
    fn joined_projections_equal_the_separate_ones() {
        let dev = Device::Cpu;
        let ws: Vec<Tensor> = [40, 8, 8].iter().map(|&n| Tensor::randn(0f32, 1.0, (n, 16), &dev).unwrap()).collect();
        let x = Tensor::randn(0f32, 1.0, (1, 3, 16), &dev).unwrap();
        let parts: Vec<Linear> = ws.iter().map(|w| Linear::new(QMatMul::Tensor(w.clone())).unwrap()).collect();
        let fused = Fused::new(parts).unwrap();
        assert!(matches!(fused, Fused::Joined { .. }));
        let outs = fused.forward(&x).unwrap();
        assert_eq!(outs.len(), 3);
        for (w, y) in ws.iter().zip(&outs) {
            let expected = QMatMul::Tensor(w.clone()).forward(&x).unwrap();
            assert_eq!(y.dims(), expected.dims());
            assert!(max_diff(y, &expected) < 1e-4);
        }
    }

    #[test]
    fn blocks_split_between_threads_give_the_same_product() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (200, 64), &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 7, 64), &dev).unwrap();
        let linear = Linear::new(QMatMul::Tensor(w.clone())).unwrap();
        let expected = QMatMul::Tensor(w).forward(&x).unwrap();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        let got = pool.install(|| linear.forward(&x)).unwrap();
        assert!(max_diff(&got, &expected) < 1e-4);
    }
}
