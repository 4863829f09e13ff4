//! Garment categories and manipulation tasks.

use crate::{Error, Result};
use std::fmt;
use std::str::FromStr;

/// A garment category of VR-Folding (the paper's names; the dataset folders use CLOTH3D's names).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Category {
    /// T-shirts with short or long sleeves (`Tshirt` in the dataset).
    Shirt,
    /// Trousers (`Trousers` in the dataset).
    Pants,
    /// Sleeveless tops (`Top`).
    Top,
    /// Skirts (`Skirt`).
    Skirt,
}

impl Category {
    /// All four categories, in the paper's order.
    pub const ALL: [Category; 4] = [
        Category::Shirt,
        Category::Pants,
        Category::Top,
        Category::Skirt,
    ];

    /// The folder / sample-key name used by VR-Folding (`Tshirt`, `Trousers`, `Top`, `Skirt`).
    pub fn dataset_name(self) -> &'static str {
        match self {
            Category::Shirt => "Tshirt",
            Category::Pants => "Trousers",
            Category::Top => "Top",
            Category::Skirt => "Skirt",
        }
    }

    /// Every lower-case spelling [`FromStr`] accepts (matched case-insensitively), the slug first.
    pub fn names(self) -> &'static [&'static str] {
        match self {
            Category::Shirt => &["shirt", "tshirt", "t-shirt"],
            Category::Pants => &["pants", "trousers"],
            Category::Top => &["top"],
            Category::Skirt => &["skirt"],
        }
    }

    /// The lowercase name used in checkpoint ids (`gaptdar-shirt`).
    pub fn slug(self) -> &'static str {
        match self {
            Category::Shirt => "shirt",
            Category::Pants => "pants",
            Category::Top => "top",
            Category::Skirt => "skirt",
        }
    }
}

impl FromStr for Category {
    type Err = Error;
    /// Parses the paper's and the dataset's names case-insensitively.
    ///
    /// ```
    /// use gaptdar::data::Category;
    /// assert_eq!("Tshirt".parse::<Category>().unwrap(), Category::Shirt);
    /// assert_eq!("trousers".parse::<Category>().unwrap(), Category::Pants);
    /// assert!("hat".parse::<Category>().is_err());
    /// ```
    fn from_str(s: &str) -> Result<Self> {
        let lower = s.to_ascii_lowercase();
        Category::ALL
            .into_iter()
            .find(|c| c.names().contains(&lower.as_str()))
            .ok_or_else(|| Error::UnknownCategory(s.to_string()))
    }
}

impl fmt::Display for Category {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.dataset_name())
    }
}

/// A manipulation task of VR-Folding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    /// Folding from a near-flat state.
    Folding,
    /// Flattening from a crumpled state.
    Flattening,
}

impl Task {
    /// Both tasks.
    pub const ALL: [Task; 2] = [Task::Folding, Task::Flattening];

    /// Every lower-case spelling [`FromStr`] accepts (matched case-insensitively), the name first.
    pub fn names(self) -> &'static [&'static str] {
        match self {
            Task::Folding => &["folding", "fold"],
            Task::Flattening => &["flattening", "flatten"],
        }
    }

    /// The lower-case name (`folding`, `flattening`), as parsed and printed.
    pub fn name(self) -> &'static str {
        match self {
            Task::Folding => "folding",
            Task::Flattening => "flattening",
        }
    }
}

impl FromStr for Task {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let lower = s.to_ascii_lowercase();
        Task::ALL
            .into_iter()
            .find(|t| t.names().contains(&lower.as_str()))
            .ok_or_else(|| {
                Error::invalid(format!(
                    "unknown task {s:?} (expected folding or flattening)"
                ))
            })
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}
