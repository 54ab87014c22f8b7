//! MLLM answer text -> predicates. BDD-X answers are free text, mapped to the 16 action
//! predicates offline (the release used GPT-4o, which also produced the ground-truth labels from
//! the same texts) by two parsers: a keyword grammar ([`bddx_rule_actions`]) and a learned text
//! classifier ([`classifier`], trained on bddx-real `train.jsonl`, compiled into the crate).
//! [`bddx_actions`] combines them: the rules answer unless they find no action or the classifier
//! is confident of another set. DriveLM answers are fixed option sentences, mapped by the paper's
//! table.

use std::collections::BTreeSet;

pub mod classifier;

pub use classifier::{ActionClassifier, ClassifierPrediction};

/// One labelled BDD-X action text (the fields of a bddx-real row the parsers need).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ParserRow {
    pub id: String,
    pub action: String,
    pub action_predicates: Vec<String>,
}

/// Which BDD-X action parser to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionParser {
    /// The keyword grammar alone.
    Rules,
    /// The learned classifier alone.
    Classifier,
    /// The rules, overruled by the classifier where they are unsure.
    Combined,
}

impl ActionParser {
    pub const ALL: [ActionParser; 3] = [
        ActionParser::Rules,
        ActionParser::Classifier,
        ActionParser::Combined,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ActionParser::Rules => "rules",
            ActionParser::Classifier => "classifier",
            ActionParser::Combined => "combined",
        }
    }

    /// Parses `text` with this parser and the given classifier (`None`: the rules stand in).
    pub fn parse(self, text: &str, model: Option<&ActionClassifier>) -> BTreeSet<&'static str> {
        match (self, model) {
            (ActionParser::Rules, _) | (_, None) => bddx_rule_actions(text),
            (ActionParser::Classifier, Some(m)) => m.predict(text).set,
            (ActionParser::Combined, Some(m)) => {
                m.combine(bddx_rule_actions(text), &m.predict(text))
            }
        }
    }
}

/// Maps a BDD-X action sentence ("The car slows down to a stop") to its action predicates with
/// the combined parser (rules, overruled by the compiled-in classifier where they are unsure).
/// An empty set means the text names no driving action (the answer counts as unparsable).
pub fn bddx_actions(text: &str) -> BTreeSet<&'static str> {
    ActionParser::Combined.parse(text, ActionClassifier::embedded())
}

/// The 16 BDD-X action predicates in the schema's order.
pub const BDDX_ACTIONS: [&str; 16] = [
    "Keep",
    "Accelerate",
    "Decelerate",
    "Stop",
    "Reverse",
    "TurnLeft",
    "TurnRight",
    "UTurn",
    "Merge",
    "LeftPass",
    "RightPass",
    "Yield",
    "ChangeToLeftLane",
    "ChangeToRightLane",
    "Park",
    "PullOver",
];

/// The 7 DriveLM action predicates.
pub const DRIVELM_ACTIONS: [&str; 7] = [
    "Normal", "Fast", "Slow", "Stop", "Left", "Right", "Straight",
];

/// Lower-cased words of a text, punctuation removed ("u-turn" -> "uturn", "n't" -> " not"): what
/// both the rules and the classifier read.
pub fn normalise(raw: &str) -> String {
    let lowered = raw
        .to_lowercase()
        .replace("u-turn", "uturn")
        .replace("n't", " not");
    let cleaned: String = lowered
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { ' ' })
        .collect();
    cleaned.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Normalised text padded with spaces so " word" matches word starts.
struct Text(String);

impl Text {
    fn new(raw: &str) -> Self {
        Text(format!(" {} ", normalise(raw)))
    }
    fn has(&self, words: &[&str]) -> bool {
        words.iter().any(|w| self.0.contains(w))
    }
    fn erase(&mut self, words: &[&str]) {
        for w in words {
            self.0 = self.0.replace(w, " ");
        }
    }
}

