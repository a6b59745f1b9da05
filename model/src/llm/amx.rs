//! bf16 projections on Intel AMX tiles (Sapphire Rapids and later): y = x·Wᵀ with W and x rounded
//! to bf16 and every product accumulated in f32.
//!
//! Why: a feature refresh pushes a few dozen positions through every weight, and on one core the
//! f32 path spends two thirds of its time in `gemm` (AVX-512 FMA, ~16 multiply-adds per
//! instruction) and in packing the weights. One `tdpbf16ps` multiplies a 16×32 bf16 tile by a
//! 32×16 tile (8 192 multiply-adds), and the weights are packed once at load in the tile layout,
//! at half the bytes of f32, so the product becomes a stream over the weights.
//!
//! Numerics: bf16 keeps 8 bits of mantissa, so weights and activations are rounded to a relative
//! 2⁻⁹ (llama.cpp's own CPU path for this model quantizes the activations to 8 bits per block of
//! 32 values, a comparable step); sums are f32. The golden test reports the agreement with
//! llama.cpp for this mode beside the f32 one.
//!
//! Layout, with K padded to a multiple of 32 and N to a multiple of 16 (zeros):
//! - B (the weight) is a sequence of 1 KiB tiles, N-block-major: tile (nb, kb) has 16 rows p and in
//!   row p, for each output column c, the pair W[16·nb + c][32·kb + 2p + e], e = 0, 1 ("VNNI"
//!   pairs: `tdpbf16ps` multiplies adjacent bf16 pairs of A's row with the pair of B's row).
//! - A (the activations) is converted per call to bf16, (M padded to 16) × K_pad row-major.
//! - C tiles (16×16 f32) are stored straight into the output rows.
//!
//! Tile registers are not known to the compiler: no Rust code uses them, so the state a sequence
//! of `asm!` statements leaves in them survives between the statements. Each call configures the
//! tiles on its thread and releases them at the end.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape};
use rayon::prelude::*;

use super::error::{LlmError, Result};

/// Rows of a tile (positions of A, column pairs of B, rows of C).
const TILE_ROWS: usize = 16;
/// bf16 values in a tile row (64 bytes).
pub(super) const TILE_K: usize = 32;
/// f32 values in a C tile row, also the output columns of one B tile.
const TILE_N: usize = 16;
/// u16 elements of one B tile.
pub(super) const TILE_ELEMS: usize = TILE_ROWS * TILE_K;

/// Which kernel multiplies the packed bf16 weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// `tdpbf16ps` on AMX tiles (this module).
    AmxTiles,
    /// `vdpbf16ps` on 512-bit registers ([`super::dpbf16`]).
    Avx512Bf16,
}

impl Bf16Kernel {
    /// The fastest kernel this host runs: AMX tiles, else AVX512-BF16, else none.
    pub fn detect() -> Option<Self> {
        if available() {
            Some(Self::AmxTiles)
        } else if super::dpbf16::available() {
            Some(Self::Avx512Bf16)
        } else {
            None
        }
    }

    fn runs_here(self) -> bool {
        match self {
            Self::AmxTiles => available(),
            Self::Avx512Bf16 => super::dpbf16::available(),
        }
    }

    /// Name and instruction, for reports.
    pub fn describe(self) -> &'static str {
        match self {
            Self::AmxTiles => "AMX tiles (tdpbf16ps)",
            Self::Avx512Bf16 => "AVX512-BF16 (vdpbf16ps)",
        }
    }
}

