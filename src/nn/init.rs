//! Seeded weight initialisation.
//!
//! candle's CPU device cannot be seeded (`Device::set_seed` bails on the CPU), so a network built through
//! `VarBuilder::from_varmap` starts from a new draw on every run, and two training runs of the same command differ
//! (docs/gaptdar.md: which flattening cell a GaPT-DAR run loses followed that draw). [`seeded_var_builder`] builds
//! into a [`VarMap`] like `from_varmap` — same names, same shapes, same [`Init`] distributions, variables shared
//! when a name is asked for twice — but draws every new variable from one ChaCha8 stream of the given seed, in
//! the order the model asks for them. A model built twice with the same seed has bit-identical weights.

use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};

/// The ChaCha8 stream of a seed used for weights, so that the weights and the batch order drawn from the same
/// `--seed` are independent streams.
const WEIGHT_STREAM: u64 = 1;

/// A `VarBuilder` that creates its variables in `varmap`, drawn from `seed` (see the module docs).
///
/// Variables already in `varmap` are returned as they are (their shape is checked), as `from_varmap` does, so
/// loading a checkpoint into the map afterwards (`--resume`) works unchanged.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(WEIGHT_STREAM);
    VarBuilder::from_backend(
        Box::new(SeededVarMap {
            varmap: varmap.clone(),
            rng: Mutex::new(rng),
        }),
        dtype,
        device.clone(),
    )
}

/// The backend behind [`seeded_var_builder`]: a `VarMap` plus the generator that fills its new variables.
struct SeededVarMap {
    varmap: VarMap,
    rng: Mutex<ChaCha8Rng>,
}

impl SeededVarMap {
    /// Values of a new variable of `shape` drawn as `init` describes (candle's `Init::var`, from our stream).
    fn draw(&self, shape: &Shape, init: Init) -> candle_core::Result<Vec<f64>> {
        let n = shape.elem_count();
        let mut rng = self.rng.lock().map_err(|_| {
            candle_core::Error::Msg("the weight generator's lock is poisoned".into())
        })?;
        let uniform = |lo: f64, up: f64, rng: &mut ChaCha8Rng| -> candle_core::Result<Vec<f64>> {
            let d = Uniform::new(lo, up).map_err(|e| {
                candle_core::Error::Msg(format!("uniform init on [{lo}, {up}): {e}"))
            })?;
            Ok((0..n).map(|_| d.sample(rng)).collect())
        };
        let normal = |mean: f64, std: f64, rng: &mut ChaCha8Rng| -> candle_core::Result<Vec<f64>> {
            let d = Normal::new(mean, std).map_err(|e| {
                candle_core::Error::Msg(format!("normal init (mean {mean}, std {std}): {e}"))
            })?;
            Ok((0..n).map(|_| d.sample(rng)).collect())
        };
        match init {
            Init::Const(c) => Ok(vec![c; n]),
            Init::Uniform { lo, up } => uniform(lo, up, &mut rng),
            Init::Randn { mean, stdev } => normal(mean, stdev, &mut rng),
            Init::Kaiming {
                dist,
                fan,
                non_linearity,
            } => {
                // The same standard deviation as candle's `Init::var`: gain / √fan.
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        uniform(-bound, bound, &mut rng)
                    }
                    NormalOrUniform::Normal => normal(0.0, std, &mut rng),
                }
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut vars = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("the VarMap's lock is poisoned".into()))?;
        if let Some(var) = vars.get(name) {
            if var.shape() != &shape {
                candle_core::bail!("shape mismatch on {name}: {shape:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = self.draw(&shape, init)?;
        let tensor = Tensor::from_vec(values, shape, device)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&tensor)?;
        let out = var.as_tensor().clone();
        vars.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("`get_unchecked` needs a shape to initialise {name}; use `get`")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|vars| vars.contains_key(name))
            .unwrap_or(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::init::{FanInOut, NonLinearity};

    fn values(vb: &VarBuilder, name: &str, shape: (usize, usize), init: Init) -> Vec<f32> {
        vb.get_with_hints(shape, name, init)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn the_same_seed_draws_the_same_weights_and_another_seed_does_not() {
        let init = Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let draw = |seed| {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu);
            (
                values(&vb, "a", (8, 8), init),
                values(&vb, "b", (8, 8), init),
            )
        };
        let (a0, b0) = draw(7);
        let (a1, b1) = draw(7);
        assert_eq!(a0, a1);
        assert_eq!(b0, b1);
        // Two variables of one build are different draws, and so is another seed.
        assert_ne!(a0, b0);
        assert_ne!(draw(8).0, a0);
    }

    #[test]
    fn draws_follow_the_init_distributions() {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu);
        let mean_std = |v: &[f32]| {
            let n = v.len() as f64;
            let m = v.iter().map(|&x| x as f64).sum::<f64>() / n;
            let s = (v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n).sqrt();
            (m, s)
        };
        let c = values(&vb, "c", (4, 5), Init::Const(0.25));
        assert!(c.iter().all(|&x| x == 0.25));
        let n = values(
            &vb,
            "n",
            (100, 100),
            Init::Randn {
                mean: 1.0,
                stdev: 2.0,
            },
        );
        let (m, s) = mean_std(&n);
        assert!((m - 1.0).abs() < 0.05 && (s - 2.0).abs() < 0.05, "{m} {s}");
        let u = values(&vb, "u", (100, 100), Init::Uniform { lo: -3.0, up: 1.0 });
        let (m, s) = mean_std(&u);
        assert!(u.iter().all(|&x| (-3.0..1.0).contains(&x)));
        assert!(
            (m + 1.0).abs() < 0.05 && (s - 4.0 / 12f64.sqrt()).abs() < 0.02,
            "{m} {s}"
        );
        // Kaiming uniform, fan-in of a (out 200, in 50) weight: bound √3 · gain / √50 (candle's formula).
        let k = Init::Kaiming {
            dist: NormalOrUniform::Uniform,
            fan: FanInOut::FanIn,
            non_linearity: NonLinearity::ReLU,
        };
        let w = values(&vb, "k", (200, 50), k);
        let bound = (3f64.sqrt() * 2f64.sqrt() / 50f64.sqrt()) as f32;
        let max = w.iter().fold(0f32, |a, &x| a.max(x.abs()));
        assert!(max <= bound && max > 0.95 * bound, "{max} vs {bound}");
    }

    #[test]
    fn a_name_asked_twice_is_one_variable_and_a_new_shape_is_an_error() {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 3, DType::F32, &Device::Cpu);
        let init = Init::Uniform { lo: 0.0, up: 1.0 };
        let first = values(&vb, "w", (3, 3), init);
        assert_eq!(values(&vb, "w", (3, 3), init), first);
        assert_eq!(vm.all_vars().len(), 1);
        let err = vb.get_with_hints((3, 4), "w", init).unwrap_err();
        assert!(err.to_string().contains("shape mismatch on w"), "{err}");
    }
}
