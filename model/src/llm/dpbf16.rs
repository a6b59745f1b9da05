//! bf16 projections with AVX512-BF16 (`vdpbf16ps`), for hosts that have it but no AMX tiles
//! (AMD Zen 4 and Zen 5, Intel Cooper Lake): the same packed weights and the same numerics as the
//! tile kernel of [`super::amx`], y = x·Wᵀ with W and x rounded to bf16 and every product summed
//! in f32.
//!
//! Why: one `vdpbf16ps` on a 512-bit register does 32 multiply-adds (16 f32 lanes, each the dot
//! product of a bf16 pair) where an f32 FMA does 16, and the weights stream at half the bytes.
//!
//! The packed tile (nb, kb) of [`super::amx::PackedBf16`] holds, in its row p, the pairs
//! W[16·nb + c][32·kb + 2p + e] for the 16 output columns c: exactly one 512-bit register of
//! `vdpbf16ps`'s second operand. The first operand is the activation pair x[32·kb + 2p + e]
//! broadcast to every lane. A micro-kernel keeps MR × NR accumulators (MR = 6 rows of x, NR = 4
//! blocks of 16 output columns) in registers over the whole K.

/// Rows of x per micro-kernel (accumulators are MR × NR registers of 16 f32: 24 of the 32
/// zmm registers, with NR for the weights and one for the broadcast activations).
const MR: usize = 6;
/// Output blocks of 16 columns per micro-kernel.
pub(super) const NR: usize = 4;

/// Whether this CPU runs `vdpbf16ps` on 512-bit registers. Asked once per process.
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// C[0..m, columns of blocks b0..b1] = A · B.
///
/// `a`: the activations in bf16, m × k_pad row-major; `b`: the packed tiles, `k_blocks` per
/// output block; `c`: m × n_pad f32, row-major.
///
/// # Safety
/// [`available`] must be true; `a` holds m·k_pad values, `b` the tiles of blocks b0..b1, `c`
/// points to m·n_pad writable f32 and no other thread writes the columns of blocks b0..b1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn kernel(
    a: &[u16],
    k_pad: usize,
    m: usize,
    b: &[u16],
    k_blocks: usize,
    c: *mut f32,
    n_pad: usize,
    b0: usize,
    b1: usize,
) {
    let tile_elems = super::amx::TILE_ELEMS;
    let mut nb = b0;
    while nb < b1 {
        let nr = (b1 - nb).min(NR);
        let mut row = 0;
        while row < m {
            let mr = (m - row).min(MR);
            // SAFETY: the caller's guarantees; rows row..row+mr and blocks nb..nb+nr are inside
            // the buffers.
            unsafe {
                let a_rows = a.as_ptr().add(row * k_pad);
                let b_tiles = b.as_ptr().add(nb * k_blocks * tile_elems);
                let c_block = c.add(row * n_pad + nb * 16);
                let args = (a_rows, k_pad, b_tiles, k_blocks, c_block, n_pad);
                match mr {
                    6 => by_width::<6>(nr, args),
                    5 => by_width::<5>(nr, args),
                    4 => by_width::<4>(nr, args),
                    3 => by_width::<3>(nr, args),
                    2 => by_width::<2>(nr, args),
                    _ => by_width::<1>(nr, args),
                }
            }
            row += mr;
        }
        nb += nr;
    }
}

/// (x rows, k_pad, first tile of the first block, k_blocks, first output, n_pad).
#[cfg(target_arch = "x86_64")]
type MicroArgs = (*const u16, usize, *const u16, usize, *mut f32, usize);

/// [`micro`] for `R` rows and `nr` ≤ [`NR`] blocks.
///
/// # Safety
/// As [`kernel`], for these rows and blocks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn by_width<const R: usize>(nr: usize, args: MicroArgs) {
    // SAFETY: forwarded from the caller.
    unsafe {
        match nr {
            4 => micro::<R, 4>(args),
            3 => micro::<R, 3>(args),
            2 => micro::<R, 2>(args),
            _ => micro::<R, 1>(args),
        }
    }
}

/// `R` rows × `N` blocks of 16 columns over the whole K.
///
/// # Safety
/// As [`kernel`], for these rows and blocks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn micro<const R: usize, const N: usize>((a, k_pad, b, k_blocks, c, n_pad): MicroArgs) {
    use core::arch::x86_64::*;
    let tile_elems = super::amx::TILE_ELEMS;
    let block_stride = k_blocks * tile_elems;
    let mut acc = [[_mm512_setzero_ps(); N]; R];
    // SAFETY (whole body): every read lies inside the rows and tiles the caller vouches for, every
    // store inside the R × 16·N output block.
    unsafe {
        for kb in 0..k_blocks {
            let tiles = b.add(kb * tile_elems);
            let xs = a.add(kb * super::amx::TILE_K);
            for p in 0..16 {
                let mut w = [_mm512_setzero_si512(); N];
                for (j, wj) in w.iter_mut().enumerate() {
                    *wj = _mm512_loadu_si512(tiles.add(j * block_stride + p * 32).cast());
                }
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let pair = xs.add(r * k_pad + 2 * p).cast::<i32>().read_unaligned();
                    let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                    for (acc_rj, wj) in acc_r.iter_mut().zip(&w) {
                        *acc_rj = _mm512_dpbf16_ps(*acc_rj, x, std::mem::transmute::<__m512i, __m512bh>(*wj));
                    }
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            for (j, acc_rj) in acc_r.iter().enumerate() {
                _mm512_storeu_ps(c.add(r * n_pad + j * 16), *acc_rj);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn kernel(
    _: &[u16],
    _: usize,
    _: usize,
    _: &[u16],
    _: usize,
    _: *mut f32,
    _: usize,
    _: usize,
    _: usize,
) {
    unreachable!("AVX512-BF16 is x86_64 only and `available()` is false elsewhere")
}
