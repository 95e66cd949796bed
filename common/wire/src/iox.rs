//! The iceoryx2 settings every kigan process shares (the pipeline stages, the trainer's
//! checkpoint announcements, the tools): which configuration its nodes use and how much
//! iceoryx2 itself logs. In one place so that no process falls back to iceoryx2's own
//! lookup, which warns "No config file was loaded" on every start of a machine without
//! a config file — every machine kigan runs on by default.
//!
//! **Domains.** `KIGAN_DOMAIN=<name>` puts a process in its own iceoryx2 domain: every
//! file iceoryx2 creates (nodes, services, shared memory) carries the prefix
//! `kigan_<name>_` instead of iceoryx2's `iox2_`, so processes of two domains on one host
//! see none of each other's services even under the same service names. That is how one
//! machine plays several hosts (an edge box, a GPU host, a fleet host), joined only by
//! the tunnel (`kigan-link`). Unset, every process shares iceoryx2's default domain.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use iceoryx2::prelude::{Config, FileName, LogLevel, SemanticString, set_log_level_from_env_or};

/// Environment variable naming the iceoryx2 domain of a process (module docs).
pub const DOMAIN_ENV: &str = "KIGAN_DOMAIN";

/// Longest domain name: the file prefix `kigan_<name>_` leaves room for iceoryx2's own
/// file names within the file system's limit.
pub const MAX_DOMAIN_LEN: usize = 32;

/// Why a domain name cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DomainError {
    #[error(
        "iceoryx2 domain {name:?} (from ${DOMAIN_ENV}): a domain is 1 to {MAX_DOMAIN_LEN} characters of a-z, 0-9, '-' and '_'"
    )]
    Invalid { name: String },
}

/// iceoryx2's own log level: warnings and errors (its default also prints progress
/// notes), unless `IOX2_LOG_LEVEL` says otherwise.
pub fn quiet_iceoryx2() {
    set_log_level_from_env_or(LogLevel::Warn);
}

/// The config files iceoryx2 looks for, in its order: `config/iceoryx2.toml` under the
/// working directory, `~/.config/iceoryx2/iceoryx2.toml`, `/etc/iceoryx2/iceoryx2.toml`.
fn config_files() -> Vec<PathBuf> {
    let mut files = vec![PathBuf::from("config/iceoryx2.toml")];
    if let Some(home) = std::env::var_os("HOME") {
        files.push(Path::new(&home).join(".config/iceoryx2/iceoryx2.toml"));
    }
    files.push("/etc/iceoryx2/iceoryx2.toml".into());
    files
}

/// `base` moved into the domain `name`: the same settings with the file prefix
/// `kigan_<name>_` (module docs).
pub fn domain_config(base: &Config, name: &str) -> Result<Config, DomainError> {
    let invalid = || DomainError::Invalid {
        name: name.to_string(),
    };
    let valid = !name.is_empty()
        && name.len() <= MAX_DOMAIN_LEN
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_');
    if !valid {
        return Err(invalid());
    }
    let prefix = FileName::new(format!("kigan_{name}_").as_bytes()).map_err(|_| invalid())?;
    let mut config = base.clone();
    config.global.prefix = prefix;
    Ok(config)
}

/// This process's domain: `$KIGAN_DOMAIN` where it is set and not empty.
pub fn domain() -> Option<String> {
    std::env::var(DOMAIN_ENV).ok().filter(|d| !d.is_empty())
}

/// The iceoryx2 configuration for every node, listing and cleanup (and sets iceoryx2's
/// log level, [`quiet_iceoryx2`]). Where one of iceoryx2's config files exists, iceoryx2
/// loads it as its global config, and warns if it cannot read it. Where none does,
/// iceoryx2's defaults are taken here, explicitly: the same defaults iceoryx2 would take,
/// without its warning that no file was loaded. A [`domain`] moves either into its own
/// file prefix ([`domain_config`]); a domain name that cannot be one is an error, every
/// time it is asked, never a silent fall back to the shared domain.
pub fn iceoryx2_config() -> Result<&'static Config, DomainError> {
    static CONFIG: OnceLock<Result<Config, DomainError>> = OnceLock::new();
    quiet_iceoryx2();
    CONFIG
        .get_or_init(|| {
            let base = if config_files().iter().any(|p| p.exists()) {
                Config::global_config().clone()
            } else {
                Config::default()
            };
            match domain() {
                Some(name) => domain_config(&base, &name),
                None => Ok(base),
            }
        })
        .as_ref()
        .map_err(Clone::clone)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_is_iceoryx2s_default() {
        if config_files().iter().any(|p| p.exists()) {
            eprintln!("SKIP the_default_is_iceoryx2s_default: an iceoryx2 config file exists");
            return;
        }
        if domain().is_some() {
            eprintln!("SKIP the_default_is_iceoryx2s_default: ${DOMAIN_ENV} is set");
            return;
        }
        assert_eq!(
            format!("{:?}", iceoryx2_config().unwrap()),
            format!("{:?}", Config::default())
        );
    }

    #[test]
    fn a_domain_changes_the_file_prefix_only() {
        let base = Config::default();
        let d = domain_config(&base, "edge-1_a").unwrap();
        assert_eq!(d.global.prefix.as_bytes(), b"kigan_edge-1_a_");
        let mut back = d.clone();
        back.global.prefix = base.global.prefix;
        assert_eq!(back, base);
    }

    #[test]
    fn a_domain_name_that_cannot_be_one_is_refused() {
        let base = Config::default();
        for bad in [
            "",
            "Edge",
            "a/b",
            "a b",
            "../x",
            "é",
            &"x".repeat(MAX_DOMAIN_LEN + 1),
        ] {
            let e = domain_config(&base, bad).unwrap_err();
            assert_eq!(
                e,
                DomainError::Invalid {
                    name: bad.to_string()
                }
            );
            assert!(e.to_string().contains(DOMAIN_ENV), "{e}");
        }
        assert!(domain_config(&base, &"x".repeat(MAX_DOMAIN_LEN)).is_ok());
    }
}
