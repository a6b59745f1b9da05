//! Building blocks shared by the encoder, decoder and planner: layer norm, multi-head attention
//! with a key padding mask, feed-forward blocks, MLPs, positional encoding.
//!
//! candle's fused `layer_norm` and `softmax_last_dim` kernels cut the autograd graph. Every op
//! here therefore checks [`Tensor::track_op`]: when the input depends on a trainable `Var` it
//! takes the differentiable composition of basic ops, otherwise (inference from safetensors) the
//! fused kernel. Both compute the same function up to float rounding.

use candle_core::{D, Device, Module, ModuleT, Result, Tensor};
use candle_nn::{Dropout, Init, Linear, VarBuilder};

/// LayerNorm ε of PyTorch's default.
pub const LAYER_NORM_EPS: f64 = 1e-5;
/// Additive attention bias of a padded key. Finite, so that a query whose keys are all padded
/// gets uniform weights instead of NaN; `exp(−1e9)` is exactly 0 in f32 otherwise.
const MASKED_LOGIT: f64 = -1e9;

/// A linear layer initialised as PyTorch's `nn.Linear` (weight and bias U(−1/√in, 1/√in)).
///
/// candle-nn's `linear` uses Kaiming-normal weights with the ReLU gain, ≈ 2.4× wider, which
/// compounds over the map encoder's three layers and saturates the attention softmaxes of a
/// freshly initialised network.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let init = Init::Uniform { lo: -bound, up: bound };
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
    let bias = vb.get_with_hints(out_dim, "bias", init)?;
    Ok(Linear::new(weight, Some(bias)))
}

/// A linear layer with uniform weights of the given bound and zero bias (the initialisation
/// of `nn.MultiheadAttention`'s projections).
fn linear_bounded(in_dim: usize, out_dim: usize, bound: f64, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Uniform { lo: -bound, up: bound })?;
    let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
    Ok(Linear::new(weight, Some(bias)))
}

/// Softmax over the last dimension, differentiable when the input needs a gradient.
pub fn softmax_last(xs: &Tensor) -> Result<Tensor> {
    if xs.track_op() { candle_nn::ops::softmax(xs, D::Minus1) } else { candle_nn::ops::softmax_last_dim(xs) }
}

/// LayerNorm with weight and bias over the last dimension.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    /// Reads `weight` and `bias` of length `size` from `vb` (a fresh `VarMap` gets 1 and 0);
    /// ε is [`LAYER_NORM_EPS`].
    pub fn load(vb: VarBuilder, size: usize) -> Result<Self> {
        let weight = vb.get_with_hints(size, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(size, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let eps = LAYER_NORM_EPS as f32;
        if xs.track_op() || !xs.is_contiguous() {
            candle_nn::ops::layer_norm_slow(xs, &self.weight, &self.bias, eps)
        } else {
            candle_nn::ops::layer_norm(xs, &self.weight, &self.bias, eps)
        }
    }
}

/// Key padding mask `(B, K)` with 1.0 where the key is padding, 0.0 where it is valid, turned
/// into the additive attention bias `(B, 1, 1, K)`.
pub fn mask_bias(mask: &Tensor) -> Result<Tensor> {
    let (b, k) = mask.dims2()?;
    (mask * MASKED_LOGIT)?.reshape((b, 1, 1, k))
}

/// Multi-head attention as `torch.nn.MultiheadAttention` (separate q/k/v/out projections with
/// bias, dropout on the attention weights).
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: usize,
    head_dim: usize,
    dropout: Dropout,
}

impl MultiHeadAttention {
    /// Builds the attention from `vb` (`q_proj`, `k_proj`, `v_proj`, `out_proj`), initialised
    /// as PyTorch's when `vb` is a fresh `VarMap`; `d_model` must be a multiple of `heads`.
    /// `dropout` applies to the attention weights in training only.
    pub fn load(vb: VarBuilder, d_model: usize, heads: usize, dropout: f32) -> Result<Self> {
        // PyTorch: Xavier-uniform over the packed (3d, d) input projection, zero biases;
        // output projection U(±1/√d) with zero bias.
        let in_bound = (6.0 / (4 * d_model) as f64).sqrt();
        let out_bound = 1.0 / (d_model as f64).sqrt();
        Ok(Self {
            q_proj: linear_bounded(d_model, d_model, in_bound, vb.pp("q_proj"))?,
            k_proj: linear_bounded(d_model, d_model, in_bound, vb.pp("k_proj"))?,
            v_proj: linear_bounded(d_model, d_model, in_bound, vb.pp("v_proj"))?,
            out_proj: linear_bounded(d_model, d_model, out_bound, vb.pp("out_proj"))?,
            heads,
            head_dim: d_model / heads,
            dropout: Dropout::new(dropout),
        })
    }

