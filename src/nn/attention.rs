//! GarmentTracking's inter-frame fusion transformer blocks (`networks/transformer.py`,
//! `networks/multihead_attention.py`): PCT-style offset attention with cosine-similarity scores, the FFN, the
//! learned positional embedding, and encoder/decoder layers whose self-attention shares one set of weights.
//!
//! All norms here are written with plain ops (candle's fused LayerNorm has no backward).

use std::sync::{Arc, Mutex};

use candle_core::{ModuleT, Tensor, D};
use candle_nn::{Init, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::batch_norm::batch_norm_rows;
use super::ops::{add_bias, exp_affine, expand_points, mean_points, mul_channels};
use crate::{Error, Result};

fn linear_w(cin: usize, cout: usize, std: f64, name: &str, vb: &VarBuilder) -> Result<Tensor> {
    Ok(vb.get_with_hints(
        (cout, cin),
        name,
        Init::Randn {
            mean: 0.0,
            stdev: std,
        },
    )?)
}

/// `x @ wᵀ` on (B, N, C), as one (B·N, C) product.
fn apply(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    // (B, N, C) -> (B·N, C) -> (B, N, O)
    Ok(x.reshape((b * n, c))?
        .matmul(&w.t()?)?
        .reshape((b, n, w.dim(0)?))?)
}

/// L2 normalisation along the last axis (`x / max(‖x‖, 1e-12)`, torch's `F.normalize`).
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(1e-12)?;
    Ok(x.broadcast_div(&n)?)
}

/// LayerNorm over the last axis, with affine `weight`/`bias` (differentiable, unlike `candle_nn::LayerNorm`).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let xn = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    add_bias(&mul_channels(&xn, weight)?, bias)
}

/// InstanceNorm1d without affine over (B, N, C): each channel normalised over the N points of its sample.
pub fn instance_norm_points(x: &Tensor, eps: f64) -> Result<Tensor> {
    let n = x.dim(1)?;
    let xc = (x - expand_points(&mean_points(x)?, n)?)?;
    let inv_std = (mean_points(&xc.sqr()?)? + eps)?.sqrt()?.recip()?;
    Ok((xc * expand_points(&inv_std, n)?)?)
}

/// Dropout with its own seeded generator, so that training runs are reproducible.
#[derive(Debug, Clone)]
pub struct SeededDropout {
    p: f64,
    rng: Arc<Mutex<ChaCha8Rng>>,
}

impl SeededDropout {
    /// Drop probability `p` in [0, 1), generator seeded with `seed`.
    pub fn new(p: f64, seed: u64) -> Result<Self> {
        if !(0.0..1.0).contains(&p) {
            return Err(Error::Config(format!("dropout must be in [0, 1), got {p}")));
        }
        Ok(Self {
            p,
            rng: Arc::new(Mutex::new(ChaCha8Rng::seed_from_u64(seed))),
        })
    }
    /// Identity unless `train`; then zeroes each element with probability p and scales by 1/(1 − p).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.p == 0.0 {
            return Ok(x.clone());
        }
        let n = x.elem_count();
        let keep = 1.0 / (1.0 - self.p);
        let mask: Vec<f32> = {
            let mut g = self.rng.lock().unwrap_or_else(|e| e.into_inner());
            (0..n)
                .map(|_| {
                    if g.random::<f64>() < self.p {
                        0.0
                    } else {
                        keep as f32
                    }
                })
                .collect()
        };
        let mask = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
        Ok((x * mask)?)
    }
}

/// The offset-attention unit (`RelationUnit`): `Q = l2norm(W_q q)`, `K = l2norm(W_k k)`, `A = softmax_keys(Q Kᵀ)`,
/// `A ← A / (1e-9 + Σ_queries A)`, `out = ReLU(W_t (q − A · W_v v))`. Weights `WQ`, `WK`, `WV`, `WT` (d, d), no bias.
/// The scores are multiplied by a temperature before the softmax: 1 upstream (see [`Self::with_temperature`]).
#[derive(Debug, Clone)]
pub struct OffsetAttention {
    wq: Tensor,
    wk: Tensor,
    wv: Tensor,
    wt: Tensor,
    temperature: f64,
}

