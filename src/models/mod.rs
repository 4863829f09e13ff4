//! The model zoo: one file per model, reading in its paper's (or released code's) order.

pub mod garmenttracking;