/// The keyword grammar: a BDD-X action sentence to its action predicates (empty: no action
/// named). Written by reading bddx-real train.jsonl and dev.jsonl, so its accuracy there is not a
/// held-out measure.
pub fn bddx_rule_actions(text: &str) -> BTreeSet<&'static str> {
    let mut t = Text::new(text);
    let mut s: BTreeSet<&'static str> = BTreeSet::new();
    // Phrases that mention an action word without performing it.
    t.erase(&[
        "stop sign",
        "stop light",
        "stopping sign",
        "without stopping",
        "parkway",
    ]);
    if t.has(&["not moving", "not move", "no longer moving", "not driving"]) {
        s.insert("Stop");
        t.erase(&["not moving", "not move", "no longer moving", "not driving"]);
    }
    if t.has(&[
        "revers",
        "back up",
        "backs up",
        "backing",
        "backed up",
        "backs out",
        "backs into",
    ]) {
        s.insert("Reverse");
    }
    if (t.has(&[" park"]) && !t.has(&["parking lot", "parked car", "parked vehicle"]))
        || t.has(&["into a parking", "parks"])
    {
        s.insert("Park");
    }
    if t.has(&[
        "uturn",
        "u turn",
        "turn around",
        "turns around",
        "turning around",
    ]) {
        s.insert("UTurn");
    }
    if t.has(&["merg"]) {
        s.insert("Merge");
    }
    if t.has(&[
        "pull over",
        "pulls over",
        "pulling over",
        "pulled over",
        "pulls to the side",
        "pulls to the curb",
        "pull to the side",
        "pulls out",
        "pulling out",
        "pulls off",
        "pulling to the side",
        "to the curb",
        "side of the road",
    ]) {
        s.insert("PullOver");
    }
    if t.has(&[" around ", "pass", "overtak"]) {
        // The labels never say which side; both are set together.
        s.insert("LeftPass");
        s.insert("RightPass");
    }
    if t.has(&["yield"]) {
        s.insert("Yield");
    }
    lane_changes(&t, &mut s);
    if t.has(&["stays to", "keeps to", "stays in", "keeps in"]) {
        // "stays to the right" is keeping the lane, not turning.
        t.erase(&[" left", " right"]);
        t.0.push_str(" driv ");
    }
    let lateral = [
        "ChangeToLeftLane",
        "ChangeToRightLane",
        "Merge",
        "PullOver",
        "UTurn",
        "LeftPass",
    ];
    if !lateral.iter().any(|p| s.contains(p)) && !t.has(&[" lane"]) {
        if t.has(&["left"]) {
            s.insert("TurnLeft");
        }
        if t.has(&["right"]) {
            s.insert("TurnRight");
        }
    }
    if t.has(&[
        " stop",
        "stationary",
        "standstill",
        "halt",
        "at rest",
        "idle",
        "still ",
        "wait",
        "sits ",
        "sitting",
        "ceases",
        "rests",
        "remains",
        "stood",
        "fixed position",
        "a rest",
    ]) && !s.contains("Park")
    {
        s.insert("Stop");
    }
    if t.has(&[
        "slows",
        "slowing",
        "slow down",
        "slowed",
        "brak",
        "decelerat",
        "reduc",
        "slower",
        "very slow",
        "right slowly",
        "left slowly",
    ]) || (t.has(&["comes to a", "coming to a", "near stop"]) && s.contains("Stop"))
    {
        s.insert("Decelerate");
    }
    let starting = t.has(&["start", "begin", "began"]);
    if t.has(&[
        "accelerat",
        "speed up",
        "speeds up",
        "speeding up",
        "gains speed",
        "gaining speed",
        "picks up",
        "picking up",
        "faster",
        "increas",
        "resum",
        "takes off",
        "quickly",
        " fast",
        "start",
        "begin",
        "began",
        "edges forward",
    ]) && !(starting && s.contains("Decelerate"))
        && !(s.contains("Stop") && t.has(&["quick", "fast"]))
    {
        s.insert("Accelerate");
    }
    if keeps_going(&t, &s) {
        s.insert("Keep");
    }
    s
}

