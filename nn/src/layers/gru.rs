use super::recurrent::{add_bias_grad, input_backward};
use super::sigmoid;
use crate::{Module, Param, Tensor, gemm, init};
use rand::Rng;

/// A single-layer GRU over time-major sequences (PyTorch's `nn.GRU`, gate
/// order reset, update, new): input `[T, B, I]`, output `[T, B, H]`, the
/// hidden state after every step, from a zero initial state. `backward`
/// runs backpropagation through the whole sequence; [`Gru::step`] runs one
/// step with the state carried by the caller. CPC's autoregressive model
/// (the paper's section 3.2) is one.
///
/// With `gi = x_t W_ih^T + b_ih` and `gh = h_{t-1} W_hh^T + b_hh`, each
/// split into `(r, z, n)` thirds: `r = sigma(gi_r + gh_r)`,
/// `z = sigma(gi_z + gh_z)`, `n = tanh(gi_n + r * gh_n)`,
/// `h_t = (1 - z) * n + z * h_{t-1}`.
pub struct Gru {
    /// `[3H, I]`.
    pub w_ih: Param,
    /// `[3H, H]`.
    pub w_hh: Param,
    /// `[3H]`.
    pub b_ih: Param,
    /// `[3H]`.
    pub b_hh: Param,
    input: Tensor,
    /// Of the last forward, `[T, B, 3H]`: r, z, n after their activations.
    gates: Vec<f32>,
    /// `gh_n` (before the reset gate multiplies it), `[T, B, H]`.
    gh_n: Vec<f32>,
    /// `h_{t-1}` for t = 0..=T, `[T + 1, B, H]` (index 0: zeros).
    hiddens: Vec<f32>,
    out: Tensor,
    grad_in: Tensor,
    /// dL/dgi for every step, `[T, B, 3H]`.
    grad_gi: Vec<f32>,
    /// dL/dgh of one step, `[B, 3H]`.
    grad_gh: Vec<f32>,
    /// Per-step scratch of `gh`, `[B, 3H]`.
    gh: Vec<f32>,
}

impl Gru {
    /// A GRU with PyTorch's initialisation (every weight and bias uniform on
    /// `[-1/sqrt(H), 1/sqrt(H)]`); parameters named `{name}.weight_ih`,
    /// `{name}.weight_hh`, `{name}.bias_ih`, `{name}.bias_hh`.
    pub fn new<R: Rng + ?Sized>(
        name: impl Into<String>,
        in_dim: usize,
        hidden: usize,
        rng: &mut R,
    ) -> Self {
        let name = name.into();
        let g = 3 * hidden;
        Gru {
            w_ih: Param::new(
                format!("{name}.weight_ih"),
                [g, in_dim],
                init::uniform_fan_in(g * in_dim, hidden, rng),
            ),
            w_hh: Param::new(
                format!("{name}.weight_hh"),
                [g, hidden],
                init::uniform_fan_in(g * hidden, hidden, rng),
            ),
            b_ih: Param::new(
                format!("{name}.bias_ih"),
                [g],
                init::uniform_fan_in(g, hidden, rng),
            ),
            b_hh: Param::new(
                format!("{name}.bias_hh"),
                [g],
                init::uniform_fan_in(g, hidden, rng),
            ),
            input: Tensor::default(),
            gates: Vec::new(),
            gh_n: Vec::new(),
            hiddens: Vec::new(),
            out: Tensor::default(),
            grad_in: Tensor::default(),
            grad_gi: Vec::new(),
            grad_gh: Vec::new(),
            gh: Vec::new(),
        }
    }

    /// Input features.
    pub fn in_dim(&self) -> usize {
        self.w_ih.shape[1]
    }

    /// Hidden (and output) features.
    pub fn hidden(&self) -> usize {
        self.w_hh.shape[1]
    }

    /// One step for `batch` sequences: `x` is `[B, I]`, `h` the state
    /// `[B, H]` (zeros at the start of a sequence), updated in place to
    /// the output. `gi` and `gh` are scratch. Gives what `forward` gives at
    /// that step of the same sequence, bit for bit (the same code).
    pub fn step(
        &self,
        x: &[f32],
        batch: usize,
        h: &mut [f32],
        gi: &mut Vec<f32>,
        gh: &mut Vec<f32>,
    ) {
        let (i_dim, hd) = (self.in_dim(), self.hidden());
        assert_eq!(x.len(), batch * i_dim, "{}: step input", self.w_ih.name);
        assert_eq!(h.len(), batch * hd, "{}: step h", self.w_ih.name);
        gi.resize(batch * 3 * hd, 0.0);
        gh.resize(batch * 3 * hd, 0.0);
        self.input_part(x, batch, gi);
        self.hidden_part(h, batch, gh);
        combine(gi, gh, hd, None, h);
    }

