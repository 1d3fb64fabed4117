//! The shared vocabulary, parsed at the edge: ids, choices, feedback kinds.

use serde::{Deserialize, Serialize};
use std::fmt;

/// A trainer's answer to a pair of clips.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Choice {
    Left,
    Right,
    Equal,
    CantTell,
}

impl Choice {
    pub const ALL: [Choice; 4] = [Choice::Left, Choice::Right, Choice::Equal, Choice::CantTell];

    pub fn parse(s: &str) -> Result<Choice, String> {
        Choice::ALL
            .into_iter()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| {
                format!("choice must be one of \"left\", \"right\", \"equal\", \"cant_tell\"; got {s:?}")
            })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Choice::Left => "left",
            Choice::Right => "right",
            Choice::Equal => "equal",
            Choice::CantTell => "cant_tell",
        }
    }

    /// The preference target μ for "left is better", or `None` for can't tell
    /// (kept in the database, not trained on).
    pub fn mu_left(self) -> Option<f32> {
        match self {
            Choice::Left => Some(1.0),
            Choice::Right => Some(0.0),
            Choice::Equal => Some(0.5),
            Choice::CantTell => None,
        }
    }
}

impl fmt::Display for Choice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The kinds of feedback an experiment asks trainers for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeedbackKind {
    /// A/B preferences between two clips.
    Pair,
    /// Good / bad presses while watching the agent act.
    Evaluative,
}

impl FeedbackKind {
    pub fn as_str(self) -> &'static str {
        match self {
            FeedbackKind::Pair => "pair",
            FeedbackKind::Evaluative => "evaluative",
        }
    }
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(pub i64);

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "{}", self.0)
            }
        }
    };
}

id_type!(
    /// Row id of an experiment.
    ExperimentId
);
id_type!(
    /// Row id of a labelling task (a pair of segments).
    TaskId
);
id_type!(
    /// Row id of a stored segment.
    SegmentId
);
id_type!(
    /// Row id of a trainer (a person, a simulated teacher, or an admin).
    TrainerId
);
id_type!(
    /// Row id of a watch clip (consecutive segments of one episode, watched for presses).
    WatchClipId
);

/// An environment id as written by users: lower-case letters, digits and dashes.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct EnvId(String);

impl EnvId {
    pub fn parse(s: &str) -> Result<EnvId, String> {
        let ok = !s.is_empty()
            && s.len() <= 64
            && s.bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
        if ok {
            Ok(EnvId(s.to_string()))
        } else {
            Err(format!(
                "environment id must be 1-64 lower-case letters, digits or dashes; got {s:?}"
            ))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for EnvId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The first character of `text` that shows as nothing, or moves or hides the text around
/// it: a control character (NUL, ESC, a line break), a zero-width space, a bidi embedding,
/// override or isolate, a line or paragraph separator, a BOM or a Hangul filler. Joiners
/// (ZWJ in emoji sequences, ZWNJ in Persian) and direction marks (LRM, RLM, ALM) are text.
/// Labels, names and notes typed by a researcher are refused with one: a CSV reader stops
/// at NUL, and a right-to-left override in a button's label turns the rest of the
/// trainer's line backwards.
pub fn unseen_character(text: &str) -> Option<char> {
    text.chars().find(|&c| {
        c.is_control()
            || matches!(c,
                '\u{115f}' | '\u{1160}' | '\u{180e}' | '\u{200b}' | '\u{2028}'..='\u{202e}'
                | '\u{2060}'..='\u{2064}' | '\u{2066}'..='\u{2069}' | '\u{3164}' | '\u{feff}'
                | '\u{ffa0}')
    })
}

/// The message for a field holding an [`unseen_character`].
pub fn unseen_character_message(field: &str, c: char) -> String {
    format!(
        "{field} must not contain control or invisible characters; found U+{:04X}",
        c as u32
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_round_trip_and_bad_ones_are_named() {
        for c in Choice::ALL {
            assert_eq!(Choice::parse(c.as_str()), Ok(c));
        }
        let err = Choice::parse("up").unwrap_err();
        assert!(err.contains("\"up\""), "{err}");
    }

    #[test]
    fn env_ids_reject_odd_characters() {
        assert!(EnvId::parse("cartpole").is_ok());
        assert!(EnvId::parse("Cart Pole").is_err());
        assert!(EnvId::parse("").is_err());
    }
}
