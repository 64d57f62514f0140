//! Trainable parameters and AdamW with a schedule and gradient clipping.
//!
//! AdamW is written here rather than taken from candle-nn because candle's keeps its moment
//! estimates private, and a resumed run must restore them.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};

use crate::eager::layers::Params;
use crate::error::{Error, Result};
use crate::weights::{Param, Weights};

/// The model's parameters as candle variables, by design §5 name.
pub struct VarParams {
    pub vars: BTreeMap<String, Var>,
}

impl VarParams {
    pub fn from_weights(weights: &Weights, device: &Device) -> Result<Self> {
        let vars = weights
            .params()
            .map(|(name, p)| Ok((name.to_string(), Var::from_slice(&p.data, p.shape.as_slice(), device)?)))
            .collect::<Result<_>>()?;
        Ok(Self { vars })
    }

    pub fn to_params(&self) -> Result<BTreeMap<String, Param>> {
        self.vars.iter().map(|(name, var)| Ok((name.clone(), to_param(var.as_tensor())?))).collect()
    }
}

impl Params for VarParams {
    fn tensor(&self, name: &str) -> Result<Tensor> {
        self.vars
            .get(name)
            .map(|v| v.as_tensor().clone())
            .ok_or_else(|| Error::weights(format!("tensor `{name}`"), "not a trainable tensor"))
    }
}

pub fn to_param(t: &Tensor) -> Result<Param> {
    Ok(Param { shape: t.dims().to_vec(), data: t.flatten_all()?.to_vec1()? })
}

#[derive(Clone, Debug)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub clip_norm: f64,
}

/// AdamW state: first and second moments of every variable, and the step count.
pub struct AdamW {
    pub config: AdamWConfig,
    pub step: usize,
    pub moments: BTreeMap<String, (Tensor, Tensor)>,
}

impl AdamW {
    pub fn new(config: AdamWConfig, params: &VarParams) -> Result<Self> {
        let moments = params
            .vars
            .iter()
            .map(|(name, var)| Ok((name.clone(), (var.zeros_like()?, var.zeros_like()?))))
            .collect::<Result<_>>()?;
        Ok(Self { config, step: 0, moments })
    }

    /// One update at learning rate `lr`; returns the gradient norm before clipping. A
    /// non-finite gradient is refused (nothing is updated) and reported as an error.
    pub fn step(&mut self, params: &VarParams, grads: &GradStore, lr: f64) -> Result<f64> {
        let mut squared = 0.0f64;
        for var in params.vars.values() {
            if let Some(g) = grads.get(var.as_tensor()) {
                squared += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        let norm = squared.sqrt();
        if !norm.is_finite() {
            return Err(Error::Training(format!("non-finite gradient norm ({norm}) at step {}", self.step + 1)));
        }
        let clip = if norm > self.config.clip_norm { self.config.clip_norm / norm } else { 1.0 };
        self.step += 1;
        let AdamWConfig { beta1, beta2, eps, weight_decay, .. } = self.config;
        let (c1, c2) = (1.0 - beta1.powi(self.step as i32), 1.0 - beta2.powi(self.step as i32));
        for (name, var) in &params.vars {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            // Detached: a gradient can carry the step's graph, and moments built from it would
            // keep every step's graph alive.
            let g = (g.detach() * clip)?;
            let (m, v) = self.moments.get_mut(name).expect("moments for every variable");
            *m = ((&*m * beta1)? + (&g * (1.0 - beta1))?)?;
            *v = ((&*v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let update = ((&*m / c1)? / ((&*v / c2)?.sqrt()? + eps)?)?;
            // Decoupled weight decay on weight matrices and kernels only, not biases or bin scores.
            let decay = if var.rank() >= 2 { 1.0 - lr * weight_decay } else { 1.0 };
            var.set(&((var.as_tensor() * decay)? - (update * lr)?)?)?;
        }
        Ok(norm)
    }
}

/// Linear warm-up, then cosine decay to `floor`·peak at `total` steps.
pub fn learning_rate(step: usize, total: usize, peak: f64, warmup: usize, floor: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let progress = ((step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64).min(1.0);
    peak * (floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adamw_minimises_a_quadratic_and_clips() {
        let device = Device::Cpu;
        let mut vars = BTreeMap::new();
        vars.insert("w".to_string(), Var::from_vec(vec![3.0f32, -2.0], (1, 2), &device).unwrap());
        let params = VarParams { vars };
        let config = AdamWConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, clip_norm: 1.0 };
        let mut opt = AdamW::new(config, &params).unwrap();
        let w = params.vars["w"].as_tensor().clone();
        let mut first_norm = 0.0;
        for step in 0..300 {
            let grads = (w.sqr().unwrap().sum_all().unwrap() * 50.0).unwrap().backward().unwrap();
            let norm = opt.step(&params, &grads, 0.05).unwrap();
            if step == 0 {
                first_norm = norm;
            }
        }
        assert!((first_norm - 100.0 * (13.0f64).sqrt()).abs() < 1e-3, "norm before clipping {first_norm}");
        let end: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        assert!(end.iter().all(|v| v.abs() < 0.05), "{end:?}");
    }

    #[test]
    fn schedule_warms_up_then_decays_to_the_floor() {
        assert!((learning_rate(0, 100, 1.0, 10, 0.1) - 0.1).abs() < 1e-12);
        assert!((learning_rate(10, 100, 1.0, 10, 0.1) - 1.0).abs() < 1e-12);
        assert!((learning_rate(100, 100, 1.0, 10, 0.1) - 0.1).abs() < 1e-12);
        assert!(learning_rate(50, 100, 1.0, 10, 0.1) < learning_rate(30, 100, 1.0, 10, 0.1));
    }
}