    /// `(B, T, d)` → `(B, heads, T, head_dim)`.
    fn split_heads(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, t, _) = xs.dims3()?;
        xs.reshape((b, t, self.heads, self.head_dim))?.transpose(1, 2)?.contiguous()
    }

    /// query `(B, Q, d)`, key/value `(B, K, d)`, `bias` from [`mask_bias`] `(B, 1, 1, K)`
    /// → `(B, Q, d)`.
    pub fn forward_t(&self, query: &Tensor, kv: &Tensor, bias: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let (b, q_len, d) = query.dims3()?;
        let q = self.split_heads(&self.q_proj.forward(query)?)?;
        let k = self.split_heads(&self.k_proj.forward(kv)?)?;
        let v = self.split_heads(&self.v_proj.forward(kv)?)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let mut logits = (q.matmul(&k.t()?)? * scale)?;
        if let Some(bias) = bias {
            logits = logits.broadcast_add(bias)?;
        }
        let weights = self.dropout.forward(&softmax_last(&logits)?, train)?;
        let out = weights.matmul(&v)?.transpose(1, 2)?.reshape((b, q_len, d))?;
        self.out_proj.forward(&out)
    }
}

/// Which nonlinearity a feed-forward block or MLP uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// `max(x, 0)`.
    Relu,
    /// Exact (erf) GELU, PyTorch's default.
    Gelu,
    /// ELU with α = 1.
    Elu,
}

impl Activation {
    /// Applies the nonlinearity element-wise.
    pub fn apply(self, xs: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Relu => xs.relu(),
            Activation::Gelu => xs.gelu_erf(),
            Activation::Elu => xs.elu(1.0),
        }
    }
}

/// Two linear layers with an activation and dropout in between:
/// `Linear(in, hidden) → act → Dropout → Linear(hidden, out)`.
#[derive(Debug, Clone)]
pub struct Mlp2 {
    fc1: Linear,
    fc2: Linear,
    act: Activation,
    dropout: Dropout,
}

impl Mlp2 {
    /// Builds the MLP from `vb` (`fc1`, `fc2`) with widths `[in, hidden, out]`.
    pub fn load(vb: VarBuilder, dims: [usize; 3], act: Activation, dropout: f32) -> Result<Self> {
        Ok(Self {
            fc1: linear(dims[0], dims[1], vb.pp("fc1"))?,
            fc2: linear(dims[1], dims[2], vb.pp("fc2"))?,
            act,
            dropout: Dropout::new(dropout),
        })
    }
}

impl ModuleT for Mlp2 {
    /// `(…, in)` → `(…, out)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.act.apply(&linear_nd(&self.fc1, xs)?)?;
        linear_nd(&self.fc2, &self.dropout.forward(&h, train)?)
    }
}

/// The transformer feed-forward block: `Linear → GELU → Dropout → Linear → Dropout`.
#[derive(Debug, Clone)]
pub struct FeedForward {
    mlp: Mlp2,
    dropout: Dropout,
}

impl FeedForward {
    /// Builds the block from `vb` (`fc1`, `fc2` of the inner [`Mlp2`]):
    /// `d_model → ffn_dim → d_model`.
    pub fn load(vb: VarBuilder, d_model: usize, ffn_dim: usize, dropout: f32) -> Result<Self> {
        Ok(Self {
            mlp: Mlp2::load(vb, [d_model, ffn_dim, d_model], Activation::Gelu, dropout)?,
            dropout: Dropout::new(dropout),
        })
    }
}

impl ModuleT for FeedForward {
    /// `(…, d)` → `(…, d)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        self.dropout.forward(&self.mlp.forward_t(xs, train)?, train)
    }
}

/// Standard sinusoidal positional encoding `(len, d)`: `pe[p, 2i] = sin(p·ω_i)`,
/// `pe[p, 2i+1] = cos(p·ω_i)`, `ω_i = 10000^(−2i/d)`.
pub fn sinusoidal_encoding(len: usize, d: usize, device: &Device) -> Result<Tensor> {
    let mut pe = vec![0f32; len * d];
    for p in 0..len {
        for i in 0..d / 2 {
            let omega = (-(2.0 * i as f64) * (10000f64).ln() / d as f64).exp();
            let angle = p as f64 * omega;
            pe[p * d + 2 * i] = angle.sin() as f32;
            pe[p * d + 2 * i + 1] = angle.cos() as f32;
        }
    }
    Tensor::from_vec(pe, (len, d), device)
}

