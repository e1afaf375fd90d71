//! Element-wise activations (ReLU, tanh, Mish, identity) and their derivatives.

use srpo_model_format::Activation;

use crate::tensor::Mat;

/// Applies `act` to every element of the pre-activation `x`.
pub fn activation_forward(act: Activation, x: &Mat) -> Mat {
    x.map(|v| act.apply(v))
}

/// `dx = dy ⊙ act'(x)` for the pre-activation `x` of the forward pass.
pub fn activation_backward(act: Activation, x: &Mat, dy: &Mat) -> Mat {
    x.zip_map(dy, |x, g| g * derivative(act, x))
}

fn derivative(act: Activation, x: f32) -> f32 {
    match act {
        Activation::Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        Activation::Tanh => {
            let t = x.tanh();
            1.0 - t * t
        }
        // d/dx x·tanh(sp(x)) = tanh(sp) + x·(1 − tanh²(sp))·sigmoid(x), sp' = sigmoid
        Activation::Mish => {
            let sp = if x > 20.0 { x } else { x.exp().ln_1p() };
            let t = sp.tanh();
            let sig = 1.0 / (1.0 + (-x).exp());
            t + x * (1.0 - t * t) * sig
        }
        Activation::Identity => 1.0,
    }
}
