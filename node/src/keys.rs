//! Serde helpers of the run file's typed keys: a [`Role`] written as its process name, an array
//! of tables whose errors name the entry (`fault[2].target`), and the one form of a list of
//! problems.

use std::fmt;
use std::marker::PhantomData;

use anyhow::Result;
use serde::de::{DeserializeOwned, Error as _, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serializer};

use crate::role::Role;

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
pub mod target {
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
pub mod stage {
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
pub fn indexed<'de, D: Deserializer<'de>, T: DeserializeOwned>(d: D, key: &str) -> Result<Vec<T>, D::Error> {
    struct Entries<'k, T>(&'k str, PhantomData<T>);

    impl<'de, T: DeserializeOwned> Visitor<'de> for Entries<'_, T> {
        type Value = Vec<T>;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "an array of tables `{}`", self.0)
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
            let (key, mut out) = (self.0, Vec::new());
            loop {
                let i = out.len();
                match seq.next_element::<T>() {
                    Ok(Some(t)) => out.push(t),
                    Ok(None) => return Ok(out),
                    Err(e) => {
                        let e = e.to_string();
                        let e = e.trim_end();
                        return Err(match e.strip_prefix('`') {
                            Some(rest) if rest.split('`').next().is_some_and(|k| !k.contains(' ')) => {
                                A::Error::custom(format_args!("`{key}[{i}].{rest}"))
                            }
                            _ => A::Error::custom(format_args!("`{key}[{i}]`: {e}")),
                        });
                    }
                }
            }
        }
    }

    d.deserialize_seq(Entries(key, PhantomData))
}

/// `Ok` when there is no problem, else one error listing every problem, one a line.
pub fn all_or_none(problems: Vec<String>) -> Result<()> {
    if problems.is_empty() { Ok(()) } else { anyhow::bail!("{}", problems.join("\n")) }
}
