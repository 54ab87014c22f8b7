//! Milvus boolean expressions built from a small typed AST.
//!
//! Expressions are only ever produced by [`Expr::render`]: string literals go through one
//! function, [`quote`], and every operator node is parenthesised, so no value can change the
//! structure of the expression around it. JSON keys cannot be escaped at all in Milvus (the
//! server splits `payload["a"]["b"]` on `][` and strips quotes without unescaping), so keys are
//! restricted to a safe character set instead and anything else is refused.

use std::fmt::Write as _;

use crate::schema::{CollectionSpec, ScalarKind, ID, LSN, PAYLOAD, PREDICATES};

pub use crate::error::FilterError;

/// What an expression compares.
#[derive(Debug, Clone, PartialEq)]
pub enum Field {
    /// The primary key.
    Id,
    /// The write's log sequence number.
    Lsn,
    /// A scalar column declared in the [`CollectionSpec`].
    Scalar(String),
    /// A path into the JSON payload.
    Payload(Vec<PathSeg>),
}

#[derive(Debug, Clone, PartialEq)]
pub enum PathSeg {
    Key(String),
    Index(u32),
}

impl Field {
    pub fn scalar(name: impl Into<String>) -> Field {
        Field::Scalar(name.into())
    }

    /// A top-level payload key.
    pub fn payload(key: impl Into<String>) -> Field {
        Field::Payload(vec![PathSeg::Key(key.into())])
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Literal {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
}

impl Literal {
    /// A JSON scalar as a literal; JSON null, arrays and objects have no Milvus comparison.
    pub fn from_json(v: &serde_json::Value) -> Result<Literal, FilterError> {
        use serde_json::Value;
        match v {
            Value::String(s) => Ok(Literal::Str(s.clone())),
            Value::Bool(b) => Ok(Literal::Bool(*b)),
            Value::Number(n) => match (n.as_i64(), n.as_f64()) {
                (Some(i), _) => Ok(Literal::Int(i)),
                (None, Some(f)) => Ok(Literal::Float(f)),
                _ => Err(FilterError::UnsupportedValue(n.to_string())),
            },
            other => Err(FilterError::UnsupportedValue(other.to_string())),
        }
    }
}

impl From<&str> for Literal {
    fn from(s: &str) -> Literal {
        Literal::Str(s.to_string())
    }
}
impl From<String> for Literal {
    fn from(s: String) -> Literal {
        Literal::Str(s)
    }
}
impl From<i64> for Literal {
    fn from(v: i64) -> Literal {
        Literal::Int(v)
    }
}
impl From<f64> for Literal {
    fn from(v: f64) -> Literal {
        Literal::Float(v)
    }
}
impl From<bool> for Literal {
    fn from(v: bool) -> Literal {
        Literal::Bool(v)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CmpOp {
    Eq,
    Ne,
    Lt,
    Le,
    Gt,
    Ge,
}

impl CmpOp {
    fn token(self) -> &'static str {
        match self {
            CmpOp::Eq => "==",
            CmpOp::Ne => "!=",
            CmpOp::Lt => "<",
            CmpOp::Le => "<=",
            CmpOp::Gt => ">",
            CmpOp::Ge => ">=",
        }
    }
}

/// A filter. On a payload key that a row lacks, Milvus (2.3) makes `Ne` and `NotIn` true and
/// every other comparison false, so `Ne` and `Not(Eq)` agree.
#[derive(Debug, Clone, PartialEq)]
pub enum Expr {
    /// Every row.
    All,
    Cmp(Field, CmpOp, Literal),
    In(Field, Vec<Literal>),
    NotIn(Field, Vec<Literal>),
    /// The JSON array at a payload path holds the value (`json_contains`; false for a row whose
    /// value there is not an array).
    JsonContains(Field, Literal),
    /// The JSON array at a payload path holds one of the values (`json_contains_any`).
    JsonContainsAny(Field, Vec<Literal>),
    /// The row has every listed predicate bit.
    HasAll(Vec<u16>),
    /// The row has at least one listed predicate bit.
    HasAny(Vec<u16>),
    And(Vec<Expr>),
    Or(Vec<Expr>),
    Not(Box<Expr>),
}

impl Expr {
    pub fn eq(field: Field, v: impl Into<Literal>) -> Expr {
        Expr::Cmp(field, CmpOp::Eq, v.into())
    }

    pub fn ne(field: Field, v: impl Into<Literal>) -> Expr {
        Expr::Cmp(field, CmpOp::Ne, v.into())
    }

    /// `lo <= field < hi`, either bound optional.
    pub fn range(field: Field, lo: Option<Literal>, hi: Option<Literal>) -> Expr {
        let mut parts = Vec::new();
        if let Some(lo) = lo {
            parts.push(Expr::Cmp(field.clone(), CmpOp::Ge, lo));
        }
        if let Some(hi) = hi {
            parts.push(Expr::Cmp(field, CmpOp::Lt, hi));
        }
        Expr::And(parts)
    }

    pub fn has_id<S: AsRef<str>>(ids: &[S]) -> Expr {
        Expr::In(Field::Id, ids.iter().map(|s| s.as_ref().into()).collect())
    }

    pub fn exclude_ids<S: AsRef<str>>(ids: &[S]) -> Expr {
        Expr::NotIn(Field::Id, ids.iter().map(|s| s.as_ref().into()).collect())
    }

    pub fn and(self, other: Expr) -> Expr {
        match self {
            Expr::All => other,
            Expr::And(mut v) => {
                v.push(other);
                Expr::And(v)
            }
            e => Expr::And(vec![e, other]),
        }
    }

    #[allow(clippy::should_implement_trait)]
    pub fn not(self) -> Expr {
        Expr::Not(Box::new(self))
    }

    pub fn is_all(&self) -> bool {
        match self {
            Expr::All => true,
            Expr::And(v) => v.iter().all(Expr::is_all),
            Expr::HasAll(bits) => bits.is_empty(),
            _ => false,
        }
    }

    /// The Milvus expression text, checked against the collection's fields.
    pub fn render(&self, spec: &CollectionSpec) -> Result<String, FilterError> {
        let mut out = String::new();
        self.write(spec, &mut out)?;
        Ok(out)
    }

    fn write(&self, spec: &CollectionSpec, out: &mut String) -> Result<(), FilterError> {
        match self {
            // Ids are never empty (rows are validated on write), so this matches every row.
            Expr::All => {
                let _ = write!(out, "({ID} != \"\")");
            }
            Expr::Cmp(field, op, lit) => {
                let kind = field_kind(field, spec)?;
                check_literal(field, kind, lit, *op != CmpOp::Eq && *op != CmpOp::Ne)?;
                out.push('(');
                write_field(field, out)?;
                let _ = write!(out, " {} ", op.token());
                write_literal(lit, out)?;
                out.push(')');
            }
            Expr::In(field, lits) | Expr::NotIn(field, lits) => {
                let kind = field_kind(field, spec)?;
                out.push('(');
                write_field(field, out)?;
                out.push_str(if matches!(self, Expr::In(..)) {
                    " in ["
                } else {
                    " not in ["
                });
                for (i, lit) in lits.iter().enumerate() {
                    check_literal(field, kind, lit, false)?;
                    if i > 0 {
                        out.push_str(", ");
                    }
                    write_literal(lit, out)?;
                }
                out.push_str("])");
            }
            Expr::JsonContains(field, lit) => {
                let Field::Payload(_) = field else {
                    return Err(FilterError::TypeMismatch {
                        field: field_label(field),
                        message: "json_contains needs a payload path".into(),
                    });
                };
                check_literal(field, None, lit, false)?;
                out.push_str("(json_contains(");
                write_field(field, out)?;
                out.push_str(", ");
                write_literal(lit, out)?;
                out.push_str("))");
            }
            Expr::JsonContainsAny(field, lits) => {
                let Field::Payload(_) = field else {
                    return Err(FilterError::TypeMismatch {
                        field: field_label(field),
                        message: "json_contains_any needs a payload path".into(),
                    });
                };
                if lits.is_empty() {
                    return Expr::In(Field::Id, vec![]).write(spec, out);
                }
                out.push_str("(json_contains_any(");
                write_field(field, out)?;
                out.push_str(", [");
                for (i, lit) in lits.iter().enumerate() {
                    check_literal(field, None, lit, false)?;
                    if i > 0 {
                        out.push_str(", ");
                    }
                    write_literal(lit, out)?;
                }
                out.push_str("]))");
            }
            Expr::HasAll(bits) | Expr::HasAny(bits) => {
                if bits.is_empty() {
                    // No bit required: true for HasAll; no bit to have: false for HasAny.
                    return if matches!(self, Expr::HasAll(_)) {
                        Expr::All.write(spec, out)
                    } else {
                        Expr::In(Field::Id, vec![]).write(spec, out)
                    };
                }
                for &bit in bits {
                    if bit as usize >= spec.predicates {
                        return Err(FilterError::PredicateOutOfRange {
                            bit,
                            count: spec.predicates,
                        });
                    }
                }
                let func = if matches!(self, Expr::HasAll(_)) {
                    "array_contains_all"
                } else {
                    "array_contains_any"
                };
                let list: Vec<String> = bits.iter().map(u16::to_string).collect();
                let _ = write!(out, "({func}({PREDICATES}, [{}]))", list.join(", "));
            }
            Expr::And(parts) | Expr::Or(parts) => {
                let is_and = matches!(self, Expr::And(_));
                if parts.is_empty() {
                    return if is_and {
                        Expr::All.write(spec, out)
                    } else {
                        Expr::In(Field::Id, vec![]).write(spec, out)
                    };
                }
                out.push('(');
                for (i, p) in parts.iter().enumerate() {
                    if i > 0 {
                        out.push_str(if is_and { " and " } else { " or " });
                    }
                    p.write(spec, out)?;
                }
                out.push(')');
            }
            Expr::Not(inner) => {
                out.push_str("(not ");
                inner.write(spec, out)?;
                out.push(')');
            }
        }
        Ok(())
    }
}

/// Quote a string as a Milvus string literal. The output is pure printable ASCII: `"` and `\` are
/// backslash-escaped and every other character outside `' '..='~'` becomes `\uXXXX` or
/// `\UXXXXXXXX`, which the server decodes (it unquotes literals as Go string literals).
pub fn quote(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            ' '..='~' => out.push(c),
            c if (c as u32) <= 0xFFFF => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => {
                let _ = write!(out, "\\U{:08x}", c as u32);
            }
        }
    }
    out.push('"');
    out
}

/// Whether a JSON key can appear in a Milvus path: non-empty printable ASCII without quotes,
/// backslash or brackets.
pub fn valid_json_key(key: &str) -> bool {
    !key.is_empty()
        && key
            .bytes()
            .all(|b| (b' '..=b'~').contains(&b) && !matches!(b, b'"' | b'\'' | b'\\' | b'[' | b']'))
}

/// The type a field holds, for literal checks; `None` for JSON (any literal).
fn field_kind<'a>(
    field: &Field,
    spec: &'a CollectionSpec,
) -> Result<Option<&'a ScalarKind>, FilterError> {
    match field {
        Field::Id => Ok(Some(&ScalarKind::VarChar { max_len: 0 })),
        Field::Lsn => Ok(Some(&ScalarKind::Int64)),
        Field::Scalar(name) => spec
            .scalars
            .iter()
            .find(|s| s.name == *name)
            .map(|s| Some(&s.kind))
            .ok_or_else(|| FilterError::UnknownField(name.clone())),
        Field::Payload(_) => Ok(None),
    }
}

