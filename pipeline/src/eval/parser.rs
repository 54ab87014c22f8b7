//! Exact-set accuracy of the BDD-X action parsers against ground-truth `action_predicates`.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use serde::{Deserialize, Serialize};

pub use crate::parser::ParserRow;
use crate::parser::{ActionClassifier, ActionParser};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Confusion {
    pub gold: Vec<String>,
    pub predicted: Vec<String>,
    pub count: usize,
    /// Up to 3 example texts.
    pub examples: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ParserReport {
    pub n: usize,
    pub exact: usize,
    pub accuracy: f64,
    /// Texts that map to no predicate while the label has some.
    pub unparsable: usize,
    /// Most frequent (gold, predicted) mismatches first.
    pub confusions: Vec<Confusion>,
}

/// (gold, predicted) predicate sets.
type SetPair = (Vec<String>, Vec<String>);

/// The combined parser (rules + the compiled-in classifier) over `rows`; `top` limits the
/// confusion list.
pub fn parser(rows: &[ParserRow], top: usize) -> ParserReport {
    parser_with(
        rows,
        top,
        ActionParser::Combined,
        ActionClassifier::embedded(),
    )
}

/// One parser over `rows`, with the given classifier (`None`: the rules stand in).
pub fn parser_with(
    rows: &[ParserRow],
    top: usize,
    which: ActionParser,
    model: Option<&ActionClassifier>,
) -> ParserReport {
    let mut exact = 0;
    let mut unparsable = 0;
    let mut conf: BTreeMap<SetPair, (usize, Vec<String>)> = BTreeMap::new();
    for r in rows {
        let got: Vec<String> = which
            .parse(&r.action, model)
            .into_iter()
            .map(str::to_string)
            .collect();
        let gold: Vec<String> = r
            .action_predicates
            .iter()
            .cloned()
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        if got == gold {
            exact += 1;
            continue;
        }
        if got.is_empty() {
            unparsable += 1;
        }
        let e = conf.entry((gold, got)).or_default();
        e.0 += 1;
        if e.1.len() < 3 {
            e.1.push(r.action.clone());
        }
    }
    let mut confusions: Vec<Confusion> = conf
        .into_iter()
        .map(|((gold, predicted), (count, examples))| Confusion {
            gold,
            predicted,
            count,
            examples,
        })
        .collect();
    confusions.sort_by_key(|c| std::cmp::Reverse(c.count));
    confusions.truncate(top);
    ParserReport {
        n: rows.len(),
        exact,
        accuracy: if rows.is_empty() {
            0.0
        } else {
            exact as f64 / rows.len() as f64
        },
        unparsable,
        confusions,
    }
}

/// The three parsers on one labelled file.
#[derive(Debug, Clone, Serialize)]
pub struct ParserFileReport {
    pub file: String,
    pub rows: usize,
    /// The file is the classifier's own training set (same rows, texts and labels): its
    /// classifier and combined numbers are not held-out.
    pub classifier_training_file: bool,
    pub accuracy: BTreeMap<&'static str, f64>,
}

/// `eval parser`: every parser on every file, and the chosen parser in full over all rows.
#[derive(Debug, Clone, Serialize)]
pub struct ParserComparison {
    /// The parser whose report is flattened into this one.
    pub parser: ActionParser,
    #[serde(flatten)]
    pub report: ParserReport,
    /// Each parser over all rows, without confusions.
    pub parsers: BTreeMap<&'static str, ParserReport>,
    pub files: Vec<ParserFileReport>,
    /// Where the classifier came from and what its cross-validation said.
    pub classifier: Option<ClassifierSummary>,
    /// Which of these numbers are held-out measures.
    pub honest: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct ClassifierSummary {
    pub trained_from: crate::parser::classifier::TrainingSet,
    pub c: f64,
    pub tau: f64,
    pub cv: crate::parser::classifier::CvReport,
}

/// What is and is not held out, said wherever parser accuracy is reported.
pub const HONEST_NUMBERS: &str = "held-out: the classifier and the combination on any file other \
    than the classifier's training file (bddx-real train.jsonl; its C and tau were chosen by \
    cross-validation on that file alone), and the cross-validated numbers on train.jsonl. Not \
    held-out: the rules on bddx-real train.jsonl and dev.jsonl (written by reading both), so the \
    rules' share of the combination on dev is optimistic too; anything on the training file.";

/// Runs every parser on each `(name, rows)` file with `model`, reporting `which` in full.
pub fn compare_parsers(
    files: &[(String, Vec<ParserRow>)],
    top: usize,
    which: ActionParser,
    model: Option<&ActionClassifier>,
) -> ParserComparison {
    let all: Vec<ParserRow> = files.iter().flat_map(|(_, r)| r.iter().cloned()).collect();
    let parsers = ActionParser::ALL
        .iter()
        .map(|&p| {
            let mut r = parser_with(&all, 0, p, model);
            r.confusions.clear();
            (p.name(), r)
        })
        .collect();
    let files = files
        .iter()
        .map(|(name, rows)| ParserFileReport {
            file: name.clone(),
            rows: rows.len(),
            classifier_training_file: model.is_some_and(|m| {
                let t = m.trained_from();
                crate::parser::classifier::TrainingSet::of(&t.source, rows) == *t
            }),
            accuracy: ActionParser::ALL
                .iter()
                .map(|&p| (p.name(), parser_with(rows, 0, p, model).accuracy))
                .collect(),
        })
        .collect();
    ParserComparison {
        parser: which,
        report: parser_with(&all, top, which, model),
        parsers,
        files,
        classifier: model.map(|m| ClassifierSummary {
            trained_from: m.trained_from().clone(),
            c: m.c(),
            tau: m.tau(),
            cv: m.cv().clone(),
        }),
        honest: HONEST_NUMBERS.into(),
    }
}

impl fmt::Display for ParserComparison {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "exact-set accuracy (rules / classifier / combined):")?;
        let row = |acc: &dyn Fn(&str) -> Option<f64>| {
            ActionParser::ALL
                .iter()
                .map(|p| acc(p.name()).map_or("n/a".into(), |a| format!("{a:.4}")))
                .collect::<Vec<_>>()
                .join(" / ")
        };
        for file in &self.files {
            writeln!(
                f,
                "  {:<40} {:>5} rows  {}{}",
                file.file,
                file.rows,
                row(&|p| file.accuracy.get(p).copied()),
                if file.classifier_training_file {
                    "  (the classifier's training file: not held-out)"
                } else {
                    ""
                }
            )?;
        }
        writeln!(
            f,
            "  {:<40} {:>5} rows  {}",
            "all",
            self.report.n,
            row(&|p| self.parsers.get(p).map(|r| r.accuracy))
        )?;
        if let Some(c) = &self.classifier {
            let best = |v: &[crate::parser::classifier::CvPoint], x: f64| {
                v.iter()
                    .find(|p| p.value == x)
                    .map_or(f64::NAN, |p| p.accuracy)
            };
            writeln!(
                f,
                "classifier: trained on {} ({} rows), C {}, tau {}; {}-fold cross-validation there: classifier {:.4}, combined {:.4} (rules {:.4}, not held-out)",
                c.trained_from.source,
                c.trained_from.rows,
                c.c,
                c.tau,
                c.cv.folds,
                best(&c.cv.classifier_by_c, c.c),
                best(&c.cv.combined_by_tau, c.tau),
                c.cv.rules_accuracy
            )?;
        }
        writeln!(f, "{}", self.honest)?;
        writeln!(
            f,
            "{}: {}/{} exact ({:.4}), unparsable {}; main confusions (gold -> predicted):",
            self.parser.name(),
            self.report.exact,
            self.report.n,
            self.report.accuracy,
            self.report.unparsable
        )?;
        for c in &self.report.confusions {
            writeln!(
                f,
                "  {:>4}  {:?} -> {:?}  e.g. {:?}",
                c.count,
                c.gold,
                c.predicted,
                c.examples.first().map(String::as_str).unwrap_or("")
            )?;
        }
        Ok(())
    }
}
