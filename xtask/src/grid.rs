//! What the paper's evidence is made of, written down once: the ablation presets, the four
//! ablation tables (their rows as config overrides of one base), the comparison's models,
//! the paper's own numbers and the claims its text makes about them. Nothing here runs or
//! renders anything.

use advent_metrics::table::SummaryRow;
use advent_metrics::MeanStd;
use advent_train::config::{Config, Preset};
use anyhow::{bail, Result};

/// A preset of the ablation grid: an `advent-cli` preset plus the overrides that make its
/// base config Advent, and the default number of seeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GridPreset {
    /// The whole grid in a few minutes on two cores: proves the plumbing, learns little.
    Smoke,
    /// Long enough on two cores that the comparison means something (docs/results/quick).
    Quick,
    /// The paper's settings (ResNet-18 DeepLabv3+ at full width, 200 epochs): a GPU job.
    Paper,
}

impl GridPreset {
    /// Every preset.
    pub const ALL: [GridPreset; 3] = [GridPreset::Smoke, GridPreset::Quick, GridPreset::Paper];

    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            GridPreset::Smoke => "smoke",
            GridPreset::Quick => "quick",
            GridPreset::Paper => "paper",
        }
    }

    /// The `advent-cli` preset it starts from.
    pub fn cli_preset(self) -> Preset {
        match self {
            GridPreset::Smoke => Preset::Smoke,
            GridPreset::Quick => Preset::Quick,
            GridPreset::Paper => Preset::Paper,
        }
    }

    /// The overrides over [`GridPreset::cli_preset`] that make the base config: Advent with
    /// LSM-CE depth 3, GSM on and URs with the preset's layers (2 for smoke and quick, the
    /// paper's 5 for paper).
    pub fn base_sets(self) -> Vec<String> {
        let sets: &[&str] = match self {
            // The smoke preset trains cross-entropy alone; the grid's base needs the URs.
            GridPreset::Smoke => &["reg.kind=urs", "reg.layers=2", "reg.anchors_per_class=8", "eval.batch_size=16"],
            // The advent-cli quick preset at 64×128 (a quarter of its pixels), 16 epochs with
            // the poly schedule, so that the grid's 27 runs fit in about 90 minutes on two
            // cores (`--jobs 2`) and each run ends with its rate near 0 (docs/results/quick
            // says how flat the curves end). Its own world folder, since the world is
            // rendered at data.size.
            GridPreset::Quick => &[
                "data.root=data/weather-world-64x128",
                "data.size=[64, 128]",
                "train.epochs=16",
                "train.schedule=poly",
                "train.checkpoint_every=0",
            ],
            GridPreset::Paper => &[],
        };
        let mut v: Vec<String> = ["lsm.enabled=true", "lsm.depth=3", "lsm.policy=ce", "gsm.enabled=true"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        v.extend(sets.iter().map(|s| s.to_string()));
        v
    }

    /// Seeds when `--seeds` is not given.
    pub fn default_seeds(self) -> u64 {
        match self {
            GridPreset::Smoke => 2,
            GridPreset::Quick | GridPreset::Paper => 3,
        }
    }
}

impl std::str::FromStr for GridPreset {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match GridPreset::ALL.into_iter().find(|p| p.name() == s) {
            Some(p) => Ok(p),
            None => bail!("preset `{s}` is not one of smoke, quick, paper"),
        }
    }
}

/// One row of a table: its label and its overrides of the base config.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// The label in the table (the paper's).
    pub label: &'static str,
    /// `key=value` overrides applied after the base and the user's `--set`s.
    pub sets: &'static [&'static str],
    /// The paper's cell values for this row: (mean, std) of mIoU, mPre, mRec, mF1.
    pub paper: [(f64, f64); 4],
}

/// A [`Row`] from its label, its overrides and the paper's cells.
const fn row(label: &'static str, sets: &'static [&'static str], paper: [(f64, f64); 4]) -> Row {
    Row { label, sets, paper }
}

/// A claim the paper's text makes about a table, tested on our runs by mIoU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Claim {
    /// Row `a` beats row `b`.
    Beats {
        /// The better row, by index.
        a: usize,
        /// The worse row.
        b: usize,
    },
    /// Row `a` beats every other row of the table.
    Best {
        /// The best row.
        a: usize,
    },
}

/// One of the paper's tables.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// Short id: the file stem of its outputs and the `--only` name.
    pub id: &'static str,
    /// A title.
    pub title: &'static str,
    /// A short name for its figures' titles.
    pub figure: &'static str,
    /// The header of the first column.
    pub first: &'static str,
    /// The keys its rows vary (for the description).
    pub varies: &'static str,
    /// The paper's table label and where its text discusses it.
    pub paper_ref: &'static str,
    /// The rows, in the paper's order.
    pub rows: Vec<Row>,
    /// What the paper says of them.
    pub claims: Vec<(Claim, &'static str)>,
    /// Whether the oracle evaluation is shown beside the label-free one (regularizers).
    pub oracle: bool,
}