impl OffsetAttention {
    /// Width `d` (keys use the same width, `key_feature_dim = d_model = 64` upstream).
    pub fn new(d: usize, vb: VarBuilder) -> Result<Self> {
        let std = (2.0 / d as f64).sqrt();
        Ok(Self {
            wq: linear_w(d, d, std, "WQ", &vb)?,
            wk: linear_w(d, d, std, "WK", &vb)?,
            wv: linear_w(d, d, std, "WV", &vb)?,
            wt: linear_w(d, d, (1.0 / d as f64).sqrt(), "WT", &vb)?,
            temperature: 1.0,
        })
    }

    /// Softmax over `temperature · cos(q, k)`. With temperature 1 (upstream) the weights of two keys differ by at
    /// most e²; a larger one lets a query attend to the few keys nearest to it.
    pub fn with_temperature(mut self, temperature: f64) -> Self {
        self.temperature = temperature;
        self
    }

    /// query (B, Nq, d), key and value (B, Nk, d) → (B, Nq, d).
    pub fn forward(&self, query: &Tensor, key: &Tensor, value: &Tensor) -> Result<Tensor> {
        let q = l2_normalize(&apply(query, &self.wq)?)?;
        let k = l2_normalize(&apply(key, &self.wk)?)?;
        let v = apply(value, &self.wv)?;
        let (b, nq, nk) = (q.dim(0)?, q.dim(1)?, k.dim(1)?);
        // (B, Nq, Nk): cosine similarities s lie in [−1, 1], so exp(τ(s − 1)) ∈ (0, 1] needs no max shift.
        let s = q.matmul(&k.transpose(1, 2)?.contiguous()?)?;
        let e = exp_affine(&s, self.temperature, -self.temperature)?;
        // Softmax over keys A = E / r with row sums r = E·1 (B, Nq, 1); the second normalisation divides column
        // k by c_k = Σ_q A_qk = (1/r)ᵀE. So A′V = diag(1/r) E (V ⊘ (c + 1e-9)): every N² op is a product.
        let ones = Tensor::ones((b, nk, 1), e.dtype(), e.device())?;
        let inv_r = e.matmul(&ones)?.recip()?;
        let c = inv_r.transpose(1, 2)?.contiguous()?.matmul(&e)?;
        let v_scaled = v.broadcast_div(&(c.transpose(1, 2)? + 1e-9)?)?;
        let av = e.matmul(&v_scaled)?.broadcast_mul(&inv_r)?;
        debug_assert_eq!(av.dims(), &[b, nq, v.dim(2)?]);
        Ok(apply(&(query - av)?, &self.wt)?.relu()?)
    }
}

/// `TransNonlinear`: `LayerNorm(x + Dropout(Lin2(Dropout(ReLU(Lin1(x))))))`; names `linear1`, `linear2`, `norm`.
#[derive(Debug, Clone)]
pub struct TransNonlinear {
    w1: Tensor,
    b1: Tensor,
    w2: Tensor,
    b2: Tensor,
    ln_w: Tensor,
    ln_b: Tensor,
    drop: SeededDropout,
}

impl TransNonlinear {
    /// `d → hidden → d`, dropout `p` seeded with `seed`.
    pub fn new(d: usize, hidden: usize, p: f64, seed: u64, vb: VarBuilder) -> Result<Self> {
        let u1 = 1.0 / (d as f64).sqrt();
        let u2 = 1.0 / (hidden as f64).sqrt();
        let l1 = vb.pp("linear1");
        let l2 = vb.pp("linear2");
        let ln = vb.pp("norm");
        Ok(Self {
            w1: l1.get_with_hints((hidden, d), "weight", Init::Uniform { lo: -u1, up: u1 })?,
            b1: l1.get_with_hints(hidden, "bias", Init::Uniform { lo: -u1, up: u1 })?,
            w2: l2.get_with_hints((d, hidden), "weight", Init::Uniform { lo: -u2, up: u2 })?,
            b2: l2.get_with_hints(d, "bias", Init::Uniform { lo: -u2, up: u2 })?,
            ln_w: ln.get_with_hints(d, "weight", Init::Const(1.0))?,
            ln_b: ln.get_with_hints(d, "bias", Init::Const(0.0))?,
            drop: SeededDropout::new(p, seed)?,
        })
    }
    /// (B, N, d) → (B, N, d).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = add_bias(&apply(x, &self.w1)?, &self.b1)?.relu()?;
        let h = self.drop.forward_t(&h, train)?;
        let h = add_bias(&apply(&h, &self.w2)?, &self.b2)?;
        let h = self.drop.forward_t(&h, train)?;
        layer_norm(&(x + h)?, &self.ln_w, &self.ln_b, 1e-5)
    }
}

