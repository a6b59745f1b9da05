//! AdamW over named candle [`Var`]s with moments that can be saved and restored exactly,
//! gradient-norm clipping and the reference's step schedule.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// AdamW hyper-parameters; defaults are PyTorch's `AdamW` (the reference passes only the
/// learning rate, so weight decay is PyTorch's 0.01).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWParams {
    /// Decay rate of the first-moment (mean) estimate (0.9).
    pub beta1: f64,
    /// Decay rate of the second-moment (uncentred variance) estimate (0.999).
    pub beta2: f64,
    /// Added to `√v̂` in the update's denominator (1e-8).
    pub eps: f64,
    /// Decoupled weight decay: each update first scales a variable by `1 − lr·weight_decay`
    /// (0.01).
    pub weight_decay: f64,
}

impl Default for AdamWParams {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// One optimised variable.
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    /// This variable's learning rate is `lr · lr_scale` (1 unless [`AdamW::set_lr_scales`]).
    lr_scale: f64,
}

/// Decoupled-weight-decay Adam (Loshchilov & Hutter), as PyTorch computes it:
/// `p ← p·(1 − lr·wd)`, then `p ← p − lr·m̂ / (√v̂ + ε)` with bias-corrected moments.
pub struct AdamW {
    slots: Vec<Slot>,
    params: AdamWParams,
    /// Updates applied so far (the bias-correction exponent).
    pub step: u64,
}

/// Moment tensor names in `optimizer.safetensors`.
fn m_name(var: &str) -> String {
    format!("m.{var}")
}
fn v_name(var: &str) -> String {
    format!("v.{var}")
}

impl AdamW {
    /// Optimises every variable of `vars`, in name order (so that the order is the same in every
    /// run).
    pub fn new(vars: &VarMap, params: AdamWParams) -> Result<Self> {
        let data = vars.data().lock().map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?;
        let mut named: Vec<(&String, &Var)> = data.iter().collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        let slots = named
            .into_iter()
            .map(|(name, var)| {
                let zeros = var.as_tensor().zeros_like()?;
                Ok(Slot { name: name.clone(), var: var.clone(), m: zeros.clone(), v: zeros, lr_scale: 1.0 })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { slots, params, step: 0 })
    }

    /// Gives each variable the learning-rate factor `scale(name)` (parameter groups: new parts
    /// of a fine-tuned network learn faster than the pretrained ones). Returns how many
    /// variables got a factor other than 1.
    pub fn set_lr_scales(&mut self, scale: impl Fn(&str) -> f64) -> usize {
        let mut scaled = 0;
        for slot in &mut self.slots {
            slot.lr_scale = scale(&slot.name);
            if slot.lr_scale != 1.0 {
                scaled += 1;
            }
        }
        scaled
    }

    /// The hyper-parameters this optimiser was built with.
    pub fn params(&self) -> &AdamWParams {
        &self.params
    }

    /// The global L2 norm of the gradients of the optimised variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sum = 0f64;
        for slot in &self.slots {
            if let Some(g) = grads.get(slot.var.as_tensor()) {
                sum += g.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_scalar::<f64>()?;
            }
        }
        Ok(sum.sqrt())
    }

