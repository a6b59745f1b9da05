//! A stacked LSTM with a fused CPU cell.
//!
//! An LSTM step written with tensor ops is about a dozen small launches (gate slices, two
//! activations, products on strided views); over 21 steps, 2 layers and 2 encoders that is
//! ~1000 launches per tick and dominated the encoder's time. On the CPU the cell update runs
//! here as one custom op (with a backward pass written in tensor ops, so training works); other
//! devices and dtypes take the plain tensor-op path, which computes the same function.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use candle_nn::VarBuilder;

/// The LSTM cell: input gates `xg (N, 4h)` and recurrent gates `hg (N, 4h)` (PyTorch order
/// input, forget, cell, output), previous cell `c (N, h)` → new state `[h | c] (N, 2h)`.
struct LstmCell;

/// `tanh` as a clamped odd rational function (degree 13/6 minimax fit, the form Eigen uses;
/// |error| < 1e-6 against `f32::tanh`). libm's `tanhf` is a call per element that the compiler
/// cannot vectorise; with 5 activations per state element it dominated the neighbour LSTM.
#[inline]
fn fast_tanh(x: f32) -> f32 {
    // Beyond this |x|, tanh(x) rounds to ±1 in f32.
    const CLAMP: f32 = 7.998_811_7;
    const ALPHA: [f32; 7] =
        [4.893_524_6e-3, 6.372_619_3e-4, 1.485_722_4e-5, 5.122_297e-8, -8.604_672e-11, 2.000_188e-13, -2.760_768_5e-16];
    const BETA: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = ALPHA[6];
    for a in ALPHA[..6].iter().rev() {
        p = p * x2 + a;
    }
    let q = ((BETA[3] * x2 + BETA[2]) * x2 + BETA[1]) * x2 + BETA[0];
    x * p / q
}

/// σ(x) = ½ + ½·tanh(x/2).
#[inline]
fn sigmoid(x: f32) -> f32 {
    0.5 + 0.5 * fast_tanh(0.5 * x)
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&s.as_slice::<f32>()?[start..end]),
        None => candle_core::bail!("lstm cell: {what} is not contiguous"),
    }
}

impl CustomOp3 for LstmCell {
    fn name(&self) -> &'static str {
        "lstm-cell"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, h) = l3.shape().dims2()?;
        let xg = contiguous(s1, l1, "xg")?;
        let hg = contiguous(s2, l2, "hg")?;
        let c_prev = contiguous(s3, l3, "c")?;
        if xg.len() != n * 4 * h || hg.len() != n * 4 * h {
            candle_core::bail!("lstm cell: gate sizes {} / {} for state ({n}, {h})", xg.len(), hg.len());
        }
        let mut out = vec![0f32; n * 2 * h];
        for row in 0..n {
            let g = row * 4 * h;
            let (h_out, c_out) = out[row * 2 * h..(row + 1) * 2 * h].split_at_mut(h);
            for j in 0..h {
                let i = sigmoid(xg[g + j] + hg[g + j]);
                let f = sigmoid(xg[g + h + j] + hg[g + h + j]);
                let cell = fast_tanh(xg[g + 2 * h + j] + hg[g + 2 * h + j]);
                let o = sigmoid(xg[g + 3 * h + j] + hg[g + 3 * h + j]);
                let c = f * c_prev[row * h + j] + i * cell;
                c_out[j] = c;
                h_out[j] = o * fast_tanh(c);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, 2 * h))))
    }

    fn bwd(
        &self,
        xg: &Tensor,
        hg: &Tensor,
        c_prev: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let h = c_prev.dim(1)?;
        let gates = (xg + hg)?;
        let sig = candle_nn::ops::sigmoid(&gates)?;
        let i = sig.narrow(1, 0, h)?;
        let f = sig.narrow(1, h, h)?;
        let g = gates.narrow(1, 2 * h, h)?.tanh()?;
        let o = sig.narrow(1, 3 * h, h)?;
        let tanh_c = res.narrow(1, h, h)?.tanh()?;
        let dh = grad_res.narrow(1, 0, h)?;
        let dc = (grad_res.narrow(1, h, h)? + (&dh * &o)?.mul(&(1.0 - tanh_c.sqr()?)?)?)?;
        let d_o = (&dh * &tanh_c)?;
        let sig_grad = |x: &Tensor| -> Result<Tensor> { x.mul(&(1.0 - x)?) };
        let d_gates = Tensor::cat(
            &[
                (&dc * &g)?.mul(&sig_grad(&i)?)?,
                (&dc * c_prev)?.mul(&sig_grad(&f)?)?,
                (&dc * &i)?.mul(&(1.0 - g.sqr()?)?)?,
                d_o.mul(&sig_grad(&o)?)?,
            ],
            1,
        )?;
        let d_c_prev = (&dc * &f)?;
        Ok((Some(d_gates.clone()), Some(d_gates), Some(d_c_prev)))
    }
}

