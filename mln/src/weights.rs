//! The weights file: `<weight>  <formula>` per soft formula, in rule-file order.
//!
//! Each line repeats its formula so a weights file can never be silently applied to a different
//! rule file: the formula is parsed and compared (fully parenthesised) with the rule file's.

use crate::error::{Location, MlnError};
use crate::program::Program;
use crate::syntax::{lex, strip_comments, Parser, Tok};

/// Reads one weight per soft formula of `program`, checking each line's formula matches.
pub fn parse_weights(text: &str, file: &str, program: &Program) -> Result<Vec<f64>, MlnError> {
    let clean = strip_comments(text, file)?;
    let soft: Vec<_> = program.formulas.iter().filter(|f| !f.is_hard()).collect();
    let mut out = Vec::with_capacity(soft.len());
    for (i, line) in clean.lines().enumerate() {
        let loc = |column: usize| Location {
            file: file.into(),
            line: i + 1,
            column,
        };
        let toks = lex(line, &loc)?;
        if toks[0].tok == Tok::End {
            continue;
        }
        let Tok::Number(w) = toks[0].tok else {
            return Err(MlnError::Weights {
                location: loc(toks[0].column),
                message: "expected a weight at the start of the line".into(),
            });
        };
        if !w.is_finite() {
            return Err(MlnError::Weights {
                location: loc(toks[0].column),
                message: format!("weight {w} is not finite"),
            });
        }
        let mut p = Parser::new(&toks, 1, &loc);
        let formula = p.formula()?;
        if p.peek().tok != Tok::End {
            return Err(p.error("end of line"));
        }
        let Some(expected) = soft.get(out.len()) else {
            return Err(MlnError::Weights {
                location: loc(1),
                message: format!(
                    "more weights than the {} soft formulas of {}",
                    soft.len(),
                    program.name
                ),
            });
        };
        if formula.to_parenthesised() != expected.formula.to_parenthesised() {
            return Err(MlnError::Weights {
                location: loc(toks[1].column),
                message: format!(
                    "formula does not match soft formula {} of {} (line {}): `{}`",
                    out.len() + 1,
                    program.name,
                    expected.line,
                    expected.text
                ),
            });
        }
        out.push(w);
    }
    if out.len() != soft.len() {
        return Err(MlnError::Weights {
            location: Location {
                file: file.into(),
                line: clean.lines().count(),
                column: 1,
            },
            message: format!(
                "{} weights for the {} soft formulas of {}",
                out.len(),
                soft.len(),
                program.name
            ),
        });
    }
    Ok(out)
}

/// Writes weights in the format [`parse_weights`] reads, with a provenance header.
pub fn format_weights(program: &Program, weights: &[f64], header: &str) -> String {
    let mut s = String::new();
    for l in header.lines() {
        s.push_str("// ");
        s.push_str(l);
        s.push('\n');
    }
    let soft = program.formulas.iter().filter(|f| !f.is_hard());
    for (f, w) in soft.zip(weights) {
        s.push_str(&format!(
            "{:<24}  {}\n",
            w.to_string(),
            f.formula.to_parenthesised()
        ));
    }
    s
}