/// Whether this CPU and kernel run AMX bf16: CPUID says AMX-TILE and AMX-BF16, and Linux grants
/// the process the tile data state (`arch_prctl(ARCH_REQ_XCOMP_PERM)`, needed before the first
/// tile instruction or it faults). Asked once per process.
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    // CPUID leaf 7 subleaf 0, EDX: bit 22 AMX-BF16, bit 24 AMX-TILE.
    let leaf7 = core::arch::x86_64::__cpuid_count(7, 0);
    let cpu_has = leaf7.edx & (1 << 22) != 0 && leaf7.edx & (1 << 24) != 0;
    if !cpu_has {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl with these arguments only changes the process's permitted XSAVE features.
    let granted = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
    granted == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// Whether weight mode bf16 runs here: AMX tiles or AVX512-BF16 ([`Bf16Kernel::detect`]).
pub fn bf16_available() -> bool {
    Bf16Kernel::detect().is_some()
}

/// f32 → bf16, rounding to nearest even; NaN stays a (quiet) NaN.
#[inline]
pub fn bf16_bits(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) as u16) | 0x0040;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

/// bf16 → f32 (exact).
#[inline]
pub fn bf16_to_f32(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// A weight W (n, k) rounded to bf16 and packed in tiles (see the module docs).
#[derive(Debug, Clone)]
pub struct PackedBf16 {
    tiles: Vec<u16>,
    /// Output features (rows of W).
    n: usize,
    /// Input features (columns of W).
    k: usize,
}

impl PackedBf16 {
    /// Packs `w`, row-major (n, k).
    pub fn pack(w: &[f32], n: usize, k: usize) -> Result<Self> {
        if w.len() != n * k || n == 0 || k == 0 {
            return Err(LlmError::InputShape { found: vec![w.len(), n, k], expected: "a non-empty (n, k) weight" });
        }
        let (n_blocks, k_blocks) = (n.div_ceil(TILE_N), k.div_ceil(TILE_K));
        let mut tiles = vec![0u16; n_blocks * k_blocks * TILE_ELEMS];
        for nb in 0..n_blocks {
            for kb in 0..k_blocks {
                let tile = &mut tiles[(nb * k_blocks + kb) * TILE_ELEMS..][..TILE_ELEMS];
                for p in 0..TILE_ROWS {
                    for c in 0..TILE_N {
                        for e in 0..2 {
                            let (row, col) = (nb * TILE_N + c, kb * TILE_K + 2 * p + e);
                            if row < n && col < k {
                                tile[p * TILE_K + 2 * c + e] = bf16_bits(w[row * k + col]);
                            }
                        }
                    }
                }
            }
        }
        Ok(Self { tiles, n, k })
    }

    /// Output features.
    pub fn out_features(&self) -> usize {
        self.n
    }

    /// Input features.
    pub fn in_features(&self) -> usize {
        self.k
    }

    fn n_blocks(&self) -> usize {
        self.n.div_ceil(TILE_N)
    }

    fn k_blocks(&self) -> usize {
        self.k.div_ceil(TILE_K)
    }

    /// Stacks weights with the same input width along the output axis ([q | k | v]): the tiles of
    /// each part follow the previous part's, which is the packed layout of the stacked W when
    /// every part but the last has a whole number of 16-column blocks. `None` otherwise.
    pub fn stack(parts: &[&PackedBf16]) -> Option<Self> {
        let first = parts.first()?;
        let whole_blocks = parts[..parts.len() - 1].iter().all(|p| p.n % TILE_N == 0);
        if !whole_blocks || parts.iter().any(|p| p.k != first.k) {
            return None;
        }
        let tiles = parts.iter().flat_map(|p| p.tiles.iter().copied()).collect();
        Some(Self { tiles, n: parts.iter().map(|p| p.n).sum(), k: first.k })
    }

    /// x (m, k) row-major f32 → x·Wᵀ (m, n) f32 with the host's fastest bf16 kernel
    /// ([`Bf16Kernel::detect`]), output blocks split between rayon's threads.
    ///
    /// # Errors
    /// `x` not (m, k), or a host with neither AMX tiles nor AVX512-BF16.
    pub fn matmul(&self, x: &[f32], m: usize) -> Result<Vec<f32>> {
        let kernel = Bf16Kernel::detect()
            .ok_or_else(|| LlmError::Unsupported("neither AMX bf16 tiles nor AVX512-BF16 on this CPU".into()))?;
        self.matmul_with(kernel, x, m)
    }

    /// [`Self::matmul`] with a chosen kernel.
    ///
    /// # Errors
    /// `x` not (m, k), or a kernel this host does not run.
    pub fn matmul_with(&self, which: Bf16Kernel, x: &[f32], m: usize) -> Result<Vec<f32>> {
        if x.len() != m * self.k {
            return Err(LlmError::InputShape { found: vec![x.len(), m, self.k], expected: "x (m, k) for x·Wᵀ" });
        }
        if !which.runs_here() {
            return Err(LlmError::Unsupported(format!("{} not available on this CPU or kernel", which.describe())));
        }
        if which == Bf16Kernel::Avx512Bf16 {
            return Ok(self.matmul_dpbf16(x, m));
        }
        let (n_blocks, k_blocks) = (self.n_blocks(), self.k_blocks());
        let (m_pad, k_pad, n_pad) = (m.div_ceil(TILE_ROWS) * TILE_ROWS, k_blocks * TILE_K, n_blocks * TILE_N);
        let a = self.bf16_rows(x, m_pad, k_pad);
        // C rows are written whole by tile stores: padded rows/columns are dropped afterwards.
        let mut c = vec![0f32; m_pad * n_pad];
        // Pairs of N blocks per thread (the kernel's 2×2 tile block).
        let ranges = block_ranges(n_blocks, 2);
        let dst = CPtr(c.as_mut_ptr());
        let run = |&(b0, b1): &(usize, usize)| {
            // SAFETY: `available()` was checked; `a` is m_pad × k_pad, the tiles cover
            // n_blocks × k_blocks, `c` is m_pad × n_pad, and this range writes only the columns of
            // its own blocks [b0, b1).
            unsafe { kernel(&a, k_pad, &self.tiles, k_blocks, dst, n_pad, m_pad / TILE_ROWS, b0, b1) }
        };
        for_each_range(&ranges, run);
        Ok(self.valid_part(c, m, n_pad))
    }
}

impl PackedBf16 {
    /// The AVX512-BF16 product: rows are not padded (the micro-kernel takes any row count), so
    /// A is m × k_pad and C m × n_pad.
    fn matmul_dpbf16(&self, x: &[f32], m: usize) -> Vec<f32> {
        let (n_blocks, k_blocks) = (self.n_blocks(), self.k_blocks());
        let (k_pad, n_pad) = (k_blocks * TILE_K, n_blocks * TILE_N);
        let a = self.bf16_rows(x, m, k_pad);
        let mut c = vec![0f32; m * n_pad];
        // Whole micro-kernel widths of N blocks per thread.
        let ranges = block_ranges(n_blocks, super::dpbf16::NR);
        let dst = CPtr(c.as_mut_ptr());
        let run = |&(b0, b1): &(usize, usize)| {
            // SAFETY: `matmul_with` checked the kernel runs here; `a` is m × k_pad, the tiles cover
            // n_blocks × k_blocks, `c` is m × n_pad, and this range writes only its own blocks.
            unsafe { super::dpbf16::kernel(&a, k_pad, m, &self.tiles, k_blocks, dst.get(), n_pad, b0, b1) }
        };
        for_each_range(&ranges, run);
        self.valid_part(c, m, n_pad)
    }

    /// x (m, k) rounded to bf16 into `rows` × `k_pad` (zero padding on both axes).
    fn bf16_rows(&self, x: &[f32], rows: usize, k_pad: usize) -> Vec<u16> {
        let mut a = vec![0u16; rows * k_pad];
        for (dst, src) in a.chunks_exact_mut(k_pad).zip(x.chunks_exact(self.k)) {
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = bf16_bits(s);
            }
        }
        a
    }

    /// The first `m` rows and `n` columns of a padded C with rows `n_pad` wide.
    fn valid_part(&self, c: Vec<f32>, m: usize, n_pad: usize) -> Vec<f32> {
        if n_pad == self.n && c.len() == m * n_pad {
            return c;
        }
        let mut out = Vec::with_capacity(m * self.n);
        for row in c.chunks_exact(n_pad).take(m) {
            out.extend_from_slice(&row[..self.n]);
        }
        out
    }
}

