//! The one line a binary prints for an error and its causes. kigan's error types name
//! their cause in their own message (`"checkpoint {path}: {source}"`) and also expose it
//! as [`Error::source`], so printing the whole chain (anyhow's `{:#}`) said every cause
//! twice or more; [`report`] appends a cause only where the text so far does not hold
//! it already, so an error type of either style reads once.

use std::error::Error;

/// `e`'s message followed by each cause in its chain that the message does not already
/// contain, joined by `": "`.
pub fn report(e: &(dyn Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut next = e.source();
    while let Some(cause) = next {
        let c = cause.to_string();
        if !text.contains(&c) {
            text.push_str(": ");
            text.push_str(&c);
        }
        next = cause.source();
    }
    text
}

#[cfg(test)]
mod tests {
    use super::report;

    #[derive(Debug, thiserror::Error)]
    #[error("disk full")]
    struct Root;

    /// Names its cause in its message.
    #[derive(Debug, thiserror::Error)]
    #[error("checkpoint v3: {0}")]
    struct Naming(#[source] Root);

    /// Leaves its cause to the chain.
    #[derive(Debug, thiserror::Error)]
    #[error("cannot save")]
    struct Silent(#[source] Naming);

    #[test]
    fn every_cause_reads_once() {
        assert_eq!(report(&Naming(Root)), "checkpoint v3: disk full");
        assert_eq!(
            report(&Silent(Naming(Root))),
            "cannot save: checkpoint v3: disk full"
        );
        let any = anyhow::Error::new(Naming(Root)).context("trainer");
        assert_eq!(report(any.as_ref()), "trainer: checkpoint v3: disk full");
        // What `{:#}` printed for the same error.
        assert_eq!(
            format!("{any:#}"),
            "trainer: checkpoint v3: disk full: disk full"
        );
    }
}
