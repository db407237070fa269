//! What a training run writes besides the policy: `metrics.csv` (one row per episode),
//! `selection.csv` (the validated snapshots of a policy selection), the
//! learning curve (Figure 9a: mean and spread over trials) and the discriminator's loss
//! (Figure 9b).

use crate::run::{EpisodeRecord, Phase, TrialPolicy};
use std::io::Write;
use std::path::Path;

/// Why a report file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// File I/O.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Drawing or encoding a plot.
    #[error("cannot draw {path}: {message}")]
    Plot {
        /// The file.
        path: String,
        /// The cause.
        message: String,
    },
}

/// The CSV header of `metrics.csv`.
pub const METRICS_HEADER: &str = "trial,episode,phase,task_type,v_ugv_m_s,a_ugv_m_s2,omega_ugv_rad_s,wind_max_m_s,dd_probability,draws,return,success,reason,landing_distance_m,steps,dd_loss,critic_loss,actor_loss,task_type_after,wall_s";

/// The name serde gives a unit variant (`EndReason::LandedOnMarker`: `landed_on_marker`); empty
/// for anything serde does not write as a string.
pub fn serde_name(value: impl serde::Serialize) -> String {
    serde_json::to_value(value)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// One CSV row (no newline).
pub fn metrics_row(r: &EpisodeRecord, wall_s: f64) -> String {
    let reason = serde_name(r.reason);
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.3}",
        r.trial,
        r.episode,
        r.phase.name(),
        r.task_type.name(),
        r.task.v_ugv_m_s,
        r.task.a_ugv_m_s2,
        r.task.omega_ugv_rad_s,
        r.task.wind_max_m_s,
        r.probability,
        r.draws,
        r.episode_return,
        u8::from(r.success),
        reason,
        r.landing_distance_m,
        r.steps,
        r.dd_loss,
        r.critic_loss,
        r.actor_loss,
        r.task_type_after.name(),
        wall_s
    )
}

/// One JSON line of `train --progress-json` (no newline): the row of `metrics.csv` as an
/// object, NaN as null.
pub fn progress_json(r: &EpisodeRecord, wall_s: f64) -> String {
    let finite = |v: f64| v.is_finite().then_some(v);
    serde_json::json!({
        "trial": r.trial,
        "episode": r.episode,
        "phase": r.phase.name(),
        "task_type": r.task_type.name(),
        "task": r.task,
        "return": finite(f64::from(r.episode_return)),
        "success": r.success,
        "reason": r.reason,
        "landing_distance_m": finite(r.landing_distance_m),
        "steps": r.steps,
        "dd_loss": finite(f64::from(r.dd_loss)),
        "critic_loss": finite(f64::from(r.critic_loss)),
        "actor_loss": finite(f64::from(r.actor_loss)),
        "task_type_after": r.task_type_after.name(),
        "wall_s": wall_s,
    })
    .to_string()
}

/// Writes `metrics.csv` from (record, wall seconds since the start) pairs.
pub fn write_metrics(path: &Path, rows: &[(EpisodeRecord, f64)]) -> Result<(), ReportError> {
    let io = |source| ReportError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut file = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    writeln!(file, "{METRICS_HEADER}").map_err(io)?;
    for (r, wall_s) in rows {
        writeln!(file, "{}", metrics_row(r, *wall_s)).map_err(io)?;
    }
    file.flush().map_err(io)
}

/// Writes `selection.csv`: for each (trial index, its policy), every validated snapshot
/// (`select` module) and whether it is the trial's chosen one.
pub fn write_selection(path: &Path, trials: &[(usize, &TrialPolicy)]) -> Result<(), ReportError> {
    let io = |source| ReportError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut file = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    writeln!(
        file,
        "trial,episode,landed,flights,mean_landing_distance_m,chosen"
    )
    .map_err(io)?;
    for (trial, policy) in trials {
        for (v, _) in &policy.snapshots {
            let chosen = policy.chosen.is_some_and(|c| c.episode == v.episode);
            writeln!(
                file,
                "{trial},{},{},{},{},{}",
                v.episode,
                v.landed,
                v.flights,
                v.mean_landing_distance_m,
                u8::from(chosen)
            )
            .map_err(io)?;
        }
    }
    file.flush().map_err(io)
}

