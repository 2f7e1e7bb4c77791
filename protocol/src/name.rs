//! Names chosen by users — sites and zones — that become zenoh key chunks and MQTT topic levels.

use alloc::string::String;
use core::fmt;

/// Longest accepted name, in bytes of UTF-8.
pub const MAX_NAME_LEN: usize = 64;

/// A site or zone name that is valid both as one zenoh key-expression chunk and as one MQTT
/// topic level.
///
/// Rules: 1 to [`MAX_NAME_LEN`] bytes; none of `* $ ? #` (zenoh wildcards and reserved
/// characters), `+ #` (MQTT wildcards) or `/` (the level separator); no whitespace or control
/// characters, which zenoh accepts but which make keys impossible to type in a shell or in a
/// Home Assistant topic. Any other Unicode is fine (`küche`, `living-room`, `étage_1`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(transparent)]
pub struct Name(String);

/// Why a string is not a valid [`Name`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum NameError {
    /// The empty string.
    #[error("a name cannot be empty")]
    Empty,
    /// Longer than [`MAX_NAME_LEN`] bytes.
    #[error("name is {len} bytes long; at most {MAX_NAME_LEN} are allowed")]
    TooLong {
        /// Length in bytes.
        len: usize,
    },
    /// Holds a character that zenoh or MQTT give a meaning to, or whitespace.
    #[error("name contains {found:?}; names may not contain * $ ? # + / whitespace or control characters")]
    ForbiddenChar {
        /// The first offending character.
        found: char,
    },
}

impl Name {
    /// Validate `s` as a name.
    pub fn new(s: impl Into<String>) -> Result<Self, NameError> {
        let s = s.into();
        check(&s)?;
        Ok(Self(s))
    }

    /// The name as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

pub(crate) fn check(s: &str) -> Result<(), NameError> {
    if s.is_empty() {
        return Err(NameError::Empty);
    }
    if s.len() > MAX_NAME_LEN {
        return Err(NameError::TooLong { len: s.len() });
    }
    if let Some(found) = s.chars().find(|&c| {
        matches!(c, '*' | '$' | '?' | '#' | '+' | '/') || c.is_whitespace() || c.is_control()
    }) {
        return Err(NameError::ForbiddenChar { found });
    }
    Ok(())
}

impl fmt::Display for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl core::str::FromStr for Name {
    type Err = NameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

impl AsRef<str> for Name {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl<'de> serde::Deserialize<'de> for Name {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Name::new(s).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_ordinary_room_names() {
        for ok in ["kitchen", "living-room", "étage_1", "küche", "a", "Room.2"] {
            assert!(Name::new(ok).is_ok(), "{ok}");
        }
        assert!(Name::new("x".repeat(MAX_NAME_LEN)).is_ok());
    }

    #[test]
    fn rejects_wildcards_separators_and_blanks() {
        assert_eq!(Name::new(""), Err(NameError::Empty));
        assert_eq!(
            Name::new("x".repeat(MAX_NAME_LEN + 1)),
            Err(NameError::TooLong {
                len: MAX_NAME_LEN + 1
            })
        );
        for (bad, c) in [
            ("kit*chen", '*'),    // zenoh single-chunk wildcard
            ("$sys", '$'),        // zenoh DSL / MQTT system topics
            ("what?", '?'),       // zenoh selector parameters
            ("room#1", '#'),      // MQTT multi-level wildcard
            ("a+b", '+'),         // MQTT single-level wildcard
            ("up/down", '/'),     // would split into two chunks / levels
            ("living room", ' '), // not typeable in a key without quoting
            ("tab\tname", '\t'),
            ("nul\0", '\0'),
        ] {
            assert_eq!(
                Name::new(bad),
                Err(NameError::ForbiddenChar { found: c }),
                "{bad:?}"
            );
        }
    }
}
