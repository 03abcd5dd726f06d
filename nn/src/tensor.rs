/// A dense f32 tensor, row-major. Images are NCHW: `shape` is always
/// `[N, C, H, W]`; `layout` says how their elements are ordered in `data`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Tensor {
    /// The dimensions, outermost first (images: `[N, C, H, W]`, whatever
    /// the layout).
    pub shape: Vec<usize>,
    /// The elements; `data.len()` is the product of `shape`.
    pub data: Vec<f32>,
    /// The order of a 4-D tensor's elements (row-major for every other).
    pub layout: Layout,
}

/// The element order of an image tensor `[N, C, H, W]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Layout {
    /// Row-major over `[N, C, H, W]`: what every constructor makes, what
    /// the faer layers take and give.
    #[default]
    Nchw,
    /// Row-major over `[N, H, W, C]`: what the oneDNN convolutions give
    /// (channels innermost, so no conversion sits between them and the
    /// norms and activations that follow).
    Nhwc,
}

impl Tensor {
    /// The empty tensor (what `Tensor::default()` gives, as a constant).
    pub const EMPTY: Tensor = Tensor {
        shape: Vec::new(),
        data: Vec::new(),
        layout: Layout::Nchw,
    };

    /// A tensor of zeros.
    pub fn zeros(shape: impl Into<Vec<usize>>) -> Self {
        let shape = shape.into();
        let len = shape.iter().product();
        Tensor {
            shape,
            data: vec![0.0; len],
            layout: Layout::Nchw,
        }
    }

    /// A tensor over `data`; panics if its length is not the product of `shape`.
    pub fn from_vec(shape: impl Into<Vec<usize>>, data: Vec<f32>) -> Self {
        let shape = shape.into();
        let len: usize = shape.iter().product();
        assert_eq!(
            len,
            data.len(),
            "Tensor::from_vec: shape {shape:?} needs {len} elements, got {}",
            data.len()
        );
        Tensor {
            shape,
            data,
            layout: Layout::Nchw,
        }
    }

    /// The number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Changes the shape, keeping the elements; panics if the element count differs.
    pub fn reshape(&mut self, shape: &[usize]) {
        let len: usize = shape.iter().product();
        assert_eq!(
            len,
            self.data.len(),
            "Tensor::reshape: {:?} -> {shape:?} changes the element count",
            self.shape
        );
        self.shape.clear();
        self.shape.extend_from_slice(shape);
    }

    /// Gives the tensor `shape`, reusing its allocation when it is large
    /// enough. The elements are unspecified afterwards (old values or zeros).
    pub fn resize(&mut self, shape: &[usize]) {
        let len: usize = shape.iter().product();
        if self.shape != shape {
            self.shape.clear();
            self.shape.extend_from_slice(shape);
        }
        self.data.resize(len, 0.0);
    }

    /// Copies shape, elements and layout from `other`, reusing the allocation.
    pub fn copy_from(&mut self, other: &Tensor) {
        self.resize(&other.shape);
        self.data.copy_from_slice(&other.data);
        self.layout = other.layout;
    }

    /// This tensor with its elements in NCHW order (a copy).
    pub fn to_nchw(&self) -> Tensor {
        self.to_layout(Layout::Nchw)
    }

    /// This tensor with its elements in `layout` (a copy; a tensor that is
    /// not 4-D is only ever NCHW).
    pub fn to_layout(&self, layout: Layout) -> Tensor {
        let mut t = Tensor::default();
        t.copy_from(self);
        if self.layout != layout {
            let &[n, c, h, w] = self.shape.as_slice() else {
                panic!("only a 4-D tensor has an NHWC layout, got {:?}", self.shape);
            };
            match layout {
                Layout::Nchw => permute(&self.data, &mut t.data, n, h * w, c),
                Layout::Nhwc => permute(&self.data, &mut t.data, n, c, h * w),
            }
            t.layout = layout;
        }
        t
    }

    /// Sets every element to `value`.
    pub fn fill(&mut self, value: f32) {
        self.data.fill(value);
    }

