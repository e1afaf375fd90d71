//! Frozen [`Linear`] layers packed once for inference, on `srpo-compute`'s panel GEMM (one
//! run-time dispatch for every kernel of the workspace), over this crate's matrices.

use srpo_compute::Kernel;
use srpo_compute::panel::{Epilogue, PanelLinear};

use crate::layers::Linear;
use crate::tensor::Mat;

/// A frozen [`Linear`] in panel layout, for the fastest kernel this CPU runs.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedLinear(PanelLinear);

impl PackedLinear {
    /// Packs `l`'s current weights.
    pub fn new(l: &Linear) -> Self {
        Self::with_kernel(l, Kernel::best())
    }

    fn with_kernel(l: &Linear, kernel: Kernel) -> Self {
        let w = &l.w.value;
        PackedLinear(PanelLinear::pack(
            kernel,
            (l.out_dim(), l.in_dim()),
            |r, c| w[(r, c)],
            l.b.value.as_slice(),
        ))
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.0.out_dim()
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.0.in_dim()
    }

    /// `y = W x + b` for `x [in, n]` into `y [out, n]`.
    pub fn forward_into(&self, x: &Mat, y: &mut Mat) {
        self.run(x, y, Epilogue::Set);
    }

    /// `y += W x + b` (a residual branch).
    pub fn forward_add(&self, x: &Mat, y: &mut Mat) {
        self.run(x, y, Epilogue::Add);
    }

    fn run(&self, x: &Mat, y: &mut Mat, epi: Epilogue) {
        assert!(
            x.ncols() == y.ncols() && y.nrows() == self.out_dim(),
            "packed linear {}x{}: x {}x{}, y {}x{}",
            self.out_dim(),
            self.in_dim(),
            x.nrows(),
            x.ncols(),
            y.nrows(),
            y.ncols()
        );
        self.0.run(x.as_slice(), y.as_mut_slice(), x.ncols(), epi);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn packed_equals_the_plain_layer_for_every_shape_and_kernel() {
        let mut rng = Rng::new(9);
        for (m, k, n) in [
            (1, 3, 1),
            (16, 8, 6),
            (17, 5, 7),
            (40, 33, 13),
            (6, 256, 64),
        ] {
            let l = Linear::init(m, k, &mut rng);
            let x = Mat::from_fn(k, n, |_, _| rng.normal());
            let want = l.forward(&x);
            for kernel in Kernel::available() {
                let packed = PackedLinear::with_kernel(&l, kernel);
                let mut y = Mat::from_element(m, n, 0.5);
                packed.forward_into(&x, &mut y);
                let mut z = Mat::from_element(m, n, 0.5);
                packed.forward_add(&x, &mut z);
                for ((a, b), c) in y.iter().zip(want.iter()).zip(z.iter()) {
                    assert!(
                        (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "{m}x{k}x{n} {kernel}"
                    );
                    assert!(
                        (c - 0.5 - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "add {kernel}"
                    );
                }
            }
        }
    }
}
