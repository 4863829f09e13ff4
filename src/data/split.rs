//! The instance-level train/val/test split of GarmentTracking, reproduced exactly.
//!
//! GarmentTracking (`SparseUnet3DTrackingDataModule2.prepare_data`) sorts the garment instances (the first field
//! of each sample key), sizes the splits as `floor(frac · n)` for `[8, 1, 1] / 10` with the remainder going to
//! train, and assigns `np.random.RandomState(0).permutation(n)`: the first `n_train` permuted positions are
//! train, the next `n_val` val, the rest test. [`NumpyRandomState`] re-implements numpy's legacy MT19937 seeding
//! and its `permutation` (Fisher–Yates from the end with masked rejection sampling), so the lists are identical
//! to the Python ones (checked against numpy 2 in `tests/split.rs`).

/// Which part of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// The training instances (the first `n_train` permuted positions).
    Train,
    /// The validation instances (the next `n_val`).
    Val,
    /// The test instances (the rest).
    Test,
}

impl std::str::FromStr for Split {
    type Err = crate::Error;
    fn from_str(s: &str) -> crate::Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "train" => Ok(Split::Train),
            "val" | "valid" | "validation" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            _ => Err(crate::Error::invalid(format!(
                "unknown split {s:?} (train, val or test)"
            ))),
        }
    }
}

/// numpy's legacy `RandomState` (MT19937) for the two calls the split needs.
pub struct NumpyRandomState {
    mt: [u32; 624],
    index: usize,
}

impl NumpyRandomState {
    /// `np.random.RandomState(seed)` for an integer seed (numpy's `init_genrand`).
    pub fn new(seed: u32) -> Self {
        let mut mt = [0u32; 624];
        mt[0] = seed;
        for i in 1..624 {
            mt[i] = 1_812_433_253u32
                .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
                .wrapping_add(i as u32);
        }
        NumpyRandomState { mt, index: 624 }
    }

    /// The next 32-bit output (`genrand_int32`).
    pub fn next_u32(&mut self) -> u32 {
        const UPPER: u32 = 0x8000_0000;
        const LOWER: u32 = 0x7fff_ffff;
        if self.index >= 624 {
            for i in 0..624 {
                let y = (self.mt[i] & UPPER) | (self.mt[(i + 1) % 624] & LOWER);
                let mut v = self.mt[(i + 397) % 624] ^ (y >> 1);
                if y & 1 != 0 {
                    v ^= 0x9908_b0df;
                }
                self.mt[i] = v;
            }
            self.index = 0;
        }
        let mut y = self.mt[self.index];
        self.index += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// A uniform integer in `[0, max]` by masked rejection (numpy's legacy `random_interval`).
    fn interval(&mut self, max: u32) -> u32 {
        if max == 0 {
            return 0;
        }
        let mut mask = max;
        for s in [1, 2, 4, 8, 16] {
            mask |= mask >> s;
        }
        loop {
            let v = self.next_u32() & mask;
            if v <= max {
                return v;
            }
        }
    }

    /// `RandomState.permutation(n)`: a shuffled `0..n`.
    pub fn permutation(&mut self, n: usize) -> Vec<usize> {
        let mut v: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = self.interval(i as u32) as usize;
            v.swap(i, j);
        }
        v
    }
}

/// Splits sorted, distinct `instances` 8:1:1 exactly as GarmentTracking does; returns (train, val, test).
pub fn split_instances(instances: &[String]) -> [Vec<String>; 3] {
    let n = instances.len();
    let total = 10.0f64;
    let n_val = ((1.0 / total) * n as f64).floor() as usize;
    let n_test = ((1.0 / total) * n as f64).floor() as usize;
    let n_train = n - n_val - n_test;
    let perm = NumpyRandomState::new(0).permutation(n);
    let pick = |r: std::ops::Range<usize>| perm[r].iter().map(|&i| instances[i].clone()).collect();
    [
        pick(0..n_train),
        pick(n_train..n_train + n_val),
        pick(n_train + n_val..n),
    ]
}