    /// The product of all dimensions but the last (1 for a 0-D or 1-D tensor).
    pub fn rows(&self) -> usize {
        match self.shape.split_last() {
            Some((_, lead)) => lead.iter().product(),
            None => 1,
        }
    }

    /// The last dimension (1 for a 0-D tensor).
    pub fn cols(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }
}

/// `dst[s][j][i] = src[s][i][j]` for `n` samples of `a x b` matrices: NCHW
/// to NHWC with `(a, b) = (C, H*W)`, NHWC to NCHW with `(H*W, C)`.
pub(crate) fn permute(src: &[f32], dst: &mut [f32], n: usize, a: usize, b: usize) {
    for (s, d) in src
        .chunks_exact(a * b)
        .zip(dst.chunks_exact_mut(a * b))
        .take(n)
    {
        // Each destination row is a strided column of the source (no index
        // checks in the loop).
        for (j, row) in d.chunks_exact_mut(a).enumerate() {
            for (v, &x) in row.iter_mut().zip(s[j..].iter().step_by(b)) {
                *v = x;
            }
        }
    }
}

/// A batch of 8-bit images `[N, H, W, C]` (row-major, channels innermost,
/// as a renderer writes RGB frames; `C = 3k` for `k` stacked frames) that a
/// network reads as `x / 255`, in `[0, 1]`.
///
/// [`crate::Module::forward_pixels`] and [`crate::Module::infer_pixels`]
/// take them: on oneDNN a first convolution converts them straight into
/// the type and layout its primitive reads (bf16 NHWC), with no f32 copy
/// between; elsewhere they become an f32 tensor ([`Pixels::to_tensor`]).
#[derive(Clone, Copy, Debug)]
pub struct Pixels<'a> {
    /// `n * h * w * c` bytes.
    pub data: &'a [u8],
    /// Images.
    pub n: usize,
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels.
    pub c: usize,
}

impl<'a> Pixels<'a> {
    /// `n` images of `h x w x c` in `data`.
    ///
    /// # Panics
    /// When `data` does not hold exactly that many bytes.
    pub fn new(data: &'a [u8], n: usize, h: usize, w: usize, c: usize) -> Self {
        assert_eq!(
            data.len(),
            n * h * w * c,
            "pixels: expected {n} images of {h}x{w}x{c} bytes, got {} bytes",
            data.len()
        );
        Pixels { data, n, h, w, c }
    }

    /// Images `first .. first + count`.
    pub fn images(&self, first: usize, count: usize) -> Pixels<'a> {
        assert!(first + count <= self.n, "pixels: images out of range");
        let per = self.h * self.w * self.c;
        Pixels {
            data: &self.data[first * per..(first + count) * per],
            n: count,
            ..*self
        }
    }

    /// The tensor shape `[N, C, H, W]`.
    pub fn shape(&self) -> [usize; 4] {
        [self.n, self.c, self.h, self.w]
    }

    /// The images as an f32 tensor `[N, C, H, W]` in `[0, 1]`, in the
    /// layout the current backend's convolutions read: NHWC (the bytes'
    /// own order) on oneDNN, NCHW on faer. Reuses `out`'s allocation.
    pub fn to_tensor(&self, out: &mut Tensor) {
        out.resize(&self.shape());
        if crate::onednn::active().is_some() {
            out.layout = Layout::Nhwc;
            crate::kernels::bytes_to_unit(self.data, &mut out.data);
            return;
        }
        out.layout = Layout::Nchw;
        const SCALE: f32 = 1.0 / 255.0;
        let (plane, c) = (self.h * self.w, self.c);
        for (image, dst) in self
            .data
            .chunks_exact(plane * c)
            .zip(out.data.chunks_exact_mut(plane * c))
        {
            for (i, px) in image.chunks_exact(c).enumerate() {
                for (ch, &v) in px.iter().enumerate() {
                    dst[ch * plane + i] = f32::from(v) * SCALE;
                }
            }
        }
    }
}