/// N-block ranges, one per rayon thread, each a whole number of `group` blocks where possible.
fn block_ranges(n_blocks: usize, group: usize) -> Vec<(usize, usize)> {
    let threads = rayon::current_num_threads().max(1);
    let per_thread = n_blocks.div_ceil(group).div_ceil(threads).max(1) * group;
    (0..n_blocks).step_by(per_thread).map(|b0| (b0, (b0 + per_thread).min(n_blocks))).collect()
}

/// Runs `run` on every range, on rayon's threads when there is more than one.
fn for_each_range(ranges: &[(usize, usize)], run: impl Fn(&(usize, usize)) + Sync + Send) {
    if ranges.len() > 1 {
        ranges.par_iter().for_each(run);
    } else {
        ranges.iter().for_each(run);
    }
}

/// The output pointer shared by threads that store disjoint column blocks.
#[derive(Clone, Copy)]
struct CPtr(*mut f32);
// SAFETY: each thread stores only the columns of its own N blocks.
unsafe impl Send for CPtr {}
unsafe impl Sync for CPtr {}

impl CPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// The 64-byte tile configuration (palette 1): tiles 0–7 all 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

impl TileConfig {
    fn all_full() -> Self {
        let mut cfg = [0u8; 64];
        cfg[0] = 1; // palette
        for t in 0..8 {
            let colsb = (TILE_K * 2) as u16;
            cfg[16 + 2 * t..16 + 2 * t + 2].copy_from_slice(&colsb.to_le_bytes());
            cfg[48 + t] = TILE_ROWS as u8;
        }
        Self(cfg)
    }
}

