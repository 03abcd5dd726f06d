use crate::{Module, Param, Tensor, gemm, init};
use rand::Rng;

/// A 3x3 convolution with padding 1 and a stride, on NCHW input.
///
/// The forward pass lays the whole batch out as one im2col matrix
/// `[C*9, N*Ho*Wo]` and runs a single matrix product with the `[O, C*9]`
/// weights; the backward pass computes dW with one product against the same
/// matrix and dX with one product followed by col2im.
pub struct Conv2d {
    /// `[out_ch, in_ch, 3, 3]`.
    pub weight: Param,
    /// `[out_ch]`.
    pub bias: Param,
    in_ch: usize,
    out_ch: usize,
    stride: usize,
    input_grad: bool,
    geometry: Geometry,
    cols: Vec<f32>,
    out_mat: Vec<f32>,
    grad_cols: Vec<f32>,
    out: Tensor,
    grad_in: Tensor,
}

#[derive(Clone, Copy, Default, Debug, PartialEq)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    stride: usize,
}

impl Geometry {
    fn pixels(&self) -> usize {
        self.ho * self.wo
    }
}

impl Conv2d {
    /// A convolution with PyTorch's default initialisation; parameters are
    /// named `{name}.weight` and `{name}.bias`.
    pub fn new<R: Rng + ?Sized>(
        name: impl Into<String>,
        in_ch: usize,
        out_ch: usize,
        stride: usize,
        rng: &mut R,
    ) -> Self {
        assert!(stride >= 1, "Conv2d: stride must be at least 1");
        let name = name.into();
        let fan_in = in_ch * 9;
        let weight = Param::new(
            format!("{name}.weight"),
            [out_ch, in_ch, 3, 3],
            init::kaiming_uniform(out_ch * fan_in, fan_in, rng),
        );
        let bias = Param::new(
            format!("{name}.bias"),
            [out_ch],
            init::uniform_fan_in(out_ch, fan_in, rng),
        );
        Conv2d {
            weight,
            bias,
            in_ch,
            out_ch,
            stride,
            input_grad: true,
            geometry: Geometry::default(),
            cols: Vec::new(),
            out_mat: Vec::new(),
            grad_cols: Vec::new(),
            out: Tensor::default(),
            grad_in: Tensor::default(),
        }
    }

    /// Whether `backward` computes dL/dinput (default true). A first layer on
    /// pixels does not need it: turning it off skips a matrix product and
    /// col2im, and `backward` then returns zeros.
    pub fn with_input_grad(mut self, input_grad: bool) -> Self {
        self.input_grad = input_grad;
        self
    }

    /// The stride.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.out_ch
    }

    /// Input channels.
    pub fn in_channels(&self) -> usize {
        self.in_ch
    }

    /// Output spatial size for an input of `h x w`.
    pub fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        ((h - 1) / self.stride + 1, (w - 1) / self.stride + 1)
    }
}

impl Module for Conv2d {
    fn forward(&mut self, input: &Tensor) -> &Tensor {
        let &[n, c, h, w] = input.shape.as_slice() else {
            panic!(
                "{}: Conv2d expects NCHW input, got shape {:?}",
                self.weight.name, input.shape
            );
        };
        assert_eq!(
            c, self.in_ch,
            "{}: input has {c} channels, expected {}",
            self.weight.name, self.in_ch
        );
        let (ho, wo) = self.output_size(h, w);
        let g = Geometry {
            n,
            c,
            h,
            w,
            ho,
            wo,
            stride: self.stride,
        };
        self.geometry = g;
        let np = n * g.pixels();
        let k = c * 9;
        let o = self.out_ch;
        self.cols.resize(k * np, 0.0);
        im2col(&input.data, &g, &mut self.cols);
        self.out_mat.resize(o * np, 0.0);
        gemm(
            &mut self.out_mat,
            o,
            np,
            k,
            &self.weight.value,
            false,
            &self.cols,
            false,
            false,
        );
        self.out.resize(&[n, o, ho, wo]);
        let p = g.pixels();
        for (oi, &b) in self.bias.value.iter().enumerate() {
            let row = &self.out_mat[oi * np..(oi + 1) * np];
            for ni in 0..n {
                let src = &row[ni * p..(ni + 1) * p];
                let dst = &mut self.out.data[(ni * o + oi) * p..(ni * o + oi + 1) * p];
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d = s + b;
                }
            }
        }
        &self.out
    }

    fn backward(&mut self, grad_output: &Tensor) -> &Tensor {
        let g = self.geometry;
        let o = self.out_ch;
        assert_eq!(
            grad_output.shape,
            [g.n, o, g.ho, g.wo],
            "{}: grad_output shape",
            self.weight.name
        );
        let p = g.pixels();
        let np = g.n * p;
        let k = g.c * 9;
        // Gradient as [O, N*P], bias gradient as its row sums.
        self.out_mat.resize(o * np, 0.0);
        for oi in 0..o {
            let row = &mut self.out_mat[oi * np..(oi + 1) * np];
            for ni in 0..g.n {
                row[ni * p..(ni + 1) * p]
                    .copy_from_slice(&grad_output.data[(ni * o + oi) * p..(ni * o + oi + 1) * p]);
            }
            self.bias.grad[oi] += row.iter().sum::<f32>();
        }
        // dW[O, K] += G[O, NP] * cols^T.
        gemm(
            &mut self.weight.grad,
            o,
            k,
            np,
            &self.out_mat,
            false,
            &self.cols,
            true,
            true,
        );
        self.grad_in.resize(&[g.n, g.c, g.h, g.w]);
        if self.input_grad {
            // dcols[K, NP] = W^T * G, then scatter-add into dX.
            self.grad_cols.resize(k * np, 0.0);
            gemm(
                &mut self.grad_cols,
                k,
                np,
                o,
                &self.weight.value,
                true,
                &self.out_mat,
                false,
                false,
            );
            col2im(&self.grad_cols, &g, &mut self.grad_in.data);
        } else {
            self.grad_in.fill(0.0);
        }
        &self.grad_in
    }

    fn visit_params(&self, f: &mut dyn FnMut(&Param)) {
        f(&self.weight);
        f(&self.bias);
    }

    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param)) {
        f(&mut self.weight);
        f(&mut self.bias);
    }
}