fn lane_changes(t: &Text, s: &mut BTreeSet<&'static str>) {
    let into_lane = t.has(&["lane"])
        && t.has(&[
            " into ",
            " to the ",
            " over",
            "chang",
            "switch",
            "pull",
            "moves to",
            "moving to",
            "move to",
            "shift",
            "drift",
            "lanes",
        ]);
    let sideways = t.has(&["shift", "drift"])
        || (t.has(&["moves to the", "moving to the", "move to the", "moves over"])
            && !t.has(&["turn", "steer", "veer"]));
    if into_lane || sideways {
        if t.has(&["chang", "switch"]) && !t.has(&["left", "right"]) {
            s.insert("ChangeToLeftLane");
            s.insert("ChangeToRightLane");
        } else if t.has(&["left"]) {
            s.insert("ChangeToLeftLane");
        } else if t.has(&["right"]) {
            s.insert("ChangeToRightLane");
        }
    }
}

/// Keep = moving on without a more specific manoeuvre, unless the text says both.
fn keeps_going(t: &Text, s: &BTreeSet<&'static str>) -> bool {
    let moving = t.has(&[
        " driv",
        " moving",
        " moves",
        " move ",
        " travel",
        " going",
        " goes",
        "continu",
        "proceed",
        "cruis",
        "forward",
        " head",
        "down the",
        "along",
        "advanc",
        "in motion",
        "roll",
        "through",
        "maintain",
        "steady",
        "constant",
    ]);
    if !moving || ["Reverse", "Park", "Stop"].iter().any(|p| s.contains(p)) {
        return false;
    }
    // "accelerates down the road" keeps going; "starts driving" is only accelerating.
    let cruising = t.has(&["down the", "driv", "along"]) && !t.has(&["start", "begin"]);
    if (s.contains("Accelerate") || s.contains("Decelerate")) && !cruising {
        return false;
    }
    let manoeuvre = [
        "TurnLeft",
        "TurnRight",
        "ChangeToLeftLane",
        "ChangeToRightLane",
        "Merge",
        "LeftPass",
        "UTurn",
    ];
    if manoeuvre.iter().any(|p| s.contains(p))
        && !t.has(&[
            "down the",
            " then ",
            " and moves forward",
            "and driv",
            "driving forward",
        ])
    {
        return false;
    }
    true
}

/// A sentence for an action world, used to phrase the MLN's suggestion as an answer; it parses
/// back to the same predicates (tested).
pub fn bddx_phrase(actions: &[String]) -> String {
    let parts: Vec<&str> = actions
        .iter()
        .filter_map(|a| {
            Some(match a.as_str() {
                "Keep" => "keeps driving",
                "Accelerate" => "accelerates",
                "Decelerate" => "slows down",
                "Stop" => "stops",
                "Reverse" => "reverses",
                "TurnLeft" => "turns left",
                "TurnRight" => "turns right",
                "UTurn" => "makes a u-turn",
                "Merge" => "merges",
                "LeftPass" | "RightPass" => "passes the vehicle ahead",
                "Yield" => "yields",
                "ChangeToLeftLane" => "changes to the left lane",
                "ChangeToRightLane" => "changes to the right lane",
                "Park" => "parks",
                "PullOver" => "pulls over",
                _ => return None,
            })
        })
        .collect();
    let mut uniq: Vec<&str> = Vec::new();
    for p in parts {
        if !uniq.contains(&p) {
            uniq.push(p);
        }
    }
    if uniq.is_empty() {
        return "The car keeps driving".to_string();
    }
    format!("The car {}", uniq.join(" and "))
}

/// DriveLM option sentence -> predicate, the paper's fixed table ("Driving slowly" -> Slow,
/// "Not moving" -> Stop, "Slightly steering to the left" -> Straight). Matching is
/// case-insensitive and ignores a leading "The ego vehicle is".
pub fn drivelm_option(text: &str) -> Option<&'static str> {
    let t = text
        .trim()
        .trim_end_matches('.')
        .to_lowercase()
        .replace("the ego vehicle is ", "");
    Some(match t.trim() {
        "going straight" | "slightly steering to the left" | "slightly steering to the right" => {
            "Straight"
        }
        "driving fast" | "driving very fast" => "Fast",
        "driving slowly" => "Slow",
        "driving with normal speed" => "Normal",
        "not moving" => "Stop",
        "steering to the left" => "Left",
        "steering to the right" => "Right",
        _ => return None,
    })
}

