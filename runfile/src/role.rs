//! Serde helpers of the run file's typed keys: a [`Role`] written as its process name, an array
//! of tables whose errors name the entry (`fault[2].target`), and the one form of a list of
//! problems.

use anyhow::Result;
use node::role::Role;
use serde::de::{DeserializeOwned, Error as _};
use serde::{Deserialize, Deserializer, Serializer};

/// Writes the process name.
fn write<S: Serializer>(r: &Role, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(r.name())
}

/// Reads a process name as the value of `key`; another name is refused with the choices.
fn read<'de, D: Deserializer<'de>>(d: D, key: &str) -> Result<Role, D::Error> {
    let name = String::deserialize(d)?;
    Role::from_name(&name).ok_or_else(|| {
        D::Error::custom(format_args!(
            "`{key}` = `{name}` is invalid: use one of {}",
            Role::ALL.map(Role::name).join(", ")
        ))
    })
}

/// A fault's `target`.
pub(crate) mod target {
    use super::*;

    /// Writes the process name.
    pub fn serialize<S: Serializer>(r: &Role, s: S) -> Result<S::Ok, S::Error> {
        write(r, s)
    }

    /// Reads a process name.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Role, D::Error> {
        read(d, "target")
    }
}

/// A stall's `stage`.
pub(crate) mod stage {
    use super::*;

    /// Writes the process name.
    pub fn serialize<S: Serializer>(r: &Role, s: S) -> Result<S::Ok, S::Error> {
        write(r, s)
    }

    /// Reads a process name.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Role, D::Error> {
        read(d, "stage")
    }
}

/// An array of tables `key` (`[[fault]]`, `[[inject.stall]]`), read entry by entry so that an
/// error names its entry: `` `target` = … `` in entry 2 of `fault` becomes `` `fault[2].target` = … ``,
/// any other error is prefixed `` `fault[2]`: ``.
pub(crate) fn indexed<'de, D: Deserializer<'de>, T: DeserializeOwned>(d: D, key: &str) -> Result<Vec<T>, D::Error> {
    Vec::<toml::Value>::deserialize(d)?
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            T::deserialize(v).map_err(|e| {
                let e = e.to_string();
                let e = e.trim_end();
                match e.strip_prefix('`') {
                    Some(rest) if rest.split('`').next().is_some_and(|k| !k.contains(' ')) => {
                        D::Error::custom(format_args!("`{key}[{i}].{rest}"))
                    }
                    _ => D::Error::custom(format_args!("`{key}[{i}]`: {e}")),
                }
            })
        })
        .collect()
}

/// `Ok` when there is no problem, else one error listing every problem, one a line.
pub(crate) fn all_or_none(problems: Vec<String>) -> Result<()> {
    if problems.is_empty() { Ok(()) } else { anyhow::bail!("{}", problems.join("\n")) }
}
