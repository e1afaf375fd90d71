//! Settings from a TOML file (`srpo-server --config FILE`), one key per long flag of the
//! command line (`block-spin-us = 50` is `--block-spin-us 50`).
//!
//! The command line's parser stays the one definition of every setting: each key of the file
//! becomes `--key=value` and goes through the same parser, ranges and choices as the flag,
//! so a file can hold nothing a flag could not. A flag or its environment variable wins over
//! the file; the file wins over the defaults.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use clap::parser::ValueSource;
use clap::{ArgAction, ArgMatches, Command};

/// Why a config file was refused; every variant names the file, and the key where there is one.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigFileError {
    /// The file could not be read.
    #[error("{}: {error}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What reading it said.
        error: std::io::Error,
    },
    /// The file is not valid TOML.
    #[error("{}: not valid TOML: {message}", path.display())]
    Syntax {
        /// The file.
        path: PathBuf,
        /// The parser's message, with the line and column.
        message: String,
    },
    /// A key that is no setting.
    #[error("{}: unknown key `{key}`{hint}", path.display())]
    UnknownKey {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// A suggestion, or the list of keys.
        hint: String,
    },
    /// A value the setting does not take.
    #[error("{}: key `{key}`: {message}", path.display())]
    BadValue {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// Why.
        message: String,
    },
}

/// The arguments that stand for the settings of the TOML file `path`, to be put before the
/// command line's own (`cli`, parsed by `cmd`): `--key=value` for every key the command line
/// and the environment left at its default. `reserved` are long flags a file may not set
/// (`config` itself, `check`). Every key is checked against `cmd` on its own, so an error
/// names the file and the key.
pub fn args_from_file(
    cmd: &Command,
    cli: &ArgMatches,
    path: &Path,
    reserved: &[&str],
) -> Result<Vec<OsString>, ConfigFileError> {
    let text = std::fs::read_to_string(path).map_err(|error| ConfigFileError::Read {
        path: path.to_path_buf(),
        error,
    })?;
    let table: toml::Table =
        text.parse()
            .map_err(|e: toml::de::Error| ConfigFileError::Syntax {
                path: path.to_path_buf(),
                message: e.to_string().trim_end().replace('\n', " "),
            })?;
    let settable = |long: &str| !reserved.contains(&long) && long != "help" && long != "version";
    let mut args = Vec::new();
    for (key, value) in &table {
        let bad = |message: String| ConfigFileError::BadValue {
            path: path.to_path_buf(),
            key: key.clone(),
            message,
        };
        let Some(arg) = cmd
            .get_arguments()
            .find(|a| a.get_long() == Some(key.as_str()) && settable(key))
        else {
            return Err(ConfigFileError::UnknownKey {
                path: path.to_path_buf(),
                key: key.clone(),
                hint: hint(cmd, key, &settable),
            });
        };
        let arg_token = match (value, arg.get_action()) {
            (toml::Value::Boolean(true), ArgAction::SetTrue) => Some(format!("--{key}")),
            (toml::Value::Boolean(false), ArgAction::SetTrue) => None,
            (_, ArgAction::SetTrue) => {
                return Err(bad(format!("expected true or false, found {value}")));
            }
            (toml::Value::String(s), _) => Some(format!("--{key}={s}")),
            (toml::Value::Integer(n), _) => Some(format!("--{key}={n}")),
            (toml::Value::Float(x), _) => Some(format!("--{key}={x}")),
            (toml::Value::Boolean(b), _) => Some(format!("--{key}={b}")),
            (other, _) => {
                return Err(bad(format!(
                    "expected a string, a number or true/false, found {} {other}",
                    other.type_str()
                )));
            }
        };
        let Some(token) = arg_token else { continue };
        // the flag's own parser judges the value: same ranges and choices as on the command line
        if let Err(e) = cmd
            .clone()
            .no_binary_name(true)
            .try_get_matches_from([token.as_str()])
        {
            return Err(bad(clap_message(&e)));
        }
        let from_caller = matches!(
            cli.value_source(arg.get_id().as_str()),
            Some(ValueSource::CommandLine | ValueSource::EnvVariable)
        );
        if !from_caller {
            args.push(OsString::from(token));
        }
    }
    Ok(args)
}

