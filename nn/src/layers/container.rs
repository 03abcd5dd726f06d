use crate::infer::{Runner, SampleSteps, Step};
use crate::{Layout, Module, Param, Pixels, Tensor, kernels};

/// Modules applied in order.
pub struct Sequential {
    modules: Vec<Box<dyn Module>>,
    identity: Tensor,
    runner: Runner,
    /// The outputs of `infer`'s compiled and chunked runs (at most one per
    /// module).
    inferred: Vec<Tensor>,
    /// The samples of the current chunk of a chunked run.
    chunk: Tensor,
    /// Per module, whether the last forward ran it inside the module
    /// before it (an ELU after an instance norm, [`Module::forward_elu`]):
    /// its backward is then part of that module's.
    fused: Vec<bool>,
}

impl Sequential {
    /// A chain of `modules` (empty: the identity).
    pub fn new(modules: Vec<Box<dyn Module>>) -> Self {
        Sequential {
            modules,
            identity: Tensor::default(),
            runner: Runner::default(),
            inferred: Vec::new(),
            chunk: Tensor::default(),
            fused: Vec::new(),
        }
    }

    /// Appends a module.
    pub fn push(&mut self, module: Box<dyn Module>) {
        self.modules.push(module);
    }

    /// The number of modules.
    pub fn len(&self) -> usize {
        self.modules.len()
    }

    /// Whether there are no modules.
    pub fn is_empty(&self) -> bool {
        self.modules.is_empty()
    }

    /// The modules, in order.
    pub fn modules(&self) -> &[Box<dyn Module>] {
        &self.modules
    }

    /// The modules, mutably.
    pub fn modules_mut(&mut self) -> &mut [Box<dyn Module>] {
        &mut self.modules
    }
}

impl Module for Sequential {
    /// Each module's forward in order, an instance norm and the ELU after
    /// it in one pass ([`Module::forward_elu`]; the same numbers).
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let Sequential {
            modules,
            identity,
            fused,
            ..
        } = self;
        if modules.is_empty() {
            identity.copy_from(input);
            return identity;
        }
        fused.clear();
        fused.resize(modules.len(), false);
        forward_each(modules, input, fused).expect("not empty")
    }

    /// The first module reads the pixels (on oneDNN a convolution writes
    /// them straight into its primitive's input), the rest run as in `forward`.
    fn forward_pixels(&mut self, pixels: Pixels<'_>, scratch: &mut Tensor) -> &Tensor {
        if self.modules.is_empty() {
            pixels.to_tensor(scratch);
            return self.forward(scratch);
        }
        let Sequential { modules, fused, .. } = self;
        fused.clear();
        fused.resize(modules.len(), false);
        let (first, rest) = modules.split_first_mut().expect("not empty");
        let x = first.forward_pixels(pixels, scratch);
        forward_each(rest, x, &mut fused[1..]).unwrap_or(x)
    }

    /// As `infer` on [`Pixels::to_tensor`]'s tensor; on oneDNN the first
    /// module reads the bytes, chunk by chunk where `infer` would chunk.
    fn infer_pixels(&mut self, pixels: Pixels<'_>, scratch: &mut Tensor) -> &Tensor {
        if self.modules.is_empty() || crate::onednn::active().is_none() {
            pixels.to_tensor(scratch);
            return self.infer(scratch);
        }
        static UNUSED: Tensor = Tensor::EMPTY;
        self.infer_from(&UNUSED, Some((pixels, scratch)))
    }

    /// The backward of the last forward, module by module in reverse
    /// (an ELU that ran inside the norm before it, inside that norm's).
    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let Sequential {
            modules,
            identity,
            fused,
            ..
        } = self;
        if modules.is_empty() {
            identity.copy_from(grad_output);
            return identity;
        }
        let ran = |i: usize| !fused.get(i).copied().unwrap_or(false);
        let last = (0..modules.len())
            .rev()
            .find(|&i| ran(i))
            .expect("the first module always runs");
        let (head, tail) = modules.split_at_mut(last);
        let mut g = tail[0].backward(grad_output);
        let mut before = head.iter_mut().enumerate().rev().peekable();
        while let Some((i, m)) = before.next() {
            if !ran(i) {
                continue;
            }
            // A norm that ran its ELU: when the module before it lends its
            // output-gradient buffer in bf16 (a oneDNN bf16 convolution),
            // the norm writes its input gradient straight there.
            if !ran(i + 1)
                && m.fuses_elu()
                && g.layout == Layout::Nhwc
                && before
                    .peek_mut()
                    .is_some_and(|(j, prev)| ran(*j) && prev.staged_grad_output().is_some())
            {
                let (_, prev) = before.next().expect("peeked");
                let buf = prev.staged_grad_output().expect("peeked");
                m.backward_into_bf16(g, buf);
                g = prev.backward_staged();
                continue;
            }
            g = m.backward(g);
        }
        g
    }

    /// Runs each maximal stretch of modules with per-sample programs that
    /// does spatial work (convolutions, instance norms) depth-first, sample
    /// by sample (see the crate's `infer` module). On oneDNN, where the
    /// layers have no such programs, a stretch of two or more modules that
    /// compute per sample ([`Module::infer_per_sample`]) runs a few samples
    /// at a time ([`infer_chunk`] of them), each module batch-wide on the
    /// chunk, so the activations between layers stay in the cache. Every
    /// other module runs by its own `infer`, an instance norm and the ELU
    /// after it in one pass.
    fn infer(&mut self, input: &Tensor) -> &Tensor {
        self.infer_from(input, None)
    }

    fn infer_per_sample(&self) -> bool {
        self.modules.iter().all(|m| m.infer_per_sample())
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        let len = steps.len();
        for m in &self.modules {
            if !m.sample_steps(steps) {
                steps.truncate(len);
                return false;
            }
        }
        true
    }

    fn visit_params(&self, f: &mut dyn FnMut(&Param)) {
        for m in &self.modules {
            m.visit_params(f);
        }
    }

    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param)) {
        for m in &mut self.modules {
            m.visit_params_mut(f);
        }
    }
}