/// Per trial, its training episodes' values of `f`, in episode order.
fn per_trial(
    rows: &[(EpisodeRecord, f64)],
    trials: usize,
    f: impl Fn(&EpisodeRecord) -> f64,
) -> Vec<Vec<f64>> {
    let mut out = vec![Vec::new(); trials];
    for (r, _) in rows.iter().filter(|(r, _)| r.phase == Phase::Train) {
        if let Some(v) = out.get_mut(r.trial) {
            v.push(f(r));
        }
    }
    out
}

/// The trial whose last fifth of training episodes had the most successes (the lowest index on
/// a tie): its policy is the one exported.
pub fn best_trial(rows: &[(EpisodeRecord, f64)], trials: usize) -> usize {
    let success = per_trial(rows, trials, |r| f64::from(u8::from(r.success)));
    let tail = |v: &Vec<f64>| v.iter().skip(v.len() - v.len() / 5).sum::<f64>();
    let mut best = 0;
    for (i, v) in success.iter().enumerate() {
        if tail(v) > tail(&success[best]) {
            best = i;
        }
    }
    best
}

/// One line: success rate over the last 50 training episodes of every trial, mean return there.
pub fn summary(rows: &[(EpisodeRecord, f64)]) -> String {
    let trials = rows.iter().map(|(r, _)| r.trial + 1).max().unwrap_or(0);
    let per = per_trial(rows, trials, |r| f64::from(u8::from(r.success)));
    let ret = per_trial(rows, trials, |r| r.episode_return as f64);
    let (mut s, mut g, mut n) = (0.0, 0.0, 0usize);
    for (a, b) in per.iter().zip(&ret) {
        let k = a.len().min(50);
        s += a[a.len() - k..].iter().sum::<f64>();
        g += b[b.len() - k..].iter().sum::<f64>();
        n += k;
    }
    let n = n.max(1) as f64;
    format!(
        "last 50 training episodes: success {:.1}%, mean return {:.1}",
        100.0 * s / n,
        g / n
    )
}

/// A trailing moving average over `window` values.
fn moving_average(v: &[f64], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    let mut count = 0usize;
    for (i, x) in v.iter().enumerate() {
        if x.is_finite() {
            sum += x;
            count += 1;
        }
        if i >= window {
            let old = v[i - window];
            if old.is_finite() {
                sum -= old;
                count -= 1;
            }
        }
        out.push(if count == 0 {
            f64::NAN
        } else {
            sum / count as f64
        });
    }
    out
}

