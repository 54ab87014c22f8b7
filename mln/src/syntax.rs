//! Lexer and recursive-descent parser for one formula line.
//!
//! Grammar (standard precedence `! > ^ > v > => > <=>`; `=>` and `<=>` do not chain, because
//! Alchemy's left-associative reading of `a => b => c` is a trap nobody means):
//! ```text
//! formula := imp [ "<=>" imp ]
//! imp     := or  [ "=>"  or  ]
//! or      := and { "v" and }
//! and     := un  { "^" un }
//! un      := "!" un | "(" formula ")" | Pred "(" "x" ")"
//! ```

use crate::error::{Location, MlnError, Warning};

/// A parsed formula over unary predicates of the single scenario variable `x`.
#[derive(Debug, Clone, PartialEq)]
pub enum Formula {
    Atom { name: String, column: usize },
    Not(Box<Formula>),
    And(Vec<Formula>),
    Or(Vec<Formula>),
    Imp(Box<Formula>, Box<Formula>),
    Iff(Box<Formula>, Box<Formula>),
}

impl Formula {
    /// Every atom with its column, in source order.
    pub fn atoms(&self) -> Vec<(&str, usize)> {
        let mut out = Vec::new();
        self.collect_atoms(&mut out);
        out
    }

    fn collect_atoms<'a>(&'a self, out: &mut Vec<(&'a str, usize)>) {
        match self {
            Formula::Atom { name, column } => out.push((name, *column)),
            Formula::Not(a) => a.collect_atoms(out),
            Formula::And(v) | Formula::Or(v) => v.iter().for_each(|f| f.collect_atoms(out)),
            Formula::Imp(a, b) | Formula::Iff(a, b) => {
                a.collect_atoms(out);
                b.collect_atoms(out);
            }
        }
    }

    /// Fully parenthesised ASCII text: what we hand to tools with other precedence rules
    /// (pracmln's StandardGrammar binds `v` tighter than `^`).
    pub fn to_parenthesised(&self) -> String {
        match self {
            Formula::Atom { name, .. } => format!("{name}(x)"),
            Formula::Not(a) => match **a {
                Formula::Atom { .. } => format!("!{}", a.to_parenthesised()),
                _ => format!("!({})", a.to_parenthesised()),
            },
            Formula::And(v) => join(v, " ^ "),
            Formula::Or(v) => join(v, " v "),
            Formula::Imp(a, b) => format!("{} => {}", wrap(a), wrap(b)),
            Formula::Iff(a, b) => format!("{} <=> {}", wrap(a), wrap(b)),
        }
    }
}

fn wrap(f: &Formula) -> String {
    match f {
        Formula::Atom { .. } | Formula::Not(_) => f.to_parenthesised(),
        _ => format!("({})", f.to_parenthesised()),
    }
}