impl Sequential {
    /// `infer` on `input`, or, when `pixels` is given (on oneDNN, with at
    /// least one module), on those pixels, `input` unused.
    fn infer_from(&mut self, input: &Tensor, pixels: Option<(Pixels<'_>, &mut Tensor)>) -> &Tensor {
        let Sequential {
            modules,
            identity,
            runner,
            inferred,
            chunk,
            ..
        } = self;
        if modules.is_empty() {
            identity.copy_from(input);
            return identity;
        }
        if inferred.len() < modules.len() {
            inferred.resize_with(modules.len(), Tensor::default);
        }
        let mut outs = inferred.iter_mut();
        // The last output (None: the input, whose lifetime is not self's).
        let mut last: Option<&Tensor> = None;
        let mut rest: &mut [Box<dyn Module>] = modules;
        let on_onednn = crate::onednn::active().is_some();
        if let Some((pixels, scratch)) = pixels {
            // The first module reads the bytes: in chunks where a tensor
            // input would be chunked (below), else batch-wide.
            let run = rest.iter().take_while(|m| m.infer_per_sample()).count();
            let k = infer_chunk();
            if run >= 2 && k > 0 && pixels.n > k {
                let out = outs.next().expect("one output per run");
                infer_chunked(&mut rest[..run], ChunkInput::Pixels(pixels), k, chunk, out);
                last = Some(out);
                rest = &mut std::mem::take(&mut rest)[run..];
            } else {
                let (first, tail) = std::mem::take(&mut rest)
                    .split_first_mut()
                    .expect("not empty");
                last = Some(first.infer_pixels(pixels, scratch));
                rest = tail;
            }
        }
        while !rest.is_empty() {
            let x = last.unwrap_or(input);
            let run = rest
                .iter()
                .take_while(|m| m.sample_steps(&mut SampleSteps::probe()))
                .count();
            if run > 0 {
                let mut steps = runner.steps();
                for m in &rest[..run] {
                    m.sample_steps(&mut steps);
                }
                if Runner::worth_running(&steps) {
                    let out = outs.next().expect("one output per run");
                    runner.run(&steps, x, out);
                    runner.recycle(steps);
                    last = Some(out);
                    rest = &mut std::mem::take(&mut rest)[run..];
                    continue;
                }
                runner.recycle(steps);
            }
            if on_onednn {
                let run = rest.iter().take_while(|m| m.infer_per_sample()).count();
                let k = infer_chunk();
                if run >= 2 && k > 0 && x.shape.first().is_some_and(|&n| n > k) {
                    let out = outs.next().expect("one output per run");
                    infer_chunked(&mut rest[..run], ChunkInput::Tensor(x), k, chunk, out);
                    last = Some(out);
                    rest = &mut std::mem::take(&mut rest)[run..];
                    continue;
                }
            }
            let alpha = rest.get(1).and_then(|m| m.elu_alpha());
            let (first, tail) = std::mem::take(&mut rest)
                .split_first_mut()
                .expect("not empty");
            match alpha {
                Some(alpha) if first.fuses_elu() => {
                    if lends_bf16(&mut tail[1..], x, false) {
                        let (y, after) = elu_into_next(first, x, alpha, &mut tail[1..], false);
                        last = Some(y);
                        rest = after;
                        continue;
                    }
                    last = Some(first.infer_elu(x, alpha));
                    rest = &mut tail[1..];
                }
                _ => {
                    last = Some(first.infer(x));
                    rest = tail;
                }
            }
        }
        last.expect("at least one module")
    }
}

/// Samples per chunk of a chunked inference run on oneDNN (see
/// [`Sequential::infer`]): `NN_INFER_CHUNK` when set (0 runs every module
/// batch-wide), else 64. Measured on `configs/bench-cpu.toml` (2 threads):
/// chunks of 8 or 16 lose more to each oneDNN call's start-up than they
/// gain in cache; 64 keeps the paper's 1,280 next-state frames from
/// needing every layer's activations at once.
pub fn infer_chunk() -> usize {
    static CHUNK: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CHUNK.get_or_init(|| {
        std::env::var("NN_INFER_CHUNK")
            .ok()
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(DEFAULT_INFER_CHUNK)
    })
}

/// See [`infer_chunk`].
const DEFAULT_INFER_CHUNK: usize = 64;

/// The input of a chunked run.
#[derive(Clone, Copy)]
enum ChunkInput<'a> {
    Tensor(&'a Tensor),
    /// Read by the run's first module.
    Pixels(Pixels<'a>),
}

/// Runs `modules` on `input` (`[N, ...]`) `k` samples at a time into `out`,
/// with `chunk` holding each chunk's input (a tensor's samples; scratch
/// for pixels).
fn infer_chunked(
    modules: &mut [Box<dyn Module>],
    input: ChunkInput<'_>,
    k: usize,
    chunk: &mut Tensor,
    out: &mut Tensor,
) {
    let n = match input {
        ChunkInput::Tensor(t) => t.shape[0],
        ChunkInput::Pixels(p) => p.n,
    };
    for first in (0..n).step_by(k) {
        let m = k.min(n - first);
        let y = match input {
            ChunkInput::Tensor(input) => {
                let per_in = input.len() / n;
                chunk.shape.clear();
                chunk.shape.extend_from_slice(&input.shape);
                chunk.shape[0] = m;
                chunk.layout = input.layout;
                chunk.data.clear();
                chunk
                    .data
                    .extend_from_slice(&input.data[first * per_in..(first + m) * per_in]);
                infer_each(&mut *modules, chunk)
            }
            ChunkInput::Pixels(pixels) => {
                let (head, tail) = modules.split_first_mut().expect("a run of modules");
                let y = head.infer_pixels(pixels.images(first, m), chunk);
                infer_each(tail, y)
            }
        };
        if first == 0 {
            out.shape.clear();
            out.shape.extend_from_slice(&y.shape);
            out.shape[0] = n;
            out.layout = y.layout;
            // Filled chunk by chunk (no zeroing of what is overwritten).
            out.data.clear();
        }
        out.data.extend_from_slice(&y.data);
    }
}

/// `modules`' `forward` in order on `input`, an instance norm and the ELU
/// after it in one pass; `fused[i]` (one per module) is set where module `i`
/// ran so, inside module `i - 1`. The last output (None: no module).
fn forward_each<'a>(
    mut rest: &'a mut [Box<dyn Module>],
    input: &Tensor,
    fused: &mut [bool],
) -> Option<&'a Tensor> {
    let mut last: Option<&'a Tensor> = None;
    let mut i = 0;
    while let Some((first, tail)) = std::mem::take(&mut rest).split_first_mut() {
        let x = last.unwrap_or(input);
        match tail.first().and_then(|m| m.elu_alpha()) {
            Some(alpha) if first.fuses_elu() => {
                fused[i + 1] = true;
                if lends_bf16(&mut tail[1..], x, true) {
                    let (y, after) = elu_into_next(first, x, alpha, &mut tail[1..], true);
                    last = Some(y);
                    rest = after;
                    i += 3;
                    continue;
                }
                last = Some(first.forward_elu(x, alpha));
                rest = &mut tail[1..];
                i += 2;
            }
            _ => {
                last = Some(first.forward(x));
                rest = tail;
                i += 1;
            }
        }
    }
    last
}