/// C[:, blocks b0..b1] = A · B for `m_blocks` row blocks.
///
/// Tiles: C in tmm0–tmm3 (2 row blocks × 2 column blocks), A in tmm4/tmm5, B in tmm6/tmm7; one
/// pass over K per 2×2 block.
///
/// # Safety
/// AMX must be available and the buffers as described in [`PackedBf16::matmul`].
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel(
    a: &[u16],
    k_pad: usize,
    b: &[u16],
    k_blocks: usize,
    c: CPtr,
    n_pad: usize,
    m_blocks: usize,
    b0: usize,
    b1: usize,
) {
    use core::arch::asm;
    let cfg = TileConfig::all_full();
    let a_stride = k_pad * 2;
    let b_stride = TILE_K * 2;
    let c_stride = n_pad * 4;
    // SAFETY (whole function): the caller guarantees AMX and the buffer sizes; every load reads
    // 16 rows of 64 bytes inside `a` or `b`, every store writes 16 rows of 64 bytes inside `c`.
    unsafe {
        asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly, preserves_flags));
        let mut nb = b0;
        while nb < b1 {
            let two_n = nb + 1 < b1;
            let mut mb = 0;
            while mb < m_blocks {
                let two_m = mb + 1 < m_blocks;
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "tilezero tmm3",
                    options(nostack, nomem, preserves_flags)
                );
                // The second row/column block's pointers may lie past the buffers when there is
                // no second block: `wrapping_add`, and they are only dereferenced when there is.
                let a0 = a.as_ptr().add(mb * TILE_ROWS * k_pad);
                let a1 = a0.wrapping_add(TILE_ROWS * k_pad);
                let bt0 = b.as_ptr().add(nb * k_blocks * TILE_ELEMS);
                let bt1 = bt0.wrapping_add(k_blocks * TILE_ELEMS);
                for kb in 0..k_blocks {
                    asm!(
                        "tileloadd tmm4, [{a} + {s}*1]",
                        "tileloadd tmm6, [{b} + {bs}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        a = in(reg) a0.add(kb * TILE_K),
                        s = in(reg) a_stride,
                        b = in(reg) bt0.add(kb * TILE_ELEMS),
                        bs = in(reg) b_stride,
                        options(nostack, readonly, preserves_flags)
                    );
                    if two_n {
                        asm!(
                            "tileloadd tmm7, [{b} + {bs}*1]",
                            "tdpbf16ps tmm1, tmm4, tmm7",
                            b = in(reg) bt1.wrapping_add(kb * TILE_ELEMS),
                            bs = in(reg) b_stride,
                            options(nostack, readonly, preserves_flags)
                        );
                    }
                    if two_m {
                        asm!(
                            "tileloadd tmm5, [{a} + {s}*1]",
                            "tdpbf16ps tmm2, tmm5, tmm6",
                            a = in(reg) a1.wrapping_add(kb * TILE_K),
                            s = in(reg) a_stride,
                            options(nostack, readonly, preserves_flags)
                        );
                        if two_n {
                            asm!("tdpbf16ps tmm3, tmm5, tmm7", options(nostack, nomem, preserves_flags));
                        }
                    }
                }
                let c0 = c.get().add(mb * TILE_ROWS * n_pad + nb * TILE_N);
                let c1 = c0.wrapping_add(TILE_ROWS * n_pad);
                asm!("tilestored [{c} + {s}*1], tmm0", c = in(reg) c0, s = in(reg) c_stride, options(nostack, preserves_flags));
                if two_n {
                    asm!("tilestored [{c} + {s}*1], tmm1", c = in(reg) c0.wrapping_add(TILE_N), s = in(reg) c_stride, options(nostack, preserves_flags));
                }
                if two_m {
                    asm!("tilestored [{c} + {s}*1], tmm2", c = in(reg) c1, s = in(reg) c_stride, options(nostack, preserves_flags));
                    if two_n {
                        asm!("tilestored [{c} + {s}*1], tmm3", c = in(reg) c1.wrapping_add(TILE_N), s = in(reg) c_stride, options(nostack, preserves_flags));
                    }
                }
                mb += 2;
            }
            nb += 2;
        }
        asm!("tilerelease", options(nostack, nomem, preserves_flags));
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel(_: &[u16], _: usize, _: &[u16], _: usize, _: CPtr, _: usize, _: usize, _: usize, _: usize) {
    unreachable!("AMX is x86_64 only and `available()` is false elsewhere")
}

