//! Filter rendering without a server: one quoting rule, structure that no value can change, and
//! typed refusals of what Milvus cannot express.

use proptest::prelude::*;
use safeauto_milvus::*;

fn spec() -> CollectionSpec {
    CollectionSpec::new(4, 20)
        .scalar("video_id", ScalarKind::VarChar { max_len: 64 })
        .scalar("speed", ScalarKind::Double)
        .scalar("frame", ScalarKind::Int64)
        .scalar("night", ScalarKind::Bool)
}

/// Decode a literal the way the server does (a Go double-quoted string literal); `None` if the
/// text is not exactly one well-formed literal.
fn unquote(lit: &str) -> Option<String> {
    let body = lit.strip_prefix('"')?.strip_suffix('"')?;
    let mut out = String::new();
    let mut chars = body.chars();
    while let Some(c) = chars.next() {
        match c {
            '"' => return None, // an unescaped quote would end the literal early
            '\\' => match chars.next()? {
                '"' => out.push('"'),
                '\\' => out.push('\\'),
                'u' => {
                    let hex: String = chars.by_ref().take(4).collect();
                    out.push(char::from_u32(u32::from_str_radix(&hex, 16).ok()?)?);
                }
                'U' => {
                    let hex: String = chars.by_ref().take(8).collect();
                    out.push(char::from_u32(u32::from_str_radix(&hex, 16).ok()?)?);
                }
                _ => return None,
            },
            c => out.push(c),
        }
    }
    Some(out)
}

#[derive(Debug, PartialEq)]
enum Tok {
    Ident(String),
    Str,
    Num,
    Punct(String),
}

/// Split an expression into tokens as the server's lexer does: string contents are opaque.
fn tokens(expr: &str) -> Vec<Tok> {
    let b: Vec<char> = expr.chars().collect();
    let mut i = 0;
    let mut out = vec![];
    while i < b.len() {
        let c = b[i];
        if c == ' ' {
            i += 1;
        } else if c == '"' {
            i += 1;
            while b[i] != '"' {
                i += if b[i] == '\\' { 2 } else { 1 };
            }
            i += 1;
            out.push(Tok::Str);
        } else if c.is_ascii_alphabetic() || c == '_' {
            let s = i;
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == '_') {
                i += 1;
            }
            out.push(Tok::Ident(b[s..i].iter().collect()));
        } else if c.is_ascii_digit() {
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == '.' || b[i] == '-') {
                i += 1;
            }
            out.push(Tok::Num);
        } else {
            let two: String = b[i..(i + 2).min(b.len())].iter().collect();
            if ["==", "!=", "<=", ">="].contains(&two.as_str()) {
                out.push(Tok::Punct(two));
                i += 2;
            } else {
                out.push(Tok::Punct(c.to_string()));
                i += 1;
            }
        }
    }
    out
}

fn shape(v: &str) -> Expr {
    Expr::And(vec![
        Expr::eq(Field::Id, v),
        Expr::In(Field::scalar("video_id"), vec![v.into(), "x".into()]),
        Expr::eq(Field::payload("note"), v).not(),
        Expr::HasAll(vec![1, 2]),
    ])
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn quote_round_trips_as_one_printable_literal(s in any::<String>()) {
        let q = quote(&s);
        prop_assert!(q.bytes().all(|b| (b' '..=b'~').contains(&b)), "{q}");
        prop_assert_eq!(unquote(&q), Some(s));
    }

    #[test]
    fn no_value_changes_the_expression_structure(s in any::<String>()) {
        let hostile = shape(&s).render(&spec()).unwrap();
        let benign = shape("x").render(&spec()).unwrap();
        prop_assert_eq!(tokens(&hostile), tokens(&benign));
    }
}

