//! `trainer suite`: the paper suite's files all load, a stopped and resumed suite ends
//! where an unstopped one does, and the results page of a tiny fake suite has the rows,
//! cells and "not run yet" marks it should.

mod common;

use std::path::Path;

use rally_sim::BallDistribution;
use std::sync::atomic::{AtomicBool, Ordering};

use common::scratch_dir;
use rally_trainer::checkpoint::Checkpoint;
use rally_trainer::suite::{self, PaperTables, Progress, RunState};
use rally_trainer::train::RunEnd;

#[test]
fn every_paper_suite_file_loads_and_names_only_real_experiments() {
    let folder = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../experiments/paper");
    let plan = suite::plan(&folder, &scratch_dir("paper-plan"), None, None).unwrap();
    let names: std::collections::BTreeSet<String> =
        plan.iter().map(|r| r.experiment.name.clone()).collect();
    // Tables II, IV, V, VI (17 experiments), III (3 ES, 6 PPO) and VIII (10).
    assert_eq!(names.len(), 36, "{names:?}");
    // At the paper's budget: ES 15,000 updates of 1,500 episodes each; PPO 6,250 updates
    // of 184 episodes (1.15M) with 320 minibatch steps each (2.0M parameter updates).
    for run in &plan {
        if let Some(ppo) = &run.experiment.ppo {
            assert_eq!(run.experiment.training.updates, 6_250, "{}", run.label());
            assert_eq!(ppo.episodes_per_update, 184, "{}", run.label());
            assert_eq!(ppo.epochs * ppo.minibatches, 320, "{}", run.label());
            continue;
        }
        let es = &run.experiment.es;
        assert_eq!(run.experiment.training.updates, 15_000, "{}", run.label());
        assert_eq!(es.directions * 2 * es.repeats, 1_500, "{}", run.label());
        assert_eq!(run.experiment.stages.len(), 1, "{}", run.label());
        assert!(run.experiment.stages[0].replay.is_none());
        // The full-table rows train or at least score on the full table.
        if run.experiment.name.starts_with("es-full") {
            assert_eq!(run.experiment.stages[0].ball, BallDistribution::Full);
        }
        if run.experiment.name.starts_with("es-bimodal") {
            let suite = run.experiment.suite.as_ref().unwrap();
            assert_eq!(
                suite.eval_ball,
                Some(BallDistribution::Full),
                "{}",
                run.label()
            );
        }
    }
    // ES sparse and shaped have 3 seeds, every other row 2.
    let seeds = |name: &str| plan.iter().filter(|r| r.experiment.name == name).count();
    assert_eq!((seeds("es-cnn-sparse"), seeds("es-cnn-shaped")), (3, 3));
    assert_eq!(seeds("es-mlp-sparse"), 2);
    let paper = PaperTables::load(&folder.join(suite::PAPER_VALUES)).unwrap();
    for table in &paper.tables {
        for row in &table.rows {
            let known = names.contains(&row.experiment)
                || (row.experiment == suite::RANDOM_ROW
                    && row.initial_of.as_ref().is_some_and(|n| names.contains(n)));
            assert!(
                known,
                "table {} row {} names {}",
                table.id, row.row, row.experiment
            );
        }
    }
}

const TINY: &str = r#"
name = "NAME"
seed = SEED

[suite]
seeds = 2

[policy]
architecture = { kind = "cnn", channels = [8, 12, 8], gated = [true, true, false] }
init_scale = 0.5

[es]
directions = 2
sigma = 0.03
repeats = 1
top_directions = 2
shaping = "standardize"
state_normalization = true
optimizer = { kind = "sgd", learning_rate = 0.01 }

[training]
updates = 4
threads = 1
checkpoint_every = 1
check_every = 2
check_episodes = 4

[[stages]]
name = "only"
ball = "forehand"
rewards = { st = 1.0, REWARDS }
"#;

const PAPER: &str = r#"
[[tables]]
id = "T"
title = "A tiny table"
columns = ["S", "H", "J", "A", "V", "JR"]
rows = [
    { row = "Random", experiment = "random", initial_of = "alpha", values = [0, 2, 1.5, 1.0, 0.9, 6.1] },
    { row = "Alpha", experiment = "alpha", values = [89, 99, 4.0, 2.9, 3.4, 9.5] },
    { row = "Beta", experiment = "beta", values = [90, 99, 2.9, 2.2, 2.9, 9.2] },
    { row = "Gamma", experiment = "gamma", values = [1, 2, 3, 4, 5, 6] },
]

[[tables]]
id = "U"
title = "Another table"
columns = ["S", "H", "J", "A", "V", "JR"]
rows = [
    { row = "Random of beta", experiment = "random", initial_of = "beta", values = [0, 1, 0.7, 0.5, 0.8, 8.6] },
]
"#;

