//! Frozen [`Linear`] layers packed once for inference, on `srpo-compute`'s panel GEMM (one
//! run-time dispatch for every kernel of the workspace), over `[features, batch]` matrices.

use srpo_compute::Kernel;
pub use srpo_compute::panel::Epilogue;
use srpo_compute::panel::PanelLinear;

use crate::Mat;
use crate::weights::Linear;

/// A frozen [`Linear`] in panel layout, for the fastest kernel this CPU runs.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedLinear(PanelLinear);

impl PackedLinear {
    /// Packs `l`'s current weights.
    pub fn new(l: &Linear) -> Self {
        Self::with_kernel(l, Kernel::best())
    }

    fn with_kernel(l: &Linear, kernel: Kernel) -> Self {
        PackedLinear(PanelLinear::pack(
            kernel,
            (l.out_dim, l.in_dim),
            |r, c| l.weight[r * l.in_dim + c],
            &l.bias,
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

    /// `y = epi(W x + b)`.
    pub fn run(&self, x: &Mat, y: &mut Mat, epi: Epilogue) {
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

    #[test]
    fn packed_equals_the_plain_product_for_every_shape_and_kernel() {
        for (m, k, n) in [
            (1, 3, 1),
            (16, 8, 6),
            (17, 5, 7),
            (40, 33, 13),
            (6, 256, 64),
        ] {
            let l = Linear {
                out_dim: m,
                in_dim: k,
                weight: (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect(),
                bias: (0..m).map(|i| (i as f32 * 0.11).cos()).collect(),
            };
            let x = Mat::from_fn(k, n, |i, j| ((i * 3 + j * 7) as f32 * 0.05).cos());
            let want = Mat::from_fn(m, n, |r, j| {
                (0..k).map(|c| l.weight[r * k + c] * x[(c, j)]).sum::<f32>() + l.bias[r]
            });
            for kernel in Kernel::available() {
                let packed = PackedLinear::with_kernel(&l, kernel);
                let mut y = Mat::from_element(m, n, 0.5);
                packed.forward_into(&x, &mut y);
                let mut z = Mat::from_element(m, n, 0.5);
                packed.forward_add(&x, &mut z);
                for ((a, b), c) in y.iter().zip(want.iter()).zip(z.iter()) {
                    assert!(
                        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "{m}x{k}x{n} {kernel}"
                    );
                    assert!(
                        (c - 0.5 - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "add {kernel}"
                    );
                }
            }
        }
    }
}
