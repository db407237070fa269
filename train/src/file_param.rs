//! A file named in the training parameters (`[env] camera_calibration`, `[land_acl]
//! frontier`), read when the parameters are: (de)serialised as its path, so a configuration
//! round-trips through TOML and a bad file is an error of the configuration.

use lvs::lens::Calibration;
use serde::{Deserialize, Serialize};
use sitl::world::Scenario;
use std::path::{Path, PathBuf};

/// What a parameter file holds, and how it is read.
pub trait FromFile: Sized {
    /// Why the file could not be read; its message names the file.
    type Error: std::fmt::Display;
    /// Reads and validates the file at `path`.
    fn from_file(path: &Path) -> Result<Self, Self::Error>;
}

impl FromFile for Calibration {
    type Error = lvs::lens::CalibrationError;
    fn from_file(path: &Path) -> Result<Self, Self::Error> {
        Calibration::load(path)
    }
}

impl FromFile for Scenario {
    type Error = sitl::world::ScenarioError;
    fn from_file(path: &Path) -> Result<Self, Self::Error> {
        Scenario::load(path)
    }
}

/// A file's path and what it holds.
#[derive(Clone, Debug, PartialEq)]
pub struct FileParam<T> {
    /// Where it was read from.
    pub path: PathBuf,
    /// What it holds.
    pub value: T,
}

impl<T: FromFile> FileParam<T> {
    /// Reads the file at `path`.
    pub fn load(path: &Path) -> Result<Self, T::Error> {
        Ok(Self {
            path: path.to_path_buf(),
            value: T::from_file(path)?,
        })
    }

    /// A command-line value: the file at that path, read.
    pub fn parse_arg(path: &str) -> Result<Self, String> {
        Self::load(Path::new(path)).map_err(|e| e.to_string())
    }
}

impl<T> Serialize for FileParam<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.path.serialize(s)
    }
}

impl<'de, T: FromFile> Deserialize<'de> for FileParam<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let path = PathBuf::deserialize(d)?;
        Self::load(&path).map_err(serde::de::Error::custom)
    }
}
