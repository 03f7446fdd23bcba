//! Radiance fields: what the trainer optimises besides the cameras. A closed enum, because the
//! trainer's hot loop differs per field (the grid is evaluated sample by sample with early ray
//! termination; the MLP in batches) and the set of fields is part of the configuration contract.

pub mod grid;
pub mod grid_step;
pub mod mlp;

use serde::{Deserialize, Serialize};

pub use grid::DenseGrid;
pub use mlp::{Mlp, MlpSpec};

/// The `field` setting.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FieldKind {
    /// Dense voxel grid with coarse-to-fine growth (fast; the default).
    Grid,
    /// The paper's 8×256 MLP with positional encoding (slow; for reproduction).
    Mlp,
}

/// A trained or training field.
#[derive(Clone, Debug, PartialEq)]
pub enum Field {
    Grid(DenseGrid),
    Mlp(Mlp),
}

impl Field {
    pub fn kind(&self) -> FieldKind {
        match self {
            Field::Grid(_) => FieldKind::Grid,
            Field::Mlp(_) => FieldKind::Mlp,
        }
    }

    /// Number of scalar parameters (for optimiser state and reports).
    pub fn n_params(&self) -> usize {
        match self {
            Field::Grid(g) => g.values.len(),
            Field::Mlp(m) => m.n_params(),
        }
    }

    /// The flat parameter vector.
    pub fn params_mut(&mut self) -> &mut [f32] {
        match self {
            Field::Grid(g) => &mut g.values,
            Field::Mlp(m) => &mut m.params,
        }
    }

    pub fn params(&self) -> &[f32] {
        match self {
            Field::Grid(g) => &g.values,
            Field::Mlp(m) => &m.params,
        }
    }
}
