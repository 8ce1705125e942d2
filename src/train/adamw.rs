//! AdamW with inspectable state (candle's keeps its moments private, so it cannot be checkpointed),
//! plus global-norm gradient clipping.
//!
//! Decoupled weight decay as in PyTorch: theta <- theta (1 - lr wd), then the Adam step with
//! bias-corrected moments.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;

use super::config::OptimConfig;

pub struct AdamW {
    /// Sorted by name, so every run visits them in the same order.
    params: Vec<(String, Var)>,
    /// Per parameter, its multiplier of the learning rate (`OptimConfig::lr_scale`; 1 for most).
    lr_scale: Vec<f64>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    cfg: OptimConfig,
    #[cfg(test)]
    composed_only: bool,
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct StepStats {
    /// Global gradient norm before clipping.
    pub(crate) grad_norm: f64,
}

impl AdamW {
    pub(crate) fn new(vars: &VarMap, cfg: OptimConfig) -> Result<Self> {
        let mut params: Vec<(String, Var)> = vars
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, &scale) in &cfg.lr_scale {
            if name != "*" && !params.iter().any(|(n, _)| n == name) {
                candle_core::bail!("optim.lr_scale names {name:?}, which is not a trainable parameter of this stage");
            }
            if !(scale.is_finite() && scale >= 0.0) {
                candle_core::bail!("optim.lr_scale of {name:?} is {scale}; it must be a number >= 0");
            }
        }
        let others = cfg.lr_scale.get("*").copied().unwrap_or(1.0);
        let lr_scale = params
            .iter()
            .map(|(n, _)| cfg.lr_scale.get(n).copied().unwrap_or(others))
            .collect();
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect::<Result<Vec<_>>>()?;
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect::<Result<Vec<_>>>()?;
        Ok(Self {
            params,
            lr_scale,
            m,
            v,
            step: 0,
            cfg,
            #[cfg(test)]
            composed_only: false,
        })
    }

