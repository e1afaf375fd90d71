//! What a user sees while a stage trains: a progress bar with the losses and the ETA, a CSV of
//! the losses, and a PNG of the loss curves at the end of the stage.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use srpo_plots::{Scale, Series, line_chart};

use crate::TrainError;

/// Progress bar, CSV rows and the in-memory curve of one stage.
pub struct StageLog {
    stage: &'static str,
    columns: &'static [&'static str],
    bar: ProgressBar,
    csv: std::fs::File,
    csv_path: PathBuf,
    every: u64,
    sums: Vec<f64>,
    count: u64,
    curve: Vec<(u64, Vec<f64>)>,
    started: Instant,
    start_step: u64,
}

impl StageLog {
    /// Opens `dir/<stage>.csv` (appending when resuming from `start_step` > 0) and a bar.
    pub fn new(
        dir: &Path,
        stage: &'static str,
        columns: &'static [&'static str],
        total: u64,
        start_step: u64,
        show: bool,
    ) -> Result<Self, TrainError> {
        std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        let csv_path = dir.join(format!("{stage}.csv"));
        let fresh = start_step == 0 || !csv_path.exists();
        let mut csv = std::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(!fresh)
            .truncate(fresh)
            .open(&csv_path)
            .map_err(|e| TrainError::io(&csv_path, e))?;
        if fresh {
            writeln!(csv, "step,{},lr,elapsed_s", columns.join(","))
                .map_err(|e| TrainError::io(&csv_path, e))?;
        }
        let bar = ProgressBar::with_draw_target(
            Some(total),
            if show {
                ProgressDrawTarget::stderr()
            } else {
                ProgressDrawTarget::hidden()
            },
        );
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>9} [{bar:30}] {pos}/{len} {per_sec:>10} ETA {eta:>4} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_prefix(stage);
        bar.set_position(start_step);
        bar.reset_eta();
        Ok(StageLog {
            stage,
            columns,
            bar,
            csv,
            csv_path,
            every: (total / 1000).max(1),
            sums: vec![0.0; columns.len()],
            count: 0,
            curve: Vec::new(),
            started: Instant::now(),
            start_step,
        })
    }

    /// Records the losses of step `step` (1-based); every `total/1000` steps writes the mean
    /// since the last row.
    pub fn record(&mut self, step: u64, values: &[f32], lr: f32) -> Result<(), TrainError> {
        for (s, v) in self.sums.iter_mut().zip(values) {
            *s += f64::from(*v);
        }
        self.count += 1;
        if step.is_multiple_of(self.every) {
            let means: Vec<f64> = self.sums.iter().map(|s| s / self.count as f64).collect();
            let row: Vec<String> = means.iter().map(|m| format!("{m:.6e}")).collect();
            writeln!(
                self.csv,
                "{step},{},{lr:.6e},{:.3}",
                row.join(","),
                self.started.elapsed().as_secs_f64()
            )
            .map_err(|e| TrainError::io(&self.csv_path, e))?;
            let msg: Vec<String> = self
                .columns
                .iter()
                .zip(&means)
                .map(|(c, m)| format!("{c} {m:.4}"))
                .collect();
            self.bar.set_message(msg.join("  "));
            self.curve.push((step, means));
            self.sums.iter_mut().for_each(|s| *s = 0.0);
            self.count = 0;
        }
        self.bar.set_position(step);
        Ok(())
    }

    /// Steps per second since this log was opened.
    pub fn steps_per_sec(&self, step: u64) -> f64 {
        (step - self.start_step) as f64 / self.started.elapsed().as_secs_f64().max(1e-9)
    }

    /// Seconds since this log was opened.
    pub fn elapsed(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// The last logged means, by column.
    pub fn last(&self) -> Option<&[f64]> {
        self.curve.last().map(|(_, v)| v.as_slice())
    }

    /// Ends the bar and draws `dir/<stage>.png` from the curve of this run.
    pub fn finish(&mut self, dir: &Path, log_y: bool) -> Result<(), TrainError> {
        self.bar.finish();
        let _ = self.csv.flush();
        if self.curve.len() < 2 {
            return Ok(());
        }
        let series: Vec<Series> = self
            .columns
            .iter()
            .enumerate()
            .map(|(i, c)| Series {
                name: (*c).to_string(),
                points: self.curve.iter().map(|(s, v)| (*s as f64, v[i])).collect(),
            })
            .collect();
        let path = dir.join(format!("{}.png", self.stage));
        let scale = if log_y { Scale::Log } else { Scale::Linear };
        line_chart(
            &path,
            &format!("{} stage", self.stage),
            ("step", "loss"),
            &series,
            (Scale::Linear, scale),
        )
        .map_err(|e| TrainError::Plot(e.to_string()))
    }

    /// Prints a line above the bar.
    pub fn println(&self, line: &str) {
        self.bar.println(line);
    }
}
