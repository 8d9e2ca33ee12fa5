//! `capacity`: the most concurrent real-time sessions a server holds within a p99 bound
//! with no lost frame, found by stepping N up (then bisecting the last step), with the
//! curve as a table and an SVG plot.

use serde::Serialize;

use crate::audio::Pcm;
use crate::load::{self, LoadOptions};
use crate::report::LoadReport;

#[derive(Debug, Clone)]
pub struct CapacityOptions {
    pub load: LoadOptions,
    pub start: usize,
    pub step: usize,
    pub max: usize,
    /// p99 bound on the server's frame latency, milliseconds.
    pub p99_ms: f64,
    /// Refine between the last passing and first failing step.
    pub bisect: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Point {
    pub sessions: usize,
    pub server_p99_ms: f64,
    pub end_to_end_p99_ms: f64,
    pub errors: u64,
    pub pass: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct CapacityReport {
    pub p99_bound_ms: f64,
    /// Most sessions that passed (0 when none did).
    pub capacity: usize,
    pub curve: Vec<Point>,
}

fn point(n: usize, r: &LoadReport, bound: f64) -> Point {
    let errors = r.error_count();
    Point {
        sessions: n,
        server_p99_ms: r.server.p99_ms,
        end_to_end_p99_ms: r.end_to_end.p99_ms,
        errors,
        pass: errors == 0 && r.server.p99_ms < bound,
    }
}

pub async fn run(
    opts: &CapacityOptions,
    audio: &Pcm,
    mut on_point: impl FnMut(&Point),
) -> CapacityReport {
    let mut curve = Vec::new();
    let mut measure = async |n: usize, curve: &mut Vec<Point>| {
        let mut o = opts.load.clone();
        o.sessions = n;
        let r = load::run(&o, audio).await;
        let p = point(n, &r, opts.p99_ms);
        on_point(&p);
        curve.push(p.clone());
        p.pass
    };
    let mut best = 0;
    let mut failed_at = None;
    let mut n = opts.start.max(1);
    while n <= opts.max {
        if measure(n, &mut curve).await {
            best = n;
            n += opts.step.max(1);
        } else {
            failed_at = Some(n);
            break;
        }
    }
    if let (true, Some(mut hi)) = (opts.bisect, failed_at) {
        let mut lo = best;
        while hi - lo > (opts.step / 8).max(1) {
            let mid = (lo + hi) / 2;
            if mid == lo {
                break;
            }
            if measure(mid, &mut curve).await {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        best = lo;
    }
    curve.sort_by_key(|p| p.sessions);
    CapacityReport {
        p99_bound_ms: opts.p99_ms,
        capacity: best,
        curve,
    }
}

impl CapacityReport {
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:>9}  {:>14}  {:>16}  {:>7}  result\n",
            "sessions", "server p99 ms", "end-to-end p99", "errors"
        );
        for p in &self.curve {
            s += &format!(
                "{:>9}  {:>14.2}  {:>16.2}  {:>7}  {}\n",
                p.sessions,
                p.server_p99_ms,
                p.end_to_end_p99_ms,
                p.errors,
                if p.pass { "pass" } else { "FAIL" }
            );
        }
        s += &format!(
            "capacity: {} sessions with server p99 < {} ms and no lost frame\n",
            self.capacity, self.p99_bound_ms
        );
        s
    }

    /// A small SVG line plot: sessions against server p99, with the bound drawn.
    pub fn svg(&self) -> String {
        let (w, h, m) = (640.0, 360.0, 50.0);
        let max_n = self
            .curve
            .iter()
            .map(|p| p.sessions)
            .max()
            .unwrap_or(1)
            .max(1) as f64;
        let max_y = self
            .curve
            .iter()
            .map(|p| p.server_p99_ms)
            .fold(self.p99_bound_ms * 1.2, f64::max);
        let x = |n: f64| m + (w - 2.0 * m) * n / max_n;
        let y = |v: f64| h - m - (h - 2.0 * m) * v / max_y;
        let pts: Vec<String> = self
            .curve
            .iter()
            .map(|p| format!("{:.1},{:.1}", x(p.sessions as f64), y(p.server_p99_ms)))
            .collect();
        let mut s = format!(
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
        );
        s += &format!(r#"<rect width="{w}" height="{h}" fill="white"/>"#);
        s += &format!(
            r#"<line x1="{m}" y1="{0}" x2="{1}" y2="{0}" stroke="black"/><line x1="{m}" y1="{m}" x2="{m}" y2="{0}" stroke="black"/>"#,
            h - m,
            w - m
        );
        s += &format!(
            r#"<line x1="{m}" y1="{0:.1}" x2="{1}" y2="{0:.1}" stroke="red" stroke-dasharray="4"/><text x="{2}" y="{3:.1}" fill="red">p99 bound {4} ms</text>"#,
            y(self.p99_bound_ms),
            w - m,
            w - m - 110.0,
            y(self.p99_bound_ms) - 4.0,
            self.p99_bound_ms
        );
        s += &format!(
            r#"<polyline fill="none" stroke="steelblue" stroke-width="2" points="{}"/>"#,
            pts.join(" ")
        );
        for p in &self.curve {
            let color = if p.pass { "steelblue" } else { "red" };
            s += &format!(
                r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{color}"/>"#,
                x(p.sessions as f64),
                y(p.server_p99_ms)
            );
        }
        s += &format!(
            r#"<text x="{0}" y="{1}" text-anchor="middle">concurrent sessions (max {max_n})</text>"#,
            w / 2.0,
            h - 15.0
        );
        s += &format!(
            r#"<text x="15" y="{0}" transform="rotate(-90 15 {0})" text-anchor="middle">server p99 latency, ms (max {max_y:.1})</text>"#,
            h / 2.0
        );
        s += &format!(
            r#"<text x="{0}" y="25" text-anchor="middle">facestream capacity: {1} sessions</text></svg>"#,
            w / 2.0,
            self.capacity
        );
        s
    }
}