/// x (m, k) · W ᵀ as a candle op over an f32 CPU tensor; the packed weight is the op's state.
pub(crate) struct TileMatmul<'a>(pub &'a PackedBf16);

impl CustomOp1 for TileMatmul<'_> {
    fn name(&self) -> &'static str {
        "amx-bf16-matmul"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (m, k) = layout.shape().dims2()?;
        if k != self.0.k {
            candle_core::bail!("amx-bf16-matmul: x has {k} columns, W has {}", self.0.k);
        }
        let Some((x0, x1)) = layout.contiguous_offsets() else {
            candle_core::bail!("amx-bf16-matmul needs a contiguous input");
        };
        let x = &storage.as_slice::<f32>()?[x0..x1];
        let y = self.0.matmul(x, m).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok((CpuStorage::F32(y), Shape::from((m, self.0.n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [−1, 1).
    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..len)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// x·Wᵀ in f64 over the bf16-rounded operands: what the tiles must give up to f32 summation.
    fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
        let r = |v: f32| bf16_to_f32(bf16_bits(v)) as f64;
        let mut y = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                y[i * n + j] = (0..k).map(|l| r(x[i * k + l]) * r(w[j * k + l])).sum::<f64>() as f32;
            }
        }
        y
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        // 1 + 2⁻⁸ lies halfway between 1 and 1 + 2⁻⁷: ties go to the even mantissa (1.0).
        assert_eq!(bf16_bits(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(bf16_bits(1.0 + 3.0 / 256.0), 0x3f82);
        assert!(bf16_to_f32(bf16_bits(f32::NAN)).is_nan());
        assert_eq!(bf16_to_f32(bf16_bits(f32::INFINITY)), f32::INFINITY);
        assert_eq!(bf16_to_f32(bf16_bits(-2.5)), -2.5);
    }

    #[test]
    fn stacking_needs_whole_blocks_and_one_width() {
        let p = |n, k| PackedBf16::pack(&values(n * k, 1), n, k).unwrap();
        assert!(PackedBf16::stack(&[&p(32, 40), &p(20, 40)]).is_some());
        assert!(PackedBf16::stack(&[&p(20, 40), &p(32, 40)]).is_none());
        assert!(PackedBf16::stack(&[&p(32, 40), &p(32, 8)]).is_none());
        assert!(PackedBf16::pack(&[1.0; 5], 2, 3).is_err());
    }

    /// The bf16 kernels this host runs (both are checked where both exist).
    fn kernels_here() -> Vec<Bf16Kernel> {
        let here: Vec<Bf16Kernel> =
            [Bf16Kernel::AmxTiles, Bf16Kernel::Avx512Bf16].into_iter().filter(|k| k.runs_here()).collect();
        if here.is_empty() {
            eprintln!("neither AMX bf16 nor AVX512-BF16 here: the bf16 kernels are not exercised");
        }
        here
    }

    #[test]
    fn kernels_equal_the_bf16_reference_for_ragged_shapes() {
        for kernel in kernels_here() {
            ragged_shapes(kernel);
        }
    }

    fn ragged_shapes(kernel: Bf16Kernel) {
        // Ragged m, n and k (padding on every axis), a single row (the read-out position), and
        // the model's own widths; 1 and 3 threads (uneven split of the N blocks).
        for &(m, n, k) in &[(5, 50, 70), (1, 576, 576), (64, 960, 576), (37, 576, 1536), (17, 16, 32)] {
            let x = values(m * k, 3);
            let w = values(n * k, 7);
            let packed = PackedBf16::pack(&w, n, k).unwrap();
            let expected = reference(&x, &w, m, n, k);
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let got = pool.install(|| packed.matmul_with(kernel, &x, m)).unwrap();
                assert_eq!(got.len(), m * n);
                let worst = got.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(
                    worst < 1e-3 * (k as f32).sqrt(),
                    "{kernel:?} {m}×{n}×{k}, {threads} threads: max error {worst}"
                );
            }
        }
    }

    #[test]
    fn stacked_weights_give_the_parts_side_by_side() {
        for kernel in kernels_here() {
            stacked(kernel);
        }
    }

    #[test]
    fn a_kernel_the_host_lacks_is_an_error() {
        let packed = PackedBf16::pack(&values(32 * 32, 5), 32, 32).unwrap();
        for kernel in [Bf16Kernel::AmxTiles, Bf16Kernel::Avx512Bf16] {
            let r = packed.matmul_with(kernel, &values(32, 6), 1);
            assert_eq!(r.is_ok(), kernel.runs_here(), "{kernel:?}");
        }
        assert!(packed.matmul_with(Bf16Kernel::Avx512Bf16, &values(31, 6), 1).is_err());
    }

    fn stacked(kernel: Bf16Kernel) {
        let (m, k) = (9, 64);
        let (wq, wk) = (values(48 * k, 11), values(20 * k, 12));
        let q = PackedBf16::pack(&wq, 48, k).unwrap();
        let kk = PackedBf16::pack(&wk, 20, k).unwrap();
        let both = PackedBf16::stack(&[&q, &kk]).unwrap();
        let x = values(m * k, 13);
        let y = both.matmul_with(kernel, &x, m).unwrap();
        let (yq, yk) = (q.matmul_with(kernel, &x, m).unwrap(), kk.matmul_with(kernel, &x, m).unwrap());
        for i in 0..m {
            assert_eq!(&y[i * 68..i * 68 + 48], &yq[i * 48..(i + 1) * 48]);
            assert_eq!(&y[i * 68 + 48..(i + 1) * 68], &yk[i * 20..(i + 1) * 20]);
        }
    }
}