/// One attention block = [`OffsetAttention`] followed by [`TransNonlinear`] (the object GarmentTracking shares
/// between the encoder's and the decoder's self-attention).
#[derive(Debug, Clone)]
pub struct AttentionBlock {
    attn: OffsetAttention,
    ffn: TransNonlinear,
}

impl AttentionBlock {
    /// Width `d`, FFN hidden width `hidden`, dropout `p` (seeded).
    pub fn new(d: usize, hidden: usize, p: f64, seed: u64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            attn: OffsetAttention::new(d, vb.clone())?,
            ffn: TransNonlinear::new(d, hidden, p, seed, vb.pp("ffn"))?,
        })
    }
    /// Sets the attention's softmax temperature ([`OffsetAttention::with_temperature`]).
    pub fn with_temperature(mut self, temperature: f64) -> Self {
        self.attn = self.attn.with_temperature(temperature);
        self
    }
    /// (B, Nq, d) × (B, Nk, d) → (B, Nq, d).
    pub fn forward_t(&self, q: &Tensor, k: &Tensor, v: &Tensor, train: bool) -> Result<Tensor> {
        self.ffn.forward_t(&self.attn.forward(q, k, v)?, train)
    }
}

/// `PositionEmbeddingLearned`: Conv1d(in → d, k1) → BN1d → ReLU → Conv1d(d → d, k1) on (B, N, in) positions.
#[derive(Debug, Clone)]
pub struct PositionEmbedding {
    w1: Tensor,
    b1: Tensor,
    bn: candle_nn::BatchNorm,
    w2: Tensor,
    b2: Tensor,
}

impl PositionEmbedding {
    /// Input dimension `cin` (3 for xyz, 6 for xyz + previous NOCS), width `d`; names `position_embedding_head.{0,1,3}`.
    pub fn new(cin: usize, d: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("position_embedding_head");
        let u1 = 1.0 / (cin as f64).sqrt();
        let u2 = 1.0 / (d as f64).sqrt();
        Ok(Self {
            w1: vb
                .pp("0")
                .get_with_hints((d, cin), "weight", Init::Uniform { lo: -u1, up: u1 })?,
            b1: vb
                .pp("0")
                .get_with_hints(d, "bias", Init::Uniform { lo: -u1, up: u1 })?,
            bn: candle_nn::batch_norm(d, 1e-5, vb.pp("1"))?,
            w2: vb
                .pp("3")
                .get_with_hints((d, d), "weight", Init::Uniform { lo: -u2, up: u2 })?,
            b2: vb
                .pp("3")
                .get_with_hints(d, "bias", Init::Uniform { lo: -u2, up: u2 })?,
        })
    }
    /// (B, N, cin) → (B, N, d).
    pub fn forward_t(&self, pos: &Tensor, train: bool) -> Result<Tensor> {
        let h = add_bias(&apply(pos, &self.w1)?, &self.b1)?;
        let h = if train {
            // BN1d over channels, statistics over B·N: the (B·N, d) rows in one fused op
            let (b, n, d) = h.dims3()?;
            batch_norm_rows(&self.bn, &h.reshape((b * n, d))?, true, true)?.reshape((b, n, d))?
        } else {
            // (B, N, d) -> (B, d, N)
            let h = self
                .bn
                .forward_t(&h.transpose(1, 2)?.contiguous()?, train)?
                .relu()?;
            h.transpose(1, 2)?
        };
        add_bias(&apply(&h, &self.w2)?, &self.b2)
    }
}

/// Encoder layer: `h = f + PE(pos)`; `f ← ReLU(InstanceNorm(f + SelfAttn(h, h, h)))`.
#[derive(Debug, Clone)]
pub struct EncoderLayer {
    pos: PositionEmbedding,
}

impl EncoderLayer {
    /// Positional embedding of `pos_dim` inputs (6 upstream: xyz + previous NOCS).
    pub fn new(pos_dim: usize, d: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            pos: PositionEmbedding::new(pos_dim, d, vb.pp("self_posembed"))?,
        })
    }
    /// `self_attn` is the shared block; f (B, N, d), pos (B, N, pos_dim).
    pub fn forward_t(
        &self,
        self_attn: &AttentionBlock,
        f: &Tensor,
        pos: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let h = (f + self.pos.forward_t(pos, train)?)?;
        let a = self_attn.forward_t(&h, &h, &h, train)?;
        Ok(instance_norm_points(&(f + a)?, 1e-5)?.relu()?)
    }
}

