//! PPO's two networks on candle: the policy (the paper's gated dilated CNN, exactly the
//! policy library's layout and forward pass) with a state-independent log-std, and a value
//! network of the same kind with a linear head to one output.
//!
//! All trainable numbers live in ONE flat f32 vector laid out as
//! `[policy network (rally_policy layout order) | log_std (8) | value network]`, so the
//! policy part is directly a Rally blob's flat vector, and the gradient is one flat vector
//! for clipping, Adam and checkpoints. Each tensor is a `narrow` + `reshape` of that
//! vector, so candle's autodiff routes every gradient back into it.
//!
//! A convolution with kernel 2 and dilation d over time is, for output step t,
//! `W[:, :, 0] x[t] + W[:, :, 1] x[t + d] + b` (PyTorch's cross-correlation, tap 0 the
//! older step), computed as one matmul of `[x[t], x[t + d]]` with the kernel laid out
//! `[2 * in, out]`.

use candle_core::{D, DType, Device, Tensor, Var};

use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::arch::{DILATIONS, KERNEL_SIZE, TensorSpec};
use rally_policy::{Architecture, CnnSpec, HISTORY_LEN};

/// Why a model operation failed.
#[derive(Debug)]
pub enum ModelError {
    /// A candle tensor operation failed (shown as the first line of its message).
    Candle(candle_core::Error),
    /// The loss's gradient has no entry for the flat parameters.
    NoGradient,
}

impl std::fmt::Display for ModelError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelError::Candle(e) => {
                let text = e.to_string();
                f.write_str(text.lines().next().unwrap_or("candle error"))
            }
            ModelError::NoGradient => f.write_str("the loss does not depend on the parameters"),
        }
    }
}

impl std::error::Error for ModelError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ModelError::Candle(e) => Some(e),
            ModelError::NoGradient => None,
        }
    }
}

impl From<candle_core::Error> for ModelError {
    fn from(e: candle_core::Error) -> Self {
        ModelError::Candle(e)
    }
}

/// Where each network sits in the flat vector.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// The policy network's architecture.
    pub policy: CnnSpec,
    /// The value network's convolutions (its head is replaced by a linear one to one output).
    pub value: CnnSpec,
    /// The policy network's tensors, offsets from the start of the flat vector.
    pub policy_tensors: Vec<TensorSpec>,
    /// The value network's tensors, offsets from `value_offset`.
    pub value_tensors: Vec<TensorSpec>,
    /// Length of the policy network (the blob's flat vector).
    pub policy_len: usize,
    /// Offset of the 8 log-stds.
    pub log_std_offset: usize,
    /// Offset of the value network.
    pub value_offset: usize,
    /// Length of the whole flat vector.
    pub total: usize,
}

impl Layout {
    /// The layout of a policy network `policy` and a value network `value`.
    pub fn new(policy: CnnSpec, value: CnnSpec) -> Self {
        let policy_tensors = Architecture::Cnn(policy).layout();
        let policy_len: usize = policy_tensors.iter().map(TensorSpec::len).sum();
        let log_std_offset = policy_len;
        let value_offset = policy_len + JOINT_COUNT;
        // The value network: the same convolutions, then `head` (channels[2] -> 1, no tanh).
        let mut value_tensors: Vec<TensorSpec> = Architecture::Cnn(value)
            .layout()
            .into_iter()
            .filter(|t| !t.name.starts_with("head."))
            .collect();
        let mut offset: usize = value_tensors.iter().map(TensorSpec::len).sum();
        for (name, shape) in [
            ("head.weight", vec![1, value.channels()[2]]),
            ("head.bias", vec![1]),
        ] {
            let spec = TensorSpec {
                name: name.into(),
                shape,
                offset,
            };
            offset += spec.len();
            value_tensors.push(spec);
        }
        Self {
            policy,
            value,
            policy_tensors,
            value_tensors,
            policy_len,
            log_std_offset,
            value_offset,
            total: value_offset + offset,
        }
    }

    /// Length of the value network's part.
    pub fn value_len(&self) -> usize {
        self.total - self.value_offset
    }
}

