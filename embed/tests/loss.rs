//! The ranking loss against hand-computed values and its gradient against finite differences.

use safeauto_embed::loss::{gram, kl_rows, ranking_loss, softmax_rows};

#[test]
fn loss_matches_hand_computed_value() {
    // z = I (orthogonal fused embeddings): p_i = softmax(1, 0) = (e, 1) / (e + 1).
    // Texts identical: S_t = 1 everywhere, so q_i = (1/2, 1/2) at any tau.
    // KL(q || p) = 1/2 ln((1/2)(e+1)/e) + 1/2 ln((1/2)(e+1)) = ln((e + 1) / 2) - 1/2, for both rows.
    let z = [1.0, 0.0, 0.0, 1.0];
    let s_t = [1.0; 4];
    let e = std::f64::consts::E;
    let want = ((e + 1.0) / 2.0).ln() - 0.5;
    let got = ranking_loss(&z, 2, &s_t, 0.5) as f64;
    assert!((got - want).abs() < 1e-6, "got {got}, want {want}");
}

#[test]
fn temperature_sharpens_only_the_target() {
    // z identical rows: p uniform. Text: t0 . t1 = 0, so S_t = I, q_i = softmax(S_t[i] / tau).
    // Row 0 at tau = 0.5: q = (e^2, 1) / (e^2 + 1); KL(q || 1/2) = sum q ln(2q).
    let z = [1.0, 0.0, 1.0, 0.0];
    let s_t = [1.0, 0.0, 0.0, 1.0];
    let e2 = std::f64::consts::E.powi(2);
    let (a, b) = (e2 / (e2 + 1.0), 1.0 / (e2 + 1.0));
    let want = a * (2.0 * a).ln() + b * (2.0 * b).ln();
    let got = ranking_loss(&z, 2, &s_t, 0.5) as f64;
    assert!((got - want).abs() < 1e-6, "got {got}, want {want}");
}

#[test]
fn analytic_gradient_matches_finite_differences() {
    let b = 4;
    let logits: Vec<f32> = (0..b * b).map(|i| ((i * 7 % 11) as f32) * 0.1).collect();
    let t: Vec<f32> = vec![1.0, 0.0, 0.6, 0.8, 0.0, 1.0, 0.8, 0.6];
    let q = softmax_rows(&gram(&t, &t, 2), b, 2.0);
    let (_, g) = kl_rows(&q, &logits, b);
    let h = 1e-3f32;
    for i in 0..b * b {
        let mut up = logits.clone();
        up[i] += h;
        let mut dn = logits.clone();
        dn[i] -= h;
        let fd = (kl_rows(&q, &up, b).0 - kl_rows(&q, &dn, b).0) / (2.0 * h);
        assert!(
            (fd - g[i]).abs() < 2e-3,
            "entry {i}: fd {fd} vs analytic {}",
            g[i]
        );
    }
}