fn join(v: &[Formula], sep: &str) -> String {
    v.iter().map(wrap).collect::<Vec<_>>().join(sep)
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Tok {
    Ident(String),
    Number(f64),
    Not,
    And,
    Or,
    Imp,
    Iff,
    LParen,
    RParen,
    Dot,
    Star,
    End,
}

impl Tok {
    fn describe(&self) -> String {
        match self {
            Tok::Ident(s) => format!("`{s}`"),
            Tok::Number(n) => format!("number `{n}`"),
            Tok::Not => "`!`".into(),
            Tok::And => "`^`".into(),
            Tok::Or => "`v`".into(),
            Tok::Imp => "`=>`".into(),
            Tok::Iff => "`<=>`".into(),
            Tok::LParen => "`(`".into(),
            Tok::RParen => "`)`".into(),
            Tok::Dot => "`.`".into(),
            Tok::Star => "`*`".into(),
            Tok::End => "end of line".into(),
        }
    }
}

/// A token with its 1-based column.
#[derive(Debug, Clone)]
pub(crate) struct Spanned {
    pub tok: Tok,
    pub column: usize,
}

/// Replaces `//` and `/* */` comments by spaces, keeping newlines so lines and columns stay true.
pub(crate) fn strip_comments(text: &str, file: &str) -> Result<String, MlnError> {
    let chars: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let (mut i, mut line, mut col) = (0, 1, 1);
    while i < chars.len() {
        let c = chars[i];
        if c == '/' && chars.get(i + 1) == Some(&'/') {
            while i < chars.len() && chars[i] != '\n' {
                out.push(' ');
                i += 1;
            }
            continue;
        }
        if c == '/' && chars.get(i + 1) == Some(&'*') {
            let (start_line, start_col) = (line, col);
            out.push_str("  ");
            i += 2;
            col += 2;
            loop {
                match chars.get(i) {
                    None => {
                        return Err(MlnError::Parse {
                            location: Location {
                                file: file.into(),
                                line: start_line,
                                column: start_col,
                            },
                            expected: "`*/` closing this comment".into(),
                            found: "end of file".into(),
                        })
                    }
                    Some('*') if chars.get(i + 1) == Some(&'/') => {
                        out.push_str("  ");
                        i += 2;
                        col += 2;
                        break;
                    }
                    Some('\n') => {
                        out.push('\n');
                        line += 1;
                        col = 1;
                        i += 1;
                    }
                    Some(_) => {
                        out.push(' ');
                        col += 1;
                        i += 1;
                    }
                }
            }
            continue;
        }
        out.push(c);
        if c == '\n' {
            line += 1;
            col = 1;
        } else {
            col += 1;
        }
        i += 1;
    }
    Ok(out)
}

/// Splits one line into tokens; `v` alone is the disjunction, Unicode operators are accepted.
pub(crate) fn lex(line: &str, loc: &dyn Fn(usize) -> Location) -> Result<Vec<Spanned>, MlnError> {
    let chars: Vec<char> = line.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        let column = i + 1;
        let rest: String = chars[i..chars.len().min(i + 3)].iter().collect();
        let (tok, len) = if c.is_whitespace() {
            i += 1;
            continue;
        } else if rest.starts_with("<=>") {
            (Tok::Iff, 3)
        } else if rest.starts_with("=>") {
            (Tok::Imp, 2)
        } else {
            match c {
                '!' | '¬' => (Tok::Not, 1),
                '^' | '∧' => (Tok::And, 1),
                '∨' => (Tok::Or, 1),
                '⇒' | '→' => (Tok::Imp, 1),
                '⇔' | '↔' => (Tok::Iff, 1),
                '(' => (Tok::LParen, 1),
                ')' => (Tok::RParen, 1),
                '*' => (Tok::Star, 1),
                '.' if !chars.get(i + 1).is_some_and(|d| d.is_ascii_digit()) => (Tok::Dot, 1),
                c if c.is_ascii_digit() || c == '-' || c == '+' || c == '.' => {
                    let mut j = i + 1;
                    while j < chars.len()
                        && (chars[j].is_ascii_digit()
                            || chars[j] == '.'
                            || chars[j] == 'e'
                            || chars[j] == 'E'
                            || ((chars[j] == '-' || chars[j] == '+')
                                && matches!(chars[j - 1], 'e' | 'E')))
                    {
                        j += 1;
                    }
                    let text: String = chars[i..j].iter().collect();
                    let n: f64 = text.parse().map_err(|_| MlnError::Parse {
                        location: loc(column),
                        expected: "a number".into(),
                        found: format!("`{text}`"),
                    })?;
                    (Tok::Number(n), j - i)
                }
                c if c.is_alphabetic() || c == '_' => {
                    let mut j = i + 1;
                    while j < chars.len() && (chars[j].is_alphanumeric() || chars[j] == '_') {
                        j += 1;
                    }
                    let text: String = chars[i..j].iter().collect();
                    (
                        if text == "v" {
                            Tok::Or
                        } else {
                            Tok::Ident(text)
                        },
                        j - i,
                    )
                }
                other => {
                    return Err(MlnError::Parse {
                        location: loc(column),
                        expected: "a predicate, an operator (! ^ v => <=>) or a parenthesis".into(),
                        found: format!("`{other}`"),
                    })
                }
            }
        };
        out.push(Spanned { tok, column });
        i += len;
    }
    out.push(Spanned {
        tok: Tok::End,
        column: chars.len() + 1,
    });
    Ok(out)
}

/// Parses tokens `toks[pos..]` as one formula; `stop` is the token allowed to follow it.
pub(crate) struct Parser<'a> {
    toks: &'a [Spanned],
    pos: usize,
    loc: &'a dyn Fn(usize) -> Location,
    pub warnings: Vec<Warning>,
}