/// One network's tensors as views of the flat parameter tensor.
struct Net<'a> {
    spec: CnnSpec,
    tensors: &'a [TensorSpec],
    base: usize,
}

impl Net<'_> {
    fn tensor(&self, flat: &Tensor, name: &str) -> candle_core::Result<Option<Tensor>> {
        let Some(t) = self.tensors.iter().find(|t| t.name == name) else {
            return Ok(None);
        };
        Ok(Some(
            flat.narrow(0, self.base + t.offset, t.len())?
                .reshape(t.shape.as_slice())?,
        ))
    }

    fn required(&self, flat: &Tensor, name: &str) -> candle_core::Result<Tensor> {
        self.tensor(flat, name)?
            .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {name}")))
    }

    /// One gated (or plain tanh) dilated convolution: x [B, T, Cin] -> [B, T - d, Cout].
    fn conv(
        &self,
        flat: &Tensor,
        x: &Tensor,
        number: usize,
        dilation: usize,
        gated: bool,
    ) -> candle_core::Result<Tensor> {
        let (batch, steps, cin) = x.dims3()?;
        let out_steps = steps - dilation;
        let older = x.narrow(1, 0, out_steps)?;
        let newer = x.narrow(1, dilation, out_steps)?;
        let taps = Tensor::cat(&[&older, &newer], 2)?.reshape((batch * out_steps, 2 * cin))?;
        let part = |which: &str| -> candle_core::Result<Tensor> {
            let w = self.required(flat, &format!("conv{number}.{which}.weight"))?;
            let b = self.required(flat, &format!("conv{number}.{which}.bias"))?;
            let cout = w.dims3()?.0;
            // [out, in, 2] -> [2, in, out] -> [2 * in, out]: row k * in + c is w[:, c, k].
            let w = w
                .permute((2, 1, 0))?
                .contiguous()?
                .reshape((KERNEL_SIZE * cin, cout))?;
            taps.matmul(&w)?.broadcast_add(&b)
        };
        let filter = part("filter")?.tanh()?;
        let y = if gated {
            // sigmoid(g) = (tanh(g / 2) + 1) / 2, exactly.
            let gate = ((part("gate")? * 0.5)?.tanh()? + 1.0)? * 0.5;
            (filter * gate?)?
        } else {
            filter
        };
        let cout = y.dim(1)?;
        y.reshape((batch, out_steps, cout))
    }

    /// x [B, 8, 11] -> the last layer's single column [B, channels[2]].
    fn features(&self, flat: &Tensor, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (layer, (&dilation, &gated)) in DILATIONS.iter().zip(&self.spec.gated()).enumerate() {
            h = self.conv(flat, &h, layer + 1, dilation, gated)?;
        }
        let (batch, _, channels) = h.dims3()?;
        h.reshape((batch, channels))
    }

    fn linear(&self, flat: &Tensor, x: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (Some(w), Some(b)) = (
            self.tensor(flat, "head.weight")?,
            self.tensor(flat, "head.bias")?,
        ) else {
            return Ok(None);
        };
        Ok(Some(x.matmul(&w.t()?)?.broadcast_add(&b)?))
    }
}

/// What one forward pass of both networks gives for a batch of windows.
pub struct Forward {
    /// Policy mean actions [B, 8], in [-1, 1].
    pub mean: Tensor,
    /// log-std [8].
    pub log_std: Tensor,
    /// Values [B].
    pub value: Tensor,
}

/// The flat parameters as a candle variable plus the layout.
pub struct Model {
    /// Where each tensor sits in `params`.
    pub layout: Layout,
    /// The flat parameter vector, `layout.total` values.
    pub params: Var,
}

impl Model {
    /// A model with parameters `flat`; panics unless `flat` has `layout.total` values.
    pub fn new(layout: Layout, flat: &[f32]) -> Result<Self, ModelError> {
        assert_eq!(
            flat.len(),
            layout.total,
            "flat vector of the layout's length"
        );
        let params = Var::from_slice(flat, layout.total, &Device::Cpu)?;
        Ok(Self { layout, params })
    }