/// `modules`' `infer` in order on `x`, an instance norm and the ELU after
/// it in one pass.
fn infer_each<'a>(mut rest: &'a mut [Box<dyn Module>], mut x: &'a Tensor) -> &'a Tensor {
    while let Some((first, tail)) = std::mem::take(&mut rest).split_first_mut() {
        match tail.first().and_then(|m| m.elu_alpha()) {
            Some(alpha) if first.fuses_elu() => {
                if lends_bf16(&mut tail[1..], x, false) {
                    (x, rest) = elu_into_next(first, x, alpha, &mut tail[1..], false);
                    continue;
                }
                x = first.infer_elu(x, alpha);
                rest = &mut tail[1..];
            }
            _ => {
                x = first.infer(x);
                rest = tail;
            }
        }
    }
    x
}

/// Whether the first of `after` (the module after a norm's ELU) lends its
/// input in bf16 for the norm's output `x` ([`Module::staged_input`]; a
/// oneDNN bf16 convolution), for `forward` (`train`) or `infer`.
fn lends_bf16(after: &mut [Box<dyn Module>], x: &Tensor, train: bool) -> bool {
    x.layout == Layout::Nhwc
        && after
            .first_mut()
            .is_some_and(|next| next.staged_input(&x.shape, train).is_some())
}