/// Decoder layer: self-attention on the search side (shared block, own positional embedding), then
/// cross-attention (own block) with key = value = the encoded template; residual + InstanceNorm + ReLU after each.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    pos: PositionEmbedding,
    cross: AttentionBlock,
}

impl DecoderLayer {
    /// Positional embedding of `pos_dim` inputs (3 upstream: xyz), width `d`, FFN hidden `hidden`.
    pub fn new(
        pos_dim: usize,
        d: usize,
        hidden: usize,
        p: f64,
        seed: u64,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            pos: PositionEmbedding::new(pos_dim, d, vb.pp("self_posembed"))?,
            cross: AttentionBlock::new(d, hidden, p, seed, vb.pp("cross_attn"))?,
        })
    }
    /// search (B, Ns, d) at `pos` (B, Ns, pos_dim), memory (B, Nt, d) → (B, Ns, d).
    pub fn forward_t(
        &self,
        self_attn: &AttentionBlock,
        search: &Tensor,
        pos: &Tensor,
        memory: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let h = (search + self.pos.forward_t(pos, train)?)?;
        let a = self_attn.forward_t(&h, &h, &h, train)?;
        let s = instance_norm_points(&(search + a)?, 1e-5)?.relu()?;
        let c = self.cross.forward_t(&s, memory, memory, train)?;
        Ok(instance_norm_points(&(s + c)?, 1e-5)?.relu()?)
    }
}

/// The one-encoder, one-decoder fusion transformer with shared self-attention (`TransformerSiamese`).
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use gaptdar::nn::attention::FusionTransformer;
/// let vm = VarMap::new();
/// let t = FusionTransformer::new(16, 16, 0.1, 0, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
/// let f1 = Tensor::zeros((1, 50, 16), DType::F32, &Device::Cpu).unwrap();
/// let p1 = Tensor::zeros((1, 50, 6), DType::F32, &Device::Cpu).unwrap();
/// let f2 = Tensor::zeros((1, 40, 16), DType::F32, &Device::Cpu).unwrap();
/// let p2 = Tensor::zeros((1, 40, 3), DType::F32, &Device::Cpu).unwrap();
/// assert_eq!(t.forward_t(&f1, &p1, &f2, &p2, false).unwrap().dims(), &[1, 40, 16]);
/// ```
#[derive(Debug, Clone)]
pub struct FusionTransformer {
    self_attn: AttentionBlock,
    encoder: EncoderLayer,
    decoder: DecoderLayer,
}

impl FusionTransformer {
    /// Width `d` (64 upstream), FFN hidden `hidden` (64), dropout `p` (0.1), dropout seed; template positions
    /// 6-D (xyz + previous NOCS), search positions 3-D (xyz), as upstream.
    pub fn new(d: usize, hidden: usize, p: f64, seed: u64, vb: VarBuilder) -> Result<Self> {
        Self::with_pos_dims(d, hidden, p, seed, [6, 3], vb)
    }
    /// As [`Self::new`] with the template and search position widths given.
    pub fn with_pos_dims(
        d: usize,
        hidden: usize,
        p: f64,
        seed: u64,
        [template_pos, search_pos]: [usize; 2],
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            self_attn: AttentionBlock::new(d, hidden, p, seed, vb.pp("self_attn"))?,
            encoder: EncoderLayer::new(template_pos, d, vb.pp("encoder"))?,
            decoder: DecoderLayer::new(
                search_pos,
                d,
                hidden,
                p,
                seed.wrapping_add(1),
                vb.pp("decoder"),
            )?,
        })
    }
    /// Sets the softmax temperature of all three attentions (1 upstream).
    pub fn with_temperature(mut self, temperature: f64) -> Self {
        self.self_attn = self.self_attn.with_temperature(temperature);
        self.decoder.cross = self.decoder.cross.with_temperature(temperature);
        self
    }
    /// Template features/positions (frame k, pos 6-D) and search features/positions (frame k+1, 3-D) → fused
    /// search features.
    pub fn forward_t(
        &self,
        template: &Tensor,
        template_pos: &Tensor,
        search: &Tensor,
        search_pos: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let mem = self
            .encoder
            .forward_t(&self.self_attn, template, template_pos, train)?;
        self.decoder
            .forward_t(&self.self_attn, search, search_pos, &mem, train)
    }
}
