//! Throwaway (not part of the workspace; decision 0007): burn's forward+backward of the
//! paper's gated CNN policy + value networks with a PPO-like loss, batches 64 and 512, to
//! compare with benches/src/bin/ppo_autodiff.rs (candle). In a crate of its own:
//!
//!     [dependencies]
//!     burn = { version = "0.22.1", default-features = false, features = ["ndarray", "flex", "autodiff", "std"] }
//!
//!     cargo run --release [-- flex]

use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Device;
use burn::tensor::{Distribution, activation};
use std::time::Instant;


#[derive(Module, Debug)]
struct Gated {
    filter: Conv1d,
    gate: Conv1d,
}

impl Gated {
    fn new(cin: usize, cout: usize, d: usize, dev: &Device) -> Self {
        let c = Conv1dConfig::new(cin, cout, 2).with_dilation(d);
        Self { filter: c.init(dev), gate: c.init(dev) }
    }
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        activation::tanh(self.filter.forward(x.clone())) * activation::sigmoid(self.gate.forward(x))
    }
}

#[derive(Module, Debug)]
struct Cnn {
    c1: Gated,
    c2: Gated,
    c3: Gated,
    head: Linear,
}

impl Cnn {
    fn new(ch: [usize; 3], out: usize, dev: &Device) -> Self {
        Self {
            c1: Gated::new(11, ch[0], 1, dev),
            c2: Gated::new(ch[0], ch[1], 2, dev),
            c3: Gated::new(ch[1], ch[2], 4, dev),
            head: LinearConfig::new(ch[2], out).init(dev),
        }
    }
    fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let y = self.c3.forward(self.c2.forward(self.c1.forward(x)));
        let [b, c, _] = y.dims();
        self.head.forward(y.reshape([b, c]))
    }
}

fn main() {
    let backend = std::env::args().nth(1).unwrap_or("ndarray".into());
    let dev = if backend == "flex" { Device::flex().autodiff() } else { Device::ndarray().autodiff() };
    for ch in [[8, 12, 8], [16, 32, 16], [32, 64, 32]] {
        let policy = Cnn::new(ch, 8, &dev);
        let value = Cnn::new(ch, 1, &dev);
        let log_std = Tensor::<1>::zeros([8], &dev).require_grad();
        for batch in [64usize, 512] {
            let x = Tensor::<3>::random([batch, 11, 8], Distribution::Uniform(-1.0, 1.0), &dev);
            let a = Tensor::<2>::random([batch, 8], Distribution::Uniform(-1.0, 1.0), &dev);
            let adv = Tensor::<1>::random([batch], Distribution::Uniform(-1.0, 1.0), &dev);
            let ret = Tensor::<1>::random([batch], Distribution::Uniform(-1.0, 1.0), &dev);
            let step = || {
                let mean = activation::tanh(policy.forward(x.clone()));
                let std = log_std.clone().exp().unsqueeze::<2>();
                let z = (a.clone() - mean) / std;
                let lp = (z.powf_scalar(2.0) * -0.5 - log_std.clone().unsqueeze::<2>()).sum_dim(1).squeeze::<1>();
                let ratio = (lp + 5.0).exp();
                let pg = (adv.clone().neg() * ratio.clone())
                    .max_pair(adv.clone().neg() * ratio.clamp(0.8, 1.2))
                    .mean();
                let v: Tensor<1> = value.forward(x.clone()).squeeze::<1>();
                let vl = (v - ret.clone()).powf_scalar(2.0).mean() * 0.5;
                let loss = pg + vl;
                let grads = loss.backward();
                let g = log_std.grad(&grads);
                std::hint::black_box(g);
            };
            for _ in 0..5 { step(); }
            let t = Instant::now();
            let mut n = 0u64;
            while t.elapsed().as_secs_f64() < 1.0 { step(); n += 1; }
            let per = t.elapsed().as_secs_f64() / n as f64;
            println!("burn {backend} cnn {ch:?} batch {batch}: {:.1} us per forward+backward, {:.0} samples/s", per * 1e6, batch as f64 / per);
        }
    }
}