impl<'a> Parser<'a> {
    pub fn new(toks: &'a [Spanned], pos: usize, loc: &'a dyn Fn(usize) -> Location) -> Self {
        Parser {
            toks,
            pos,
            loc,
            warnings: Vec::new(),
        }
    }

    pub fn peek(&self) -> &Spanned {
        &self.toks[self.pos.min(self.toks.len() - 1)]
    }

    pub fn bump(&mut self) -> Spanned {
        let t = self.peek().clone();
        if self.pos < self.toks.len() {
            self.pos += 1;
        }
        t
    }

    pub fn error(&self, expected: &str) -> MlnError {
        let t = self.peek();
        MlnError::Parse {
            location: (self.loc)(t.column),
            expected: expected.into(),
            found: t.tok.describe(),
        }
    }

    pub fn formula(&mut self) -> Result<Formula, MlnError> {
        let a = self.imp()?;
        if self.peek().tok == Tok::Iff {
            self.bump();
            let b = self.imp()?;
            if self.peek().tok == Tok::Iff {
                return Err(self.error("parentheses: `<=>` does not chain"));
            }
            return Ok(Formula::Iff(Box::new(a), Box::new(b)));
        }
        Ok(a)
    }

    fn imp(&mut self) -> Result<Formula, MlnError> {
        let a = self.or()?;
        if self.peek().tok == Tok::Imp {
            self.bump();
            let b = self.or()?;
            if self.peek().tok == Tok::Imp {
                return Err(self.error("parentheses: `=>` does not chain"));
            }
            return Ok(Formula::Imp(Box::new(a), Box::new(b)));
        }
        Ok(a)
    }

    fn or(&mut self) -> Result<Formula, MlnError> {
        let start = self.peek().column;
        let (first, mut mixed) = self.and()?;
        let mut terms = vec![first];
        while self.peek().tok == Tok::Or {
            self.bump();
            let (t, bare) = self.and()?;
            mixed |= bare;
            terms.push(t);
        }
        if terms.len() == 1 {
            return Ok(terms.pop().unwrap_or(Formula::And(Vec::new())));
        }
        // A bare conjunction directly under a disjunction means `^` and `v` were mixed at one
        // level: the paper's own rules are ambiguous there, so make the author say what they mean.
        if mixed {
            self.warnings.push(Warning {
                location: (self.loc)(start),
                message: "`^` and `v` mixed without parentheses; read with standard precedence \
                          (`^` binds tighter); add parentheses to make the meaning explicit"
                    .into(),
            });
        }
        Ok(Formula::Or(terms))
    }

    /// The conjunction and whether it is bare (two or more `^`-joined terms, not in parentheses).
    fn and(&mut self) -> Result<(Formula, bool), MlnError> {
        let mut terms = vec![self.unary()?];
        while self.peek().tok == Tok::And {
            self.bump();
            terms.push(self.unary()?);
        }
        Ok(if terms.len() == 1 {
            (terms.pop().unwrap_or(Formula::And(Vec::new())), false)
        } else {
            (Formula::And(terms), true)
        })
    }

    fn unary(&mut self) -> Result<Formula, MlnError> {
        match self.peek().tok.clone() {
            Tok::Not => {
                self.bump();
                Ok(Formula::Not(Box::new(self.unary()?)))
            }
            Tok::LParen => {
                self.bump();
                let f = self.formula()?;
                if self.peek().tok != Tok::RParen {
                    return Err(self.error("`)`"));
                }
                self.bump();
                Ok(f)
            }
            Tok::Ident(name) => {
                let column = self.peek().column;
                self.bump();
                self.expect(Tok::LParen, "`(` after the predicate name")?;
                match self.bump().tok {
                    Tok::Ident(v) if v == "x" => {}
                    _ => {
                        self.pos -= 1;
                        return Err(self.error("the scenario variable `x`"));
                    }
                }
                self.expect(Tok::RParen, "`)`")?;
                Ok(Formula::Atom { name, column })
            }
            _ => Err(self.error("a predicate, `!` or `(`")),
        }
    }

    pub fn expect(&mut self, tok: Tok, what: &str) -> Result<(), MlnError> {
        if self.peek().tok != tok {
            return Err(self.error(what));
        }
        self.bump();
        Ok(())
    }
}
