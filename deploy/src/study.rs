//! `demait study`: the paper's whole simulation study (Table 2, Fig 5–10) in one command.
//!
//! Every cell is a campaign (`demait campaign` with one scenario, plume and team size), and all
//! cells' trials run as one job list on the workers (`campaign::run_cells`), so no core idles
//! while one cell's last trials finish. `--shard I/N` applies inside every cell exactly as in a
//! campaign, so each cell's shard files merge with the campaign's merge (`demait study merge`
//! does it per cell).
//!
//! Outputs in `--out DIR`:
//! - `DIR/<cell>/`: what a campaign writes (shard files; for a whole study also `summary.json`,
//!   `timing.json`, `success.svg`, `box.svg`);
//! - for a whole study (no `--shard`, or after `merge`): `study.json` (one row per cell and
//!   planner: every scalar of the campaign summary with 95 % intervals of the found rates),
//!   `study.md` (the same table in Markdown, a row per cell, every planner's figure side by side),
//!   `team-size.svg` (found rate vs team size, Table 2(c), as Fig 7 and 10(b)) and `area.svg`
//!   (found rate vs the side of the search area, Table 2(d), as Fig 8 and 10(c)).

mod pictures;
mod table;

use crate::campaign::confidence::rate_interval_95;
use crate::campaign::summary::PlannerSummary;
use crate::campaign::{self, Cell, CellArgs, RunArgs, Summary};
use anyhow::{bail, Context as _, Result};
use plotters::chart::SeriesLabelPosition;
use serde_json::{json, Map, Value};
use std::path::{Path, PathBuf};

/// The plumes of the study, in cell order.
pub const PLUMES: [&str; 2] = ["rate", "filament"];

/// Team sizes of Table 2(c) (scenario c).
pub const TEAM_SIZES: [usize; 5] = [1, 2, 3, 4, 5];

/// Scenarios of Table 2(d), one per side of the square search area (50 … 150 m).
pub const AREA_SCENARIOS: [&str; 5] = ["d50", "d75", "d100", "d125", "d150"];

/// Arguments of `demait study`.
#[derive(Debug, Clone, clap::Args)]
#[command(args_conflicts_with_subcommands = true, after_help = cell_list_help())]
pub struct StudyArgs {
    /// `merge`: combine every cell's shard files, then write the study's table and figures.
    #[command(subcommand)]
    pub command: Option<StudyCommand>,
    /// Run the study.
    #[command(flatten)]
    pub run: StudyRunArgs,
}

/// Subcommands of `demait study`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum StudyCommand {
    /// Merge each cell's shard files (DIR/<cell>/trials-I-of-N.json) found in DIRs, then write
    /// study.json, team-size.svg and area.svg.
    Merge {
        /// Study folders holding shard files (the `--out` of each shard's run).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Output folder (a folder per cell, study.json, team-size.svg, area.svg).
        #[arg(long, default_value = "study-out")]
        out: PathBuf,
        /// Summarize the trials that are there even when shards are missing, as `demait campaign
        /// merge --partial` does per cell.
        #[arg(long)]
        partial: bool,
    },
}

/// Arguments of a study run.
#[derive(Debug, Clone, clap::Args)]
pub struct StudyRunArgs {
    /// Output directory: a folder per cell, study.json, team-size.svg, area.svg.
    #[arg(long, default_value = "study-out")]
    pub out: PathBuf,
    /// The cells to run, comma-separated (e.g. rate-a,filament-c3; default: every cell).
    #[arg(long, value_name = "LIST")]
    pub cells: Option<String>,
    /// mi | raster | clustering | all (comma-separated lists work too: mi,raster).
    #[arg(long, default_value = "all")]
    pub planner: String,
    /// Trials (per planner per cell), seed, sharding and stage settings.
    #[command(flatten)]
    pub cell: CellArgs,
}

