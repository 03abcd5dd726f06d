use crate::{Module, NnError, Tensor};
use std::collections::{BTreeMap, HashMap};

/// Adam (Kingma and Ba) with PyTorch's semantics: bias-corrected moments,
/// `eps` added to `sqrt(v_hat)`. State is kept per parameter name, so one
/// optimiser can step several modules, and each parameter counts its own steps.
pub struct Adam {
    /// Learning rate.
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Added to the denominator.
    pub eps: f32,
    state: HashMap<String, Moments>,
}

struct Moments {
    step: u64,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    /// An optimiser; PyTorch's defaults are `(lr, 0.9, 0.999, 1e-8)`.
    pub fn new(lr: f32, beta1: f32, beta2: f32, eps: f32) -> Self {
        Adam {
            lr,
            beta1,
            beta2,
            eps,
            state: HashMap::new(),
        }
    }

    /// Updates every trainable parameter of `module` from its gradient (the
    /// gradient is left as it is; call [`zero_grad`] before the next backward).
    pub fn step(&mut self, module: &mut dyn Module) {
        let (lr, b1, b2, eps) = (self.lr, self.beta1, self.beta2, self.eps);
        let state = &mut self.state;
        module.visit_params_mut(&mut |p| {
            if !p.trainable {
                return;
            }
            if !state.contains_key(p.name.as_str()) {
                state.insert(
                    p.name.clone(),
                    Moments {
                        step: 0,
                        m: vec![0.0; p.len()],
                        v: vec![0.0; p.len()],
                    },
                );
            }
            let s = state.get_mut(p.name.as_str()).expect("inserted above");
            assert_eq!(
                s.m.len(),
                p.len(),
                "Adam: parameter {} changed size",
                p.name
            );
            s.step += 1;
            let bc1 = 1.0 - (b1 as f64).powi(s.step.min(i32::MAX as u64) as i32);
            let bc2 = 1.0 - (b2 as f64).powi(s.step.min(i32::MAX as u64) as i32);
            let step_size = (lr as f64 / bc1) as f32;
            let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
            // Under the CPU dispatch for wide registers; the same IEEE
            // operations in the same order, so the same bits.
            crate::kernels::dispatch(
                #[inline(always)]
                || {
                    for (((w, &g), m), v) in p
                        .value
                        .iter_mut()
                        .zip(&p.grad)
                        .zip(s.m.iter_mut())
                        .zip(s.v.iter_mut())
                    {
                        *m = b1 * *m + (1.0 - b1) * g;
                        *v = b2 * *v + (1.0 - b2) * g * g;
                        *w -= step_size * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
                    }
                },
            )
        });
    }

    /// The number of steps taken for parameter `name` (0 if never stepped).
    pub fn steps(&self, name: &str) -> u64 {
        self.state.get(name).map_or(0, |s| s.step)
    }

    /// The optimiser state as named tensors (`{param}.adam_m`, `{param}.adam_v`)
    /// plus string metadata (`{param}.adam_step`), for a checkpoint written
    /// with [`crate::write_tensors`].
    pub fn state_tensors(&self) -> (Vec<(String, Tensor)>, HashMap<String, String>) {
        let mut tensors = Vec::with_capacity(self.state.len() * 2);
        let mut meta = HashMap::with_capacity(self.state.len());
        for (name, s) in &self.state {
            tensors.push((
                format!("{name}.adam_m"),
                Tensor::from_vec([s.m.len()], s.m.clone()),
            ));
            tensors.push((
                format!("{name}.adam_v"),
                Tensor::from_vec([s.v.len()], s.v.clone()),
            ));
            meta.insert(format!("{name}.adam_step"), s.step.to_string());
        }
        (tensors, meta)
    }

    /// Restores state saved by [`Adam::state_tensors`] (replacing the current state).
    pub fn load_state_tensors(
        &mut self,
        tensors: &BTreeMap<String, Tensor>,
        meta: &HashMap<String, String>,
    ) -> Result<(), NnError> {
        let mut state = HashMap::new();
        for (key, step) in meta {
            let Some(name) = key.strip_suffix(".adam_step") else {
                continue;
            };
            let missing = |what: &str| NnError::MissingTensor {
                path: "<adam state>".into(),
                name: format!("{name}.{what}"),
            };
            let m = tensors
                .get(&format!("{name}.adam_m"))
                .ok_or_else(|| missing("adam_m"))?;
            let v = tensors
                .get(&format!("{name}.adam_v"))
                .ok_or_else(|| missing("adam_v"))?;
            let step = step.parse::<u64>().map_err(|e| NnError::Format {
                path: "<adam state>".into(),
                message: format!("{key} = {step:?}: {e}"),
            })?;
            if m.len() != v.len() {
                return Err(NnError::ShapeMismatch {
                    path: "<adam state>".into(),
                    name: format!("{name}.adam_v"),
                    expected: m.shape.clone(),
                    got: v.shape.clone(),
                });
            }
            state.insert(
                name.to_string(),
                Moments {
                    step,
                    m: m.data.clone(),
                    v: v.data.clone(),
                },
            );
        }
        self.state = state;
        Ok(())
    }
}

/// Sets every trainable parameter's gradient to zero.
pub fn zero_grad(module: &mut dyn Module) {
    module.visit_params_mut(&mut |p| {
        if p.trainable {
            p.grad.fill(0.0);
        }
    });
}

/// The L2 norm of all trainable gradients of `modules` together.
pub fn global_grad_norm(modules: &[&dyn Module]) -> f32 {
    let mut sum = 0.0f64;
    for m in modules {
        add_squared_grads(*m, &mut sum);
    }
    sum.sqrt() as f32
}

fn add_squared_grads(module: &dyn Module, sum: &mut f64) {
    module.visit_params(&mut |p| {
        if p.trainable {
            *sum += crate::kernels::sum_sq_f64(&p.grad);
        }
    });
}

/// Scales the trainable gradients so their global L2 norm is at most
/// `max_norm` (PyTorch's `clip_grad_norm_`); returns the norm before clipping.
pub fn clip_grad_global_norm(module: &mut dyn Module, max_norm: f32) -> f32 {
    clip_grad_global_norm_many(&mut [module], max_norm)
}

/// [`clip_grad_global_norm`] over several modules sharing one norm (a torso and its head).
pub fn clip_grad_global_norm_many(modules: &mut [&mut dyn Module], max_norm: f32) -> f32 {
    let mut sum = 0.0f64;
    for m in modules.iter() {
        add_squared_grads(&**m, &mut sum);
    }
    let norm = sum.sqrt() as f32;
    let scale = max_norm / (norm + 1e-6);
    if scale < 1.0 {
        for m in modules.iter_mut() {
            m.visit_params_mut(&mut |p| {
                if p.trainable {
                    crate::kernels::dispatch(
                        #[inline(always)]
                        || p.grad.iter_mut().for_each(|g| *g *= scale),
                    );
                }
            });
        }
    }
    norm
}