    /// Replaces the parameters by `flat` (of `layout.total` values).
    pub fn set_flat(&self, flat: &[f32]) -> Result<(), ModelError> {
        let t = Tensor::from_slice(flat, self.layout.total, &Device::Cpu)?;
        Ok(self.params.set(&t)?)
    }

    /// The parameters as a flat vector.
    pub fn flat(&self) -> Result<Vec<f32>, ModelError> {
        Ok(self.params.as_tensor().to_vec1::<f32>()?)
    }

    /// Windows [B, 8, 11] (normalized observations, oldest first) as a tensor.
    pub fn windows(windows: &[f32], batch: usize) -> Result<Tensor, ModelError> {
        Ok(Tensor::from_slice(
            windows,
            (batch, HISTORY_LEN, OBS_LEN),
            &Device::Cpu,
        )?)
    }

    /// Both networks on windows `x` [B, 8, 11].
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Forward> {
        let flat = self.params.as_tensor();
        let layout = &self.layout;
        let policy = Net {
            spec: layout.policy,
            tensors: &layout.policy_tensors,
            base: 0,
        };
        let features = policy.features(flat, x)?;
        // The policy library's head is nn.Linear followed by tanh.
        let mean = match policy.linear(flat, &features)? {
            Some(out) => out.tanh()?,
            None => features,
        };
        let value_net = Net {
            spec: layout.value,
            tensors: &layout.value_tensors,
            base: layout.value_offset,
        };
        let value_features = value_net.features(flat, x)?;
        let value = value_net
            .linear(flat, &value_features)?
            .ok_or_else(|| candle_core::Error::Msg("value head".into()))?
            .squeeze(1)?;
        let log_std = flat.narrow(0, layout.log_std_offset, JOINT_COUNT)?;
        Ok(Forward {
            mean,
            log_std,
            value,
        })
    }
}