/// Inference: one layer's whole recurrence in plain loops, for weights that need no
/// gradient. `x_gates (T, N, 4h)` (input projection plus both biases), `w_hh_t (h, 4h)`
/// row-major → the last hidden state `(N, h)` and, when `keep_seq`, every step's `(T, N, h)`.
///
/// With tensor ops every step is a small matmul that re-packs the recurrent weights plus a
/// handful of launches; here a step is a register-blocked pass over the weights and the cell
/// update reads the gates where they were summed.
fn recurrence(x_gates: &[f32], w_hh_t: &[f32], t: usize, n: usize, h: usize, keep_seq: bool) -> (Vec<f32>, Vec<f32>) {
    // Hidden states padded to whole row blocks (the padding rows stay zero).
    let padded = n.div_ceil(ROW_BLOCK) * ROW_BLOCK;
    let mut hs = vec![0f32; padded * h];
    let mut cs = vec![0f32; n * h];
    let mut gates = vec![0f32; n * 4 * h];
    let mut seq = Vec::with_capacity(if keep_seq { t * n * h } else { 0 });
    for step in 0..t {
        gates.copy_from_slice(&x_gates[step * n * 4 * h..(step + 1) * n * 4 * h]);
        if step > 0 {
            add_recurrent_gates(&hs, w_hh_t, n, h, &mut gates);
        }
        for row in 0..n {
            let g = &gates[row * 4 * h..(row + 1) * 4 * h];
            for j in 0..h {
                let i = sigmoid(g[j]);
                let f = sigmoid(g[h + j]);
                let cell = fast_tanh(g[2 * h + j]);
                let o = sigmoid(g[3 * h + j]);
                let c = f * cs[row * h + j] + i * cell;
                cs[row * h + j] = c;
                hs[row * h + j] = o * fast_tanh(c);
            }
        }
        if keep_seq {
            seq.extend_from_slice(&hs[..n * h]);
        }
    }
    hs.truncate(n * h);
    (hs, seq)
}

/// Rows of the hidden state that share one pass over the weights.
const ROW_BLOCK: usize = 4;
/// Gate columns per register tile (two 256-bit registers of f32).
const COL_BLOCK: usize = 16;

/// `gates[r, j] += Σ_k hs[r, k] · w_t[k, j]` for `r < n`; `hs` holds `n` rounded up to
/// [`ROW_BLOCK`] rows. Uses AVX2 + FMA where the CPU has them.
fn add_recurrent_gates(hs: &[f32], w_t: &[f32], n: usize, h: usize, gates: &mut [f32]) {
    let g = 4 * h;
    assert!(hs.len() >= n.div_ceil(ROW_BLOCK) * ROW_BLOCK * h && w_t.len() == h * g && gates.len() >= n * g);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA (checked above) and the lengths were checked.
        unsafe { add_recurrent_gates_fma(hs, w_t, n, h, gates) };
        return;
    }
    add_gate_columns(hs, w_t, 0..n, 0..g, h, gates);
}

/// The plain loop of [`add_recurrent_gates`] for rows `rows` and gate columns `cols`.
fn add_gate_columns(
    hs: &[f32],
    w_t: &[f32],
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    h: usize,
    gates: &mut [f32],
) {
    let g = 4 * h;
    for r in rows {
        for k in 0..h {
            let x = hs[r * h + k];
            let weights = &w_t[k * g + cols.start..k * g + cols.end];
            for (gate, w) in gates[r * g + cols.start..r * g + cols.end].iter_mut().zip(weights) {
                *gate += x * w;
            }
        }
    }
}

