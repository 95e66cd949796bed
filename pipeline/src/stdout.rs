//! Printing results to stdout without panicking when the reader goes away. `print!`
//! panics on a write error, so `kigan eval … | head -2` used to end with "failed
//! printing to stdout: Broken pipe" and exit status 101. Everything kigan prints to
//! stdout goes through [`print`] instead, whose error says whether the reader closed the
//! pipe ([`PrintError::Closed`]); the `kigan` binary ends quietly with exit status 0 on
//! that error, as ripgrep and the Unix tools do ([`is_closed`]).

use std::io::{self, Write};

/// Why printing to stdout failed.
#[derive(Debug, thiserror::Error)]
pub enum PrintError {
    /// The reader closed the pipe (`head`, a pager that quit): not a failure of the
    /// command.
    #[error("stdout was closed by its reader")]
    Closed(#[source] io::Error),
    /// Any other write error (a full disk, ...).
    #[error("cannot write to stdout")]
    Write(#[source] io::Error),
}

impl From<io::Error> for PrintError {
    fn from(e: io::Error) -> PrintError {
        if e.kind() == io::ErrorKind::BrokenPipe {
            PrintError::Closed(e)
        } else {
            PrintError::Write(e)
        }
    }
}

/// Writes `text` to stdout and flushes it.
pub fn print(text: &str) -> Result<(), PrintError> {
    let mut out = io::stdout().lock();
    out.write_all(text.as_bytes())?;
    out.flush()?;
    Ok(())
}

/// Writes `text` and a newline to stdout and flushes it.
pub fn println(text: &str) -> Result<(), PrintError> {
    let mut out = io::stdout().lock();
    out.write_all(text.as_bytes())?;
    out.write_all(b"\n")?;
    out.flush()?;
    Ok(())
}

/// Whether `error` (or any error under it) is a closed stdout.
pub fn is_closed(error: &(dyn std::error::Error + 'static)) -> bool {
    let mut e = Some(error);
    while let Some(cur) = e {
        if let Some(PrintError::Closed(_)) = cur.downcast_ref::<PrintError>() {
            return true;
        }
        e = cur.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_broken_pipe_is_told_apart() {
        let closed = PrintError::from(io::Error::from(io::ErrorKind::BrokenPipe));
        assert!(is_closed(&closed));
        let full = PrintError::from(io::Error::from(io::ErrorKind::StorageFull));
        assert!(!is_closed(&full));
        #[derive(Debug, thiserror::Error)]
        #[error("report")]
        struct Outer(#[source] PrintError);
        assert!(is_closed(&Outer(closed)));
        assert!(!is_closed(&Outer(full)));
        // A broken pipe that is not stdout's (a socket, a FIFO report file) is an error.
        assert!(!is_closed(&io::Error::from(io::ErrorKind::BrokenPipe)));
    }
}
