//! Exact-set accuracy of the BDD-X action parser against ground-truth `action_predicates`.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::parser::bddx_actions;

/// One labelled action text.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ParserRow {
    pub id: String,
    pub action: String,
    pub action_predicates: Vec<String>,
}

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

/// Runs the parser over `rows`; `top` limits the confusion list.
pub fn parser(rows: &[ParserRow], top: usize) -> ParserReport {
    let mut exact = 0;
    let mut unparsable = 0;
    let mut conf: BTreeMap<SetPair, (usize, Vec<String>)> = BTreeMap::new();
    for r in rows {
        let got: Vec<String> = bddx_actions(&r.action)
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