/// `atan(z)` from basic tensor ops (candle has no atan), differentiable and NaN-free.
///
/// On |z| ≤ 1 a degree-17 odd polynomial (Abramowitz & Stegun 4.4.49, |error| ≤ 2·10⁻⁸);
/// beyond, `atan(z) = sign(z)·π/2 − atan(1/z)`.
pub fn atan(z: &Tensor) -> Result<Tensor> {
    // Coefficients of x², x⁴, …, x¹⁶ in atan(x)/x.
    const COEFFS: [f64; 8] = [
        -0.333_331_452_8,
        0.199_935_508_5,
        -0.142_088_994_4,
        0.106_562_639_3,
        -0.075_289_640_0,
        0.042_909_613_8,
        -0.016_165_736_7,
        0.002_866_225_7,
    ];
    let outside = z.abs()?.gt(1.0)?;
    // Only divide where |z| > 1, so that neither branch ever sees 1/0 (its NaN gradient would
    // leak through `where_cond`).
    let safe = outside.where_cond(z, &z.ones_like()?)?;
    let t = outside.where_cond(&safe.recip()?, z)?;
    let t2 = t.sqr()?;
    let mut poly = t2.ones_like()?;
    let mut power = t2.ones_like()?;
    for c in COEFFS {
        power = (&power * &t2)?;
        poly = (poly + (&power * c)?)?;
    }
    let inner = (t * poly)?;
    let outer = ((z.sign()? * std::f64::consts::FRAC_PI_2)? - &inner)?;
    outside.where_cond(&outer, &inner)
}

/// The current values of `vm`'s variables as plain tensors (sharing their storage), as a
/// safetensors checkpoint would give them: a network built from these takes the inference
/// kernels, which run only for tensors that track no gradient.
pub fn untracked_tensors(vm: &candle_nn::VarMap) -> Result<std::collections::HashMap<String, Tensor>> {
    let vars = vm.data().lock().map_err(|_| candle_core::Error::Msg("variable map poisoned".into()))?;
    Ok(vars.iter().map(|(name, var)| (name.clone(), var.as_tensor().detach())).collect())
}

/// A linear layer on any number of leading dimensions `(…, in)` → `(…, out)`, as one matmul.
pub fn linear_nd(layer: &Linear, xs: &Tensor) -> Result<Tensor> {
    let dims = xs.dims();
    if dims.len() <= 3 {
        return layer.forward(xs);
    }
    let (lead, last) = dims.split_at(dims.len() - 1);
    let rows: usize = lead.iter().product();
    let out = layer.forward(&xs.reshape((rows, last[0]))?)?;
    let mut shape = lead.to_vec();
    shape.push(out.dim(1)?);
    out.reshape(shape)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Var};

    #[test]
    fn atan_matches_std() {
        let xs: Vec<f32> = vec![-1e5, -30.0, -2.0, -1.0, -0.7, -1e-4, 0.0, 1e-4, 0.3, 0.999, 1.0, 1.001, 5.0, 1e4];
        let t = Tensor::new(xs.as_slice(), &Device::Cpu).unwrap();
        let got = atan(&t).unwrap().to_vec1::<f32>().unwrap();
        for (x, g) in xs.iter().zip(got) {
            assert!((x.atan() - g).abs() < 1e-6, "atan({x}) = {g}, expected {}", x.atan());
        }
    }

    #[test]
    fn atan_gradient_is_finite() {
        let v = Var::new(&[0.0f32, 0.5, 2.0, -3.0], &Device::Cpu).unwrap();
        let grads = atan(v.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (x, g) in [0.0f32, 0.5, 2.0, -3.0].iter().zip(g) {
            assert!((g - 1.0 / (1.0 + x * x)).abs() < 1e-4, "d atan({x}) = {g}");
        }
    }

    #[test]
    fn fused_and_differentiable_paths_agree() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 8), &dev).unwrap();
        let vm = candle_nn::VarMap::new();
        let ln = LayerNorm::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), 8).unwrap();
        let fused = ln.forward(&x).unwrap();
        let var = Var::from_tensor(&x).unwrap();
        let slow = ln.forward(var.as_tensor()).unwrap();
        let diff = (fused - slow).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "{diff}");
        let s1 = softmax_last(&x).unwrap();
        let s2 = softmax_last(var.as_tensor()).unwrap();
        let diff = (s1 - s2).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-6, "{diff}");
    }

    #[test]
    fn padded_keys_get_no_weight() {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let mha = MultiHeadAttention::load(VarBuilder::from_varmap(&vm, DType::F32, &dev), 8, 2, 0.0).unwrap();
        let q = Tensor::randn(0f32, 1.0, (1, 2, 8), &dev).unwrap();
        let kv = Tensor::randn(0f32, 1.0, (1, 3, 8), &dev).unwrap();
        let mask = Tensor::new(&[[0f32, 0.0, 1.0]], &dev).unwrap();
        let bias = mask_bias(&mask).unwrap();
        let base = mha.forward_t(&q, &kv, Some(&bias), false).unwrap();
        // Changing the padded key must not change the output.
        let other =
            Tensor::cat(&[kv.narrow(1, 0, 2).unwrap(), (kv.narrow(1, 2, 1).unwrap() * 50.0).unwrap()], 1).unwrap();
        let moved = mha.forward_t(&q, &other, Some(&bias), false).unwrap();
        let diff = (base - moved).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0);
    }
}