/// One multiple-choice option of a DriveLM behaviour question.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DriveLmOption {
    pub letter: char,
    pub text: String,
    /// The predicates of its sentences (steering, then speed); unknown sentences are skipped.
    pub predicates: Vec<String>,
}

/// Splits "... options: A. <s>. <s>. B. ..." into options with their predicates.
pub fn drivelm_options(question: &str) -> Vec<DriveLmOption> {
    let body = match question.find("options:") {
        Some(i) => &question[i + "options:".len()..],
        None => question,
    };
    let mut starts: Vec<(usize, char)> = Vec::new();
    for letter in ['A', 'B', 'C', 'D', 'E', 'F'] {
        let tag = format!(" {letter}. ");
        if let Some(i) = format!(" {body}").find(&tag) {
            starts.push((i, letter));
        }
    }
    starts.sort();
    let padded = format!(" {body}");
    let mut out = Vec::new();
    for (k, &(i, letter)) in starts.iter().enumerate() {
        let end = starts.get(k + 1).map_or(padded.len(), |n| n.0);
        let text = padded[i + 4..end].trim().to_string();
        let predicates = text
            .split(". ")
            .filter_map(drivelm_option)
            .map(str::to_string)
            .collect();
        out.push(DriveLmOption {
            letter,
            text,
            predicates,
        });
    }
    out
}

/// Jaccard overlap of two predicate sets (1 when both are empty: nothing disagrees).
pub fn predicate_overlap(a: &[String], b: &[String]) -> f64 {
    let union = a.iter().chain(b.iter().filter(|p| !a.contains(p))).count();
    if union == 0 {
        return 1.0;
    }
    let shared = a.iter().filter(|p| b.contains(p)).count();
    shared as f64 / union as f64
}

/// Rebuilds a behaviour question keeping only `keep` (letters re-assigned A, B, ...).
pub fn drivelm_question_with(question: &str, keep: &[DriveLmOption]) -> String {
    let head = match question.find("options:") {
        Some(i) => &question[..i + "options:".len()],
        None => question,
    };
    let opts: Vec<String> = keep
        .iter()
        .enumerate()
        .map(|(i, o)| format!("{}. {}", (b'A' + i as u8) as char, o.text))
        .collect();
    format!("{head} {}", opts.join(" "))
}

/// The chosen option letter of a DriveLM answer ("C", "C.", "The answer is C").
pub fn drivelm_choice(answer: &str) -> Option<char> {
    let a = answer.trim();
    let first = a.chars().next()?;
    if first.is_ascii_uppercase() && a.chars().nth(1).is_none_or(|c| !c.is_ascii_alphabetic()) {
        return Some(first);
    }
    a.split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| w.len() == 1)
        .filter_map(|w| w.chars().next())
        .find(|c| ('A'..='F').contains(c))
}

/// "Speed: 04.632 Course: -00.023" -> (speed, course), the release's tolerant regex
/// (`Speed:\s*\[?([+\-0-9., ]+)\]?`, first value when a list is given).
pub fn control_answer(text: &str) -> Option<(f64, f64)> {
    Some((field_value(text, "Speed:")?, field_value(text, "Course:")?))
}

