use crate::{Module, Param, Tensor};

/// Modules applied in order.
pub struct Sequential {
    modules: Vec<Box<dyn Module>>,
    identity: Tensor,
}

impl Sequential {
    /// A chain of `modules` (empty: the identity).
    pub fn new(modules: Vec<Box<dyn Module>>) -> Self {
        Sequential {
            modules,
            identity: Tensor::default(),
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
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let Some((first, rest)) = self.modules.split_first_mut() else {
            self.identity.copy_from(input);
            return &self.identity;
        };
        let mut x = first.forward(input);
        for m in rest {
            x = m.forward(x);
        }
        x
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let Some((last, rest)) = self.modules.split_last_mut() else {
            self.identity.copy_from(grad_output);
            return &self.identity;
        };
        let mut g = last.backward(grad_output);
        for m in rest.iter_mut().rev() {
            g = m.backward(g);
        }
        g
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

/// A residual connection `x + f(x)`; `f` must keep the shape.
pub struct Residual {
    inner: Box<dyn Module>,
    out: Tensor,
    grad_in: Tensor,
}

impl Residual {
    /// Wraps `inner` with a skip connection.
    pub fn new(inner: Box<dyn Module>) -> Self {
        Residual {
            inner,
            out: Tensor::default(),
            grad_in: Tensor::default(),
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

impl Module for Residual {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let y = self.inner.forward(input);
        assert_eq!(
            y.shape, input.shape,
            "Residual: the inner module changed the shape"
        );
        self.out.resize(&input.shape);
        for ((o, &a), &b) in self.out.data.iter_mut().zip(&input.data).zip(&y.data) {
            *o = a + b;
        }
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let g = self.inner.backward(grad_output);
        self.grad_in.resize(&grad_output.shape);
        for ((d, &a), &b) in self
            .grad_in
            .data
            .iter_mut()
            .zip(&grad_output.data)
            .zip(&g.data)
        {
            *d = a + b;
        }
        &self.grad_in
    }

    fn visit_params(&self, f: &mut dyn FnMut(&Param)) {
        self.inner.visit_params(f);
    }

    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param)) {
        self.inner.visit_params_mut(f);
    }
}

/// Flattens `[N, ...]` to `[N, product of the rest]`.
#[derive(Default)]
pub struct Flatten {
    in_shape: Vec<usize>,
    out: Tensor,
    grad_in: Tensor,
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
        let n = input.shape[0];
        let rest = input.shape[1..].iter().product();
        self.out.resize(&[n, rest]);
        self.out.data.copy_from_slice(&input.data);
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        assert_eq!(
            grad_output.len(),
            self.out.len(),
            "Flatten: grad_output size"
        );
        self.grad_in.resize(&self.in_shape);
        self.grad_in.data.copy_from_slice(&grad_output.data);
        &self.grad_in
    }

    fn visit_params(&self, _: &mut dyn FnMut(&Param)) {}

    fn visit_params_mut(&mut self, _: &mut dyn FnMut(&mut Param)) {}
}
