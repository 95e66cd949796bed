//! The iceoryx2 settings every kigan process shares (the pipeline stages, the trainer's
//! checkpoint announcements, the tools): which configuration its nodes use and how much
//! iceoryx2 itself logs. In one place so that no process falls back to iceoryx2's own
//! lookup, which warns "No config file was loaded" on every start of a machine without
//! a config file — every machine kigan runs on by default.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use iceoryx2::prelude::{Config, LogLevel, set_log_level_from_env_or};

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

/// The iceoryx2 configuration for every node, listing and cleanup (and sets iceoryx2's
/// log level, [`quiet_iceoryx2`]). Where one of iceoryx2's config files exists, iceoryx2
/// loads it as its global config, and warns if it cannot read it. Where none does,
/// iceoryx2's defaults are taken here, explicitly: the same defaults iceoryx2 would take,
/// without its warning that no file was loaded.
pub fn iceoryx2_config() -> &'static Config {
    static DEFAULTS: OnceLock<Config> = OnceLock::new();
    quiet_iceoryx2();
    if config_files().iter().any(|p| p.exists()) {
        Config::global_config()
    } else {
        DEFAULTS.get_or_init(Config::default)
    }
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
        assert_eq!(
            format!("{:?}", iceoryx2_config()),
            format!("{:?}", Config::default())
        );
    }
}