    /// Global L2 norm of the gradients of this optimiser's parameters.
    pub(crate) fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0f64;
        for (_, p) in &self.params {
            if let Some(g) = grads.get(p.as_tensor()) {
                sq += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        Ok(sq.sqrt())
    }

    pub(crate) fn step(&mut self, grads: &GradStore, lr: f64) -> Result<StepStats> {
        let grad_norm = self.grad_norm(grads)?;
        if !grad_norm.is_finite() {
            candle_core::bail!("gradient norm is {grad_norm}: refusing to update the weights");
        }
        let clip = if self.cfg.grad_clip > 0.0 && grad_norm > self.cfg.grad_clip {
            self.cfg.grad_clip / (grad_norm + 1e-6)
        } else {
            1.0
        };
        self.step += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        let consts_at = |lr: f64| UpdateConsts {
            clip: clip as f32,
            b1: b1 as f32,
            one_minus_b1: (1.0 - b1) as f32,
            b2: b2 as f32,
            one_minus_b2: (1.0 - b2) as f32,
            inv_bc1: (1.0 / bc1) as f32,
            inv_bc2: (1.0 / bc2) as f32,
            eps: self.cfg.eps as f32,
            decay: (1.0 - lr * self.cfg.weight_decay) as f32,
            lr: lr as f32,
        };
        for (i, (_, p)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(p.as_tensor()) else { continue };
            let lr = lr * self.lr_scale[i];
            let consts = consts_at(lr);
            #[cfg(test)]
            let fuse = !self.composed_only;
            #[cfg(not(test))]
            let fuse = true;
            if let Some((theta, m, v)) = fuse
                .then(|| fused_update(p.as_tensor(), g, &self.m[i], &self.v[i], &consts))
                .transpose()?
                .flatten()
            {
                p.set(&theta)?;
                self.m[i] = m;
                self.v[i] = v;
                continue;
            }
            let g = (g * clip)?;
            let m = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + self.cfg.eps)?)?;
            let decayed = (p.as_tensor() * (1.0 - lr * self.cfg.weight_decay))?;
            p.set(&decayed.sub(&(update * lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(StepStats { grad_norm })
    }

    /// The same step with candle's element-wise ops throughout (the reference of the fused loop).
    #[cfg(test)]
    fn without_fusion(&mut self) -> &mut Self {
        self.composed_only = true;
        self
    }

    /// (name -> first moment, name -> second moment, steps taken), for checkpoints.
    pub(crate) fn state(&self) -> (HashMap<String, Tensor>, HashMap<String, Tensor>, u64) {
        let names = self.params.iter().map(|(n, _)| n.clone());
        let m = names.clone().zip(self.m.iter().cloned()).collect();
        let v = names.zip(self.v.iter().cloned()).collect();
        (m, v, self.step)
    }

    /// Restores moments; the caller has checked that every name is present with the right shape.
    pub(crate) fn set_state(
        &mut self,
        m: &HashMap<String, Tensor>,
        v: &HashMap<String, Tensor>,
        step: u64,
    ) -> anyhow::Result<()> {
        for (i, (name, p)) in self.params.iter().enumerate() {
            let (mi, vi) = (m.get(name), v.get(name));
            let (Some(mi), Some(vi)) = (mi, vi) else {
                anyhow::bail!("optimiser state lacks {name}")
            };
            anyhow::ensure!(
                mi.dims() == p.dims() && vi.dims() == p.dims(),
                "optimiser state for {name} has the wrong shape"
            );
            self.m[i] = mi.clone();
            self.v[i] = vi.clone();
        }
        self.step = step;
        Ok(())
    }
}

/// The step's scalars, as f32 the way candle's affine ops convert them.
struct UpdateConsts {
    clip: f32,
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    inv_bc1: f32,
    inv_bc2: f32,
    eps: f32,
    decay: f32,
    lr: f32,
}

/// One parameter's AdamW update in a single pass over its f32 CPU data: (theta, m, v), or None when a
/// tensor is elsewhere (the caller then takes candle's ops). The composed step is ten element-wise
/// ops, each a pass over memory with a fresh tensor; this computes the same expressions in the same
/// order, with the scalars converted as candle's affine converts them (`x * mul + add`, division by a
/// scalar as multiplication by its f32 reciprocal), so it gives the same bits (`tests` checks).
fn fused_update(
    p: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    c: &UpdateConsts,
) -> Result<Option<(Tensor, Tensor, Tensor)>> {
    use crate::model::kernels::with_cpu_f32;
    let applies = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && t.is_contiguous();
    if ![p, g, m, v].into_iter().all(applies) || [g, m, v].iter().any(|t| t.shape() != p.shape()) {
        return Ok(None);
    }
    let n = p.elem_count();
    let (mut theta, mut m_new, mut v_new) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    with_cpu_f32(p, "adamw theta", |p| {
        with_cpu_f32(g, "adamw grad", |g| {
            with_cpu_f32(m, "adamw m", |m| {
                with_cpu_f32(v, "adamw v", |v| {
                    let outs = theta.iter_mut().zip(m_new.iter_mut()).zip(v_new.iter_mut());
                    let ins = p.iter().zip(g).zip(m).zip(v);
                    for (((t, m_out), v_out), (((&p, &g), &m), &v)) in outs.zip(ins) {
                        let g = g * c.clip + 0.0;
                        let m = (m * c.b1 + 0.0) + (g * c.one_minus_b1 + 0.0);
                        let v = (v * c.b2 + 0.0) + ((g * g) * c.one_minus_b2 + 0.0);
                        let update = (m * c.inv_bc1 + 0.0) / ((v * c.inv_bc2 + 0.0).sqrt() * 1.0 + c.eps);
                        *t = (p * c.decay + 0.0) - (update * c.lr + 0.0);
                        *m_out = m;
                        *v_out = v;
                    }
                    Ok(())
                })
            })
        })
    })?;
    let t = |data: Vec<f32>| Tensor::from_vec(data, p.shape(), p.device());
    Ok(Some((t(theta)?, t(m_new)?, t(v_new)?)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn first_step_moves_each_weight_by_lr_against_the_gradient_sign() {
        let vars = VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
        let w = vb.get_with_hints(3, "w", candle_nn::Init::Const(1.0)).unwrap();
        let loss = w
            .mul(&Tensor::new(&[2f32, -3., 0.5], &Device::Cpu).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let cfg = OptimConfig {
            weight_decay: 0.0,
            grad_clip: 0.0,
            ..OptimConfig::default()
        };
        let mut opt = AdamW::new(&vars, cfg).unwrap();
        opt.step(&grads, 0.1).unwrap();
        let after: Vec<f32> = vars.data().lock().unwrap()["w"].as_tensor().to_vec1().unwrap();
        // Bias-corrected Adam's first step is lr * sign(g) (up to eps).
        for (a, want) in after.iter().zip([0.9f32, 1.1, 0.9]) {
            assert!((a - want).abs() < 1e-5, "{after:?}");
        }
        assert_eq!(opt.step, 1);
    }

    /// `lr_scale` multiplies one parameter's rate (and decay) and no other's; a name that is not a
    /// parameter, or a negative scale, is refused; `"*"` sets the others' scale.
    #[test]
    fn a_learning_rate_scale_moves_its_parameter_alone_faster() {
        let vars = VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
        let g = Tensor::new(&[2f32, -3., 0.5], &Device::Cpu).unwrap();
        let (a, b) = (
            vb.get_with_hints(3, "a", candle_nn::Init::Const(1.0)).unwrap(),
            vb.get_with_hints(3, "b", candle_nn::Init::Const(1.0)).unwrap(),
        );
        let loss = a.mul(&g).unwrap().add(&b.mul(&g).unwrap()).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let with = |scale: &[(&str, f64)]| OptimConfig {
            weight_decay: 0.0,
            grad_clip: 0.0,
            lr_scale: scale.iter().map(|(n, s)| (n.to_string(), *s)).collect(),
            ..OptimConfig::default()
        };
        let mut opt = AdamW::new(&vars, with(&[("b", 3.0)])).unwrap();
        opt.step(&grads, 0.1).unwrap();
        let data = vars.data().lock().unwrap();
        let (a, b): (Vec<f32>, Vec<f32>) = (
            data["a"].as_tensor().to_vec1().unwrap(),
            data["b"].as_tensor().to_vec1().unwrap(),
        );
        drop(data);
        for (got, want) in a.iter().zip([0.9f32, 1.1, 0.9]) {
            assert!((got - want).abs() < 1e-5, "{a:?}");
        }
        for (got, want) in b.iter().zip([0.7f32, 1.3, 0.7]) {
            assert!((got - want).abs() < 1e-5, "{b:?}");
        }
        let err = AdamW::new(&vars, with(&[("c", 3.0)])).err().unwrap().to_string();
        assert!(err.contains("\"c\", which is not a trainable parameter"), "{err}");
        let err = AdamW::new(&vars, with(&[("a", -1.0)])).err().unwrap().to_string();
        assert!(err.contains("must be a number >= 0"), "{err}");

        // "*" is every other parameter's scale; 0 leaves a parameter as it is.
        let mut opt = AdamW::new(&vars, with(&[("*", 0.0), ("a", 1.0)])).unwrap();
        opt.step(&grads, 0.1).unwrap();
        let data = vars.data().lock().unwrap();
        let (a2, b2): (Vec<f32>, Vec<f32>) = (
            data["a"].as_tensor().to_vec1().unwrap(),
            data["b"].as_tensor().to_vec1().unwrap(),
        );
        assert_eq!(b2, b, "a zero scale must not move b");
        assert!(a2.iter().zip(&a).all(|(x, y)| (x - y).abs() > 0.05), "{a2:?} {a:?}");
    }

    /// The fused loop against candle's ops, bit for bit, over steps with clipping and weight decay.
    #[test]
    fn fused_update_gives_the_bits_of_the_composed_one() {
        let dev = Device::Cpu;
        let run = |fused: bool| -> Vec<Vec<f32>> {
            let vars = VarMap::new();
            let vb = candle_nn::VarBuilder::from_varmap(&vars, DType::F32, &dev);
            // Seeded data (candle's randn draws from a global generator, different in each run).
            let mut rng = crate::rng::Rng::new(5);
            let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.normal() as f32).collect() };
            let w = vb.get_with_hints((7, 33), "w", candle_nn::Init::Const(0.)).unwrap();
            vars.data().lock().unwrap()["w"]
                .set(&Tensor::from_vec(draw(7 * 33), (7, 33), &dev).unwrap())
                .unwrap();
            let b = vb.get_with_hints(33, "b", candle_nn::Init::Const(0.5)).unwrap();
            let cfg = OptimConfig {
                grad_clip: 0.5,
                weight_decay: 0.05,
                ..OptimConfig::default()
            };
            let mut opt = AdamW::new(&vars, cfg).unwrap();
            if !fused {
                opt.without_fusion();
            }
            let x = Tensor::from_vec(draw(5 * 7), (5, 7), &dev).unwrap();
            for step in 0..4 {
                let y = x.matmul(&w).unwrap().broadcast_add(&b).unwrap();
                let loss = (y.sqr().unwrap().mean_all().unwrap() * (step + 1) as f64).unwrap();
                opt.step(&loss.backward().unwrap(), 1e-2).unwrap();
            }
            let (m, v, _) = opt.state();
            [
                w.flatten_all().unwrap(),
                b,
                m["w"].flatten_all().unwrap(),
                v["b"].clone(),
            ]
            .iter()
            .map(|t| t.to_vec1().unwrap())
            .collect()
        };
        let (fused, composed) = (run(true), run(false));
        for (i, (f, c)) in fused.iter().zip(&composed).enumerate() {
            let worst = f
                .iter()
                .zip(c)
                .map(|(a, b)| (a - b).abs() / b.abs().max(1e-30))
                .fold(0f32, f32::max);
            let same = f.iter().zip(c).filter(|(a, b)| a.to_bits() == b.to_bits()).count();
            assert!(
                same == f.len(),
                "tensor {i}: {same} of {} equal, worst relative {worst}",
                f.len()
            );
        }
    }

    #[test]
    fn clipping_bounds_the_global_norm() {
        let vars = VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
        let w = vb.get_with_hints(2, "w", candle_nn::Init::Const(0.0)).unwrap();
        let loss = w
            .mul(&Tensor::new(&[30f32, 40.], &Device::Cpu).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let mut opt = AdamW::new(
            &vars,
            OptimConfig {
                grad_clip: 1.0,
                ..OptimConfig::default()
            },
        )
        .unwrap();
        let stats = opt.step(&grads, 1e-3).unwrap();
        assert!((stats.grad_norm - 50.0).abs() < 1e-4);
        let (m, _, _) = opt.state();
        let m: Vec<f32> = m["w"].to_vec1().unwrap();
        // m = (1 - beta1) * clipped g, with clipped g = (0.6, 0.8).
        assert!((m[0] - 0.06).abs() < 1e-5 && (m[1] - 0.08).abs() < 1e-5, "{m:?}");
    }
}
