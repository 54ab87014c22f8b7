//! `serve --config FILE.toml`: a file sets what flags and the environment leave at the default,
//! and a key or value it cannot take is named.

use std::ffi::OsString;

use safeauto_db::cli::{parse_from, Cli, Cmd, ConfigError, ParseError};
use serde_json::{json, Value};

fn args(a: &[&str]) -> Vec<OsString> {
    std::iter::once("safeauto-db")
        .chain(a.iter().copied())
        .map(OsString::from)
        .collect()
}

fn resolved_of(a: &[&str]) -> Value {
    match parse_from(args(a)) {
        Ok(Cli {
            cmd: Cmd::Serve(s), ..
        }) => s.resolved.unwrap_or_default(),
        Ok(_) => panic!("not serve"),
        Err(ParseError::Clap(e)) => panic!("{e}"),
        Err(ParseError::Config(e)) => panic!("{e}"),
    }
}

#[test]
fn a_file_sets_what_flags_leave_at_the_default() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("s.toml");
    std::fs::write(
        &f,
        "addr = \"127.0.0.1:1111\"\nmax_body_mb = 8\nallow-unauthenticated = true\napi-key = \"k-from-file\"\nallowed-hosts = [\"a\", \"b\"]\n",
    )
    .unwrap();
    let f = f.to_str().unwrap();
    let r = resolved_of(&["serve", "--config", f, "--addr", "127.0.0.1:2222"]);
    assert_eq!(
        r["addr"],
        json!({"value": "127.0.0.1:2222", "source": "flag"})
    );
    assert_eq!(r["max-body-mb"], json!({"value": "8", "source": "file"}));
    assert_eq!(
        r["allowed-hosts"],
        json!({"value": "a,b", "source": "file"})
    );
    assert_eq!(
        r["allow-unauthenticated"],
        json!({"value": "true", "source": "file"})
    );
    assert_eq!(r["api-key"], json!({"value": "<set>", "source": "file"}));
    assert_eq!(r["header-timeout-s"]["source"], "default");
    assert!(!r.to_string().contains("k-from-file"));
}

#[test]
fn unknown_keys_and_wrong_types_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("s.toml");
    std::fs::write(&f, "adr = \"127.0.0.1:1\"\n").unwrap();
    let e = match parse_from(args(&["serve", "--config", f.to_str().unwrap()])) {
        Err(ParseError::Config(e)) => e.to_string(),
        _ => panic!("accepted an unknown key"),
    };
    assert!(e.contains("unknown key `adr`") && e.contains("addr"), "{e}");
    std::fs::write(&f, "addr = \"nowhere\"\n").unwrap();
    let e = match parse_from(args(&["serve", "--config", f.to_str().unwrap()])) {
        Err(ParseError::Config(e)) => e.to_string(),
        _ => panic!("accepted a bad address"),
    };
    assert!(e.contains("'nowhere'") && e.contains("--addr"), "{e}");
    std::fs::write(&f, "allow-unauthenticated = \"yes\"\n").unwrap();
    assert!(matches!(
        parse_from(args(&["serve", "--config", f.to_str().unwrap()])),
        Err(ParseError::Config(ConfigError::Value { .. }))
    ));
    std::fs::write(&f, "print-config = true\n").unwrap();
    assert!(matches!(
        parse_from(args(&["serve", "--config", f.to_str().unwrap()])),
        Err(ParseError::Config(ConfigError::UnknownKey { .. }))
    ));
}