/// Per episode, the mean over trials and the band mean +- std (trials that reached it).
fn mean_band(series: &[Vec<f64>]) -> Vec<(f64, f64, f64)> {
    let n = series.iter().map(Vec::len).max().unwrap_or(0);
    (0..n)
        .map(|i| {
            let xs: Vec<f64> = series
                .iter()
                .filter_map(|s| s.get(i).copied())
                .filter(|x| x.is_finite())
                .collect();
            if xs.is_empty() {
                return (f64::NAN, f64::NAN, f64::NAN);
            }
            let m = xs.iter().sum::<f64>() / xs.len() as f64;
            let sd = (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
            (m, m - sd, m + sd)
        })
        .collect()
}

/// Mean and band over trials of a per-episode quantity smoothed over `window` episodes.
pub fn curve(
    rows: &[(EpisodeRecord, f64)],
    trials: usize,
    window: usize,
    f: impl Fn(&EpisodeRecord) -> f64,
) -> Vec<(f64, f64, f64)> {
    let series: Vec<Vec<f64>> = per_trial(rows, trials, f)
        .iter()
        .map(|v| moving_average(v, window))
        .collect();
    mean_band(&series)
}

/// Draws one panel: the mean line and its band, episodes on x.
fn band_panel(
    area: &plotters::drawing::DrawingArea<plotters::backend::BitMapBackend, plotters::coord::Shift>,
    title: &str,
    y_desc: &str,
    series: &[(f64, f64, f64)],
    colour: plotters::style::RGBColor,
) -> Result<(), String> {
    use plotters::prelude::*;
    let e2s = |e: &dyn std::fmt::Display| e.to_string();
    let points: Vec<(f64, (f64, f64, f64))> = series
        .iter()
        .enumerate()
        .filter(|(_, (m, _, _))| m.is_finite())
        .map(|(i, &v)| ((i + 1) as f64, v))
        .collect();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (_, (_, l, h)) in &points {
        lo = lo.min(*l);
        hi = hi.max(*h);
    }
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        (lo, hi) = (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    let x_max = (series.len().max(2)) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(1.0..x_max, (lo - pad)..(hi + pad))
        .map_err(|e| e2s(&e))?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc(y_desc)
        .draw()
        .map_err(|e| e2s(&e))?;
    let mut outline: Vec<(f64, f64)> = points.iter().map(|(x, (_, _, h))| (*x, *h)).collect();
    outline.extend(points.iter().rev().map(|(x, (_, l, _))| (*x, *l)));
    chart
        .draw_series(std::iter::once(Polygon::new(
            outline,
            colour.mix(0.2).filled(),
        )))
        .map_err(|e| e2s(&e))?;
    chart
        .draw_series(LineSeries::new(
            points.iter().map(|(x, (m, _, _))| (*x, *m)),
            colour.stroke_width(2),
        ))
        .map_err(|e| e2s(&e))?;
    Ok(())
}

fn plot_error(path: &Path, e: crate::plots::PlotError) -> ReportError {
    ReportError::Plot {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Figure 9a: the return (top) and success rate (bottom) of the training episodes, each
/// smoothed over 10 episodes per trial, as the mean over trials with a +-1 std band.
pub fn plot_learning_curve(
    path: &Path,
    rows: &[(EpisodeRecord, f64)],
    trials: usize,
) -> Result<(), ReportError> {
    let returns = curve(rows, trials, 10, |r| r.episode_return as f64);
    let success = curve(rows, trials, 10, |r| 100.0 * f64::from(u8::from(r.success)));
    crate::plots::save_png(path, |root| {
        let panels = root.split_evenly((2, 1));
        let n = format!("{trials} trial{}", if trials == 1 { "" } else { "s" });
        band_panel(
            &panels[0],
            &format!("Episode return (10-episode mean; mean +- std over {n})"),
            "return",
            &returns,
            plotters::style::BLUE,
        )?;
        band_panel(
            &panels[1],
            &format!("Success rate (10-episode mean; mean +- std over {n})"),
            "success %",
            &success,
            plotters::style::GREEN,
        )
    })
    .map_err(|e| plot_error(path, e))
}

/// Figure 9b: the difficulty discriminator's loss after every training episode, mean +- std
/// over trials (flat without a curriculum: no discriminator).
pub fn plot_dd_loss(
    path: &Path,
    rows: &[(EpisodeRecord, f64)],
    trials: usize,
) -> Result<(), ReportError> {
    let loss = curve(rows, trials, 1, |r| r.dd_loss as f64);
    crate::plots::save_png(path, |root| {
        band_panel(
            root,
            "Difficulty discriminator loss (BCE)",
            "loss",
            &loss,
            plotters::style::RED,
        )
    })
    .map_err(|e| plot_error(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_skips_nan_and_band_spans_trials() {
        let m = moving_average(&[1.0, f64::NAN, 3.0, 5.0], 2);
        assert_eq!(m[0], 1.0);
        assert_eq!(m[1], 1.0);
        assert_eq!(m[2], 3.0);
        assert_eq!(m[3], 4.0);
        let band = mean_band(&[vec![1.0, 2.0], vec![3.0]]);
        assert_eq!(band[0], (2.0, 1.0, 3.0));
        assert_eq!(band[1], (2.0, 2.0, 2.0));
    }

    #[test]
    fn a_progress_line_is_the_metrics_row_as_json_with_nan_as_null() {
        use crate::land_acl::TaskType;
        use sitl::world::EndReason;
        let record = EpisodeRecord {
            trial: 1,
            episode: 12,
            phase: Phase::Train,
            task_type: TaskType::Basic,
            task: crate::land_acl::TaskSet::paper().critical(TaskType::Basic),
            probability: 0.5,
            draws: 2,
            episode_return: -42.5,
            success: false,
            reason: EndReason::Timeout,
            landing_distance_m: f64::NAN,
            steps: 300,
            dd_loss: 0.25,
            critic_loss: 3.0,
            actor_loss: f32::NAN,
            task_type_after: TaskType::Default,
        };
        let line: serde_json::Value = serde_json::from_str(&progress_json(&record, 7.5)).unwrap();
        assert_eq!(line["episode"], 12);
        assert_eq!(line["phase"], "train");
        assert_eq!(line["reason"], "timeout");
        assert_eq!(line["return"], -42.5);
        assert_eq!(line["task"]["v_ugv_m_s"], 1.0);
        assert!(line["landing_distance_m"].is_null() && line["actor_loss"].is_null());
        assert_eq!(line["task_type_after"], "default");
        assert_eq!(line["wall_s"], 7.5);
    }
}
