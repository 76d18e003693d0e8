//! How the binary fails: an error with its exit code, and the library's option errors shown
//! with the flags that set them.

/// Exit code for bad usage or bad input (clap uses it for usage errors too).
pub const EXIT_BAD_INPUT: u8 = 2;
/// Exit code for an internal error.
pub const EXIT_INTERNAL: u8 = 1;

/// An error with the exit code it maps to.
pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
}

impl Failure {
    /// Bad usage or bad input (exit 2) with this error.
    pub fn bad_input(error: impl Into<anyhow::Error>) -> Self {
        Failure {
            code: EXIT_BAD_INPUT,
            error: error.into(),
        }
    }
}

impl From<raptr::Error> for Failure {
    fn from(e: raptr::Error) -> Self {
        let code = match e {
            raptr::Error::Tensor(_) => EXIT_INTERNAL,
            _ => EXIT_BAD_INPUT,
        };
        Failure {
            code,
            error: e.into(),
        }
    }
}

/// A bad-usage failure (exit 2) with this message.
pub fn usage(msg: String) -> Failure {
    Failure::bad_input(anyhow::anyhow!(msg))
}

/// A library option error as the flag that set it (`threshold 2 ...` -> `--threshold 2 ...`,
/// `max_non_finite` -> `--max-non-finite`); other errors as they are.
pub fn option_flag(e: raptr::Error) -> Failure {
    match e {
        raptr::Error::Options(m) => {
            let (name, rest) = m.split_once(' ').unwrap_or((&m, ""));
            usage(
                format!("--{} {rest}", name.replace('_', "-"))
                    .trim_end()
                    .to_string(),
            )
        }
        other => other.into(),
    }
}