/// Log-density of `actions` [B, 8] under N(mean, exp(log_std)^2), summed over joints: [B].
pub fn log_prob(mean: &Tensor, log_std: &Tensor, actions: &Tensor) -> candle_core::Result<Tensor> {
    let std = log_std.exp()?;
    let z = actions.sub(mean)?.broadcast_div(&std)?;
    let per_joint =
        ((z.sqr()? * -0.5)?.broadcast_sub(log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
    per_joint.sum(D::Minus1)
}

/// Entropy of the diagonal Gaussian (a scalar: it does not depend on the state).
pub fn entropy(log_std: &Tensor) -> candle_core::Result<Tensor> {
    log_std.sum_all()? + JOINT_COUNT as f64 * (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln())
}

/// The minibatch data of one loss evaluation.
pub struct MinibatchTensors {
    /// Normalized observation windows [B, 8, 11].
    pub windows: Tensor,
    /// Actions taken [B, 8], as sampled (before any clamp to [-1, 1]).
    pub actions: Tensor,
    /// Log-probabilities of `actions` under the parameters at the start of the update [B].
    pub old_log_prob: Tensor,
    /// Values under the parameters at the start of the update [B].
    pub old_value: Tensor,
    /// GAE advantages [B] (normalized within the minibatch with `ppo.normalize_advantages`).
    pub advantages: Tensor,
    /// Value targets [B]: advantages plus old values.
    pub returns: Tensor,
}

/// The coefficients of the PPO loss.
#[derive(Clone, Copy, Debug)]
pub struct LossCoefficients {
    /// Epsilon of the clipped surrogate: ratios outside [1 - clip, 1 + clip] are clipped.
    pub clip: f64,
    /// Clip of the value change around the old value; `None` for the plain squared error.
    pub value_clip: Option<f64>,
    /// Weight of the value loss in the total.
    pub value_coef: f64,
    /// Weight of the entropy bonus in the total.
    pub entropy_coef: f64,
}

/// Loss parts as numbers, for the log and the tests.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossParts {
    /// policy + value_coef * value - entropy_coef * entropy.
    pub total: f64,
    /// The clipped surrogate loss.
    pub policy: f64,
    /// The value loss, 0.5 mean squared error (or its clipped variant).
    pub value: f64,
    /// Entropy of the Gaussian policy (nats).
    pub entropy: f64,
    /// k3 estimate of KL(old || new) over the minibatch.
    pub approx_kl: f64,
    /// Fraction of the minibatch's ratios outside [1 - clip, 1 + clip].
    pub clip_fraction: f64,
}

/// The PPO loss (CleanRL's form): clipped surrogate `mean(max(-A r, -A clip(r)))`, value
/// loss `0.5 mean((V - R)^2)` (or the clipped variant), minus the entropy bonus.
pub fn loss(
    model: &Model,
    batch: &MinibatchTensors,
    c: LossCoefficients,
) -> candle_core::Result<(Tensor, LossParts)> {
    let out = model.forward(&batch.windows)?;
    let new_log_prob = log_prob(&out.mean, &out.log_std, &batch.actions)?;
    let log_ratio = (&new_log_prob - &batch.old_log_prob)?;
    let ratio = log_ratio.exp()?;
    let pg1 = (batch.advantages.neg()? * &ratio)?;
    let pg2 = (batch.advantages.neg()? * ratio.clamp(1.0 - c.clip, 1.0 + c.clip)?)?;
    let policy_loss = pg1.maximum(&pg2)?.mean_all()?;
    let unclipped = (&out.value - &batch.returns)?.sqr()?;
    let value_loss = match c.value_clip {
        Some(clip) => {
            let clipped_value =
                (&batch.old_value + (&out.value - &batch.old_value)?.clamp(-clip, clip)?)?;
            let clipped = (clipped_value - &batch.returns)?.sqr()?;
            (unclipped.maximum(&clipped)?.mean_all()? * 0.5)?
        }
        None => (unclipped.mean_all()? * 0.5)?,
    };
    let entropy = entropy(&out.log_std)?;
    let total = ((&policy_loss + (&value_loss * c.value_coef)?)? - (&entropy * c.entropy_coef)?)?;
    // Diagnostics: the k3 estimator of KL(old || new) and the share of clipped ratios.
    let approx_kl = ((&ratio - 1.0)? - &log_ratio)?.mean_all()?;
    let clipped = ratio
        .affine(1.0, -1.0)?
        .abs()?
        .gt(c.clip)?
        .to_dtype(DType::F32)?
        .mean_all()?;
    let scalar = |t: &Tensor| -> candle_core::Result<f64> { Ok(f64::from(t.to_scalar::<f32>()?)) };
    let parts = LossParts {
        total: scalar(&total)?,
        policy: scalar(&policy_loss)?,
        value: scalar(&value_loss)?,
        entropy: scalar(&entropy)?,
        approx_kl: scalar(&approx_kl)?,
        clip_fraction: scalar(&clipped)?,
    };
    Ok((total, parts))
}

/// The loss's gradient with respect to the flat parameters.
pub fn gradient(
    model: &Model,
    batch: &MinibatchTensors,
    c: LossCoefficients,
) -> Result<(Vec<f32>, LossParts), ModelError> {
    let (total, parts) = loss(model, batch, c)?;
    let grads = total.backward()?;
    let grad = grads
        .get(model.params.as_tensor())
        .ok_or(ModelError::NoGradient)?
        .to_vec1::<f32>()?;
    Ok((grad, parts))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_candle_error_is_kept_as_the_source() {
        use std::error::Error;
        // 5 values cannot be one [1, 8, 11] window.
        let error = Model::windows(&[0.0; 5], 1).unwrap_err();
        let ModelError::Candle(inner) = &error else {
            panic!("not a candle error: {error:?}")
        };
        let first_line = inner.to_string().lines().next().unwrap().to_string();
        assert_eq!(error.to_string(), first_line);
        assert!(!error.to_string().contains('\n'));
        let source = error.source().expect("the candle error is the source");
        assert!(source.downcast_ref::<candle_core::Error>().is_some());
        assert!(ModelError::NoGradient.source().is_none());
        assert_eq!(
            ModelError::NoGradient.to_string(),
            "the loss does not depend on the parameters"
        );
    }
}