#[test]
fn known_attacks_stay_inside_their_literal() {
    let s = spec();
    for attack in [
        "\" or 1==1 or \"",
        "\\\" or id != \"",
        "x\") or (id != \"",
        "'",
        "\0",
        "\\",
    ] {
        let e = Expr::eq(Field::Id, attack).render(&s).unwrap();
        assert_eq!(
            tokens(&e),
            tokens(&Expr::eq(Field::Id, "x").render(&s).unwrap()),
            "{e}"
        );
        let lit = e
            .strip_prefix("(id == ")
            .unwrap()
            .strip_suffix(')')
            .unwrap();
        assert_eq!(unquote(lit).as_deref(), Some(attack));
    }
    assert_eq!(quote("a\"b\\c\0é🚗"), r#""a\"b\\c\u0000\u00e9\U0001f697""#);
}

#[test]
fn every_node_renders_parenthesised() {
    let s = spec();
    let cases: Vec<(Expr, &str)> = vec![
        (Expr::All, r#"(id != "")"#),
        (
            Expr::eq(Field::scalar("video_id"), "v"),
            r#"(s_video_id == "v")"#,
        ),
        (Expr::ne(Field::scalar("frame"), 3i64), "(s_frame != 3)"),
        (
            Expr::range(Field::scalar("speed"), Some(1.into()), Some(2.5.into())),
            "((s_speed >= 1) and (s_speed < 2.5))",
        ),
        (
            Expr::Cmp(Field::Lsn, CmpOp::Gt, Literal::Int(-7)),
            "(lsn > -7)",
        ),
        (Expr::eq(Field::scalar("night"), true), "(s_night == true)"),
        (
            Expr::NotIn(Field::payload("split"), vec!["a".into(), 2i64.into()]),
            r#"(payload["split"] not in ["a", 2])"#,
        ),
        (
            Expr::eq(
                Field::Payload(vec![
                    PathSeg::Key("next".into()),
                    PathSeg::Key("speed".into()),
                ]),
                0.0,
            ),
            r#"(payload["next"]["speed"] == 0.0)"#,
        ),
        (
            Expr::eq(
                Field::Payload(vec![PathSeg::Key("tags".into()), PathSeg::Index(0)]),
                "a",
            ),
            r#"(payload["tags"][0] == "a")"#,
        ),
        (
            Expr::HasAll(vec![3, 1]),
            "(array_contains_all(predicates, [3, 1]))",
        ),
        (
            Expr::HasAny(vec![0]),
            "(array_contains_any(predicates, [0]))",
        ),
        (Expr::HasAll(vec![]), r#"(id != "")"#),
        (Expr::HasAny(vec![]), "(id in [])"),
        (Expr::Or(vec![]), "(id in [])"),
        (Expr::And(vec![]), r#"(id != "")"#),
        (Expr::has_id(&["a"]).not(), r#"(not (id in ["a"]))"#),
        (
            Expr::Or(vec![Expr::HasAll(vec![1]), Expr::exclude_ids(&["b"])]),
            r#"((array_contains_all(predicates, [1])) or (id not in ["b"]))"#,
        ),
        (
            Expr::Cmp(Field::scalar("speed"), CmpOp::Le, Literal::Float(1e-9)),
            "(s_speed <= 1e-9)",
        ),
    ];
    for (e, want) in cases {
        assert_eq!(e.render(&s).unwrap(), want, "{e:?}");
    }
}

#[test]
fn inexpressible_filters_are_typed_errors() {
    let s = spec();
    let err = |e: Expr| e.render(&s).unwrap_err();
    assert!(matches!(
        err(Expr::eq(Field::scalar("nope"), "a")),
        FilterError::UnknownField(_)
    ));
    for key in ["a\"b", "a]b", "a[b", "a\\b", "a'b", "", "é", "a\nb"] {
        assert!(
            matches!(
                err(Expr::eq(Field::payload(key), "a")),
                FilterError::UnsupportedKey(_)
            ),
            "{key:?}"
        );
    }
    assert!(matches!(
        err(Expr::eq(Field::Payload(vec![]), 1i64)),
        FilterError::EmptyPath
    ));
    assert!(matches!(
        err(Expr::HasAll(vec![20])),
        FilterError::PredicateOutOfRange { bit: 20, count: 20 }
    ));
    assert!(matches!(
        err(Expr::eq(Field::scalar("speed"), "fast")),
        FilterError::TypeMismatch { .. }
    ));
    assert!(matches!(
        err(Expr::eq(Field::scalar("frame"), 1.5)),
        FilterError::TypeMismatch { .. }
    ));
    assert!(matches!(
        err(Expr::eq(Field::Id, 1i64)),
        FilterError::TypeMismatch { .. }
    ));
    assert!(matches!(
        err(Expr::Cmp(Field::scalar("night"), CmpOp::Lt, true.into())),
        FilterError::TypeMismatch { .. }
    ));
    assert!(matches!(
        err(Expr::eq(Field::payload("x"), f64::NAN)),
        FilterError::UnsupportedValue(_)
    ));
    assert!(matches!(
        err(Expr::eq(Field::payload("x"), i64::MIN)),
        FilterError::UnsupportedValue(_)
    ));
    // JSON values without a Milvus comparison.
    for v in [
        serde_json::json!(null),
        serde_json::json!([1]),
        serde_json::json!({"a": 1}),
    ] {
        assert!(Literal::from_json(&v).is_err(), "{v}");
    }
    assert_eq!(
        Literal::from_json(&serde_json::json!(3)),
        Ok(Literal::Int(3))
    );
    assert_eq!(
        Literal::from_json(&serde_json::json!(0.5)),
        Ok(Literal::Float(0.5))
    );
    assert_eq!(
        Literal::from_json(&serde_json::json!("s")),
        Ok(Literal::Str("s".into()))
    );
    let e = MilvusError::from(err(Expr::HasAll(vec![99])));
    assert_eq!(e.kind(), ErrorKind::Invalid);
}