    /// `gi = x W_ih^T + b_ih` for `rows` rows of `x`.
    fn input_part(&self, x: &[f32], rows: usize, gi: &mut [f32]) {
        let g = 3 * self.hidden();
        crate::count_flops(rows * g * self.in_dim());
        gemm(
            gi,
            rows,
            g,
            self.in_dim(),
            x,
            false,
            &self.w_ih.value,
            true,
            false,
        );
        for row in gi.chunks_exact_mut(g) {
            for (p, &b) in row.iter_mut().zip(&self.b_ih.value) {
                *p += b;
            }
        }
    }

    /// `gh = h W_hh^T + b_hh` for `batch` rows of `h`.
    fn hidden_part(&self, h: &[f32], batch: usize, gh: &mut [f32]) {
        let (hd, g) = (self.hidden(), 3 * self.hidden());
        crate::count_flops(batch * g * hd);
        gemm(gh, batch, g, hd, h, false, &self.w_hh.value, true, false);
        for row in gh.chunks_exact_mut(g) {
            for (p, &b) in row.iter_mut().zip(&self.b_hh.value) {
                *p += b;
            }
        }
    }

    fn check_input(&self, input: &Tensor) -> (usize, usize) {
        assert!(
            input.shape.len() == 3 && input.shape[2] == self.in_dim(),
            "{}: input shape {:?}, expected [T, B, {}]",
            self.w_ih.name,
            input.shape,
            self.in_dim()
        );
        (input.shape[0], input.shape[1])
    }
}

/// One step's gates from `gi` and `gh` (`[B, 3H]` each): `gi` is
/// overwritten with the activated `(r, z, n)`, `gh_n` (when given)
/// receives `gh`'s n third, and `h`, which holds `h_{t-1}` on entry, the
/// new state.
fn combine(gi: &mut [f32], gh: &[f32], hd: usize, mut gh_n: Option<&mut [f32]>, h: &mut [f32]) {
    let g = 3 * hd;
    for b in 0..h.len() / hd {
        let a = &mut gi[b * g..(b + 1) * g];
        let c = &gh[b * g..(b + 1) * g];
        for j in 0..hd {
            let r = sigmoid(a[j] + c[j]);
            let z = sigmoid(a[hd + j] + c[hd + j]);
            let hn = c[2 * hd + j];
            let n = (a[2 * hd + j] + r * hn).tanh();
            a[j] = r;
            a[hd + j] = z;
            a[2 * hd + j] = n;
            let k = b * hd + j;
            if let Some(gh_n) = gh_n.as_deref_mut() {
                gh_n[k] = hn;
            }
            h[k] = (1.0 - z) * n + z * h[k];
        }
    }
}

