"""The leaderboard as a function of run records: rows, the reward mark, and the ablation section."""

import json

from offirl_bench.leaderboard import build_leaderboard, mean_and_spread, wrapped_label
from offirl_bench.results import REQUIRED_KEYS, record_path, write_record
from offirl_bench.tasks import get_task


def write_run(results, label, task, seed, score, uses_true_reward=False, config=None, curve=None):
    """A run record with every required key; only the fields the leaderboard reads carry meaning."""
    record = {key: None for key in REQUIRED_KEYS}
    record.update(
        schema_version=1,
        agent=label.split("+")[0],
        label=label,
        task=task,
        env_id=get_task(task).env_id,
        seed=seed,
        budget="standard",
        config=config or {},
        uses_true_reward=uses_true_reward,
        datasets={},
        versions={},
        wall_s=1.0,
        final={"normalized_score": score, "returns": [score]},
        curve=curve,
        best=max(curve, key=lambda p: p["normalized_score"]) if curve else None,
    )
    write_record(record_path(results, task, label, seed), record)


def test_ablation_rows_get_their_own_section_and_figure(tmp_path):
    results = tmp_path / "results"
    for seed, (base, variant) in enumerate([(10.0, 4.0), (12.0, 6.0), (14.0, 8.0)]):
        write_run(results, "cameron", "hopper-mixed", seed, base)
        write_run(results, "cameron+f_D=0", "hopper-mixed", seed, variant)
        write_run(results, "cameron", "hopper-medium", seed, 40.0)
        write_run(results, "combo", "hopper-mixed", seed, 25.0, uses_true_reward=True)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    ablation = text[text.index("## Ablation") :]
    assert "| cameron | 12.0 ± 1.6 (n=3) |" in ablation
    assert "| cameron+f_D=0 | 6.0 ± 1.6 (n=3) |" in ablation
    assert "hopper-medium" not in ablation and "combo" not in ablation
    assert "| combo † |" in text
    assert (tmp_path / "board" / "figures" / "ablation.png").stat().st_size > 1000


def test_no_ablation_section_without_variants(tmp_path):
    results = tmp_path / "results"
    write_run(results, "cameron", "hopper-mixed", 0, 10.0)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    assert "Ablation" not in text and not (tmp_path / "board" / "figures" / "ablation.png").exists()


def test_files_that_are_not_records_are_skipped(tmp_path):
    results = tmp_path / "results"
    write_run(results, "bc", "hopper-mixed", 0, 80.0)
    (results / "hopper-mixed" / "bc" / "seed-1.json").write_text("{not json")
    (results / "hopper-mixed" / "bc" / "seed-2.json").write_text(json.dumps({"agent": "bc"}))
    text = build_leaderboard(results, tmp_path / "board").read_text()
    assert "from 1 run records" in text and "80.0 (n=1)" in text
    assert "| bc | 80.0 [one run] | 80.0 [one run] | 1 | 1 |" in text


def test_a_row_shows_its_seeds_spread_and_a_single_seed_shows_none():
    assert mean_and_spread([10.0, 20.0]) == "15.0 ± 5.0 (n=2)"
    assert mean_and_spread([10.0]) == "10.0 (n=1)"
    assert mean_and_spread([10.0, 20.0], with_count=False) == "15.0 ± 5.0"


def test_intervals_are_the_same_on_every_regeneration(tmp_path):
    results = tmp_path / "results"
    for seed, offset in enumerate([0.0, 17.0, 41.0, 5.0]):
        for t, task in enumerate(("hopper-mixed", "hopper-medium", "hopper-random")):
            write_run(results, "cameron", task, seed, offset + 13.0 * t)
            write_run(results, "oril", task, seed, 3.0 * offset - 7.0 * t)
    first = build_leaderboard(results, tmp_path / "first").read_text()
    second = build_leaderboard(results, tmp_path / "second").read_text()
    assert "IQM" in first and first == second
    profiles = [(tmp_path / out / "figures" / "profiles.png").read_bytes() for out in ("first", "second")]
    assert profiles[0] == profiles[1]


def test_a_rows_interval_does_not_depend_on_the_other_rows(tmp_path):
    results = tmp_path / "results"
    for seed in range(10):
        write_run(results, "oril", "hopper-mixed", seed, 7.3 * seed**1.5)
    alone = build_leaderboard(results, tmp_path / "alone").read_text()
    for seed in range(10):
        write_run(results, "bc", "hopper-mixed", seed, 50.0 + 3.1 * seed)
    beside_bc = build_leaderboard(results, tmp_path / "beside").read_text()
    oril_row = [line for line in alone.splitlines() if line.startswith("| oril |") and "[" in line]
    assert oril_row and set(oril_row) <= set(beside_bc.splitlines())


