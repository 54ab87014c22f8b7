//! Parsing the command line, with `serve --config FILE.toml` merged in. A file key is a flag's
//! long name (`max-body-mb`, or `max_body_mb`); it sets the flag only where neither the command
//! line nor the environment did, so the precedence is flag > environment > file > default.
//! Keys unknown to `serve` are an error naming the key.

use std::collections::BTreeSet;
use std::ffi::OsString;
use std::path::{Path, PathBuf};

use clap::parser::ValueSource;
use clap::{ArgAction, ArgMatches, CommandFactory, FromArgMatches};
use serde_json::{json, Map, Value};

use super::{Cli, Cmd};

/// The flags whose values are secrets: `--print-config` shows only whether they are set.
const SECRET: [&str; 2] = ["api-key", "read-only-api-key"];

/// Flags a config file may not set (they select the file or what to do with it).
const NOT_IN_FILE: [&str; 4] = ["config", "print-config", "help", "version"];

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not valid TOML: {source}")]
    Syntax {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("{path}: unknown key `{key}` (the keys are serve's flag names: {known})")]
    UnknownKey {
        path: PathBuf,
        key: String,
        known: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: key `{key}`: {why}")]
    Value {
        path: PathBuf,
        key: String,
        why: String,
    },
}

/// Parse the process's arguments, merging `serve --config`; on an error print it and exit 2
/// (clap's own errors exit as clap does).
pub fn parse() -> Cli {
    match parse_from(std::env::args_os().collect()) {
        Ok(cli) => cli,
        Err(ParseError::Clap(e)) => e.exit(),
        Err(ParseError::Config(e)) => {
            eprintln!("error: {e}");
            std::process::exit(2)
        }
    }
}

pub enum ParseError {
    Clap(clap::Error),
    Config(ConfigError),
}

impl From<clap::Error> for ParseError {
    fn from(e: clap::Error) -> Self {
        ParseError::Clap(e)
    }
}

impl From<ConfigError> for ParseError {
    fn from(e: ConfigError) -> Self {
        ParseError::Config(e)
    }
}

/// [`parse`] over explicit arguments (the first is the program name).
pub fn parse_from(mut args: Vec<OsString>) -> Result<Cli, ParseError> {
    let mut cmd = Cli::command();
    cmd.build();
    let first = cmd.clone().try_get_matches_from(&args)?;
    let mut from_file = BTreeSet::new();
    // What `serve --config FILE` adds to the command line, and the file.
    let extra = match first.subcommand() {
        Some(("serve", sm)) => match sm.get_one::<PathBuf>("config") {
            Some(path) => {
                let serve = cmd.find_subcommand("serve").cloned().unwrap_or_default();
                Some((path.clone(), file_args(&serve, sm, path, &mut from_file)?))
            }
            None => None,
        },
        _ => None,
    };
    let m = match extra {
        Some((path, extra)) if !extra.is_empty() => {
            args.extend(extra);
            // The command line parsed without them, so an error is the file's.
            cmd.clone()
                .try_get_matches_from(&args)
                .map_err(|e| ConfigError::Invalid {
                    path,
                    message: first_line(&e),
                })?
        }
        _ => first,
    };
    let mut cli = Cli::from_arg_matches(&m)?;
    if let (Cmd::Serve(a), Some(("serve", sm))) = (&mut cli.cmd, m.subcommand()) {
        let serve = cmd.find_subcommand("serve").cloned().unwrap_or_default();
        a.resolved = Some(resolved(&serve, sm, &from_file));
    }
    Ok(cli)
}

fn first_line(e: &clap::Error) -> String {
    let text = e.to_string();
    let line = text.lines().next().unwrap_or("").trim();
    line.strip_prefix("error: ").unwrap_or(line).to_string()
}

/// The long names `serve` takes from a file, sorted.
fn known_keys(serve: &clap::Command) -> Vec<&str> {
    let mut v: Vec<&str> = serve
        .get_arguments()
        .filter_map(clap::Arg::get_long)
        .filter(|l| !NOT_IN_FILE.contains(l))
        .collect();
    v.sort_unstable();
    v
}

/// The arguments the file adds: `--flag=value` for each key whose flag got its value from
/// nowhere but its default.
fn file_args(
    serve: &clap::Command,
    sm: &ArgMatches,
    path: &Path,
    from_file: &mut BTreeSet<String>,
) -> Result<Vec<OsString>, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let table: toml::Table = text.parse().map_err(|source| ConfigError::Syntax {
        path: path.to_path_buf(),
        source,
    })?;
    let mut out = Vec::new();
    for (key, value) in &table {
        let long = key.replace('_', "-");
        let arg = serve
            .get_arguments()
            .find(|a| a.get_long() == Some(long.as_str()))
            .filter(|_| !NOT_IN_FILE.contains(&long.as_str()))
            .ok_or_else(|| ConfigError::UnknownKey {
                path: path.to_path_buf(),
                key: key.clone(),
                known: known_keys(serve).join(", "),
            })?;
        let bad = |why: &str| ConfigError::Value {
            path: path.to_path_buf(),
            key: key.clone(),
            why: why.to_string(),
        };
        let id = arg.get_id().as_str();
        let set_elsewhere = matches!(
            sm.value_source(id),
            Some(ValueSource::CommandLine | ValueSource::EnvVariable)
        );
        if set_elsewhere {
            continue;
        }
        let text = match value {
            toml::Value::String(s) => s.clone(),
            toml::Value::Integer(i) => i.to_string(),
            toml::Value::Float(f) => f.to_string(),
            toml::Value::Boolean(b) => b.to_string(),
            toml::Value::Array(items) => items
                .iter()
                .map(|v| v.as_str().map(str::to_string))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| bad("an array may only hold strings"))?
                .join(","),
            _ => {
                return Err(bad(
                    "expected a string, number, boolean or array of strings",
                ))
            }
        };
        if matches!(arg.get_action(), ArgAction::SetTrue) {
            match value {
                toml::Value::Boolean(true) => out.push(OsString::from(format!("--{long}"))),
                toml::Value::Boolean(false) => {}
                _ => return Err(bad("expected true or false")),
            }
        } else {
            out.push(OsString::from(format!("--{long}={text}")));
        }
        from_file.insert(id.to_string());
    }
    Ok(out)
}

/// Every serve setting with its value and where it came from; secrets as set or unset.
fn resolved(serve: &clap::Command, sm: &ArgMatches, from_file: &BTreeSet<String>) -> Value {
    let mut out = Map::new();
    for arg in serve.get_arguments() {
        let Some(long) = arg.get_long() else { continue };
        if NOT_IN_FILE.contains(&long) {
            continue;
        }
        let id = arg.get_id().as_str();
        let raw: Option<Vec<String>> = sm
            .get_raw(id)
            .map(|vs| vs.map(|v| v.to_string_lossy().into_owned()).collect());
        let value = match raw {
            None => Value::Null,
            Some(_) if SECRET.contains(&long) => Value::String("<set>".into()),
            Some(v) if v.len() == 1 => Value::String(v[0].clone()),
            Some(v) => json!(v),
        };
        let source = if from_file.contains(id) {
            "file"
        } else {
            match sm.value_source(id) {
                Some(ValueSource::CommandLine) => "flag",
                Some(ValueSource::EnvVariable) => "env",
                Some(ValueSource::DefaultValue) => "default",
                _ => "unset",
            }
        };
        out.insert(long.to_string(), json!({"value": value, "source": source}));
    }
    Value::Object(out)
}
