//! The ensemble network in burn, as batched tensors: layer l holds weights [B, in, out] and biases
//! [B, 1, out], so one batched matmul per layer runs every member at once (inputs [B, N, in]).
//! Each hidden layer is followed by swish (SiLU). A probabilistic network outputs a mean and a
//! soft-bounded log-variance per target; a deterministic one (Vanilla DM) outputs the mean only.

use burn::module::Param;
use burn::prelude::*;
use burn::tensor::activation::softplus;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

#[derive(Module, Debug)]
pub struct EnsembleNet {
    pub weights: Vec<Param<Tensor<3>>>,
    pub biases: Vec<Param<Tensor<3>>>,
    /// Learned upper bound of the log-variance, [1, 1, D] (probabilistic only).
    pub max_logvar: Option<Param<Tensor<3>>>,
    /// Learned lower bound of the log-variance, [1, 1, D] (probabilistic only).
    pub min_logvar: Option<Param<Tensor<3>>>,
    #[module(skip)]
    pub output_dim: usize,
}

/// Shape of an ensemble network.
#[derive(Debug, Clone, PartialEq)]
pub struct NetShape {
    pub members: usize,
    pub input_dim: usize,
    pub hidden: Vec<usize>,
    /// Targets predicted (the mean's width).
    pub output_dim: usize,
    pub probabilistic: bool,
}

impl NetShape {
    /// (in, out) of every layer, the output layer last.
    pub fn layer_dims(&self) -> Vec<(usize, usize)> {
        let mut dims = Vec::new();
        let mut width = self.input_dim;
        for &h in &self.hidden {
            dims.push((width, h));
            width = h;
        }
        let out = if self.probabilistic {
            2 * self.output_dim
        } else {
            self.output_dim
        };
        dims.push((width, out));
        dims
    }

    /// Multiply-adds x2 per input row through the whole network (one member).
    pub fn flops_per_row(&self) -> f64 {
        self.layer_dims()
            .iter()
            .map(|&(i, o)| 2.0 * (i * o) as f64)
            .sum()
    }
}

/// Swish, written as x / (1 + e^-x): measured 2-3x faster in burn than its own `silu`.
pub fn swish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.clone() / (x.neg().exp() + 1.0)
}

impl EnsembleNet {
    /// PETS's initialisation: weights from a normal truncated at 2 std, std = 1 / (2 sqrt(in)),
    /// biases 0; log-variance bounds at the configured starts. Seeded, so runs repeat exactly.
    pub fn init(
        shape: &NetShape,
        max_logvar: f64,
        min_logvar: f64,
        seed: u64,
        device: &Device,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for (fan_in, fan_out) in shape.layer_dims() {
            let std = 1.0 / (2.0 * (fan_in as f64).sqrt());
            let normal = Normal::new(0.0, std).expect("positive std");
            let values: Vec<f32> = (0..shape.members * fan_in * fan_out)
                .map(|_| loop {
                    let v: f64 = normal.sample(&mut rng);
                    if v.abs() <= 2.0 * std {
                        break v as f32;
                    }
                })
                .collect();
            let w = Tensor::<3>::from_data(
                TensorData::new(values, [shape.members, fan_in, fan_out]),
                device,
            );
            weights.push(Param::from_tensor(w));
            biases.push(Param::from_tensor(Tensor::<3>::zeros(
                [shape.members, 1, fan_out],
                device,
            )));
        }
        let bound = |v: f64| {
            Param::from_tensor(Tensor::<3>::full(
                [1, 1, shape.output_dim],
                v as f32,
                device,
            ))
        };
        let (max_logvar, min_logvar) = if shape.probabilistic {
            (Some(bound(max_logvar)), Some(bound(min_logvar)))
        } else {
            (None, None)
        };
        Self {
            weights,
            biases,
            max_logvar,
            min_logvar,
            output_dim: shape.output_dim,
        }
    }

    pub fn members(&self) -> usize {
        self.weights[0].dims()[0]
    }

    pub fn input_dim(&self) -> usize {
        self.weights[0].dims()[1]
    }

    pub fn probabilistic(&self) -> bool {
        self.max_logvar.is_some()
    }

    pub fn shape(&self) -> NetShape {
        NetShape {
            members: self.members(),
            input_dim: self.input_dim(),
            hidden: self.weights[..self.weights.len() - 1]
                .iter()
                .map(|w| w.dims()[2])
                .collect(),
            output_dim: self.output_dim,
            probabilistic: self.probabilistic(),
        }
    }

    /// Normalised inputs [B, N, in] -> (mean [B, N, D], log-variance [B, N, D] if probabilistic),
    /// both in normalised target units.
    pub fn forward(&self, input: Tensor<3>) -> (Tensor<3>, Option<Tensor<3>>) {
        let last = self.weights.len() - 1;
        let mut h = input;
        for (l, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            h = h.matmul(w.val()) + b.val();
            if l < last {
                h = swish(h);
            }
        }
        let d = self.output_dim;
        match (&self.max_logvar, &self.min_logvar) {
            (Some(max), Some(min)) => {
                let mean = h.clone().narrow(2, 0, d);
                let logvar = bound_logvar(h.narrow(2, d, d), max.val(), min.val());
                (mean, Some(logvar))
            }
            _ => (h, None),
        }
    }

    /// Sum over layers of decay_l * ||W_l||^2 / 2 (PETS's per-layer L2 weight decay).
    pub fn weight_decay_loss(&self, decay: &[f64]) -> Tensor<1> {
        let device = self.weights[0].val().device();
        let mut total = Tensor::<1>::zeros([1], &device);
        for (w, &lambda) in self.weights.iter().zip(decay) {
            if lambda > 0.0 {
                total = total + w.val().square().sum().mul_scalar(0.5 * lambda);
            }
        }
        total
    }

    /// Sum of the upper bounds minus sum of the lower bounds (penalised so the bounds stay tight).
    pub fn logvar_bound_spread(&self) -> Option<Tensor<1>> {
        match (&self.max_logvar, &self.min_logvar) {
            (Some(max), Some(min)) => Some(max.val().sum() - min.val().sum()),
            _ => None,
        }
    }
}

/// PETS's soft bounds: lv = max - softplus(max - lv), then lv = min + softplus(lv - min).
pub fn bound_logvar(raw: Tensor<3>, max: Tensor<3>, min: Tensor<3>) -> Tensor<3> {
    let upper = max.clone() - softplus(max - raw, 1.0);
    min.clone() + softplus(upper - min, 1.0)
}

/// Reads a rank-3 float tensor back as (values, dims).
pub fn tensor_values(t: &Tensor<3>) -> (Vec<f32>, [usize; 3]) {
    let dims = t.dims();
    let values = t
        .to_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("float tensor");
    (values, dims)
}