/// A did-you-mean for `key`, or the list of the keys there are.
fn hint(cmd: &Command, key: &str, settable: &dyn Fn(&str) -> bool) -> String {
    let keys: Vec<&str> = cmd
        .get_arguments()
        .filter_map(|a| a.get_long())
        .filter(|l| settable(l))
        .collect();
    let kebab = key.replace('_', "-");
    if keys.contains(&kebab.as_str()) {
        format!(" (did you mean `{kebab}`? keys are the long flags, with dashes)")
    } else {
        format!(" (the keys are the long flags: {})", keys.join(", "))
    }
}

/// clap's error on one line, without its "error:" prefix and its pointer to --help.
fn clap_message(e: &clap::Error) -> String {
    e.to_string()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("For more information"))
        .collect::<Vec<_>>()
        .join(" ")
        .trim_start_matches("error: ")
        .to_string()
}

#[cfg(test)]
mod tests {
    use clap::{Arg, value_parser};

    use super::*;

    fn cmd() -> Command {
        Command::new("t")
            .arg(Arg::new("config").long("config"))
            .arg(
                Arg::new("wait")
                    .long("wait")
                    .value_parser(["spin", "block"])
                    .default_value("block"),
            )
            .arg(
                Arg::new("max_clients")
                    .long("max-clients")
                    .value_parser(value_parser!(u32).range(1..=64))
                    .default_value("32"),
            )
            .arg(
                Arg::new("log_json")
                    .long("log-json")
                    .action(ArgAction::SetTrue),
            )
    }

    fn run(toml: &str, argv: &[&str]) -> Result<Vec<String>, String> {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("robot.toml");
        std::fs::write(&path, toml).unwrap_or_else(|e| panic!("{e}"));
        let cli = cmd()
            .try_get_matches_from(std::iter::once("t").chain(argv.iter().copied()))
            .unwrap_or_else(|e| panic!("{e}"));
        args_from_file(&cmd(), &cli, &path, &["config"])
            .map(|a| {
                a.into_iter()
                    .map(|s| s.to_string_lossy().into_owned())
                    .collect()
            })
            .map_err(|e| e.to_string())
    }

    #[test]
    fn keys_become_flags_unless_the_command_line_set_them() {
        let args = run("wait = \"spin\"\nmax-clients = 8\nlog-json = true\n", &[]);
        assert_eq!(
            args,
            Ok(vec![
                "--log-json".into(),
                "--max-clients=8".into(),
                "--wait=spin".into()
            ])
        );
        let args = run("wait = \"spin\"\nmax-clients = 8\n", &["--wait", "block"]);
        assert_eq!(args, Ok(vec!["--max-clients=8".into()]));
        assert_eq!(run("log-json = false\n", &[]), Ok(vec![]));
    }

    #[test]
    fn every_bad_key_or_value_names_the_file_and_the_key() {
        let cases = [
            ("wait = \"fast\"\n", "key `wait`: invalid value 'fast'"),
            ("max-clients = 0\n", "key `max-clients`: invalid value '0'"),
            (
                "max-clients = \"many\"\n",
                "key `max-clients`: invalid value 'many'",
            ),
            (
                "max-clients = [1, 2]\n",
                "key `max-clients`: expected a string",
            ),
            ("log-json = 1\n", "key `log-json`: expected true or false"),
            (
                "max_clients = 3\n",
                "unknown key `max_clients` (did you mean `max-clients`?",
            ),
            (
                "colour = \"red\"\n",
                "unknown key `colour` (the keys are the long flags: wait, max-clients, log-json)",
            ),
            ("config = \"other.toml\"\n", "unknown key `config`"),
            ("wait = \"spin\"\nwait = \"block\"\n", "not valid TOML"),
            ("wait = \n", "not valid TOML"),
        ];
        for (toml, want) in cases {
            let err = run(toml, &[]).expect_err(toml);
            assert!(err.contains("robot.toml: "), "{toml:?}: {err}");
            assert!(err.contains(want), "{toml:?}: {err} (wanted {want:?})");
        }
    }
}