/// Where [`lends_bf16`] said yes: the norm (with its ELU fused) writes its
/// output into the next module's bf16 input and that module runs on it
/// (`forward` when `train`, else `infer`). Returns that module's output and
/// the modules after it.
fn elu_into_next<'a>(
    norm: &mut Box<dyn Module>,
    x: &Tensor,
    alpha: f32,
    after: &'a mut [Box<dyn Module>],
    train: bool,
) -> (&'a Tensor, &'a mut [Box<dyn Module>]) {
    let (next, rest) = after.split_first_mut().expect("lends_bf16 saw it");
    let buf = next
        .staged_input(&x.shape, train)
        .expect("lends_bf16 said it lends");
    norm.elu_into_bf16(x, alpha, buf, train);
    (next.run_staged(&x.shape, train), rest)
}

/// A residual connection `x + f(x)`; `f` must keep the shape.
pub struct Residual {
    inner: Box<dyn Module>,
    out: Tensor,
    grad_in: Tensor,
    runner: Runner,
    inferred: Tensor,
}

impl Residual {
    /// Wraps `inner` with a skip connection.
    pub fn new(inner: Box<dyn Module>) -> Self {
        Residual {
            inner,
            out: Tensor::default(),
            grad_in: Tensor::default(),
            runner: Runner::default(),
            inferred: Tensor::default(),
        }
    }

    /// The wrapped module.
    pub fn inner(&self) -> &dyn Module {
        self.inner.as_ref()
    }

    /// The wrapped module, mutably.
    pub fn inner_mut(&mut self) -> &mut dyn Module {
        self.inner.as_mut()
    }
}

impl Residual {
    /// `SkipBegin, inner..., SkipEnd`, or false (and nothing) when the
    /// inner module has no program.
    fn steps_of<'a>(inner: &'a dyn Module, steps: &mut SampleSteps<'a>) -> bool {
        let len = steps.len();
        steps.push(Step::SkipBegin);
        if !inner.sample_steps(steps) {
            steps.truncate(len);
            return false;
        }
        steps.push(Step::SkipEnd);
        true
    }
}

impl Module for Residual {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let y = self.inner.forward(input);
        assert_eq!(
            y.shape, input.shape,
            "Residual: the inner module changed the shape"
        );
        assert_eq!(
            y.layout, input.layout,
            "Residual: the inner module changed the layout"
        );
        self.out.resize(&input.shape);
        self.out.layout = input.layout;
        add_into(&mut self.out.data, &input.data, &y.data);
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let g = self.inner.backward(grad_output);
        assert_eq!(
            g.layout, grad_output.layout,
            "Residual: the inner module changed the gradient's layout"
        );
        self.grad_in.resize(&grad_output.shape);
        self.grad_in.layout = grad_output.layout;
        add_into(&mut self.grad_in.data, &grad_output.data, &g.data);
        &self.grad_in
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        let mut steps = self.runner.steps();
        if Self::steps_of(self.inner.as_ref(), &mut steps) {
            self.runner.run(&steps, input, &mut self.inferred);
            self.runner.recycle(steps);
            return &self.inferred;
        }
        self.runner.recycle(steps);
        let y = self.inner.infer(input);
        assert_eq!(
            y.shape, input.shape,
            "Residual: the inner module changed the shape"
        );
        assert_eq!(
            y.layout, input.layout,
            "Residual: the inner module changed the layout"
        );
        self.inferred.resize(&input.shape);
        self.inferred.layout = input.layout;
        add_into(&mut self.inferred.data, &input.data, &y.data);
        &self.inferred
    }

    fn infer_per_sample(&self) -> bool {
        self.inner.infer_per_sample()
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        Self::steps_of(self.inner.as_ref(), steps)
    }

    fn visit_params(&self, f: &mut dyn FnMut(&Param)) {
        self.inner.visit_params(f);
    }

    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param)) {
        self.inner.visit_params_mut(f);
    }
}

