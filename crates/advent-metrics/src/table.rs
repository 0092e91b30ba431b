//! Tables of one run or of several runs (seeds): a per-class table (class × IoU, Pre, Rec,
//! F1) and a summary table (method × mIoU, mPre, mRec, mF1), rendered as Markdown, LaTeX
//! or CSV. Figures are percentages with two decimals; a cell over several runs is
//! `mean ± std` (sample std), over one run just the mean, and an undefined cell "—" in
//! Markdown, `---` in LaTeX, an empty field in CSV. This module must not compute scores and
//! never writes files: it returns strings.
//!
//! How runs combine into a cell follows the runs' [`Absent`] convention, as the class mean
//! does: under [`Absent::Zero`] an undefined value counts as 0; under [`Absent::Skip`] it is
//! left out, so the cell is over the runs where it is defined (undefined if none is).
//!
//! The formats, for a cell of mean m, std s (n ≥ 2):
//! - Markdown: a pipe table, first column left-aligned, numbers right-aligned, `m ± s`;
//!   `|` in names escaped as `\|`.
//! - LaTeX: a plain `tabular` (`l` then `r` columns, `\hline` above and below the header and
//!   at the end; no booktabs), `m $\pm$ s`; LaTeX's special characters in names escaped.
//! - CSV: a header row, then one row per class or method, mean and std in separate columns
//!   (`IoU,IoU_std,…`; std empty for one run); fields with `,`, `"` or a line break quoted
//!   (RFC 4180), lines ended by `\n`.

use crate::{Absent, MeanStd, MetricsError, Report};

/// An output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// A GitHub-flavoured Markdown pipe table.
    Markdown,
    /// A LaTeX `tabular` environment (no booktabs).
    Latex,
    /// Comma-separated values.
    Csv,
}

/// One class's cells, each over the runs it was built from (`None`: undefined).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassRow {
    /// IoU cell.
    pub iou: Option<MeanStd>,
    /// Precision cell.
    pub precision: Option<MeanStd>,
    /// Recall cell.
    pub recall: Option<MeanStd>,
    /// F1 cell.
    pub f1: Option<MeanStd>,
}

/// One method's cells over its runs (`None`: undefined).
#[derive(Debug, Clone, PartialEq)]
pub struct SummaryRow {
    /// The row's name (a method, an ablation).
    pub name: String,
    /// mIoU cell.
    pub miou: Option<MeanStd>,
    /// mPre cell.
    pub mpre: Option<MeanStd>,
    /// mRec cell.
    pub mrec: Option<MeanStd>,
    /// mF1 cell.
    pub mf1: Option<MeanStd>,
}

/// Checks that `runs` is non-empty and shares one convention; returns it.
fn convention(runs: &[Report]) -> Result<Absent, MetricsError> {
    let first = runs.first().ok_or(MetricsError::Empty("a table cell over runs"))?.absent;
    if let Some((run, r)) = runs.iter().enumerate().find(|(_, r)| r.absent != first) {
        return Err(MetricsError::MixedAbsent { run, got: r.absent.as_str().into(), expected: first.as_str().into() });
    }
    Ok(first)
}

/// The cell of one value over runs, under `absent`.
fn cell(absent: Absent, values: impl Iterator<Item = Option<f64>>) -> Result<Option<MeanStd>, MetricsError> {
    let v: Vec<f64> = values.filter_map(|v| absent.resolve(v)).collect();
    if v.is_empty() {
        Ok(None)
    } else {
        MeanStd::of(&v).map(Some)
    }
}

/// The per-class rows over `runs` (one run or several seeds of one method; all with the
/// same classes and convention).
pub fn class_rows(runs: &[Report]) -> Result<Vec<ClassRow>, MetricsError> {
    let absent = convention(runs)?;
    let c = runs[0].num_classes();
    if let Some((i, r)) = runs.iter().enumerate().find(|(_, r)| r.num_classes() != c) {
        return Err(MetricsError::ClassCountMismatch { what: format!("run {i}"), got: r.num_classes(), expected: c });
    }
    (0..c)
        .map(|k| {
            let col = |f: fn(&crate::ClassScores) -> Option<f64>| cell(absent, runs.iter().map(|r| f(&r.per_class[k])));
            Ok(ClassRow {
                iou: col(|s| s.iou)?,
                precision: col(|s| s.precision)?,
                recall: col(|s| s.recall)?,
                f1: col(|s| s.f1)?,
            })
        })
        .collect()
}

impl SummaryRow {
    /// The summary row `name` over `runs` (several seeds, or one run; same convention).
    pub fn from_reports(name: impl Into<String>, runs: &[Report]) -> Result<Self, MetricsError> {
        let absent = convention(runs)?;
        let col = |f: fn(&Report) -> Option<f64>| cell(absent, runs.iter().map(f));
        Ok(SummaryRow {
            name: name.into(),
            miou: col(|r| r.miou)?,
            mpre: col(|r| r.mpre)?,
            mrec: col(|r| r.mrec)?,
            mf1: col(|r| r.mf1)?,
        })
    }
}