/// The four ablation tables, in the paper's order.
pub fn ablation_tables() -> Vec<Table> {
    vec![
        Table {
            id: "depth",
            figure: "LSM depth",
            title: "LSM depth",
            first: "Depth",
            varies: "`lsm.depth`",
            paper_ref: "Table \"LSM_depth_comp\" and Fig. \"LSM_depth_comp\"",
            rows: vec![
                row("Depth-1", &["lsm.depth=1"], [(41.52, 0.77), (57.83, 0.92), (46.90, 0.67), (49.96, 0.78)]),
                row("Depth-2", &["lsm.depth=2"], [(41.29, 0.80), (57.43, 0.60), (46.68, 0.84), (49.76, 0.80)]),
                row("Depth-3", &["lsm.depth=3"], [(41.58, 0.78), (57.52, 0.85), (47.08, 0.72), (50.09, 0.75)]),
                row("Depth-4", &["lsm.depth=4"], [(41.81, 0.88), (56.78, 0.70), (46.23, 0.81), (49.13, 0.84)]),
            ],
            claims: vec![(Claim::Best { a: 2 }, "LSM depth 3 is best")],
            oracle: false,
        },
        Table {
            id: "policy",
            figure: "Merge policy",
            title: "Merge policy: CE against FI",
            first: "Merge policy",
            varies: "`lsm.policy`",
            paper_ref: "Table \"CE_FI_perf\"",
            rows: vec![
                row("CE", &["lsm.policy=ce"], [(42.75, 0.92), (60.26, 0.66), (48.32, 0.80), (51.29, 0.88)]),
                row("FI", &["lsm.policy=fi"], [(43.57, 0.84), (60.29, 0.67), (49.18, 0.73), (52.04, 0.87)]),
            ],
            claims: vec![(Claim::Beats { a: 1, b: 0 }, "FI beats CE")],
            oracle: false,
        },
        Table {
            id: "gsm",
            figure: "GSM",
            title: "GSM off against on",
            first: "GSM",
            varies: "`gsm.enabled`",
            paper_ref: "Table \"GSM_comp\" and Fig. \"GSM_comp\"",
            rows: vec![
                row("GSM off", &["gsm.enabled=false"], [(27.12, 1.84), (46.81, 1.76), (32.96, 1.69), (35.36, 1.94)]),
                row("GSM on", &["gsm.enabled=true"], [(41.52, 0.77), (57.83, 0.92), (46.90, 0.67), (49.96, 0.78)]),
            ],
            claims: vec![(Claim::Beats { a: 1, b: 0 }, "GSM helps")],
            oracle: false,
        },
        Table {
            id: "regularizers",
            figure: "Regularizers",
            title: "Regularizers: CE, VRs, URs (2), URs (5)",
            first: "Loss",
            varies: "`reg.kind` and `reg.layers`",
            paper_ref: "Table \"regularizer_comp\" and Fig. \"regularizer_comp\"",
            rows: vec![
                row("CE", &["reg.kind=none"], [(26.77, 0.77), (38.35, 0.78), (31.09, 0.64), (32.54, 0.87)]),
                row("VRs", &["reg.kind=vrs"], [(31.49, 0.34), (50.23, 0.89), (35.56, 0.40), (37.84, 0.43)]),
                row(
                    "URs (2)",
                    &["reg.kind=urs", "reg.layers=2"],
                    [(52.13, 2.94), (68.06, 1.21), (53.96, 2.86), (58.02, 2.57)],
                ),
                row(
                    "URs (5)",
                    &["reg.kind=urs", "reg.layers=5"],
                    [(59.35, 0.57), (81.38, 2.22), (60.76, 0.49), (65.28, 0.55)],
                ),
            ],
            claims: vec![
                (Claim::Beats { a: 3, b: 2 }, "URs (5) beat URs (2)"),
                (Claim::Beats { a: 2, b: 1 }, "URs (2) beat VRs"),
                (Claim::Beats { a: 1, b: 0 }, "VRs beat CE"),
            ],
            oracle: true,
        },
    ]
}

/// A row of the paper's Table "perf_comp": (mean, std) of mIoU, mPre, mRec, mF1 on
/// Apolloscape, then on CARLA_ADV.
pub type PaperPerf = [[(f64, f64); 4]; 2];

/// A model of the comparison: its name, its overrides of the base, and the paper's rows
/// (Apolloscape, CARLA_ADV: (mean, std) of mIoU, mPre, mRec, mF1) and GFLOPs/FPS.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    /// The name in the tables.
    pub name: &'static str,
    /// Overrides of the base config.
    pub sets: &'static [&'static str],
    /// The paper's Table "perf_comp" row: Apolloscape then CARLA_ADV.
    pub paper: PaperPerf,
    /// The paper's Table "flops_and_fps" row: GFLOPs, FPS.
    pub paper_cost: (f64, f64),
}