/// One cell of the study: a scenario of Table 2 under one plume and team size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StudyCell {
    /// `<plume>-<scenario>`, with the team size after c (`rate-a`, `rate-c3`, `filament-d125`).
    pub name: String,
    /// rate | filament.
    pub plume: &'static str,
    /// Built-in scenario name (deploy/scenarios).
    pub scenario: &'static str,
    /// Team size (`None`: the scenario's).
    pub agents: Option<usize>,
}

impl StudyCell {
    fn new(plume: &'static str, scenario: &'static str, agents: Option<usize>) -> Self {
        let team = agents.map_or(String::new(), |n| n.to_string());
        Self { name: format!("{plume}-{scenario}{team}"), plume, scenario, agents }
    }

    /// The campaign of this cell under the study's settings, writing into `out/<name>`.
    fn run_args(&self, study: &StudyRunArgs) -> RunArgs {
        RunArgs {
            scenario: self.scenario.to_string(),
            planner: study.planner.clone(),
            cell: study.cell.clone(),
            out: study.out.join(&self.name),
            plume: Some(self.plume.to_string()),
            agents: self.agents,
            // scenario e draws its source per trial by itself
            random_source: false,
        }
    }
}

/// Every cell of the study, in order: per plume, a, b, c with 1–5 robots, d50 … d150, and for
/// the rate plume e (randomized sources; the paper runs e with the rate model only).
pub fn cells() -> Vec<StudyCell> {
    let mut out = Vec::new();
    for plume in PLUMES {
        out.push(StudyCell::new(plume, "a", None));
        out.push(StudyCell::new(plume, "b", None));
        out.extend(TEAM_SIZES.iter().map(|&n| StudyCell::new(plume, "c", Some(n))));
        out.extend(AREA_SCENARIOS.iter().map(|&d| StudyCell::new(plume, d, None)));
        if plume == "rate" {
            out.push(StudyCell::new(plume, "e", None));
        }
    }
    out
}

fn cell_names() -> String {
    cells().iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
}

fn cell_list_help() -> String {
    format!("Cells: {}.", cell_names())
}

/// `--cells` as cells, in the study's order (so every run and merge of one selection lists them
/// alike); `None` is every cell. An unknown name is an error that lists the valid ones.
pub fn parse_cells(text: Option<&str>) -> Result<Vec<StudyCell>> {
    let all = cells();
    let Some(text) = text else { return Ok(all) };
    let names: Vec<&str> = text.split(',').map(str::trim).filter(|n| !n.is_empty()).collect();
    if names.is_empty() {
        bail!("--cells {text:?}: no cell named; the cells are {}", cell_names());
    }
    if let Some(unknown) = names.iter().find(|n| !all.iter().any(|c| c.name == **n)) {
        bail!("--cells: no cell {unknown:?}; the cells are {}", cell_names());
    }
    Ok(all.into_iter().filter(|c| names.contains(&c.name.as_str())).collect())
}

/// Runs `demait study`.
pub fn run(args: StudyArgs) -> Result<()> {
    match args.command {
        Some(StudyCommand::Merge { dirs, out, partial }) => merge(&dirs, &out, partial),
        None => run_study(&args.run),
    }
}

fn run_study(a: &StudyRunArgs) -> Result<()> {
    let chosen = parse_cells(a.cells.as_deref())?;
    if a.cell.trials == 0 {
        bail!("--trials 0: nothing to run");
    }
    let (_, shards) = campaign::parse_shard(a.cell.shard.as_deref())?;
    // every cell checked and its scenario loaded before any trial runs
    let prepared: Vec<Cell> = chosen.iter().map(|c| Cell::prepare(format!("cell {}", c.name), c.run_args(a))).collect::<Result<_>>()?;
    let summaries = campaign::run_cells("demait study", &prepared, a.cell.jobs)?;
    if shards > 1 {
        println!(
            "wrote the shard of {} cells in {}; merge every shard with `demait study merge DIR... --out DIR`",
            chosen.len(),
            a.out.display()
        );
        return Ok(());
    }
    let done: Vec<(StudyCell, Summary)> = chosen.into_iter().zip(summaries).filter_map(|(c, s)| s.map(|s| (c, s))).collect();
    write_study(&a.out, &done)
}