fn check_literal(
    field: &Field,
    kind: Option<&ScalarKind>,
    lit: &Literal,
    ordered: bool,
) -> Result<(), FilterError> {
    if let Literal::Float(f) = lit {
        if !f.is_finite() {
            return Err(FilterError::UnsupportedValue(f.to_string()));
        }
    }
    // The server parses the magnitude before the sign, and 2^63 does not fit an int64.
    if *lit == Literal::Int(i64::MIN) {
        return Err(FilterError::UnsupportedValue(i64::MIN.to_string()));
    }
    let Some(kind) = kind else { return Ok(()) };
    let ok = matches!(
        (kind, lit),
        (ScalarKind::VarChar { .. }, Literal::Str(_))
            | (ScalarKind::Int64, Literal::Int(_))
            | (ScalarKind::Double, Literal::Int(_) | Literal::Float(_))
            | (ScalarKind::Bool, Literal::Bool(_))
    );
    if !ok {
        return Err(FilterError::TypeMismatch {
            field: field_label(field),
            message: format!("a {kind:?} field cannot be compared with {lit:?}"),
        });
    }
    if ordered && *kind == ScalarKind::Bool {
        return Err(FilterError::TypeMismatch {
            field: field_label(field),
            message: "booleans have no order".into(),
        });
    }
    Ok(())
}