/// A 4-row × 16-column tile of gates in eight registers per pass over `k`, as a GEMM
/// micro-kernel, without packing (the weights are already laid out as `(h, 4h)`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn add_recurrent_gates_fma(hs: &[f32], w_t: &[f32], n: usize, h: usize, gates: &mut [f32]) {
    use std::arch::x86_64::*;
    let g = 4 * h;
    let tiles = g / COL_BLOCK;
    let (hp, wp) = (hs.as_ptr(), w_t.as_ptr());
    for r0 in (0..n).step_by(ROW_BLOCK) {
        let rows = ROW_BLOCK.min(n - r0);
        for tile in 0..tiles {
            let j = tile * COL_BLOCK;
            let mut acc = [[_mm256_setzero_ps(); 2]; ROW_BLOCK];
            for k in 0..h {
                // SAFETY: k < h, j + 16 ≤ g, r0 + r < padded rows: inside the checked lengths.
                let (w0, w1) = unsafe { (_mm256_loadu_ps(wp.add(k * g + j)), _mm256_loadu_ps(wp.add(k * g + j + 8))) };
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let x = _mm256_set1_ps(unsafe { *hp.add((r0 + r) * h + k) });
                    acc_r[0] = _mm256_fmadd_ps(x, w0, acc_r[0]);
                    acc_r[1] = _mm256_fmadd_ps(x, w1, acc_r[1]);
                }
            }
            for (r, acc_r) in acc.iter().enumerate().take(rows) {
                let out = &mut gates[(r0 + r) * g + j..(r0 + r) * g + j + COL_BLOCK];
                let mut sums = [0f32; COL_BLOCK];
                // SAFETY: `sums` holds 16 f32.
                unsafe {
                    _mm256_storeu_ps(sums.as_mut_ptr(), acc_r[0]);
                    _mm256_storeu_ps(sums.as_mut_ptr().add(8), acc_r[1]);
                }
                for (o, s) in out.iter_mut().zip(sums) {
                    *o += s;
                }
            }
        }
        // Columns beyond the last whole tile.
        add_gate_columns(hs, w_t, r0..r0 + rows, tiles * COL_BLOCK..g, h, gates);
    }
}

/// One cell update with tensor ops only (any device, any float dtype).
fn cell_ops(xg: &Tensor, hg: &Tensor, c_prev: &Tensor) -> Result<(Tensor, Tensor)> {
    let h = c_prev.dim(1)?;
    let gates = (xg + hg)?;
    let i = candle_nn::ops::sigmoid(&gates.narrow(1, 0, h)?)?;
    let f = candle_nn::ops::sigmoid(&gates.narrow(1, h, h)?)?;
    let g = gates.narrow(1, 2 * h, h)?.tanh()?;
    let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * h, h)?)?;
    let c = ((f * c_prev)? + (i * g)?)?;
    let h = (o * c.tanh()?)?;
    Ok((h, c))
}

/// A stacked unidirectional LSTM, batch first, PyTorch gate order (input, forget, cell, output)
/// and parameter names (`weight_ih_l{k}`, `weight_hh_l{k}`, `bias_ih_l{k}`, `bias_hh_l{k}`).
#[derive(Debug, Clone)]
pub struct Lstm {
    layers: Vec<LstmLayer>,
    hidden: usize,
    /// Use the tensor-op cell even on the CPU (for tests of the fused cell).
    force_ops: bool,
}

#[derive(Debug, Clone)]
struct LstmLayer {
    /// `(h, 4h)` row-major copy of the transposed recurrent weights for the inference kernel,
    /// when the weights are plain tensors (loaded for inference, not trainable variables).
    w_hh_t_host: Option<std::sync::Arc<Vec<f32>>>,
    /// `(D_in, 4h)`, a transposed view of the `(4h, D_in)` variable (shares its storage, so an
    /// optimiser's in-place update is seen).
    w_ih_t: Tensor,
    /// `(h, 4h)`.
    w_hh_t: Tensor,
    /// `(4h,)` each. Kept apart (not summed at load) for the same reason.
    b_ih: Tensor,
    b_hh: Tensor,
}