fn has_shard_files(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| entries.flatten().any(|e| e.file_name().to_str().is_some_and(campaign::is_shard_file)))
}

/// `demait study merge DIR... --out DIR [--partial]`: per cell found in any DIR, the campaign
/// merge of its shard files into `out/<cell>`; then the study's table and figures.
fn merge(dirs: &[PathBuf], out: &Path, partial: bool) -> Result<()> {
    let mut done = Vec::new();
    for cell in cells() {
        let cell_dirs: Vec<PathBuf> = dirs.iter().map(|d| d.join(&cell.name)).filter(|d| has_shard_files(d)).collect();
        if cell_dirs.is_empty() {
            continue;
        }
        let summary = campaign::merge(&cell_dirs, &out.join(&cell.name), partial).with_context(|| format!("cell {}", cell.name))?;
        done.push((cell, summary));
    }
    if done.is_empty() {
        bail!("no cell folder with shard files (DIR/<cell>/trials-I-of-N.json) in {dirs:?}");
    }
    eprintln!("demait study merge: {} cells: {}", done.len(), done.iter().map(|(c, _)| c.name.as_str()).collect::<Vec<_>>().join(", "));
    write_study(out, &done)
}

/// The side of a cell's square search area (m).
fn area_side_m(info: &campaign::CampaignInfo) -> f64 {
    info.area_max_m[0] - info.area_min_m[0]
}

/// One row of study.json: the cell, its planner, and every scalar field of the planner's
/// summary (its `results` and curves, arrays, stay in the cell's summary.json), with the 95 %
/// Wilson interval of each found rate.
fn row(cell: &StudyCell, info: &campaign::CampaignInfo, planner: &str, s: &PlannerSummary) -> Result<Value> {
    let mut row = Map::new();
    row.insert("cell".into(), json!(cell.name));
    row.insert("planner".into(), json!(planner));
    row.insert("plume".into(), json!(info.plume));
    row.insert("scenario".into(), json!(info.scenario_name));
    row.insert("agents".into(), json!(info.agents));
    row.insert("area_side_m".into(), json!(area_side_m(info)));
    let Value::Object(fields) = serde_json::to_value(s)? else { bail!("a planner summary is not a JSON object") };
    row.extend(fields.into_iter().filter(|(_, v)| !v.is_array()));
    let intervals: Map<String, Value> =
        s.success_rate_at_s.iter().map(|(t, rate)| (t.clone(), json!(rate.and_then(|r| rate_interval_95(r, s.trials))))).collect();
    row.insert("success_rate_interval_95_percent_at_s".into(), Value::Object(intervals));
    Ok(Value::Object(row))
}