/// The input column index for output column `o` and kernel offset `kx` (0..3),
/// or None in the padding.
#[inline]
fn source_index(o: usize, kx: usize, stride: usize, w: usize) -> Option<usize> {
    let i = (o * stride + kx).checked_sub(1)?;
    (i < w).then_some(i)
}

/// Writes the im2col matrix `[C*9, N*Ho*Wo]`, row `(c*3 + ky)*3 + kx`.
fn im2col(input: &[f32], g: &Geometry, cols: &mut [f32]) {
    let p = g.pixels();
    let np = g.n * p;
    for ci in 0..g.c {
        for ky in 0..3 {
            for kx in 0..3 {
                let row = &mut cols[((ci * 3 + ky) * 3 + kx) * np..][..np];
                for ni in 0..g.n {
                    let plane = &input[(ni * g.c + ci) * g.h * g.w..][..g.h * g.w];
                    let dst = &mut row[ni * p..(ni + 1) * p];
                    for oy in 0..g.ho {
                        let drow = &mut dst[oy * g.wo..(oy + 1) * g.wo];
                        let Some(iy) = source_index(oy, ky, g.stride, g.h) else {
                            drow.fill(0.0);
                            continue;
                        };
                        let srow = &plane[iy * g.w..(iy + 1) * g.w];
                        if g.stride == 1 {
                            shifted_copy(drow, srow, kx);
                        } else {
                            for (ox, d) in drow.iter_mut().enumerate() {
                                *d = match source_index(ox, kx, g.stride, g.w) {
                                    Some(ix) => srow[ix],
                                    None => 0.0,
                                };
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Stride 1: `dst[x] = src[x + kx - 1]`, zero outside.
#[inline]
fn shifted_copy(dst: &mut [f32], src: &[f32], kx: usize) {
    let w = dst.len();
    match kx {
        0 => {
            dst[0] = 0.0;
            dst[1..].copy_from_slice(&src[..w - 1]);
        }
        1 => dst.copy_from_slice(src),
        _ => {
            dst[..w - 1].copy_from_slice(&src[1..]);
            dst[w - 1] = 0.0;
        }
    }
}

/// Stride 1: `dst[x + kx - 1] += src[x]` inside the row.
#[inline]
fn shifted_add(dst: &mut [f32], src: &[f32], kx: usize) {
    let w = dst.len();
    let (d, s) = match kx {
        0 => (&mut dst[..w - 1], &src[1..]),
        1 => (&mut dst[..], src),
        _ => (&mut dst[1..], &src[..w - 1]),
    };
    for (d, &s) in d.iter_mut().zip(s) {
        *d += s;
    }
}

/// Scatter-adds the column gradient back into an NCHW gradient (overwrites `grad_in`).
fn col2im(cols: &[f32], g: &Geometry, grad_in: &mut [f32]) {
    grad_in.fill(0.0);
    let p = g.pixels();
    let np = g.n * p;
    for ci in 0..g.c {
        for ky in 0..3 {
            for kx in 0..3 {
                let row = &cols[((ci * 3 + ky) * 3 + kx) * np..][..np];
                for ni in 0..g.n {
                    let plane = &mut grad_in[(ni * g.c + ci) * g.h * g.w..][..g.h * g.w];
                    let src = &row[ni * p..(ni + 1) * p];
                    for oy in 0..g.ho {
                        let Some(iy) = source_index(oy, ky, g.stride, g.h) else {
                            continue;
                        };
                        let srow = &src[oy * g.wo..(oy + 1) * g.wo];
                        let drow = &mut plane[iy * g.w..(iy + 1) * g.w];
                        if g.stride == 1 {
                            shifted_add(drow, srow, kx);
                        } else {
                            for (ox, &s) in srow.iter().enumerate() {
                                if let Some(ix) = source_index(ox, kx, g.stride, g.w) {
                                    drow[ix] += s;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
