//! Number text exactly as SafeAuto's conversation builders print it. The MLLM learns digits
//! position by position (and PDCE weights them that way), so the width must never drift.

/// `{sign}{int part zero-padded to int_digits}.{frac_digits decimals}`, the released
/// `_format_float`: 8.65 -> "08.650", -1.2 -> "-01.200", -0.0 -> "00.000" (the sign comes from
/// `v < 0` before rounding, so -0.0001 prints "-00.000" as in the release). Values with more
/// integer digits than `int_digits` keep them all ("123.000").
pub fn number(v: f64, int_digits: usize, frac_digits: usize) -> String {
    let sign = if v < 0.0 { "-" } else { "" };
    let body = format!("{:.*}", frac_digits, v.abs());
    let (int, frac) = body.split_once('.').unwrap_or((body.as_str(), ""));
    let pad = int_digits.saturating_sub(int.len());
    let zeros = "0".repeat(pad);
    if frac_digits == 0 {
        format!("{sign}{zeros}{int}")
    } else {
        format!("{sign}{zeros}{int}.{frac}")
    }
}

/// DriveLM's `format_pos`: rounds first, so a value that rounds to zero never carries a sign.
pub fn number_rounded(v: f64, int_digits: usize, frac_digits: usize) -> String {
    let scale = 10f64.powi(frac_digits as i32);
    let r = (v * scale).round() / scale;
    number(if r == 0.0 { 0.0 } else { r }, int_digits, frac_digits)
}

/// BDD-X value: 2 integer digits, 3 decimals.
pub fn bddx(v: f64) -> String {
    number(v, 2, 3)
}

/// "[a, b, c]" of BDD-X values; a single value prints bare, as the release does.
pub fn bddx_list(values: &[f32]) -> String {
    if values.len() == 1 {
        return bddx(f64::from(values[0]));
    }
    let parts: Vec<String> = values.iter().map(|&v| bddx(f64::from(v))).collect();
    format!("[{}]", parts.join(", "))
}

/// "[(x, y), ...]" of DriveLM pairs with 2 decimals.
pub fn drivelm_pairs(pairs: &[(f32, f32)]) -> String {
    let parts: Vec<String> = pairs
        .iter()
        .map(|&(x, y)| {
            format!(
                "({}, {})",
                number_rounded(f64::from(x), 2, 2),
                number_rounded(f64::from(y), 2, 2)
            )
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_examples() {
        assert_eq!(number(8.65, 2, 3), "08.650");
        assert_eq!(number(-1.2, 2, 3), "-01.200");
        assert_eq!(number(-0.0, 2, 3), "00.000");
        assert_eq!(number(14.793, 2, 3), "14.793");
        assert_eq!(number(123.4, 2, 3), "123.400");
        assert_eq!(number(4.632, 2, 3), "04.632");
        assert_eq!(number(-0.0001, 2, 3), "-00.000");
        assert_eq!(number(7.5, 2, 2), "07.50");
    }

    #[test]
    fn drivelm_rounds_before_sign() {
        assert_eq!(number_rounded(-0.001, 2, 2), "00.00");
        assert_eq!(number_rounded(-1.64, 2, 2), "-01.64");
        assert_eq!(
            drivelm_pairs(&[(-20.39, 10.36), (0.0, 0.0)]),
            "[(-20.39, 10.36), (00.00, 00.00)]"
        );
    }

    #[test]
    fn single_value_list_is_bare() {
        assert_eq!(bddx_list(&[1.0]), "01.000");
        assert_eq!(bddx_list(&[1.0, -2.5]), "[01.000, -02.500]");
    }
}