/// Writes study.json, team-size.svg and area.svg for the summarized cells.
fn write_study(out: &Path, done: &[(StudyCell, Summary)]) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut rows = Vec::new();
    for (cell, summary) in done {
        for (planner, s) in &summary.planners {
            rows.push(row(cell, &summary.campaign, planner, s)?);
        }
    }
    let cells: Vec<Value> = done.iter().map(|(c, s)| json!({ "cell": c.name, "campaign": s.campaign })).collect();
    let table = json!({ "commit": campaign::COMMIT, "cells": cells, "rows": rows });
    let path = out.join("study.json");
    std::fs::write(&path, serde_json::to_string_pretty(&table)? + "\n").with_context(|| format!("cannot write {}", path.display()))?;
    let markdown_path = out.join("study.md");
    std::fs::write(&markdown_path, table::markdown(done)).with_context(|| format!("cannot write {}", markdown_path.display()))?;
    let points = |x: &dyn Fn(&StudyCell, &campaign::CampaignInfo) -> Option<f64>| -> Vec<pictures::SweepPoint> {
        done.iter()
            .filter_map(|(c, s)| x(c, &s.campaign).map(|x| (c, s, x)))
            .flat_map(|(c, s, x)| {
                s.planners.iter().filter_map(move |(planner, p)| {
                    p.success_curve.last().map(|end| pictures::SweepPoint {
                        plume: c.plume,
                        planner: planner.clone(),
                        x,
                        rate: end[1],
                        trials: p.trials,
                    })
                })
            })
            .collect()
    };
    let duration_s = done.first().map_or(0.0, |(_, s)| s.campaign.duration_s);
    let team = points(&|c, info| (c.scenario == "c").then_some(info.agents as f64));
    let area = points(&|c, info| AREA_SCENARIOS.contains(&c.scenario).then(|| area_side_m(info)));
    // the found rate rises with the team and falls with the area: the legends go where it is not
    let team_axis = pictures::SweepAxis { description: "team size (robots)", span: [1.0, 5.0], legend: SeriesLabelPosition::UpperLeft };
    let area_axis = pictures::SweepAxis {
        description: "side of the square search area (m)",
        span: [50.0, 150.0],
        legend: SeriesLabelPosition::UpperRight,
    };
    pictures::write_sweep(&out.join("team-size.svg"), "Found rate vs team size (Table 2(c))", &team_axis, &team, duration_s)?;
    pictures::write_sweep(&out.join("area.svg"), "Found rate vs search area (Table 2(d))", &area_axis, &area, duration_s)?;
    println!("wrote {}, study.md, team-size.svg, area.svg ({} cells)", path.display(), done.len());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_study_has_every_cell_of_the_paper() {
        let names: Vec<String> = cells().into_iter().map(|c| c.name).collect();
        assert_eq!(names.len(), 25);
        for expected in
            ["rate-a", "rate-b", "rate-c1", "rate-c5", "rate-d50", "rate-d150", "rate-e", "filament-a", "filament-c3", "filament-d125"]
        {
            assert!(names.iter().any(|n| n == expected), "{expected} missing from {names:?}");
        }
        assert!(!names.iter().any(|n| n == "filament-e"), "e is rate only");
        let distinct: std::collections::BTreeSet<&String> = names.iter().collect();
        assert_eq!(distinct.len(), names.len(), "names are unique");
        let c3 = cells().into_iter().find(|c| c.name == "filament-c3").unwrap();
        assert_eq!((c3.plume, c3.scenario, c3.agents), ("filament", "c", Some(3)));
    }

    #[test]
    fn cells_parse_in_study_order() {
        assert_eq!(parse_cells(None).unwrap(), cells());
        let chosen: Vec<String> = parse_cells(Some("filament-c3, rate-a,rate-a")).unwrap().into_iter().map(|c| c.name).collect();
        assert_eq!(chosen, vec!["rate-a", "filament-c3"]);
        let error = parse_cells(Some("rate-a,rate-z")).unwrap_err().to_string();
        assert!(error.contains("\"rate-z\"") && error.contains("filament-d150"), "{error}");
        assert!(parse_cells(Some(" , ")).is_err());
    }

    #[test]
    fn a_cell_is_a_campaign_of_its_scenario_plume_and_team() {
        #[derive(clap::Parser)]
        struct Study {
            #[command(flatten)]
            run: StudyRunArgs,
        }
        let arguments =
            ["demait-study", "--out", "s", "--trials", "3", "--seed", "4", "--shard", "1/2", "--particles", "200", "--duration-s", "20"];
        let study = <Study as clap::Parser>::try_parse_from(arguments).unwrap().run;
        let cell = Cell::prepare("c2".into(), StudyCell::new("filament", "c", Some(2)).run_args(&study)).unwrap();
        assert_eq!(cell.out(), Path::new("s/filament-c2"));
        let info = &cell.info;
        assert_eq!((info.plume.as_str(), info.agents, info.trials, info.seed, info.particles), ("filament", 2, 3, 4, 200));
        assert_eq!(info.planners, vec!["mi", "raster", "clustering"]);
        assert!(!info.random_source);
        let e = Cell::prepare("e".into(), StudyCell::new("rate", "e", None).run_args(&study)).unwrap();
        assert!(e.info.random_source, "scenario e draws its sources per trial");
    }
}
