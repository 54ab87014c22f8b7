//! The human sentence built from a MAP world, as SafeAuto appends to the MLLM's action query.

/// Verb phrase for an action predicate; unknown names fall back to their words lower-cased.
pub fn phrase(action: &str) -> String {
    let p = match action {
        "Keep" => "keep its current speed",
        "Accelerate" => "accelerate",
        "Decelerate" => "decelerate",
        "Stop" => "stop",
        "Reverse" => "reverse",
        "TurnLeft" => "turn left",
        "TurnRight" => "turn right",
        "UTurn" => "make a U-turn",
        "Merge" => "merge",
        "LeftPass" => "pass on the left",
        "RightPass" => "pass on the right",
        "Yield" => "yield",
        "ChangeToLeftLane" => "change to the left lane",
        "ChangeToRightLane" => "change to the right lane",
        "Park" => "park",
        "PullOver" => "pull over",
        "Normal" => "drive at normal speed",
        "Fast" => "drive fast",
        "Slow" => "drive slowly",
        "Left" => "steer to the left",
        "Right" => "steer to the right",
        "Straight" => "go straight",
        other => return split_camel(other),
    };
    p.to_string()
}

fn split_camel(s: &str) -> String {
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push(' ');
        }
        out.extend(c.to_lowercase());
    }
    out
}

/// "The ego vehicle should decelerate and stop." for `["Decelerate", "Stop"]`.
pub fn sentence(world: &[String]) -> String {
    let parts: Vec<String> = world.iter().map(|a| phrase(a)).collect();
    match parts.as_slice() {
        [] => "The ego vehicle should take none of the listed actions.".into(),
        [one] => format!("The ego vehicle should {one}."),
        [init @ .., last] => format!("The ego vehicle should {} and {last}.", init.join(", ")),
    }
}
