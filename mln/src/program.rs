//! A rule file: predicate declarations and weighted / hard formulas (Alchemy-style `.mln`).
//!
//! Line forms (after comments are removed):
//! - `Keep(scenario)` / `*StopSign(scenario)`: a declaration; `*` marks an observed predicate
//!   (the Tuffy/RockIt closed-world convention).
//! - `1.5  StopSign(x) => Stop(x)`: a soft formula with its weight.
//! - `SolidRedLight(x) => !Accelerate(x).`: a hard formula (trailing `.`), a mask on worlds.

use crate::error::{Location, MlnError, Warning};
use crate::syntax::{lex, strip_comments, Formula, Parser, Tok};

/// A declared unary predicate.
#[derive(Debug, Clone, PartialEq)]
pub struct Predicate {
    pub name: String,
    pub observed: bool,
    pub line: usize,
}

/// One formula of the file; `weight == None` means hard.
#[derive(Debug, Clone, PartialEq)]
pub struct FormulaDef {
    /// The formula as written (without weight and trailing `.`), used in reports.
    pub text: String,
    pub formula: Formula,
    pub weight: Option<f64>,
    pub line: usize,
}

impl FormulaDef {
    pub fn is_hard(&self) -> bool {
        self.weight.is_none()
    }
}

/// A parsed, name-checked rule file.
#[derive(Debug, Clone, PartialEq)]
pub struct Program {
    pub name: String,
    pub predicates: Vec<Predicate>,
    pub formulas: Vec<FormulaDef>,
}

impl Program {
    /// Parses `text` (named `file` in messages). Mixed `^`/`v` is a warning, or an error if `strict`.
    pub fn parse(
        text: &str,
        file: &str,
        strict: bool,
    ) -> Result<(Program, Vec<Warning>), MlnError> {
        let clean = strip_comments(text, file)?;
        let mut program = Program {
            name: file.to_string(),
            predicates: Vec::new(),
            formulas: Vec::new(),
        };
        let mut warnings = Vec::new();
        for (i, raw) in clean.lines().enumerate() {
            let line_no = i + 1;
            let loc = |column: usize| Location {
                file: file.to_string(),
                line: line_no,
                column,
            };
            let toks = lex(raw, &loc)?;
            if toks[0].tok == Tok::End {
                continue;
            }
            if let Some(decl) = declaration(&toks) {
                let (observed, name) = decl;
                if program.predicates.iter().any(|p| p.name == name) {
                    return Err(MlnError::DuplicatePredicate {
                        location: loc(1),
                        name,
                    });
                }
                program.predicates.push(Predicate {
                    name,
                    observed,
                    line: line_no,
                });
                continue;
            }
            let mut p = Parser::new(&toks, 0, &loc);
            let weight = match p.peek().tok {
                Tok::Number(w) => {
                    p.bump();
                    Some(w)
                }
                _ => None,
            };
            let body_start = p.peek().column;
            let formula = p.formula()?;
            let mut body_end = p.peek().column;
            match (weight, &p.peek().tok) {
                (Some(_), Tok::End) => {}
                (None, Tok::Dot) => {
                    p.bump();
                    if p.peek().tok != Tok::End {
                        return Err(p.error("end of line after the hard formula's `.`"));
                    }
                }
                (Some(_), Tok::Dot) => {
                    return Err(p.error(
                        "end of line (a formula has either a weight or a trailing `.`, not both)",
                    ))
                }
                (None, Tok::End) => {
                    return Err(MlnError::Parse {
                        location: loc(body_start),
                        expected: "a leading weight or a trailing `.` (hard formula)".into(),
                        found: "a formula with neither".into(),
                    })
                }
                _ => return Err(p.error("an operator or end of line")),
            }
            for (name, column) in formula.atoms() {
                if !program.predicates.iter().any(|d| d.name == name) {
                    return Err(MlnError::UndeclaredPredicate {
                        location: loc(column),
                        name: name.to_string(),
                    });
                }
            }
            for w in p.warnings {
                if strict {
                    return Err(MlnError::Strict {
                        location: w.location,
                        message: w.message,
                    });
                }
                warnings.push(w);
            }
            body_end = body_end.max(body_start);
            let text: String = raw
                .chars()
                .skip(body_start - 1)
                .take(body_end - body_start)
                .collect();
            program.formulas.push(FormulaDef {
                text: text.trim().to_string(),
                formula,
                weight,
                line: line_no,
            });
        }
        if !program.predicates.iter().any(|p| !p.observed) {
            return Err(MlnError::Invalid {
                file: file.into(),
                message: "no action (unobserved) predicate is declared".into(),
            });
        }
        Ok((program, warnings))
    }

    pub fn predicate_index(&self, name: &str) -> Option<usize> {
        self.predicates.iter().position(|p| p.name == name)
    }
}

/// `*? Ident ( Ident )` alone on a line, where the argument is a domain name, not the variable `x`.
fn declaration(toks: &[crate::syntax::Spanned]) -> Option<(bool, String)> {
    let (observed, rest) = match toks.first().map(|t| &t.tok) {
        Some(Tok::Star) => (true, &toks[1..]),
        _ => (false, toks),
    };
    match rest.iter().map(|t| &t.tok).collect::<Vec<_>>().as_slice() {
        [Tok::Ident(name), Tok::LParen, Tok::Ident(domain), Tok::RParen, Tok::End]
            if domain != "x" =>
        {
            Some((observed, name.clone()))
        }
        _ => None,
    }
}
