/// Gymnasium's two space kinds that the suite handles.
#[derive(Debug, Clone, PartialEq)]
pub enum Space {
    /// A box of f32 values; `low`/`high` are flattened in C order and may be infinite.
    Box { shape: Vec<usize>, low: Vec<f32>, high: Vec<f32> },
    /// The integers 0..n.
    Discrete { n: usize },
}

impl Space {
    /// Number of f32 values an element of this space takes in a flat vector
    /// (a Discrete action travels as one value).
    pub fn flat_dim(&self) -> usize {
        match self {
            Space::Box { shape, .. } => shape.iter().product(),
            Space::Discrete { .. } => 1,
        }
    }

    /// A uniform sample, from the given uniform [0, 1) draws (one per flat dimension), so
    /// that callers own the random stream. Boxes with infinite bounds sample in [-1, 1].
    pub fn sample_from_unit(&self, unit: &[f32]) -> Vec<f32> {
        match self {
            Space::Box { low, high, .. } => unit
                .iter()
                .zip(low.iter().zip(high))
                .map(|(u, (&lo, &hi))| {
                    let (lo, hi) = if lo.is_finite() && hi.is_finite() { (lo, hi) } else { (-1.0, 1.0) };
                    lo + u * (hi - lo)
                })
                .collect(),
            Space::Discrete { n } => vec![((unit[0] * *n as f32) as usize).min(n - 1) as f32],
        }
    }
}

impl std::fmt::Display for Space {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Space::Box { shape, .. } => write!(f, "Box{shape:?}"),
            Space::Discrete { n } => write!(f, "Discrete({n})"),
        }
    }
}
