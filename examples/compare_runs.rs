//! Training runs' loss logs side by side: one term of each run's `loss.jsonl`
//! as a moving mean over a window of steps, in one log-scale chart (PNG), and
//! the window means printed as a table. Runs drawn with the same seed and data
//! see the same batches, so their curves compare step for step.
//!
//! ```sh
//! cargo run --release --example compare_runs -- training/run4 training/run5 \
//!     --labels "end to end,head only" --term depth --window 100 --out docs/training/run4_vs_run5.png
//! ```

use std::path::PathBuf;

use clap::Parser;
use ddlmvs::plot::write_loss_curve_png;

#[derive(Parser, Debug)]
struct Args {
    /// Training output folders (each with a loss.jsonl).
    #[arg(required = true, num_args = 1..)]
    runs: Vec<PathBuf>,
    /// Comma-separated names of the runs (default: the folders' names).
    #[arg(long)]
    labels: Option<String>,
    /// The loss.jsonl field to draw (total, depth, smooth, edge, bimodal).
    #[arg(long, default_value = "depth")]
    term: String,
    /// Steps per moving-mean window.
    #[arg(long, default_value_t = 100)]
    window: usize,
    /// Only steps up to this one (default: the last step every run reached).
    #[arg(long)]
    upto: Option<u64>,
    #[arg(long)]
    title: Option<String>,
    #[arg(long)]
    out: PathBuf,
}

/// `(step, value)` of `term` in `dir/loss.jsonl`, in file order.
fn read_term(dir: &std::path::Path, term: &str) -> Result<Vec<(u64, f32)>, String> {
    let path = dir.join("loss.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("{}:{}: {e}", path.display(), i + 1))?;
        let (Some(step), Some(x)) = (v["step"].as_u64(), v[term].as_f64()) else {
            return Err(format!("{}:{}: no `step` or `{term}` number", path.display(), i + 1));
        };
        out.push((step, x as f32));
    }
    Ok(out)
}

/// Means of consecutive `window`-step blocks up to `upto`, each at its last step.
fn window_means(pts: &[(u64, f32)], window: usize, upto: u64) -> Vec<(u64, f32)> {
    let kept: Vec<&(u64, f32)> = pts.iter().filter(|(s, _)| *s <= upto).collect();
    kept.chunks(window)
        .filter(|c| c.len() == window)
        .map(|c| {
            (
                c[c.len() - 1].0,
                c.iter().map(|(_, v)| *v as f64).sum::<f64>() as f32 / window as f32,
            )
        })
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    if a.window == 0 {
        return Err("--window must be at least 1".into());
    }
    let labels: Vec<String> = match &a.labels {
        Some(l) => l.split(',').map(str::to_string).collect(),
        None => a
            .runs
            .iter()
            .map(|r| r.file_name().unwrap_or_default().to_string_lossy().into_owned())
            .collect(),
    };
    if labels.len() != a.runs.len() {
        return Err(format!("{} labels for {} runs", labels.len(), a.runs.len()).into());
    }
    let raw = a.runs.iter().map(|r| read_term(r, &a.term)).collect::<Result<Vec<_>, _>>()?;
    let last = raw.iter().map(|p| p.last().map_or(0, |x| x.0)).min().unwrap_or(0);
    let upto = a.upto.unwrap_or(last).min(last);
    let means: Vec<Vec<(u64, f32)>> = raw.iter().map(|p| window_means(p, a.window, upto)).collect();
    println!("| steps | {} |", labels.join(" | "));
    println!("|---|{}", "---|".repeat(labels.len()));
    for (i, (step, _)) in means[0].iter().enumerate() {
        let cells: Vec<String> = means
            .iter()
            .map(|m| m.get(i).map_or("-".into(), |x| format!("{:.2}", x.1)))
            .collect();
        println!("| {}–{step} | {} |", step + 1 - a.window as u64, cells.join(" | "));
    }
    let series: Vec<(&str, &[(u64, f32)])> = labels.iter().map(String::as_str).zip(means.iter().map(|m| &m[..])).collect();
    let title = a
        .title
        .clone()
        .unwrap_or(format!("{} loss, mean of every {} steps", a.term, a.window));
    write_loss_curve_png(&a.out, &series, &title)?;
    println!("wrote {}", a.out.display());
    Ok(())
}
