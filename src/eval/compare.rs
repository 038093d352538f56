//! Two predictions of the same scene against one ground truth, side by side:
//! each metric for A and B, the difference B − A and the change in per cent.

use std::fmt::Write as _;

use super::{DepthMetrics, EdgeMetrics, EvalReport};

/// One compared metric: its name, A's and B's values, and whether lower is better.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricPair {
    pub name: &'static str,
    pub a: f64,
    pub b: f64,
    pub lower_is_better: bool,
}

impl MetricPair {
    /// (B − A) / A in per cent (NaN when A is 0 or either is undefined).
    pub fn change_pct(&self) -> f64 {
        if self.a == 0.0 {
            f64::NAN
        } else {
            100.0 * (self.b - self.a) / self.a
        }
    }
    /// Whether B is better than A on this metric.
    pub fn b_better(&self) -> bool {
        if self.lower_is_better { self.b < self.a } else { self.b > self.a }
    }
}

/// The depth metrics of A and B (and the edge F1 when both have edge maps).
pub fn metric_pairs(a: &DepthMetrics, b: &DepthMetrics, ea: Option<&EdgeMetrics>, eb: Option<&EdgeMetrics>) -> Vec<MetricPair> {
    let p = |name, a, b, lower_is_better| MetricPair {
        name,
        a,
        b,
        lower_is_better,
    };
    let mut v = vec![
        p("MAE", a.mae(), b.mae(), true),
        p(">T share", a.ratio_above(), b.ratio_above(), true),
        p("boundary MAE", a.boundary_mae(), b.boundary_mae(), true),
        p("smooth MAE", a.smooth_mae(), b.smooth_mae(), true),
        p("coverage", a.coverage(), b.coverage(), false),
    ];
    if let (Some(ea), Some(eb)) = (ea, eb) {
        v.push(p("edge F1 @ 0.5", ea.score().f1, eb.score().f1, false));
    }
    v
}

fn num(x: f64) -> String {
    if x.is_finite() { format!("{x:.4}") } else { "-".into() }
}

fn signed_pct(x: f64) -> String {
    if x.is_finite() { format!("{x:+.1} %") } else { "-".into() }
}

/// The comparison as plain text: pooled totals, then MAE and boundary MAE per view
/// for the views both reports have.
pub fn comparison_table(names: [&str; 2], a: &EvalReport, b: &EvalReport) -> String {
    let mut s = String::new();
    writeln!(s, "A = {}, B = {}", names[0], names[1]).unwrap();
    writeln!(
        s,
        "{:>14} {:>10} {:>10} {:>10} {:>9} {:>7}",
        "total", "A", "B", "B - A", "change", "better"
    )
    .unwrap();
    for m in metric_pairs(&a.total, &b.total, a.edges.as_ref(), b.edges.as_ref()) {
        writeln!(
            s,
            "{:>14} {:>10} {:>10} {:>10} {:>9} {:>7}",
            m.name,
            num(m.a),
            num(m.b),
            num(m.b - m.a),
            signed_pct(m.change_pct()),
            if m.a == m.b || !(m.a - m.b).is_finite() {
                "="
            } else if m.b_better() {
                "B"
            } else {
                "A"
            }
        )
        .unwrap();
    }
    writeln!(
        s,
        "{:>6} {:>10} {:>10} {:>9} {:>10} {:>10} {:>9}",
        "view", "MAE A", "MAE B", "change", "bd A", "bd B", "change"
    )
    .unwrap();
    for va in &a.views {
        let Some(vb) = b.views.iter().find(|v| v.id == va.id) else {
            continue;
        };
        let (ma, mb) = (&va.metrics, &vb.metrics);
        let ch = |x: f64, y: f64| signed_pct(if x == 0.0 { f64::NAN } else { 100.0 * (y - x) / x });
        writeln!(
            s,
            "{:>6} {:>10} {:>10} {:>9} {:>10} {:>10} {:>9}",
            va.id,
            num(ma.mae()),
            num(mb.mae()),
            ch(ma.mae(), mb.mae()),
            num(ma.boundary_mae()),
            num(mb.boundary_mae()),
            ch(ma.boundary_mae(), mb.boundary_mae())
        )
        .unwrap();
    }
    let only = |x: &EvalReport, y: &EvalReport| -> Vec<u32> {
        x.views
            .iter()
            .filter(|v| !y.views.iter().any(|w| w.id == v.id))
            .map(|v| v.id)
            .collect()
    };
    let (oa, ob) = (only(a, b), only(b, a));
    if !oa.is_empty() || !ob.is_empty() {
        writeln!(
            s,
            "views only in A: {oa:?}; only in B: {ob:?} (totals pool each report's own views)"
        )
        .unwrap();
    }
    s
}