/// The per-class table: one row per class, named by `class_names` (as many as rows).
pub fn per_class<S: AsRef<str>>(rows: &[ClassRow], class_names: &[S], format: Format) -> Result<String, MetricsError> {
    if class_names.len() != rows.len() {
        return Err(MetricsError::ClassCountMismatch {
            what: "the class names".into(),
            got: class_names.len(),
            expected: rows.len(),
        });
    }
    let body: Vec<(&str, [Option<MeanStd>; 4])> =
        rows.iter().zip(class_names).map(|(r, n)| (n.as_ref(), [r.iou, r.precision, r.recall, r.f1])).collect();
    Ok(render(format, ["Class", "IoU", "Pre", "Rec", "F1"], &body, [None; 4]))
}

/// The summary table: one row per method.
pub fn summary(rows: &[SummaryRow], format: Format) -> String {
    render(format, ["Method", "mIoU", "mPre", "mRec", "mF1"], &summary_body(rows), [None; 4])
}

/// The summary table with the best mean of each column in bold (`**…**` in Markdown,
/// `\textbf{…}` in LaTeX; CSV has no emphasis), as papers mark their tables. `first` names
/// the first column (`"Method"`, `"Depth"`, ...). Ties go to the earlier row; a column with
/// no defined cell has none in bold.
pub fn summary_best(rows: &[SummaryRow], first: &str, format: Format) -> String {
    let body = summary_body(rows);
    let mut best = [None; 4];
    for (col, b) in best.iter_mut().enumerate() {
        let mut top: Option<(usize, f64)> = None;
        for (i, (_, cells)) in body.iter().enumerate() {
            if let Some(m) = cells[col] {
                if top.is_none_or(|(_, t)| m.mean > t) {
                    top = Some((i, m.mean));
                }
            }
        }
        *b = top.map(|(i, _)| i);
    }
    render(format, [first, "mIoU", "mPre", "mRec", "mF1"], &body, best)
}

fn summary_body(rows: &[SummaryRow]) -> Vec<(&str, [Option<MeanStd>; 4])> {
    rows.iter().map(|r| (r.name.as_str(), [r.miou, r.mpre, r.mrec, r.mf1])).collect()
}

/// Renders `body` under `head`; `best[c]` is the row whose cell of column `c` is in bold.
fn render(format: Format, head: [&str; 5], body: &[(&str, [Option<MeanStd>; 4])], best: [Option<usize>; 4]) -> String {
    let mut out = String::new();
    match format {
        Format::Markdown => {
            out += &format!("| {} |\n|:--|--:|--:|--:|--:|\n", head.join(" | "));
            for (row, (name, cells)) in body.iter().enumerate() {
                let cells: Vec<String> = cells
                    .iter()
                    .enumerate()
                    .map(|(c, v)| bold(text(v, " ± ", "—"), best[c] == Some(row), "**", "**"))
                    .collect();
                out += &format!("| {} | {} |\n", markdown_escape(name), cells.join(" | "));
            }
        }
        Format::Latex => {
            out += &format!("\\begin{{tabular}}{{lrrrr}}\n\\hline\n{} \\\\\n\\hline\n", head.join(" & "));
            for (row, (name, cells)) in body.iter().enumerate() {
                let cells: Vec<String> = cells
                    .iter()
                    .enumerate()
                    .map(|(c, v)| bold(text(v, " $\\pm$ ", "---"), best[c] == Some(row), "\\textbf{", "}"))
                    .collect();
                out += &format!("{} & {} \\\\\n", latex_escape(name), cells.join(" & "));
            }
            out += "\\hline\n\\end{tabular}\n";
        }
        Format::Csv => {
            let mut fields = vec![head[0].to_lowercase()];
            for h in &head[1..] {
                fields.push(h.to_string());
                fields.push(format!("{h}_std"));
            }
            out += &fields.join(",");
            out += "\n";
            for (name, cells) in body {
                let mut fields = vec![csv_field(name)];
                for c in cells {
                    fields.push(c.map_or(String::new(), |m| format!("{:.2}", m.mean)));
                    fields.push(c.and_then(|m| m.std).map_or(String::new(), |s| format!("{s:.2}")));
                }
                out += &fields.join(",");
                out += "\n";
            }
        }
    }
    out
}

/// `s` between `open` and `close` when `on`.
fn bold(s: String, on: bool, open: &str, close: &str) -> String {
    if on {
        format!("{open}{s}{close}")
    } else {
        s
    }
}

/// A cell's text: `m`, `m<pm>s`, or `undefined`.
fn text(c: &Option<MeanStd>, pm: &str, undefined: &str) -> String {
    match c {
        None => undefined.to_string(),
        Some(MeanStd { mean, std: None, .. }) => format!("{mean:.2}"),
        Some(MeanStd { mean, std: Some(s), .. }) => format!("{mean:.2}{pm}{s:.2}"),
    }
}

/// A name fit for a Markdown table cell.
fn markdown_escape(s: &str) -> String {
    s.replace('|', "\\|").replace(['\n', '\r'], " ")
}

/// A name fit for LaTeX text mode.
fn latex_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '\\' => out += "\\textbackslash{}",
            '~' => out += "\\textasciitilde{}",
            '^' => out += "\\textasciicircum{}",
            '|' => out += "\\textbar{}",
            '<' => out += "\\textless{}",
            '>' => out += "\\textgreater{}",
            '&' | '%' | '$' | '#' | '_' | '{' | '}' => {
                out.push('\\');
                out.push(ch);
            }
            '\n' | '\r' => out.push(' '),
            _ => out.push(ch),
        }
    }
    out
}

/// A CSV field, quoted when it must be.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