def test_runs_whose_configs_differ_are_never_averaged_under_one_row(tmp_path):
    results = tmp_path / "results"
    write_run(results, "oril", "hopper-mixed", 0, 10.0, config={"updates": 20000, "lr": 3e-4})
    write_run(results, "oril", "hopper-mixed", 1, 30.0, config={"updates": 20000, "lr": 3e-4, "log_every": 7})
    write_run(results, "oril", "hopper-mixed", 2, 90.0, config={"updates": 80000, "lr": 3e-4, "new_field": 1})
    text = build_leaderboard(results, tmp_path / "board").read_text()
    assert "| oril [config 1] | 20.0 ± 10.0 (n=2) |" in text
    assert "| oril [config 2] | 90.0 (n=1) |" in text


def test_a_field_moved_into_a_nested_config_makes_a_row_of_its_own(tmp_path):
    results = tmp_path / "results"
    write_run(results, "combo", "hopper-medium", 0, 10.0, config={"updates": 20000, "lr": 3e-4})
    write_run(results, "combo", "hopper-medium", 1, 30.0, config={"updates": 20000, "learner": {"lr": 3e-4}})
    write_run(results, "combo", "hopper-medium", 2, 50.0, config={"updates": 20000, "learner": {"lr": 3e-4, "x": 1}})
    text = build_leaderboard(results, tmp_path / "board").read_text()
    assert "| combo [config 1] | 10.0 (n=1) |" in text
    assert "| combo [config 2] | 40.0 ± 10.0 (n=2) |" in text


def test_a_field_a_budget_sets_per_environment_splits_a_row_only_on_that_environment(tmp_path):
    results = tmp_path / "results"
    plain, beta = (
        {"updates": 100, "dynamics": {"lr": 1e-3, "nll_beta": 0.0}},
        {"updates": 100, "dynamics": {"lr": 1e-3, "nll_beta": 0.5}},
    )
    write_run(results, "combo", "hopper-medium", 0, 80.0, config=plain)
    write_run(results, "combo", "ant-mixed", 0, 30.0, config=beta)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    assert "[config" not in text, "COMBO's standard sets nll_beta on Ant only: one row"
    before = {"updates": 100, "dynamics": {"lr": 1e-3}}  # made before nll_beta existed: it ran at 0
    write_run(results, "combo", "ant-mixed", 1, -50.0, config=before)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    assert "| combo [config 1] | 30.0 (n=1) |" in text and "| combo [config 2] | -50.0 (n=1) |" in text


def test_curves_get_a_figure_per_task_and_the_best_of_run_table(tmp_path):
    results = tmp_path / "results"
    for seed in range(3):
        curve = [{"updates": u, "normalized_score": float(s + seed)} for u, s in ((10, 5), (20, 40), (30, 20))]
        write_run(results, "combo", "hopper-medium", seed, 20.0 + seed, uses_true_reward=True, curve=curve)
    write_run(results, "bc", "hopper-medium", 0, 70.0)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    best = text[text.index("### Best policy") :]
    assert "oracle" in best and "| combo † | 41.0 ± 0.8 (n=3) |" in best and "| bc |" not in best
    assert (tmp_path / "board" / "figures" / "curve-hopper-medium.png").stat().st_size > 1000


def test_the_offline_pick_is_the_point_with_the_highest_model_value(tmp_path):
    results = tmp_path / "results"
    points = ((10, 5.0, -3.0, 0.9), (20, 40.0, 2.0, 0.2), (30, 20.0, 1.0, 0.4), (40, 30.0, 4.0, 0.3))
    for seed in range(2):
        curve = [
            {"updates": u, "normalized_score": s + seed, "model_value": v, "model_cost": c, "mean_cost": c}
            for u, s, v, c in points
        ]
        write_run(results, "oril", "hopper-mixed", seed, 20.0, curve=curve)
    write_run(results, "tgr", "hopper-mixed", 0, 20.0, curve=[{"updates": 10, "normalized_score": 1.0}])
    true_reward_curve = [{"updates": u, "normalized_score": s, "model_value": v} for u, s, v, _ in points]
    write_run(results, "combo", "hopper-medium", 0, 9.0, uses_true_reward=True, curve=true_reward_curve)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    offline = text[text.index("### Policy chosen offline") :]
    assert "| oril | hopper-mixed | 30.5 ± 0.5 | 0.800 | 1.000 | 1.000 | 2 |" in offline and "| tgr |" not in offline
    assert "| combo † | hopper-medium | 30.0 | 0.800 | – | – | 1 |" in offline


def test_the_settled_table_gives_the_last_five_points_and_the_swing_over_the_second_half(tmp_path):
    results = tmp_path / "results"
    for seed in range(2):
        scores = [0.0, 10.0, 50.0, 30.0, 40.0, 20.0]
        curve = [{"updates": 10 * (k + 1), "normalized_score": s + 10 * seed} for k, s in enumerate(scores)]
        write_run(results, "oril", "hopper-mixed", seed, 20.0, curve=curve)
    short = [{"updates": u, "normalized_score": 1.0} for u in (10, 20, 30)]
    write_run(results, "tgr", "hopper-mixed", 0, 1.0, curve=short)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    settled = text[text.index("### How settled") :]
    assert "| oril | hopper-mixed | 35.0 ± 5.0 | 15.0 | 2 |" in settled and "| tgr |" not in settled


