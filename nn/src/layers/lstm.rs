use super::recurrent::{add_bias_grad, input_backward};
use super::sigmoid;
use crate::{Module, Param, Tensor, gemm, init};
use rand::Rng;

/// A single-layer LSTM over time-major sequences (PyTorch's `nn.LSTM`, gate
/// order input, forget, cell, output): input `[T, B, I]`, output `[T, B, H]`,
/// the hidden state after every step, from a zero initial state.
/// `backward` runs backpropagation through the whole sequence. For acting
/// one step at a time with the state carried along, see [`Lstm::step`].
///
/// With pre-activations `a_t = x_t W_ih^T + b_ih + h_{t-1} W_hh^T + b_hh`
/// split into `(i, f, g, o)`: `c_t = sigma(f) c_{t-1} + sigma(i) tanh(g)`,
/// `h_t = sigma(o) tanh(c_t)`.
pub struct Lstm {
    /// `[4H, I]`.
    pub w_ih: Param,
    /// `[4H, H]`.
    pub w_hh: Param,
    /// `[4H]`.
    pub b_ih: Param,
    /// `[4H]`.
    pub b_hh: Param,
    input: Tensor,
    /// Gate activations of the last forward, `[T, B, 4H]`: sigma(i),
    /// sigma(f), tanh(g), sigma(o).
    gates: Vec<f32>,
    /// `c_{t-1}` and `h_{t-1}` for t = 0..=T, `[T + 1, B, H]` (index 0: zeros).
    cells: Vec<f32>,
    hiddens: Vec<f32>,
    out: Tensor,
    grad_in: Tensor,
    grad_pre: Vec<f32>,
    dh: Vec<f32>,
    dc: Vec<f32>,
}