impl Lstm {
    /// Reads `layers` stacked layers from `vb` (PyTorch names, initialised U(±1/√hidden) when
    /// `vb` is a fresh `VarMap`): layer 0 takes `input` channels, every layer has `hidden`
    /// units. Fails on `layers == 0`.
    pub fn load(vb: VarBuilder, input: usize, hidden: usize, layers: usize) -> Result<Self> {
        // PyTorch's LSTM initialisation: U(−1/√h, 1/√h) for every parameter.
        let bound = 1.0 / (hidden as f64).sqrt();
        let init = candle_nn::Init::Uniform { lo: -bound, up: bound };
        let layers = (0..layers)
            .map(|k| {
                let d_in = if k == 0 { input } else { hidden };
                let w_ih = vb.get_with_hints((4 * hidden, d_in), &format!("weight_ih_l{k}"), init)?;
                let w_hh = vb.get_with_hints((4 * hidden, hidden), &format!("weight_hh_l{k}"), init)?;
                let b_ih = vb.get_with_hints(4 * hidden, &format!("bias_ih_l{k}"), init)?;
                let b_hh = vb.get_with_hints(4 * hidden, &format!("bias_hh_l{k}"), init)?;
                // Same condition as at run time: a tensor that tracks no op needs no gradient.
                let w_hh_t_host = if w_hh.track_op() || !w_hh.device().is_cpu() || w_hh.dtype() != DType::F32 {
                    None
                } else {
                    Some(std::sync::Arc::new(w_hh.t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?))
                };
                Ok(LstmLayer { w_hh_t_host, w_ih_t: w_ih.t()?, w_hh_t: w_hh.t()?, b_ih, b_hh })
            })
            .collect::<Result<Vec<_>>>()?;
        if layers.is_empty() {
            candle_core::bail!("Lstm needs at least one layer");
        }
        Ok(Self { layers, hidden, force_ops: false })
    }