    /// One update at learning rate `lr` (times each variable's factor), with gradients scaled by
    /// `grad_scale` first (the clipping factor). Variables without a gradient keep their value and moments (PyTorch
    /// skips parameters whose `grad` is `None`).
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step += 1;
        let AdamWParams { beta1, beta2, eps, weight_decay } = self.params;
        let t = self.step as i32;
        let bias1 = 1.0 - beta1.powi(t);
        let bias2 = 1.0 - beta2.powi(t);
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else { continue };
            let g = if grad_scale == 1.0 { g.clone() } else { (g * grad_scale)? };
            slot.m = ((&slot.m * beta1)? + (&g * (1.0 - beta1))?)?;
            slot.v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let update = ((&slot.m / bias1)? / ((&slot.v / bias2)?.sqrt()? + eps)?)?;
            let lr = lr * slot.lr_scale;
            let decayed = (slot.var.as_tensor() * (1.0 - lr * weight_decay))?;
            slot.var.set(&(decayed - (update * lr)?)?)?;
        }
        Ok(())
    }

    /// Writes both moments of every variable (the step count goes in the caller's state file).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut tensors = HashMap::with_capacity(2 * self.slots.len());
        for slot in &self.slots {
            tensors.insert(m_name(&slot.name), slot.m.clone());
            tensors.insert(v_name(&slot.name), slot.v.clone());
        }
        candle_core::safetensors::save(&tensors, path)
    }

    /// Restores the moments saved by [`Self::save`] and the step count; every variable must
    /// have both moments with its shape.
    pub fn load(&mut self, path: &Path, step: u64, device: &Device) -> Result<()> {
        let mut tensors = candle_core::safetensors::load(path, device)?;
        for slot in &mut self.slots {
            for (name, target) in [(m_name(&slot.name), &mut slot.m), (v_name(&slot.name), &mut slot.v)] {
                let Some(t) = tensors.remove(&name) else {
                    candle_core::bail!("{}: no tensor {name}", path.display());
                };
                if t.dims() != slot.var.dims() {
                    candle_core::bail!(
                        "{}: {name} has shape {:?}, expected {:?}",
                        path.display(),
                        t.dims(),
                        slot.var.dims()
                    );
                }
                *target = t;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// The clipping factor of `torch.nn.utils.clip_grad_norm_`: `max_norm / (norm + 1e-6)` when
/// the norm exceeds `max_norm`, else 1.
pub fn clip_factor(norm: f64, max_norm: f64) -> f64 {
    if max_norm > 0.0 && norm > max_norm { max_norm / (norm + 1e-6) } else { 1.0 }
}

/// The reference schedule (`MultiStepLR`, milestones at epochs 10, 12, 14, 16, 18 of 50,
/// γ = 0.5) scaled to a run of any length: each milestone sits at the same fraction of the
/// run's total steps, and the rate halves when a step reaches one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepSchedule {
    /// Learning rate before the first milestone.
    pub base_lr: f64,
    /// Milestones as fractions of the run (reference: [0.2, 0.24, 0.28, 0.32, 0.36]).
    pub milestones: Vec<f64>,
    /// Factor applied to the rate at each milestone passed (reference: 0.5).
    pub gamma: f64,
}

impl StepSchedule {
    /// The reference's milestones `[0.2, 0.24, 0.28, 0.32, 0.36]` and γ = 0.5, from `base_lr`.
    pub fn reference(base_lr: f64) -> Self {
        Self { base_lr, milestones: vec![0.2, 0.24, 0.28, 0.32, 0.36], gamma: 0.5 }
    }

    /// The learning rate of update `step` (0-based) of `total_steps`.
    pub fn lr(&self, step: u64, total_steps: u64) -> f64 {
        let passed = self.milestones.iter().filter(|&&f| step >= (f * total_steps as f64).round() as u64).count();
        self.base_lr * self.gamma.powi(passed as i32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_halves_at_scaled_milestones() {
        let s = StepSchedule::reference(2e-4);
        assert_eq!(s.lr(0, 100), 2e-4);
        assert_eq!(s.lr(19, 100), 2e-4);
        assert_eq!(s.lr(20, 100), 1e-4);
        assert_eq!(s.lr(24, 100), 5e-5);
        assert!((s.lr(99, 100) - 2e-4 / 32.0).abs() < 1e-12);
    }

    #[test]
    fn clip_factor_matches_torch() {
        assert_eq!(clip_factor(3.0, 5.0), 1.0);
        assert!((clip_factor(10.0, 5.0) - 5.0 / (10.0 + 1e-6)).abs() < 1e-12);
    }

    #[test]
    fn adamw_first_step_matches_the_closed_form() {
        // After one step m̂ = g and v̂ = g², so the update is lr·g/(|g| + ε) ≈ lr·sign(g).
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let w = vm.get((2,), "w", candle_nn::Init::Const(1.0), DType::F32, &dev).unwrap();
        let mut opt = AdamW::new(&vm, AdamWParams { weight_decay: 0.1, ..Default::default() }).unwrap();
        let loss = (w.sqr().unwrap().sum_all().unwrap() * 0.5).unwrap(); // grad = w = 1
        let grads = loss.backward().unwrap();
        assert!((opt.grad_norm(&grads).unwrap() - 2f64.sqrt()).abs() < 1e-6);
        opt.step(&grads, 0.1, 1.0).unwrap();
        let expected = 1.0 * (1.0 - 0.1 * 0.1) - 0.1 * 1.0 / (1.0 + 1e-8);
        for v in w.to_vec1::<f32>().unwrap() {
            assert!((v as f64 - expected).abs() < 1e-6, "{v} vs {expected}");
        }
    }

    #[test]
    fn a_scaled_variable_moves_by_its_factor_and_the_others_do_not_change() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let fast = vm.get((1,), "new.gate", candle_nn::Init::Const(1.0), DType::F32, &dev).unwrap();
        let slow = vm.get((1,), "old.w", candle_nn::Init::Const(1.0), DType::F32, &dev).unwrap();
        let mut opt = AdamW::new(&vm, AdamWParams { weight_decay: 0.0, ..Default::default() }).unwrap();
        assert_eq!(opt.set_lr_scales(|name| if name.starts_with("new.") { 10.0 } else { 1.0 }), 1);
        let loss = ((fast.sqr().unwrap() + slow.sqr().unwrap()).unwrap().sum_all().unwrap() * 0.5).unwrap();
        opt.step(&loss.backward().unwrap(), 0.01, 1.0).unwrap();
        // First Adam step: each moves by lr·factor (sign of the gradient).
        let moved = |v: &Tensor| 1.0 - f64::from(v.to_vec1::<f32>().unwrap()[0]);
        assert!((moved(&fast) - 0.1).abs() < 1e-6, "{}", moved(&fast));
        assert!((moved(&slow) - 0.01).abs() < 1e-6, "{}", moved(&slow));
    }
}
