//! Caption metrics for action/justification text, single reference per item: corpus BLEU-4
//! (Papineni et al. 2002, as pycocoevalcap computes it: clipped n-gram counts summed over the
//! corpus, closest reference length for the brevity penalty) and CIDEr-D (Vedantam et al. 2015:
//! tf-idf n-gram cosine, n = 1..4, idf from the references, clipped counts, Gaussian length
//! penalty sigma = 6, x10). Tokenisation is lower-cased alphanumeric words, a simplification of
//! COCO's PTB tokenizer, so scores are close to but not bit-identical with pycocoevalcap.
//! METEOR needs WordNet synonyms and is not implemented.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CaptionScores {
    pub n: usize,
    pub bleu4: f64,
    pub cider_d: f64,
}

fn tokens(s: &str) -> Vec<String> {
    s.to_lowercase()
        .split(|c: char| !c.is_alphanumeric() && c != '\'')
        .filter(|w| !w.is_empty())
        .map(str::to_string)
        .collect()
}

fn ngrams(t: &[String], n: usize) -> HashMap<&[String], usize> {
    let mut m = HashMap::new();
    if t.len() >= n {
        for w in t.windows(n) {
            *m.entry(w).or_insert(0) += 1;
        }
    }
    m
}

/// Corpus BLEU-4 over (hypothesis, reference) pairs, in [0, 1].
pub fn bleu4(pairs: &[(&str, &str)]) -> f64 {
    let (mut hyp_len, mut ref_len) = (0usize, 0usize);
    let mut matched = [0usize; 4];
    let mut total = [0usize; 4];
    for (h, r) in pairs {
        let (h, r) = (tokens(h), tokens(r));
        hyp_len += h.len();
        ref_len += r.len();
        for n in 1..=4 {
            let rc = ngrams(&r, n);
            for (g, c) in ngrams(&h, n) {
                matched[n - 1] += c.min(rc.get(g).copied().unwrap_or(0));
            }
            total[n - 1] += h.len().saturating_sub(n - 1);
        }
    }
    if hyp_len == 0 {
        return 0.0;
    }
    // pycocoevalcap's tiny smoothing keeps log finite when an order has no match.
    let (tiny, small) = (1e-15, 1e-9);
    let log_p: f64 = (0..4)
        .map(|i| ((matched[i] as f64 + tiny) / (total[i] as f64 + small)).ln())
        .sum::<f64>()
        / 4.0;
    let ratio = (hyp_len as f64 + tiny) / (ref_len as f64 + small);
    let bp = if ratio < 1.0 {
        (1.0 - 1.0 / ratio).exp()
    } else {
        1.0
    };
    bp * log_p.exp()
}

/// Corpus CIDEr-D over (hypothesis, reference) pairs (0 to 10 per item, averaged).
pub fn cider_d(pairs: &[(&str, &str)]) -> f64 {
    if pairs.is_empty() {
        return 0.0;
    }
    let toks: Vec<(Vec<String>, Vec<String>)> =
        pairs.iter().map(|(h, r)| (tokens(h), tokens(r))).collect();
    let n_docs = toks.len() as f64;
    let mut score = 0.0;
    let mut df: [HashMap<&[String], f64>; 4] = Default::default();
    for (_, r) in &toks {
        for n in 1..=4 {
            for g in ngrams(r, n).into_keys() {
                *df[n - 1].entry(g).or_insert(0.0) += 1.0;
            }
        }
    }
    for (h, r) in &toks {
        let mut per_n = 0.0;
        for n in 1..=4 {
            let vec = |t: &[String]| -> HashMap<Vec<String>, f64> {
                ngrams(t, n)
                    .into_iter()
                    .map(|(g, c)| {
                        let idf = (n_docs / df[n - 1].get(g).copied().unwrap_or(0.0).max(1.0)).ln();
                        (g.to_vec(), c as f64 * idf)
                    })
                    .collect()
            };
            let (vh, vr) = (vec(h), vec(r));
            let norm =
                |v: &HashMap<Vec<String>, f64>| v.values().map(|x| x * x).sum::<f64>().sqrt();
            // CIDEr-D clips the hypothesis weight at the reference's.
            let dot: f64 = vh
                .iter()
                .map(|(g, &x)| {
                    x.min(vr.get(g).copied().unwrap_or(0.0)) * vr.get(g).copied().unwrap_or(0.0)
                })
                .sum();
            let (nh, nr) = (norm(&vh), norm(&vr));
            if nh > 0.0 && nr > 0.0 {
                let delta = h.len() as f64 - r.len() as f64;
                per_n += dot / (nh * nr) * (-(delta * delta) / (2.0 * 36.0)).exp();
            }
        }
        score += 10.0 * per_n / 4.0;
    }
    score / n_docs
}

pub fn captions(pairs: &[(&str, &str)]) -> CaptionScores {
    CaptionScores {
        n: pairs.len(),
        bleu4: bleu4(pairs),
        cider_d: cider_d(pairs),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bleu4_reference_values() {
        // 3 words have no 4-gram: COCO's smoothing makes p4 = 1e-15 / 1e-9, so BLEU = 1e-6^(1/4).
        let b = bleu4(&[("The car stops.", "the car stops")]);
        assert!((b - 1e-6f64.powf(0.25)).abs() < 1e-6, "{b}");
        let same = "the car slows down to a stop";
        assert!((bleu4(&[(same, same)]) - 1.0).abs() < 1e-9);
        // All n-gram precisions are 1; brevity penalty exp(1 - 7/4).
        let b = bleu4(&[("the car slows down", same)]);
        assert!((b - (-0.75f64).exp()).abs() < 1e-6, "{b}");
        // Reversed words: every unigram matches, no bigram does -> ~0 with COCO smoothing.
        assert!(bleu4(&[("stop a to down", same)]) < 1e-3);
        // p = 7/8, 5/7, 4/6, 3/5 and BP 1.
        let b = bleu4(&[("the car slows down to a full stop", same)]);
        let want = (7.0f64 / 8.0 * 5.0 / 7.0 * 4.0 / 6.0 * 3.0 / 5.0).powf(0.25);
        assert!((b - want).abs() < 1e-6, "{b} {want}");
    }

    #[test]
    fn cider_d_reference_values() {
        let pairs = [
            ("the car stops at the light", "the car stops at the light"),
            ("a truck turns left", "a truck turns left"),
        ];
        assert!((cider_d(&pairs) - 10.0).abs() < 1e-9);
        let off = [
            ("the car stops at the light", "a truck turns left"),
            ("a truck turns left", "the car stops at the light"),
        ];
        assert_eq!(cider_d(&off), 0.0);
        let partial = cider_d(&[
            ("the car stops", "the car stops at the light"),
            ("a truck turns left", "a truck turns left"),
        ]);
        assert!(partial > 0.0 && partial < 10.0, "{partial}");
    }
}
