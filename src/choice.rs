//! Enums whose values users name in text (graph kinds, runtimes, detectors, matchers): one
//! spelling per value, shared by `Display`, `FromStr`, serde and the command line.

/// A value named in text: every value and its one spelling.
pub trait Choice: Copy + Send + Sync + 'static {
    const ALL: &'static [Self];
    fn name(self) -> &'static str;
}

/// Gives a fieldless enum `Choice`, `Display` and `FromStr` from one list of (variant, name)
/// pairs; `what` names the kind of value in parse errors.
macro_rules! named_choices {
    ($ty:ident, $what:literal, { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl crate::choice::Choice for $ty {
            const ALL: &'static [$ty] = &[$($ty::$variant),+];

            fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.pad(crate::choice::Choice::name(*self))
            }
        }

        impl std::str::FromStr for $ty {
            type Err = crate::error::Error;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                use crate::choice::Choice;
                Self::ALL.iter().copied().find(|v| v.name() == s).ok_or_else(|| {
                    let known: Vec<&str> = Self::ALL.iter().map(|v| v.name()).collect();
                    crate::error::Error::Argument(format!(
                        "unknown {} `{s}` (known: {})",
                        $what,
                        known.join(", ")
                    ))
                })
            }
        }
    };
}

pub(crate) use named_choices;