fn field_label(field: &Field) -> String {
    let mut s = String::new();
    match write_field(field, &mut s) {
        Ok(()) => s,
        Err(_) => format!("{field:?}"),
    }
}

fn write_field(field: &Field, out: &mut String) -> Result<(), FilterError> {
    match field {
        Field::Id => out.push_str(ID),
        Field::Lsn => out.push_str(LSN),
        Field::Scalar(name) => out.push_str(&crate::schema::scalar_column(name)),
        Field::Payload(path) => {
            if path.is_empty() {
                return Err(FilterError::EmptyPath);
            }
            out.push_str(PAYLOAD);
            for seg in path {
                match seg {
                    PathSeg::Key(k) => {
                        if !valid_json_key(k) {
                            return Err(FilterError::UnsupportedKey(k.clone()));
                        }
                        let _ = write!(out, "[\"{k}\"]");
                    }
                    PathSeg::Index(i) => {
                        let _ = write!(out, "[{i}]");
                    }
                }
            }
        }
    }
    Ok(())
}

fn write_literal(lit: &Literal, out: &mut String) -> Result<(), FilterError> {
    match lit {
        Literal::Str(s) => out.push_str(&quote(s)),
        Literal::Int(i) => {
            let _ = write!(out, "{i}");
        }
        Literal::Float(f) => {
            if !f.is_finite() {
                return Err(FilterError::UnsupportedValue(f.to_string()));
            }
            // `{:?}` always prints a decimal point or an exponent, so the server reads a float.
            let _ = write!(out, "{f:?}");
        }
        Literal::Bool(b) => out.push_str(if *b { "true" } else { "false" }),
    }
    Ok(())
}