def test_early_falls_count_the_seeds_whose_final_episodes_mostly_end_within_50_steps(tmp_path):
    results = tmp_path / "results"
    for seed, lengths in enumerate(([20, 30, 1000], [1000, 1000, 49], [1000, 1000, 1000])):
        write_run(results, "oril", "hopper-mixed", seed, 10.0)
        path = record_path(results, "hopper-mixed", "oril", seed)
        record = json.loads(path.read_text())
        record["final"]["lengths"] = lengths
        write_record(path, record)
    write_run(results, "bc", "hopper-mixed", 0, 70.0)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    falls = text[text.index("## Early falls") :]
    assert "| oril | 0.33 (1 of 3 seeds) |" in falls and "| bc | – |" in falls


def test_the_leaderboard_checks_every_record_and_says_what_it_skipped(tmp_path):
    results = tmp_path / "results"
    write_run(results, "bc", "hopper-mixed", 0, 80.0)
    write_run(results, "x|y\nz", "hopper-mixed", 0, 50.0)
    bad = {
        "string-reward": {"uses_true_reward": "false"},
        "no-score": {"final": {"returns": [1.0]}},
        "seed-text": {"seed": "one"},
        "task-slash": {"task": "../evil"},
        "nan-score": {"final": {"normalized_score": None}},
    }
    for name, change in bad.items():
        record = json.loads((results / "hopper-mixed" / "bc" / "seed-0.json").read_text()) | change
        path = results / "hopper-mixed" / name / "seed-0.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(record))
    mismatched = json.loads((results / "hopper-mixed" / "bc" / "seed-0.json").read_text())
    mismatched |= {"label": "reduced", "datasets": {"offirl/hopper/random-v0": {"matches_manifest": False}}}
    write_record(record_path(results, "hopper-mixed", "reduced", 0), mismatched)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    assert "| bc | 80.0 (n=1) |" in text and "| x_y_z |" in text
    skipped = text[text.index("## Skipped") :]
    for name, why in [
        ("string-reward", "uses_true_reward"),
        ("no-score", "final"),
        ("seed-text", "seed"),
        ("task-slash", "task"),
        ("nan-score", "final"),
        ("reduced", "did not match"),
    ]:
        line = next(line for line in skipped.splitlines() if name in line)
        assert why in line
    assert "reduced" not in text[: text.index("## Skipped")]


def test_the_header_says_what_each_agents_standard_budget_sets(tmp_path):
    results = tmp_path / "results"
    write_run(results, "combo", "hopper-medium", 0, 50.0, uses_true_reward=True)
    write_run(results, "bc", "hopper-medium", 0, 80.0)
    text = build_leaderboard(results, tmp_path / "board").read_text()
    header = text[: text.index("## hopper")]
    assert "- `standard` for bc: its defaults." in header
    combo_line = next(line for line in header.splitlines() if line.startswith("- `standard` for combo:"))
    assert "`updates=100000`" in combo_line and "`learner.expert_fraction=0.25`" in combo_line


def test_long_row_labels_break_at_their_joins_and_short_ones_stay():
    assert wrapped_label("combo+a=1+b=2", width=8) == "combo\n+a=1+b=2"
    assert wrapped_label("oril+reward_form=gail") == "oril+reward_form=gail"
    long = "combo+learner.conservative_start_rollouts=False+learner.rollout_start_share=0.1 †"
    assert wrapped_label(long).replace("\n", "") == long and len(wrapped_label(long).splitlines()) == 3


def test_figures_of_tasks_that_left_the_results_are_removed_and_other_files_kept(tmp_path, capsys):
    results, board = tmp_path / "results", tmp_path / "board"
    curve = [{"updates": 10, "normalized_score": 5.0}, {"updates": 20, "normalized_score": 9.0}]
    write_run(results, "combo", "hopper-medium", 0, 9.0, uses_true_reward=True, curve=curve)
    write_run(results, "combo", "hopper-mixed", 0, 9.0, uses_true_reward=True, curve=curve)
    build_leaderboard(results, board)
    assert (board / "figures" / "curve-hopper-mixed.png").exists()
    (board / "figures" / "my-notes.png").write_bytes(b"a user's own file")
    (results / "hopper-mixed" / "combo" / "seed-0.json").unlink()
    text = build_leaderboard(results, board).read_text()
    assert "removed what the leaderboard no longer shows: curve-hopper-mixed.png" in capsys.readouterr().err
    assert not (board / "figures" / "curve-hopper-mixed.png").exists()
    assert (board / "figures" / "curve-hopper-medium.png").exists() and "curve-hopper-medium.png" in text
    assert (board / "figures" / "my-notes.png").read_bytes() == b"a user's own file"
