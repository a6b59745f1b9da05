//! Reproducible fresh weights: a `VarBuilder` backend that creates each variable from a seed and
//! its name (candle's CPU random generator cannot be seeded), recording them in a `VarMap`.

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarMap};

use super::fingerprint::Fnv64;

/// splitmix64: a small, well-mixed generator; enough for weight initialisation.
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box–Muller).
    fn normal(&mut self) -> f64 {
        let u = 1.0 - self.unit();
        let v = self.unit();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// Values of `init` for `shape`, drawn from a stream seeded by `seed` and `name` (so that the
/// result does not depend on the order in which variables are created).
fn draw(init: Init, shape: &Shape, seed: u64, name: &str) -> Vec<f32> {
    let n = shape.elem_count();
    let mut hash = Fnv64::new();
    hash.write(&seed.to_le_bytes());
    hash.write(name.as_bytes());
    let mut rng = SplitMix(hash.finish());
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => (0..n).map(|_| (lo + (up - lo) * rng.unit()) as f32).collect(),
        Init::Randn { mean, stdev } => (0..n).map(|_| (mean + stdev * rng.normal()) as f32).collect(),
        Init::Kaiming { dist, fan, non_linearity } => {
            let fan = fan.for_shape(shape).max(1) as f64;
            let std = non_linearity.gain() / fan.sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Normal => (0..n).map(|_| (std * rng.normal()) as f32).collect(),
                candle_nn::init::NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    (0..n).map(|_| (bound * (2.0 * rng.unit() - 1.0)) as f32).collect()
                }
            }
        }
    }
}

/// A backend that initialises missing variables reproducibly and keeps them in `vars`.
pub struct SeededInit {
    pub seed: u64,
    pub vars: VarMap,
}

impl SimpleBackend for SeededInit {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut data = self.vars.data().lock().map_err(|_| candle_core::Error::Msg("poisoned VarMap".into()))?;
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("variable {name} has shape {:?}, asked for {s:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = draw(h, &s, self.seed, name);
        let var = Var::from_tensor(&Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)?;
        let tensor = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        let data = self.vars.data().lock().map_err(|_| candle_core::Error::Msg("poisoned VarMap".into()))?;
        data.get(name)
            .map(|v| v.as_tensor().clone())
            .ok_or_else(|| candle_core::Error::CannotFindTensor { path: name.to_string() })
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars.data().lock().is_ok_and(|d| d.contains_key(name))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_depend_on_seed_and_name_only() {
        let shape = Shape::from((4, 3));
        let init = Init::Uniform { lo: -0.5, up: 0.5 };
        let a = draw(init, &shape, 7, "w");
        assert_eq!(a, draw(init, &shape, 7, "w"));
        assert_ne!(a, draw(init, &shape, 8, "w"));
        assert_ne!(a, draw(init, &shape, 7, "v"));
        assert!(a.iter().all(|x| (-0.5..0.5).contains(x)));
        assert_eq!(draw(Init::Const(1.0), &shape, 0, "w"), vec![1.0; 12]);
        let n = draw(Init::Randn { mean: 0.0, stdev: 1.0 }, &Shape::from(20_000), 1, "n");
        let mean = n.iter().sum::<f32>() / n.len() as f32;
        let var = n.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n.len() as f32;
        assert!(mean.abs() < 0.05 && (var - 1.0).abs() < 0.05, "mean {mean} var {var}");
    }
}
