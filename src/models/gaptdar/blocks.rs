//! GaPT-DAR's small learned blocks: the plain linear stack (θ regressor, direct3d head), the voting MLP of one
//! stream (§4.2) and the depth regressor (§4.4).

use candle_core::{Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Init, VarBuilder};

use crate::nn::ops;
use crate::nn::point::{MlpOrder, SharedMlp};
use crate::Result;

/// A plain linear stack (ReLU between layers, none after the last), on rows of a (B, C) tensor: the θ regressor
/// and the direct3d head see one row per sample, too few for BatchNorm statistics.
#[derive(Debug, Clone)]
pub(super) struct PlainMlp {
    layers: Vec<(Tensor, Tensor)>,
}

impl PlainMlp {
    /// `zero_last`: the last layer starts at zero (θ = 0 is the identity warp).
    pub(super) fn new(channels: &[usize], zero_last: bool, vb: VarBuilder) -> Result<Self> {
        let n = channels.len() - 1;
        let mut layers = Vec::with_capacity(n);
        for i in 0..n {
            let (cin, cout) = (channels[i], channels[i + 1]);
            let vb = vb.pp(format!("layers.{i}"));
            let bound = 1.0 / (cin as f64).sqrt();
            let init = if zero_last && i == n - 1 {
                Init::Const(0.0)
            } else {
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                }
            };
            layers.push((
                vb.get_with_hints((cout, cin), "weight", init)?,
                vb.get_with_hints(cout, "bias", Init::Const(0.0))?,
            ));
        }
        Ok(Self { layers })
    }

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let c = *dims.last().unwrap_or(&0);
        // (..., C) -> (P, C)
        let mut h = x.reshape(((), c))?;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = ops::add_bias(&h.matmul(&w.t()?)?, b)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        let mut out = dims;
        *out.last_mut().unwrap_or(&mut 0) = h.dim(1)?;
        Ok(h.reshape(out)?)
    }
}

/// The voting MLP of one stream: a per-point layer, the max-pooled global feature joined to every point, two
/// more layers → `V_i ∈ R⁷`. The global join lets a point regress its offset to a pivot it cannot see.
#[derive(Debug, Clone)]
pub(super) struct VoteNet {
    local: SharedMlp,
    head: SharedMlp,
}

impl VoteNet {
    /// `zero_init`: the last layer starts at zero, so that fresh votes are the prior normal, a zero offset and a
    /// 0.5 heat ([`super::Config::vote_zero_init`]).
    pub(super) fn new(
        cin: usize,
        [h1, h2]: [usize; 2],
        zero_init: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let channels = [2 * h1, h2, 7];
        let head = if zero_init {
            SharedMlp::new_zero_last(&channels, MlpOrder::BnRelu, vb.pp("head"))?
        } else {
            SharedMlp::new(&channels, MlpOrder::BnRelu, true, vb.pp("head"))?
        };
        Ok(Self {
            local: SharedMlp::new(&[cin, h1], MlpOrder::BnRelu, false, vb.pp("local"))?,
            head,
        })
    }

    /// (B, N, cin) → raw votes (B, N, 7).
    pub(super) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let n = x.dim(1)?;
        let local = self.local.forward_t(x, train)?;
        let global = ops::expand_points(&ops::max_points(&local)?, n)?;
        self.head
            .forward_t(&Tensor::cat(&[&local, &global], 2)?, train)
    }
}

/// The depth regressor: three 3 × 3 convolutions (ReLU between) over the splatted grid → one depth channel.
#[derive(Debug, Clone)]
pub(super) struct DepthNet {
    convs: Vec<(Conv2d, Tensor)>,
}

impl DepthNet {
    pub(super) fn new(cin: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let widths = [cin, hidden, hidden, 1];
        let mut convs = Vec::new();
        for i in 0..3 {
            let vb = vb.pp(format!("conv{i}"));
            // Bias added with a ones-product (nn::ops) rather than candle's broadcast, whose backward is slow.
            let conv = candle_nn::conv2d_no_bias(widths[i], widths[i + 1], 3, cfg, vb.clone())?;
            let bias = vb.get_with_hints(widths[i + 1], "bias", Init::Const(0.0))?;
            convs.push((conv, bias));
        }
        Ok(Self { convs })
    }

    /// (B, cin, H, W) → (B, 1, H, W).
    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, (conv, bias)) in self.convs.iter().enumerate() {
            h = ops::channel_affine(&conv.forward(&h)?, None, Some(bias))?;
            if i + 1 < self.convs.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}
