//! Rule-language parsing: precedence, warnings, strictness and error locations.

use safeauto_mln::program::Program;
use safeauto_mln::syntax::Formula;
use safeauto_mln::{Engine, Evidence, MlnError};

const DECLS: &str = "A(s)\nB(s)\nC(s)\n*E(s)\n";

fn parse(body: &str, strict: bool) -> Result<(Program, Vec<safeauto_mln::Warning>), MlnError> {
    Program::parse(&format!("{DECLS}{body}"), "t.mln", strict)
}

#[test]
fn standard_precedence_and_parenthesised_output() {
    let (p, w) = parse("1  E(x) => A(x) v B(x) ^ !C(x)\n", false).unwrap();
    // `^` binds tighter than `v`: E => (A v (B ^ !C)); and it is flagged as mixed.
    assert_eq!(
        p.formulas[0].formula.to_parenthesised(),
        "E(x) => (A(x) v (B(x) ^ !C(x)))"
    );
    assert_eq!(w.len(), 1);
    assert_eq!(w[0].location.line, 5);
    let (p, w) = parse("1  E(x) => (A(x) v B(x)) ^ !C(x)\n", false).unwrap();
    assert_eq!(
        p.formulas[0].formula.to_parenthesised(),
        "E(x) => ((A(x) v B(x)) ^ !C(x))"
    );
    assert!(w.is_empty());
    let (p, _) = parse("-2.5e-1  A(x) <=> !B(x) ^ C(x)\n", true).unwrap();
    assert_eq!(p.formulas[0].weight, Some(-0.25));
    assert!(matches!(p.formulas[0].formula, Formula::Iff(..)));
}

#[test]
fn unicode_operators_and_comments() {
    let body = "/* block\n comment */ 1  E(x) ⇒ ¬A(x) ∧ (B(x) ∨ C(x)) // tail\nA(x) ⇔ B(x).\n";
    let (p, w) = parse(body, true).unwrap();
    assert!(w.is_empty());
    assert_eq!(p.formulas.len(), 2);
    assert_eq!(p.formulas[0].text, "E(x) ⇒ ¬A(x) ∧ (B(x) ∨ C(x))");
    assert_eq!(p.formulas[0].line, 6);
    assert!(p.formulas[1].is_hard());
}

#[test]
fn strict_mode_refuses_mixed_operators() {
    let err = parse("1  A(x) ^ B(x) v C(x)\n", true).unwrap_err();
    assert!(
        matches!(&err, MlnError::Strict { location, .. } if location.line == 5),
        "{err}"
    );
}

#[test]
fn errors_name_line_column_and_expectation() {
    let err = parse("\n1  E(x) => (A(x) v B(x)\n", false).unwrap_err();
    match err {
        MlnError::Parse {
            location, expected, ..
        } => {
            assert_eq!((location.line, location.column), (6, 24));
            assert!(expected.contains(')'));
        }
        other => panic!("{other}"),
    }
    let err = parse("1  A(x) => B(x) => C(x)\n", false).unwrap_err();
    assert!(err.to_string().contains("does not chain"), "{err}");
    let err = parse("1  A(y)\n", false).unwrap_err();
    assert!(err.to_string().contains("t.mln:5:6"), "{err}");
    let err = parse("A(x) => B(x)\n", false).unwrap_err();
    assert!(err.to_string().contains("trailing `.`"), "{err}");
    let err = parse("1  A(x) => Nope(x)\n", false).unwrap_err();
    assert!(
        matches!(&err, MlnError::UndeclaredPredicate { name, location } if name == "Nope" && location.column == 12),
        "{err}"
    );
    let err = Program::parse("A(s)\nA(s)\n", "d.mln", false).unwrap_err();
    assert!(matches!(err, MlnError::DuplicatePredicate { .. }));
}

#[test]
fn worlds_file_errors() {
    let rules = format!("{DECLS}1  A(x)\n");
    let load = |w: &str| Engine::from_sources(&rules, "t.mln", Some((w, "t.worlds")), None, false);
    let err = load("A\nA, Z\n").unwrap_err();
    assert!(
        matches!(&err, MlnError::UndeclaredPredicate { name, location } if name == "Z" && location.line == 2 && location.column == 4),
        "{err}"
    );
    let err = load("A, E\n").unwrap_err();
    assert!(matches!(err, MlnError::BadWorldAtom { .. }), "{err}");
    let err = load("A, B\nB, A\n").unwrap_err();
    assert!(matches!(err, MlnError::DuplicateWorld { .. }), "{err}");
    let (e, _) = load("// c\nnone\nC, A\n").unwrap();
    assert_eq!(
        e.world_names(),
        vec![vec![], vec!["A".to_string(), "C".to_string()]]
    );
}

#[test]
fn weights_file_roundtrip_and_mismatch() {
    use safeauto_mln::weights::format_weights;
    let rules = format!("{DECLS}1  E(x) => A(x)\nA(x) => !B(x).\n2  B(x) v C(x)\n");
    let (e, _) = Engine::from_sources(&rules, "t.mln", None, None, true).unwrap();
    let text = format_weights(e.program(), &[0.125, -3.5], "test");
    let (e2, _) =
        Engine::from_sources(&rules, "t.mln", None, Some((&text, "t.weights")), true).unwrap();
    assert_eq!(e2.soft_weights(), vec![0.125, -3.5]);
    let ev = Evidence::from_true_names(&["E"]);
    assert_ne!(e.infer(&ev).unwrap(), e2.infer(&ev).unwrap());
    let wrong = "0.5  E(x) => B(x)\n1  B(x) v C(x)\n";
    let err = Engine::from_sources(&rules, "t.mln", None, Some((wrong, "w")), true).unwrap_err();
    assert!(
        matches!(&err, MlnError::Weights { location, .. } if location.line == 1),
        "{err}"
    );
    let short = "0.5  E(x) => A(x)\n";
    assert!(Engine::from_sources(&rules, "t.mln", None, Some((short, "w")), true).is_err());
}
