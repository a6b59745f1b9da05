//! A [`VarMap`] filled from a seeded random stream.
//!
//! candle's `VarMap` initialises missing variables from the thread's unseeded generator, so two
//! runs never start from the same weights. [`SeededVarMap`] draws them from a ChaCha stream in
//! the order the network asks for them (its construction order, which is fixed), with the same
//! distributions as candle's [`Init`] (uniform, normal, Kaiming, constants).

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Mutex;

/// Backend of a [`VarBuilder`] that creates missing variables in `vars` from a seeded stream.
pub struct SeededVarMap {
    vars: VarMap,
    rng: Mutex<ChaCha8Rng>,
}

impl SeededVarMap {
    /// A builder over `vars` (usually empty) whose new variables come from `seed`.
    pub fn builder(vars: &VarMap, seed: u64, dtype: DType, device: &Device) -> VarBuilder<'static> {
        let backend = Self { vars: vars.clone(), rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)) };
        VarBuilder::from_backend(Box::new(backend), dtype, device.clone())
    }
}

fn poisoned<T>(_: T) -> candle_core::Error {
    candle_core::Error::Msg("variable map lock poisoned".into())
}

/// Values of `init` for a tensor of `shape`.
fn draw(init: Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = shape.elem_count();
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| (0..n).map(|_| rng.random_range(lo..hi) as f32).collect();
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| {
        (0..n)
            .map(|_| {
                // Box–Muller; 1 − u keeps the logarithm finite.
                let u: f64 = 1.0 - rng.random::<f64>();
                let v: f64 = rng.random();
                (mean + std * (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
            })
            .collect()
    };
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } if up > lo => uniform(rng, lo, up),
        Init::Uniform { lo, .. } => vec![lo as f32; n],
        Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape).max(1) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(rng, -bound, bound)
                }
                NormalOrUniform::Normal => normal(rng, 0.0, std),
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let data = self.vars.data();
        let mut data = data.lock().map_err(poisoned)?;
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("variable {name}: shape {:?}, requested {:?}", var.shape(), s);
            }
            return Ok(var.as_tensor().clone());
        }
        let values = draw(h, &s, &mut *self.rng.lock().map_err(poisoned)?);
        let var = Var::from_tensor(&Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)?;
        let tensor = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("SeededVarMap: variable {name} requested without a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars.data().lock().is_ok_and(|d| d.contains_key(name))
    }
}

/// Sets each variable of `vars` whose name `key_of` maps to a tensor name from that tensor of
/// `stored` (a loaded checkpoint; `source` names it in errors). A mapped tensor that `stored`
/// lacks is an error unless `may_lack(variable name)`; a shape that differs is an error.
/// Returns how many variables were set and how many were absent.
pub fn set_vars_from(
    vars: &VarMap,
    stored: &std::collections::HashMap<String, Tensor>,
    source: &str,
    key_of: impl Fn(&str) -> Option<String>,
    may_lack: impl Fn(&str) -> bool,
) -> Result<(usize, usize)> {
    let data = vars.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let (mut set, mut absent) = (0, 0);
    for (name, var) in data.iter() {
        let Some(key) = key_of(name) else { continue };
        match stored.get(&key) {
            Some(t) if t.dims() == var.dims() => {
                var.set(&t.to_dtype(DType::F32)?.to_device(var.device())?)?;
                set += 1;
            }
            Some(t) => candle_core::bail!("{source}: {key} has shape {:?}, the network {:?}", t.dims(), var.dims()),
            None if may_lack(name) => absent += 1,
            None => candle_core::bail!("{source}: {key} is missing"),
        }
    }
    Ok((set, absent))
}