    /// `(N, T, D_in)` → the last layer's hidden state at the last step, `(N, h)`.
    pub fn forward_last(&self, xs: &Tensor) -> Result<Tensor> {
        let (n, t, _) = xs.dims3()?;
        let h_dim = self.hidden;
        let fused = !self.force_ops && xs.device().is_cpu() && xs.dtype() == DType::F32;
        // Time-major, so that each step's input gates are one contiguous block.
        let mut seq = xs.transpose(0, 1)?.contiguous()?;
        let mut h = Tensor::zeros((n, h_dim), xs.dtype(), xs.device())?;
        for (k, layer) in self.layers.iter().enumerate() {
            let keep_seq = k + 1 < self.layers.len();
            let d_in = seq.dim(2)?;
            let bias = (&layer.b_ih + &layer.b_hh)?;
            // Input gates of every step in one matmul: (T, N, 4h).
            let x_gates =
                seq.reshape((t * n, d_in))?.matmul(&layer.w_ih_t)?.broadcast_add(&bias)?.reshape((t, n, 4 * h_dim))?;
            // The plain-loop recurrence when nothing needs a gradient (weights loaded for
            // inference, an input that is not tracked).
            if let Some(w_hh) = layer.w_hh_t_host.as_deref().filter(|_| fused && !xs.track_op()) {
                let x_gates = x_gates.flatten_all()?.to_vec1::<f32>()?;
                let (last, outputs) = recurrence(&x_gates, w_hh, t, n, h_dim, keep_seq);
                h = Tensor::from_vec(last, (n, h_dim), xs.device())?;
                if keep_seq {
                    seq = Tensor::from_vec(outputs, (t, n, h_dim), xs.device())?;
                }
                continue;
            }
            h = Tensor::zeros((n, h_dim), xs.dtype(), xs.device())?;
            let mut c = h.clone();
            let mut outputs = Vec::with_capacity(if keep_seq { t } else { 0 });
            for step in 0..t {
                let xg = x_gates.get(step)?;
                let hg = h.matmul(&layer.w_hh_t)?;
                (h, c) = if fused {
                    let state = xg.apply_op3(&hg, &c, LstmCell)?;
                    (state.narrow(1, 0, h_dim)?.contiguous()?, state.narrow(1, h_dim, h_dim)?.contiguous()?)
                } else {
                    cell_ops(&xg, &hg, &c)?
                };
                if keep_seq {
                    outputs.push(h.clone());
                }
            }
            if keep_seq {
                seq = Tensor::stack(&outputs, 0)?;
            }
        }
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    #[test]
    fn fast_activations_match_std() {
        let mut worst: f32 = 0.0;
        for i in -20_000..=20_000 {
            let x = i as f32 * 1e-3;
            worst = worst.max((fast_tanh(x) - x.tanh()).abs());
            worst = worst.max((sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs());
        }
        assert!(worst < 1e-6, "{worst}");
        assert!((fast_tanh(1e4) - 1.0).abs() < 1e-6);
        assert!((fast_tanh(-50.0) + 1.0).abs() < 1e-6);
    }

    #[test]
    fn one_step_matches_a_hand_computation() {
        // One layer, one step, hidden 1: h = o·tanh(i·g) with c0 = 0.
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let lstm = Lstm::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), 1, 1, 1).unwrap();
        {
            let data = vm.data().lock().unwrap();
            data["weight_ih_l0"].set(&Tensor::new(&[[0.5f32], [-1.0], [2.0], [0.25]], &dev).unwrap()).unwrap();
            data["bias_ih_l0"].set(&Tensor::new(&[0.1f32, 0.0, -0.3, 0.2], &dev).unwrap()).unwrap();
            data["bias_hh_l0"].set(&Tensor::zeros(4, DType::F32, &dev).unwrap()).unwrap();
        }
        let x = 0.8f32;
        let exact_sigmoid = |v: f32| 1.0 / (1.0 + (-v).exp());
        let (i, g, o) = (exact_sigmoid(0.5 * x + 0.1), (2.0 * x - 0.3).tanh(), exact_sigmoid(0.25 * x + 0.2));
        let expected = o * (i * g).tanh();
        for force_ops in [false, true] {
            let lstm = Lstm { force_ops, ..lstm.clone() };
            let h = lstm.forward_last(&Tensor::new(&[[[x]]], &dev).unwrap()).unwrap();
            let got = h.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0];
            assert!((got - expected).abs() < 1e-6, "force_ops {force_ops}: {got} vs {expected}");
        }
    }

    #[test]
    fn inference_kernel_matches_the_tensor_path() {
        // Widths with and without a remainder of the 8-lane chunks, rows with and without a
        // remainder of the 4-row blocks.
        for (input, hidden, rows) in [(11, 16, 6), (3, 5, 4), (7, 20, 1)] {
            let dev = Device::Cpu;
            let vm = VarMap::new();
            let trained = Lstm::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), input, hidden, 2).unwrap();
            // The same weights as plain tensors, as a safetensors checkpoint would give them.
            let plain = super::super::layers::untracked_tensors(&vm).unwrap();
            let inference = Lstm::load(VarBuilder::from_tensors(plain, DType::F32, &dev), input, hidden, 2).unwrap();
            assert!(inference.layers.iter().all(|l| l.w_hh_t_host.is_some()));
            assert!(trained.layers.iter().all(|l| l.w_hh_t_host.is_none()));
            let x = Tensor::randn(0f32, 1.0, (rows, 9, input), &dev).unwrap();
            let a = trained.forward_last(&x).unwrap();
            let b = inference.forward_last(&x).unwrap();
            let diff =
                (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "({input}, {hidden}, {rows}): {diff}");
        }
    }

    #[test]
    fn fused_cell_matches_tensor_ops_in_value_and_gradient() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let lstm = Lstm::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), 3, 5, 2).unwrap();
        let x = Var::new(Tensor::randn(0f32, 1.0, (4, 6, 3), &dev).unwrap().to_vec3::<f32>().unwrap(), &dev).unwrap();
        let weights = Tensor::randn(0f32, 1.0, (4, 5), &dev).unwrap();
        let run = |force_ops: bool| {
            let lstm = Lstm { force_ops, ..lstm.clone() };
            let h = lstm.forward_last(x.as_tensor()).unwrap();
            let grads = (&h * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let mut all = vec![h, grads.get(x.as_tensor()).unwrap().clone()];
            for var in vm.all_vars() {
                all.push(grads.get(var.as_tensor()).unwrap().clone());
            }
            all
        };
        let (fused, ops) = (run(false), run(true));
        for (a, b) in fused.iter().zip(&ops) {
            let diff =
                (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "{diff}");
        }
    }
}