/// `out = a + b` elementwise, vectorised, split across threads when large.
fn add_into(out: &mut [f32], a: &[f32], b: &[f32]) {
    use rayon::prelude::*;
    let run = |out: &mut [f32], a: &[f32], b: &[f32]| {
        kernels::dispatch(
            #[inline(always)]
            || {
                for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
                    *o = x + y;
                }
            },
        )
    };
    let threads = kernels::threads_for(out.len());
    if threads == 1 {
        run(out, a, b);
    } else {
        let chunk = out.len().div_ceil(threads);
        out.par_chunks_mut(chunk)
            .zip(a.par_chunks(chunk))
            .zip(b.par_chunks(chunk))
            .for_each(|((o, a), b)| run(o, a, b));
    }
}

/// Flattens `[N, ...]` to `[N, product of the rest]`.
#[derive(Default)]
pub struct Flatten {
    in_shape: Vec<usize>,
    in_layout: Layout,
    out: Tensor,
    grad_in: Tensor,
    inferred: Tensor,
}

impl Flatten {
    /// A flatten layer.
    pub fn new() -> Self {
        Self::default()
    }
}

impl Module for Flatten {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        assert!(!input.shape.is_empty(), "Flatten: 0-D input");
        self.in_shape.clear();
        self.in_shape.extend_from_slice(&input.shape);
        self.in_layout = input.layout;
        let n = input.shape[0];
        let rest = input.shape[1..].iter().product();
        self.out.resize(&[n, rest]);
        self.out.layout = Layout::Nchw;
        flatten_into(input, &mut self.out.data);
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        assert_eq!(
            grad_output.len(),
            self.out.len(),
            "Flatten: grad_output size"
        );
        self.grad_in.resize(&self.in_shape);
        self.grad_in.layout = self.in_layout;
        match (self.in_layout, self.in_shape.as_slice()) {
            (Layout::Nhwc, &[n, c, h, w]) => {
                crate::tensor::permute(&grad_output.data, &mut self.grad_in.data, n, c, h * w)
            }
            _ => self.grad_in.data.copy_from_slice(&grad_output.data),
        }
        &self.grad_in
    }

    fn infer(&mut self, input: &Tensor) -> &Tensor {
        assert!(!input.shape.is_empty(), "Flatten: 0-D input");
        let rest = input.shape[1..].iter().product();
        self.inferred.resize(&[input.shape[0], rest]);
        self.inferred.layout = Layout::Nchw;
        flatten_into(input, &mut self.inferred.data);
        &self.inferred
    }

    fn infer_per_sample(&self) -> bool {
        true
    }

    fn sample_steps<'a>(&'a self, steps: &mut SampleSteps<'a>) -> bool {
        // On oneDNN the image tensors before it may be NHWC.
        if crate::onednn::active().is_some() {
            return false;
        }
        steps.push(Step::Flatten);
        true
    }

    fn visit_params(&self, _: &mut dyn FnMut(&Param)) {}

    fn visit_params_mut(&mut self, _: &mut dyn FnMut(&mut Param)) {}
}

/// `input`'s elements in NCHW order (an NHWC image tensor is permuted, so
/// a layer after the flatten sees the same features on every backend).
fn flatten_into(input: &Tensor, out: &mut [f32]) {
    match (input.layout, input.shape.as_slice()) {
        (Layout::Nhwc, &[n, c, h, w]) => crate::tensor::permute(&input.data, out, n, h * w, c),
        _ => out.copy_from_slice(&input.data),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Elu, InstanceNorm2d, Tanh};

    /// The fusion is taken where an instance norm meets an ELU, and only
    /// there: the ELU after the norm is marked as run inside it (so its own
    /// backward is skipped), an ELU after another module runs on its own.
    #[test]
    fn a_norm_and_the_elu_after_it_run_as_one_module() {
        let x = Tensor::from_vec(
            [2, 3, 2, 2],
            (0..24).map(|v| v as f32 / 7.0 - 1.5).collect(),
        );
        let mut chain = Sequential::new(vec![
            Box::new(InstanceNorm2d::new("n", 3)),
            Box::new(Elu::new()),
            Box::new(Tanh::new()),
            Box::new(Elu::new()),
        ]);
        chain.forward(&x);
        assert_eq!(chain.fused, vec![false, true, false, false]);
        let g = Tensor::from_vec([2, 3, 2, 2], vec![0.5; 24]);
        assert_eq!(chain.backward(&g).shape, x.shape);
    }
}