impl Module for Gru {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let (t_len, batch) = self.check_input(input);
        let hd = self.hidden();
        let g = 3 * hd;
        let step_h = batch * hd;
        self.input.copy_from(input);
        self.gates.clear();
        self.gates.resize(t_len * batch * g, 0.0);
        self.gh_n.clear();
        self.gh_n.resize(t_len * step_h, 0.0);
        self.hiddens.clear();
        self.hiddens.resize((t_len + 1) * step_h, 0.0);
        self.gh.resize(batch * g, 0.0);
        let i_dim = self.in_dim();
        let mut gates = std::mem::take(&mut self.gates);
        let mut gh = std::mem::take(&mut self.gh);
        for t in 0..t_len {
            // Step by step, as `step` does (bit-identical results).
            let x = &input.data[t * batch * i_dim..(t + 1) * batch * i_dim];
            let a = &mut gates[t * batch * g..(t + 1) * batch * g];
            self.input_part(x, batch, a);
            self.hidden_part(&self.hiddens[t * step_h..(t + 1) * step_h], batch, &mut gh);
            // h_t starts as h_{t-1}; the update works in place.
            let (prev, next) = self.hiddens.split_at_mut((t + 1) * step_h);
            next[..step_h].copy_from_slice(&prev[t * step_h..]);
            combine(
                a,
                &gh,
                hd,
                Some(&mut self.gh_n[t * step_h..(t + 1) * step_h]),
                &mut next[..step_h],
            );
        }
        self.gates = gates;
        self.gh = gh;
        self.out.resize(&[t_len, batch, hd]);
        self.out.data.copy_from_slice(&self.hiddens[step_h..]);
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        assert_eq!(
            grad_output.shape, self.out.shape,
            "{}: grad_output shape",
            self.w_ih.name
        );
        let (t_len, batch) = (self.out.shape[0], self.out.shape[1]);
        let (hd, i_dim) = (self.hidden(), self.in_dim());
        let g = 3 * hd;
        let step_h = batch * hd;
        crate::count_flops(2 * t_len * batch * g * (i_dim + hd));
        self.grad_gi.clear();
        self.grad_gi.resize(t_len * batch * g, 0.0);
        self.grad_gh.clear();
        self.grad_gh.resize(batch * g, 0.0);
        // dL/dh_t carried from step t + 1, and the next one's.
        let mut dh_carry = vec![0.0f32; step_h];
        let mut dh_prev = vec![0.0f32; step_h];
        for t in (0..t_len).rev() {
            let gates = &self.gates[t * batch * g..(t + 1) * batch * g];
            let gh_n = &self.gh_n[t * step_h..(t + 1) * step_h];
            let h_prev = &self.hiddens[t * step_h..(t + 1) * step_h];
            let go = &grad_output.data[t * step_h..(t + 1) * step_h];
            let dgi = &mut self.grad_gi[t * batch * g..(t + 1) * batch * g];
            for b in 0..batch {
                let a = &gates[b * g..(b + 1) * g];
                let di = &mut dgi[b * g..(b + 1) * g];
                let dhh = &mut self.grad_gh[b * g..(b + 1) * g];
                for j in 0..hd {
                    let k = b * hd + j;
                    let (r, z, n) = (a[j], a[hd + j], a[2 * hd + j]);
                    let dh = go[k] + dh_carry[k];
                    let dn = dh * (1.0 - z) * (1.0 - n * n);
                    let dz = dh * (h_prev[k] - n) * z * (1.0 - z);
                    let dr = dn * gh_n[k] * r * (1.0 - r);
                    di[j] = dr;
                    di[hd + j] = dz;
                    di[2 * hd + j] = dn;
                    dhh[j] = dr;
                    dhh[hd + j] = dz;
                    dhh[2 * hd + j] = dn * r;
                    // The direct path h_t = ... + z h_{t-1}.
                    dh_prev[k] = dh * z;
                }
            }
            // dL/dh_{t-1} += dgh W_hh; dW_hh += dgh^T h_{t-1}.
            gemm(
                &mut dh_prev,
                batch,
                hd,
                g,
                &self.grad_gh,
                false,
                &self.w_hh.value,
                false,
                true,
            );
            if self.w_hh.trainable {
                gemm(
                    &mut self.w_hh.grad,
                    g,
                    hd,
                    batch,
                    &self.grad_gh,
                    true,
                    h_prev,
                    false,
                    true,
                );
            }
            add_bias_grad(&mut self.b_hh, &self.grad_gh);
            std::mem::swap(&mut dh_carry, &mut dh_prev);
        }
        input_backward(
            &mut self.w_ih,
            &mut self.b_ih,
            &self.grad_gi,
            &self.input,
            &mut self.grad_in,
        )
    }

    fn visit_params(&self, f: &mut dyn FnMut(&Param)) {
        f(&self.w_ih);
        f(&self.w_hh);
        f(&self.b_ih);
        f(&self.b_hh);
    }

    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param)) {
        f(&mut self.w_ih);
        f(&mut self.w_hh);
        f(&mut self.b_ih);
        f(&mut self.b_hh);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn gru(i: usize, h: usize) -> Gru {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        Gru::new("gru", i, h, &mut rng)
    }

    fn input(t: usize, b: usize, i: usize) -> Tensor {
        Tensor::from_vec(
            [t, b, i],
            (0..t * b * i)
                .map(|k| ((k * 37 % 19) as f32 / 9.5) - 1.0)
                .collect(),
        )
    }

    #[test]
    fn gradients_match_finite_differences_through_time() {
        let mut m = gru(5, 4);
        let x = input(6, 3, 5);
        let err = crate::grad_check(&mut m, &x, 1e-2);
        assert!(err < 2e-2, "GRU gradient check: worst relative error {err}");
    }

    #[test]
    fn step_by_step_gives_the_sequence_forward() {
        let mut m = gru(5, 4);
        let x = input(7, 2, 5);
        let out = m.forward(&x).clone();
        let (mut h, mut gi, mut gh) = (vec![0.0; 8], Vec::new(), Vec::new());
        for t in 0..7 {
            m.step(&x.data[t * 10..(t + 1) * 10], 2, &mut h, &mut gi, &mut gh);
            assert_eq!(h, out.data[t * 8..(t + 1) * 8], "step {t}");
        }
    }

    #[test]
    fn one_step_is_the_textbook_update() {
        // T = 1, B = 1: h_1 = (1 - z) n (h_0 = 0), computed by hand from
        // the parameters.
        let mut m = gru(2, 1);
        let x = [0.3f32, -0.7];
        let out = m.forward(&Tensor::from_vec([1, 1, 2], x.to_vec())).data[0];
        let (w, bi, bh) = (&m.w_ih.value, &m.b_ih.value, &m.b_hh.value);
        let s = |v: f32| 1.0 / (1.0 + (-v).exp());
        let gi = |q: usize| w[2 * q] * x[0] + w[2 * q + 1] * x[1] + bi[q];
        let r = s(gi(0) + bh[0]);
        let z = s(gi(1) + bh[1]);
        let n = (gi(2) + r * bh[2]).tanh();
        let want = (1.0 - z) * n;
        assert!((out - want).abs() < 1e-6, "{out} vs {want}");
    }

    #[test]
    fn the_state_carries_information_across_steps() {
        // The last output depends on the first input: BPTT reaches it.
        let mut m = gru(3, 4);
        let x = input(5, 1, 3);
        m.forward(&x);
        let mut g = Tensor::zeros([5, 1, 4]);
        g.data[16..].fill(1.0);
        let gi = m.backward(&g);
        assert!(
            gi.data[..3].iter().any(|v| v.abs() > 1e-6),
            "{:?}",
            &gi.data[..3]
        );
    }
}