/// The models `cargo xtask compare` trains: Advent (the base) and every baseline the project
/// can train (DeepLabv3+, SegNet, BiSeNetV2, AttaNet, TopFormer, SeaFormer, BASeg and HRDA with
/// its MiT-B0 encoder: LSM off, each with its own loss, no regularizer).
pub fn models() -> Vec<Model> {
    vec![
        Model {
            name: "DeepLabv3+",
            sets: &["lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(26.58, 0.49), (30.23, 0.89), (31.14, 0.57), (32.32, 0.59)],
                [(36.90, 1.00), (46.96, 0.97), (42.44, 0.79), (43.78, 0.93)],
            ],
            paper_cost: (50.58, 297.06),
        },
        Model {
            name: "SegNet",
            sets: &["model.arch=segnet", "lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(21.01, 0.51), (24.80, 1.11), (24.96, 0.54), (24.60, 0.70)],
                [(31.67, 2.11), (38.45, 3.09), (36.55, 2.44), (37.15, 2.70)],
            ],
            paper_cost: (327.93, 65.54),
        },
        Model {
            name: "BiSeNetV2",
            sets: &["model.arch=bisenetv2", "lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(22.92, 0.86), (27.85, 1.20), (27.10, 1.11), (27.12, 1.57)],
                [(28.80, 1.93), (34.47, 2.23), (33.46, 2.19), (33.59, 2.30)],
            ],
            paper_cost: (36.46, 545.84),
        },
        Model {
            name: "AttaNet",
            sets: &["model.arch=attanet", "lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(20.59, 0.18), (25.88, 0.31), (25.38, 0.22), (25.55, 0.19)],
                [(27.12, 1.40), (33.41, 1.68), (32.90, 1.65), (32.60, 1.57)],
            ],
            paper_cost: (23.91, 506.40),
        },
        Model {
            name: "TopFormer",
            sets: &["model.arch=topformer", "lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(20.41, 0.00), (25.19, 0.45), (25.20, 0.22), (24.28, 0.20)],
                [(29.84, 1.73), (38.09, 2.72), (34.29, 1.75), (35.41, 2.08)],
            ],
            paper_cost: (3.56, 490.38),
        },
        Model {
            name: "SeaFormer",
            sets: &["model.arch=seaformer", "lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(20.34, 0.16), (25.33, 0.21), (25.03, 0.13), (24.26, 0.16)],
                [(27.85, 0.64), (35.80, 0.55), (32.58, 0.58), (33.48, 0.56)],
            ],
            paper_cost: (13.77, 234.00),
        },
        Model {
            name: "BASeg",
            sets: &["model.arch=baseg", "lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(20.14, 0.18), (31.72, 0.29), (25.26, 0.20), (25.75, 0.31)],
                [(36.36, 0.76), (57.16, 0.43), (43.86, 0.82), (45.01, 0.71)],
            ],
            paper_cost: (562.31, 35.60),
        },
        Model {
            name: "HRDA (MiT-B0)",
            sets: &["model.arch=hrda", "lsm.enabled=false", "reg.kind=none"],
            paper: [
                [(21.55, 0.27), (34.13, 0.31), (26.09, 0.34), (26.40, 0.31)],
                [(33.66, 0.14), (50.87, 1.04), (39.23, 1.30), (41.57, 1.23)],
            ],
            paper_cost: (823.57, 9.69),
        },
        Model {
            name: "Advent",
            sets: &[],
            paper: [
                [(59.35, 0.57), (81.38, 2.22), (60.76, 0.49), (65.28, 0.55)],
                [(69.58, 1.79), (85.71, 2.01), (70.78, 1.56), (75.01, 1.56)],
            ],
            paper_cost: (50.02, 28.11),
        },
    ]
}

/// A summary row of the paper's numbers (the paper does not say over how many seeds; the
/// cells carry its mean and std as printed).
pub fn paper_row(name: &str, cells: &[(f64, f64); 4]) -> SummaryRow {
    let c = |(mean, std): (f64, f64)| Some(MeanStd { mean, std: Some(std), n: 0 });
    SummaryRow { name: name.to_string(), miou: c(cells[0]), mpre: c(cells[1]), mrec: c(cells[2]), mf1: c(cells[3]) }
}

/// A one-line description of a config's method and schedule, for table headers.
pub fn describe(cfg: &Config) -> String {
    use advent_train::RegKind;
    let lsm = if cfg.lsm.enabled {
        format!("LSM-{} depth {}", format!("{:?}", cfg.lsm.policy).to_uppercase(), cfg.lsm.depth)
    } else {
        "LSM off".to_string()
    };
    let gsm = if cfg.gsm.enabled { "GSM on" } else { "GSM off" };
    let reg = match cfg.reg.kind {
        RegKind::None => "cross-entropy alone".to_string(),
        RegKind::Vrs => format!("VRs (α {}, γ {})", cfg.reg.alpha, cfg.reg.gamma),
        RegKind::Urs => format!("URs ({} layers, {} anchors a class)", cfg.reg.layers, cfg.reg.anchors_per_class),
    };
    format!(
        "{lsm}, {gsm}, {reg}; {:?} DeepLabv3+ at width {}, {}×{}; {} epochs, batch {}, {:?} lr {} ({:?} schedule)",
        cfg.model.backbone,
        cfg.model.width,
        cfg.data.size[0],
        cfg.data.size[1],
        cfg.train.epochs,
        cfg.train.batch_size,
        cfg.train.optimizer,
        cfg.train.lr,
        cfg.train.schedule
    )
}