fn tiny_suite(folder: &Path) {
    std::fs::create_dir_all(folder).unwrap();
    for (name, seed, rewards) in [("alpha", 7, "dtr = 0.3"), ("beta", 9, "dtr = 0.3, v = 0.1")] {
        let text = TINY
            .replace("NAME", name)
            .replace("SEED", &seed.to_string())
            .replace("REWARDS", rewards);
        std::fs::write(folder.join(format!("{name}.toml")), text).unwrap();
    }
    std::fs::write(folder.join(suite::PAPER_VALUES), PAPER).unwrap();
}

fn finals(plan: &[suite::SuiteRun]) -> Vec<Checkpoint> {
    plan.iter()
        .map(|run| Checkpoint::load(&run.dir.join("checkpoints/latest.json")).unwrap())
        .collect()
}

#[test]
fn a_stopped_and_resumed_suite_ends_where_an_unstopped_one_does() {
    let (straight, stopped) = (scratch_dir("suite-straight"), scratch_dir("suite-stopped"));
    tiny_suite(&straight.join("suite"));
    tiny_suite(&stopped.join("suite"));
    let plan_a = suite::plan(&straight.join("suite"), &straight.join("runs"), None, None).unwrap();
    let plan_b = suite::plan(&stopped.join("suite"), &stopped.join("runs"), None, None).unwrap();
    assert_eq!(plan_a.len(), 4);
    let never = AtomicBool::new(false);
    assert_eq!(
        suite::run_suite(&plan_a, 2, &never, &mut None, &mut |_| {}).unwrap(),
        RunEnd::Finished
    );
    // Stop in the middle of the second run (alpha seed 1, after its 2nd update).
    let stop = AtomicBool::new(false);
    let mut updates = 0;
    let end = suite::run_suite(&plan_b, 2, &stop, &mut None, &mut |progress| {
        if let Progress::Update { .. } = progress {
            updates += 1;
            if updates == 6 {
                stop.store(true, Ordering::Relaxed);
            }
        }
    })
    .unwrap();
    assert_eq!(end, RunEnd::Interrupted);
    assert!(matches!(
        suite::state(&plan_b[0]).unwrap(),
        RunState::Finished { .. }
    ));
    assert_eq!(
        suite::state(&plan_b[1]).unwrap(),
        RunState::InProgress {
            update: 2,
            wall_s: Checkpoint::load(&plan_b[1].dir.join("checkpoints/latest.json"))
                .unwrap()
                .wall_s
        }
    );
    assert_eq!(suite::state(&plan_b[2]).unwrap(), RunState::NotStarted);
    let status = suite::status(&plan_b).unwrap();
    assert!(
        status.contains("1 of 4 runs finished; 10 updates left"),
        "{status}"
    );
    let resumed = AtomicBool::new(false);
    assert_eq!(
        suite::run_suite(&plan_b, 1, &resumed, &mut None, &mut |_| {}).unwrap(),
        RunEnd::Finished
    );
    for (a, b) in finals(&plan_a).iter().zip(finals(&plan_b)) {
        assert_eq!(a.es, b.es);
        assert_eq!(a.episodes, b.episodes);
    }
    for (a, b) in plan_a.iter().zip(&plan_b) {
        assert_eq!(
            std::fs::read(a.final_policy()).unwrap(),
            std::fs::read(b.final_policy()).unwrap()
        );
    }
}

