//! The study's table in Markdown (`study.md`): one row per cell, each figure given for every
//! planner in [`PLANNERS`] order, so the README can show the whole study at a glance.

use super::StudyCell;
use crate::campaign::summary::PlannerSummary;
use crate::campaign::{Summary, PLANNERS};
use std::fmt::Write as _;

/// The figures of one column: a title and how one planner's summary is written in it.
struct Column {
    title: &'static str,
    value: fn(&PlannerSummary) -> String,
}

fn count_of(rate: f64, trials: usize) -> String {
    format!("{}/{trials}", (rate * trials as f64).round() as usize)
}

fn seconds(value: Option<f64>) -> String {
    value.map_or_else(|| "never".to_string(), |s| format!("{s:.0}"))
}

fn found_by_end(s: &PlannerSummary) -> String {
    format!("{}/{}", s.found, s.trials)
}

fn holding_at_end(s: &PlannerSummary) -> String {
    s.holding_curve.last().map_or_else(|| "-".to_string(), |end| count_of(end[1], s.trials))
}

const COLUMNS: [Column; 6] = [
    Column { title: "found by the end", value: found_by_end },
    Column { title: "median time to found (s)", value: |s| seconds(s.median_time_to_success_s) },
    Column { title: "80 % found by (s)", value: |s| seconds(s.time_to_80_percent_s) },
    Column { title: "holding at the end", value: holding_at_end },
    Column { title: "confidently wrong for 30 s", value: |s| count_of(s.confidently_wrong_rate, s.trials) },
    Column { title: "confidently wrong at the end", value: |s| count_of(s.confidently_wrong_at_end_rate, s.trials) },
];

/// The planners that appear in any cell, in [`PLANNERS`] order.
fn planners_of(done: &[(StudyCell, Summary)]) -> Vec<&'static str> {
    PLANNERS.into_iter().filter(|p| done.iter().any(|(_, s)| s.planners.contains_key(*p))).collect()
}

/// The Markdown table of `done`: a line naming the commit and settings of the first cell, then
/// one row per cell with each column's figure for every planner, separated by " · ".
pub fn markdown(done: &[(StudyCell, Summary)]) -> String {
    let planners = planners_of(done);
    let mut out = String::new();
    if let Some((_, first)) = done.first() {
        let c = &first.campaign;
        // a partial merge holds fewer trials than the campaign was set to run: say how many
        let counts: Vec<usize> = done.iter().flat_map(|(_, s)| s.planners.values().map(|p| p.trials)).collect();
        let (fewest, most) = (counts.iter().copied().min().unwrap_or(0), counts.iter().copied().max().unwrap_or(0));
        let held = if fewest == most { fewest.to_string() } else { format!("{fewest}-{most}") };
        let partial = if most as u64 == c.trials { String::new() } else { format!(" (a partial merge of a study set to {})", c.trials) };
        let _ = writeln!(
            out,
            "Commit `{}`; {held} trials per planner per cell{partial} (campaign seed {}), {} particles per robot, {:.0} s trials, \
             {:.0} s confirmation. Each figure is given for {} in this order.\n",
            c.commit,
            c.seed,
            c.particles,
            c.duration_s,
            c.confirmation_s,
            planners.join(" · "),
        );
    }
    let _ = write!(out, "| cell | robots | area (m) |");
    for column in &COLUMNS {
        let _ = write!(out, " {} |", column.title);
    }
    let _ = write!(out, "\n|---|---|---|");
    for _ in &COLUMNS {
        out.push_str("---|");
    }
    out.push('\n');
    for (cell, summary) in done {
        let info = &summary.campaign;
        let side_x = info.area_max_m[0] - info.area_min_m[0];
        let side_y = info.area_max_m[1] - info.area_min_m[1];
        let _ = write!(out, "| {} | {} | {side_x:.0} × {side_y:.0} |", cell.name, info.agents);
        for column in &COLUMNS {
            let values: Vec<String> =
                planners.iter().map(|p| summary.planners.get(*p).map_or_else(|| "-".to_string(), column.value)).collect();
            let _ = write!(out, " {} |", values.join(" · "));
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::summary::summarize;

    #[test]
    fn the_table_has_a_row_per_cell_and_every_planner_in_order() {
        let mi = PlannerSummary {
            trials: 4,
            found: 3,
            holding_curve: vec![[0.0, 0.0], [900.0, 0.5]],
            median_time_to_success_s: Some(120.0),
            time_to_80_percent_s: None,
            confidently_wrong_rate: 0.25,
            confidently_wrong_at_end_rate: 0.0,
            ..summarize(Vec::new(), 900.0)
        };
        let raster = PlannerSummary { median_time_to_success_s: Some(300.0), time_to_80_percent_s: Some(400.0), ..mi.clone() };
        let cell = super::super::cells().into_iter().find(|c| c.name == "rate-a").unwrap();
        #[derive(clap::Parser)]
        struct Study {
            #[command(flatten)]
            run: super::super::StudyRunArgs,
        }
        let study = <Study as clap::Parser>::try_parse_from(["demait-study", "--trials", "4"]).unwrap().run;
        let info = crate::campaign::Cell::prepare("rate-a".into(), cell.run_args(&study)).unwrap().info;
        let planners: std::collections::BTreeMap<String, PlannerSummary> = [("raster".to_string(), raster), ("mi".to_string(), mi)].into();
        let partial = Summary { campaign: crate::campaign::CampaignInfo { trials: 10, ..info.clone() }, planners: planners.clone() };
        let partial_table = markdown(&[(cell.clone(), partial)]);
        assert!(partial_table.contains("; 4 trials per planner per cell (a partial merge of a study set to 10)"), "{partial_table}");
        let summary = Summary { campaign: info, planners };
        let table = markdown(&[(cell, summary)]);
        let lines: Vec<&str> = table.lines().collect();
        assert!(lines[0].contains("mi · raster"), "{}", lines[0]);
        assert!(lines[0].contains("; 4 trials per planner per cell"), "{}", lines[0]);
        let row = lines.iter().find(|l| l.starts_with("| rate-a |")).expect("a row for rate-a");
        assert_eq!(*row, "| rate-a | 5 | 50 × 50 | 3/4 · 3/4 | 120 · 300 | never · 400 | 2/4 · 2/4 | 1/4 · 1/4 | 0/4 · 0/4 |");
    }
}