fn field_value(text: &str, key: &str) -> Option<f64> {
    let at = text.find(key)? + key.len();
    let rest = text[at..].trim_start().trim_start_matches('[');
    let num: String = rest
        .chars()
        .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == '-' || *c == '+')
        .collect();
    num.parse::<f64>().ok().filter(|v| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(text: &str) -> Vec<&'static str> {
        bddx_rule_actions(text).into_iter().collect()
    }

    fn combined(text: &str) -> Vec<&'static str> {
        bddx_actions(text).into_iter().collect()
    }

    #[test]
    fn issue_examples() {
        assert_eq!(
            set("The car slows down to a stop"),
            vec!["Decelerate", "Stop"]
        );
        assert_eq!(
            set("The car merges left and comes to a stop"),
            vec!["Decelerate", "Merge", "Stop"]
        );
        assert_eq!(set("The car is driving forward"), vec!["Keep"]);
        assert_eq!(set("The car turns right"), vec!["TurnRight"]);
        assert_eq!(set("The car isn't moving"), vec!["Stop"]);
        assert_eq!(set("The car rolls through a stop sign"), vec!["Keep"]);
        assert!(set("The camera has become dislodged").is_empty());
    }

    #[test]
    fn phrases_parse_back() {
        for a in BDDX_ACTIONS {
            if a == "LeftPass" || a == "RightPass" {
                continue;
            }
            let phrase = bddx_phrase(&[a.to_string()]);
            assert_eq!(set(&phrase), vec![a], "{phrase}");
        }
        let both = bddx_phrase(&["Decelerate".into(), "Stop".into()]);
        assert_eq!(set(&both), vec!["Decelerate", "Stop"]);
        // The drive loop parses the MLN's suggestion with the combined parser: same sets.
        for a in BDDX_ACTIONS {
            let phrase = bddx_phrase(&[a.to_string()]);
            assert_eq!(combined(&phrase), set(&phrase), "{phrase}");
        }
        assert_eq!(combined(&both), vec!["Decelerate", "Stop"]);
    }

    #[test]
    fn parsers_by_name() {
        let model = ActionClassifier::embedded();
        assert!(model.is_some());
        let text = "The car slows down to a stop";
        for p in ActionParser::ALL {
            assert_eq!(
                p.parse(text, model).into_iter().collect::<Vec<_>>(),
                vec!["Decelerate", "Stop"],
                "{}",
                p.name()
            );
        }
        // Without a classifier every parser is the rules.
        assert_eq!(
            ActionParser::Classifier.parse("The car turns right", None),
            bddx_rule_actions("The car turns right")
        );
        // Answers that name no action stay unparsable with the combination too.
        assert!(combined("I cannot tell from the video").is_empty());
        assert!(combined("").is_empty());
        assert_eq!(
            serde_json::to_value(ActionParser::Combined).unwrap(),
            "combined"
        );
    }

    #[test]
    fn drivelm_table() {
        assert_eq!(drivelm_option("Driving slowly"), Some("Slow"));
        assert_eq!(drivelm_option("Not moving"), Some("Stop"));
        assert_eq!(
            drivelm_option("Slightly steering to the left"),
            Some("Straight")
        );
        assert_eq!(
            drivelm_option("The ego vehicle is driving very fast."),
            Some("Fast")
        );
        assert_eq!(drivelm_option("flying"), None);
    }

    #[test]
    fn drivelm_options_split() {
        let q = "Predict the behavior of the ego vehicle. Please select the correct answer from the following options: A. The ego vehicle is going straight. The ego vehicle is driving fast. B. The ego vehicle is steering to the right. The ego vehicle is not moving.";
        let o = drivelm_options(q);
        assert_eq!(o.len(), 2);
        assert_eq!(o[0].predicates, vec!["Straight", "Fast"]);
        assert_eq!(o[1].letter, 'B');
        assert_eq!(o[1].predicates, vec!["Right", "Stop"]);
        let rebuilt = drivelm_question_with(q, &o[1..]);
        assert!(rebuilt.ends_with(
            "options: A. The ego vehicle is steering to the right. The ego vehicle is not moving."
        ));
        assert_eq!(drivelm_choice("C"), Some('C'));
        assert_eq!(drivelm_choice("The answer is B."), Some('B'));
        assert_eq!(drivelm_choice("none"), None);
    }

    #[test]
    fn control_answers() {
        assert_eq!(
            control_answer("Speed: 04.632 Course: -00.023"),
            Some((4.632, -0.023))
        );
        assert_eq!(
            control_answer("Speed: [2.22] Course: -0.14"),
            Some((2.22, -0.14))
        );
        assert_eq!(control_answer("Speed: fast"), None);
    }
}