#[test]
fn the_results_page_of_a_tiny_suite_sets_each_row_beside_the_paper() {
    let dir = scratch_dir("suite-table");
    tiny_suite(&dir.join("suite"));
    // Only alpha has run: beta and gamma must say so.
    let plan = suite::plan(&dir.join("suite"), &dir.join("runs"), None, None).unwrap();
    let alpha: Vec<_> = plan
        .iter()
        .filter(|r| r.experiment.name == "alpha")
        .cloned()
        .collect();
    suite::run_suite(&alpha, 2, &AtomicBool::new(false), &mut None, &mut |_| {}).unwrap();
    let paper = PaperTables::load(&dir.join("suite").join(suite::PAPER_VALUES)).unwrap();
    let page_path = dir.join("RESULTS.md");
    let tables = suite::write_results_page(&plan, &paper, 2, 40, &page_path).unwrap();
    let page = std::fs::read_to_string(&page_path).unwrap();
    let line = |row: &str| {
        page.lines()
            .find(|l| l.starts_with(&format!("| {row} |")))
            .unwrap_or_else(|| panic!("no row {row} in {page}"))
            .to_string()
    };
    assert!(page.contains("## A tiny table"));
    // Alpha: two finished seeds, so mean (min-max); the paper's 89 beside it.
    let alpha_line = line("Alpha");
    assert!(alpha_line.starts_with("| Alpha | 89 | "), "{alpha_line}");
    assert!(alpha_line.contains("2 of 2 |"), "{alpha_line}");
    assert!(
        alpha_line.contains('('),
        "a spread over two seeds: {alpha_line}"
    );
    // Beta planned but not run, gamma not in the suite at all.
    assert!(line("Beta").contains("not run yet") && line("Beta").contains("0 of 2 |"));
    assert!(line("Gamma").contains("not run yet") && line("Gamma").contains("0 of 0 |"));
    // The random row evaluates alpha's two initial policies, the other table's beta's: their
    // own untrained policies, not one table's copied into the other.
    assert!(line("Random").contains("2 of 2 |"), "{}", line("Random"));
    assert!(line("Random of beta").contains("2 of 2 |"));
    assert_ne!(tables[0].rows[0].rally, tables[1].rows[0].rally);
    // The figures are the evaluations', cached in each run.
    let alpha_row = &tables[0].rows[1];
    let cached: Vec<suite::RunResult> = alpha
        .iter()
        .map(|run| {
            serde_json::from_str(&std::fs::read_to_string(run.dir.join("eval.json")).unwrap())
                .unwrap()
        })
        .collect();
    let mean_s = cached.iter().map(|r| 100.0 * r.success).sum::<f64>() / 2.0;
    assert_eq!(alpha_row.rally[0].unwrap().mean, mean_s);
    assert_eq!(cached[0].eval_episodes, 40);
    // A curve SVG for the table (alpha has check points).
    assert!(dir.join("results-table-T.svg").exists());
    // Writing again reads the cache and gives the same page.
    suite::write_results_page(&plan, &paper, 1, 40, &page_path).unwrap();
    assert_eq!(std::fs::read_to_string(&page_path).unwrap(), page);
}

#[test]
fn side_and_bimodality_columns_are_tabulated_by_name_and_rally_only_columns_have_no_paper_value() {
    let result = |success_backhand: Option<f64>, own: Option<f64>| suite::RunResult {
        label: "x/seed-0".into(),
        policy_hash: "h".into(),
        episodes_trained: 1,
        wall_s: 1.0,
        eval_episodes: 10,
        eval_seed: 1,
        success: 0.5,
        hit: 0.9,
        legal_success: 0.5,
        jerk: 1.0,
        accel: 1.0,
        vel: 1.0,
        joint_range: 1.0,
        disturbed_success: 0.4,
        disturbed_hit: 0.8,
        success_forehand: Some(0.6),
        hit_forehand: Some(1.0),
        success_backhand,
        hit_backhand: Some(0.8),
        forehand_strokes_forehand_side: Some(1.0),
        backhand_strokes_backhand_side: own,
    };
    let paper: PaperTables = toml::from_str(
        r#"
[[tables]]
id = "T"
title = "T"
columns = ["S", "S-F", "S-B"]
rally_columns = ["B-B"]
rows = [
    { row = "both", experiment = "x", values = [10, 20, 30] },
    { row = "none", experiment = "y", values = [1, 2, 3] },
]
"#,
    )
    .unwrap();
    let results = std::collections::BTreeMap::from([(
        "x".to_string(),
        vec![result(Some(0.2), Some(0.75)), result(Some(0.4), None)],
    )]);
    let planned = std::collections::BTreeMap::from([("x".to_string(), 2), ("y".to_string(), 1)]);
    let tables = suite::result_tables(&paper, &results, &planned);
    let row = &tables[0].rows[0];
    assert_eq!(tables[0].columns, ["S", "S-F", "S-B", "B-B"]);
    let means: Vec<Option<f64>> = row.rally.iter().map(|s| s.map(|s| s.mean)).collect();
    // S-B over both seeds; B-B only from the seed that has it.
    assert_eq!(means[0], Some(50.0));
    assert_eq!(means[1], Some(60.0));
    assert!((means[2].unwrap() - 30.0).abs() < 1e-9);
    assert_eq!(means[3], Some(75.0));
    let page = suite::markdown(&tables, "", 10, &Default::default());
    assert!(
        page.contains("| both | 10 | 50.0 (50.0-50.0) | 20 | 60.0 (60.0-60.0) |"),
        "{page}"
    );
    assert!(page.contains("| - | 75.0 (75.0-75.0) |"), "{page}");
    assert!(page.contains("| none | 1 | not run yet |"), "{page}");
    // An unknown column is refused when the file is read.
    let dir = scratch_dir("bad-columns");
    let path = dir.join("paper-values.toml");
    std::fs::write(
        &path,
        "[[tables]]\nid = \"T\"\ntitle = \"T\"\ncolumns = [\"S\", \"Q\"]\nrows = []\n",
    )
    .unwrap();
    let error = PaperTables::load(&path).unwrap_err().to_string();
    assert!(error.contains("unknown column \"Q\""), "{error}");
}