impl Lstm {
    /// An LSTM with PyTorch's initialisation (every weight and bias uniform
    /// on `[-1/sqrt(H), 1/sqrt(H)]`); parameters named `{name}.weight_ih`,
    /// `{name}.weight_hh`, `{name}.bias_ih`, `{name}.bias_hh`.
    pub fn new<R: Rng + ?Sized>(
        name: impl Into<String>,
        in_dim: usize,
        hidden: usize,
        rng: &mut R,
    ) -> Self {
        let name = name.into();
        let g = 4 * hidden;
        Lstm {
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
            cells: Vec::new(),
            hiddens: Vec::new(),
            out: Tensor::default(),
            grad_in: Tensor::default(),
            grad_pre: Vec::new(),
            dh: Vec::new(),
            dc: Vec::new(),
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

    /// One step for `batch` sequences: `x` is `[B, I]`, `h` and `c` the
    /// state `[B, H]` (zeros at the start of a sequence), updated in place;
    /// `h` is then the output. `pre` is scratch. Gives what `forward` gives
    /// at that step of the same sequence, bit for bit (the same code).
    pub fn step(&self, x: &[f32], batch: usize, h: &mut [f32], c: &mut [f32], pre: &mut Vec<f32>) {
        let (i_dim, hd) = (self.in_dim(), self.hidden());
        assert_eq!(x.len(), batch * i_dim, "{}: step input", self.w_ih.name);
        assert_eq!(h.len(), batch * hd, "{}: step h", self.w_ih.name);
        assert_eq!(c.len(), batch * hd, "{}: step c", self.w_ih.name);
        pre.resize(batch * 4 * hd, 0.0);
        self.step_gates(x, batch, h, pre);
        cell(pre, hd, c, h);
    }

    /// The gate activations of one step for `batch` rows into `pre`
    /// (`[B, 4H]`): `x W_ih^T + b_ih + h W_hh^T + b_hh`, then sigma on the
    /// i, f, o quarters and tanh on g.
    fn step_gates(&self, x: &[f32], batch: usize, h: &[f32], pre: &mut [f32]) {
        let (i_dim, hd) = (self.in_dim(), self.hidden());
        let g = 4 * hd;
        crate::count_flops(batch * g * (i_dim + hd));
        gemm(
            pre,
            batch,
            g,
            i_dim,
            x,
            false,
            &self.w_ih.value,
            true,
            false,
        );
        gemm(pre, batch, g, hd, h, false, &self.w_hh.value, true, true);
        for row in pre.chunks_exact_mut(g) {
            for ((p, &bi), &bh) in row.iter_mut().zip(&self.b_ih.value).zip(&self.b_hh.value) {
                *p += bi + bh;
            }
            activate(row, hd);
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

/// The cell update of one step, per row of `gates` (`[B, 4H]`, activated):
/// `c = f c + i g` in place (`c` holds `c_{t-1}` on entry), `h = o tanh(c)`.
fn cell(gates: &[f32], hd: usize, c: &mut [f32], h: &mut [f32]) {
    for ((a, cb), hb) in gates
        .chunks_exact(4 * hd)
        .zip(c.chunks_exact_mut(hd))
        .zip(h.chunks_exact_mut(hd))
    {
        for j in 0..hd {
            let (ig, fg, gg, og) = (a[j], a[hd + j], a[2 * hd + j], a[3 * hd + j]);
            cb[j] = fg * cb[j] + ig * gg;
            hb[j] = og * cb[j].tanh();
        }
    }
}

/// In place: sigma on the i, f, o quarters of a row of pre-activations,
/// tanh on the g quarter.
fn activate(a: &mut [f32], hd: usize) {
    for (q, chunk) in a.chunks_exact_mut(hd).enumerate() {
        if q == 2 {
            for v in chunk {
                *v = v.tanh();
            }
        } else {
            for v in chunk {
                *v = sigmoid(*v);
            }
        }
    }
}

impl Module for Lstm {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let (t_len, batch) = self.check_input(input);
        let hd = self.hidden();
        let g = 4 * hd;
        let step_h = batch * hd;
        self.input.copy_from(input);
        self.gates.clear();
        self.gates.resize(t_len * batch * g, 0.0);
        self.cells.clear();
        self.cells.resize((t_len + 1) * step_h, 0.0);
        self.hiddens.clear();
        self.hiddens.resize((t_len + 1) * step_h, 0.0);
        let i_dim = self.in_dim();
        let mut gates = std::mem::take(&mut self.gates);
        for t in 0..t_len {
            let x = &input.data[t * batch * i_dim..(t + 1) * batch * i_dim];
            let a = &mut gates[t * batch * g..(t + 1) * batch * g];
            self.step_gates(x, batch, &self.hiddens[t * step_h..(t + 1) * step_h], a);
            // c_t starts as c_{t-1}; the cell updates it in place.
            let (c_prev, c_next) = self.cells.split_at_mut((t + 1) * step_h);
            c_next[..step_h].copy_from_slice(&c_prev[t * step_h..]);
            let h_next = &mut self.hiddens[(t + 1) * step_h..(t + 2) * step_h];
            cell(a, hd, &mut c_next[..step_h], h_next);
        }
        self.gates = gates;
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
        let g = 4 * hd;
        let step_h = batch * hd;
        crate::count_flops(2 * t_len * batch * g * (i_dim + hd));
        self.grad_pre.clear();
        self.grad_pre.resize(t_len * batch * g, 0.0);
        self.dh.clear();
        self.dh.resize(step_h, 0.0);
        self.dc.clear();
        self.dc.resize(step_h, 0.0);
        let mut dh_next = vec![0.0f32; step_h];
        for t in (0..t_len).rev() {
            let gates = &self.gates[t * batch * g..(t + 1) * batch * g];
            let c_prev = &self.cells[t * step_h..(t + 1) * step_h];
            let c_t = &self.cells[(t + 1) * step_h..(t + 2) * step_h];
            let go = &grad_output.data[t * step_h..(t + 1) * step_h];
            let da = &mut self.grad_pre[t * batch * g..(t + 1) * batch * g];
            for b in 0..batch {
                let a = &gates[b * g..(b + 1) * g];
                let d = &mut da[b * g..(b + 1) * g];
                for j in 0..hd {
                    let k = b * hd + j;
                    let (ig, fg, gg, og) = (a[j], a[hd + j], a[2 * hd + j], a[3 * hd + j]);
                    let dh = go[k] + self.dh[k];
                    let tc = c_t[k].tanh();
                    let dc = dh * og * (1.0 - tc * tc) + self.dc[k];
                    d[j] = dc * gg * ig * (1.0 - ig);
                    d[hd + j] = dc * c_prev[k] * fg * (1.0 - fg);
                    d[2 * hd + j] = dc * ig * (1.0 - gg * gg);
                    d[3 * hd + j] = dh * tc * og * (1.0 - og);
                    self.dc[k] = dc * fg;
                }
            }
            // dL/dh_{t-1} = da_t W_hh; dW_hh += da_t^T h_{t-1}.
            let h_prev = &self.hiddens[t * step_h..(t + 1) * step_h];
            gemm(
                &mut dh_next,
                batch,
                hd,
                g,
                da,
                false,
                &self.w_hh.value,
                false,
                false,
            );
            if self.w_hh.trainable {
                gemm(
                    &mut self.w_hh.grad,
                    g,
                    hd,
                    batch,
                    da,
                    true,
                    h_prev,
                    false,
                    true,
                );
            }
            std::mem::swap(&mut self.dh, &mut dh_next);
        }
        // pre = x W_ih^T + b_ih + h W_hh^T + b_hh: both biases take grad_pre.
        add_bias_grad(&mut self.b_hh, &self.grad_pre);
        input_backward(
            &mut self.w_ih,
            &mut self.b_ih,
            &self.grad_pre,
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

    fn lstm(i: usize, h: usize) -> Lstm {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        Lstm::new("lstm", i, h, &mut rng)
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
        let mut m = lstm(5, 4);
        let x = input(6, 3, 5);
        let err = crate::grad_check(&mut m, &x, 1e-2);
        assert!(
            err < 2e-2,
            "LSTM gradient check: worst relative error {err}"
        );
    }

    #[test]
    fn step_by_step_acting_gives_the_sequence_forward() {
        let mut m = lstm(5, 4);
        let x = input(7, 2, 5);
        let out = m.forward(&x).clone();
        let (mut h, mut c, mut pre) = (vec![0.0; 8], vec![0.0; 8], Vec::new());
        for t in 0..7 {
            m.step(&x.data[t * 10..(t + 1) * 10], 2, &mut h, &mut c, &mut pre);
            assert_eq!(h, out.data[t * 8..(t + 1) * 8], "step {t}");
        }
    }

    #[test]
    fn the_state_carries_information_across_steps() {
        // The last output depends on the first input: BPTT reaches it.
        let mut m = lstm(3, 4);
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
