"""The command line as a user meets it: listings, runs, records, the leaderboard, bad input."""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from offirl_bench.cli import main
from offirl_bench.results import REQUIRED_KEYS

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "linear_agent.py"

REFERENCE = EXAMPLE.parent / "reference_policies.py"


def agent_file(path: Path, name: str, fit: str, act: str, imports: str = "") -> Path:
    """A user agent in a file of its own: ``fit`` runs one statement, ``act`` returns one expression."""
    header = "import numpy as np\n" + (f"import {imports}\n" if imports else "")
    path.write_text(
        f"{header}class {name}:\n    def fit(self, data, *, logger):\n        {fit}\n"
        f"    def act(self, obs):\n        return {act}\n"
    )
    return path


def run_cli(*args):
    return main([str(a) for a in args])


def test_tasks_and_agents_listings(capsys):
    assert run_cli("tasks") == 0
    out = capsys.readouterr().out
    assert "hopper-mixed" in out and "ant-random" in out and "Hopper-v5" in out
    assert run_cli("agents") == 0
    out = capsys.readouterr().out
    assert "bc " in out and "true reward" in out


def test_file_agent_gets_a_complete_run_record(tiny_suite, tmp_path, capsys):
    assert run_cli("eval", "--agent", f"{EXAMPLE}:LinearAgent", "--task", "hopper-mixed", "--out", tmp_path) == 0
    out = capsys.readouterr().out
    record_path = tmp_path / "hopper-mixed" / "linearagent" / "seed-0.json"
    assert str(record_path) in out and "normalised score" in out
    record = json.loads(record_path.read_text())
    assert set(REQUIRED_KEYS) <= set(record)
    assert record["uses_true_reward"] is False
    assert len(record["final"]["returns"]) == 10
    assert set(record["datasets"]) == {"offirl/hopper/expert-v0", "offirl/hopper/medium-v0", "offirl/hopper/random-v0"}
    assert (tmp_path / "hopper-mixed" / "linearagent" / "seed-0" / "metrics-train.csv").exists()
    assert record["machine"]["logical_cpus"] == os.cpu_count() and record["machine"]["torch_threads"] >= 1


def test_machine_facts_read_the_first_processor_s_model_and_vector_units(tmp_path):
    from offirl_bench.results import machine_facts

    cpuinfo = tmp_path / "cpuinfo"
    first = "processor\t: 0\nmodel name\t: AMD EPYC 9B45\nflags\t\t: fpu sse2 avx2 avx512f avx512_bf16 sha_ni\n"
    cpuinfo.write_text(first + "\nprocessor\t: 1\nmodel name\t: other\nflags\t\t: amx_tile\n")
    facts = machine_facts(cpuinfo)
    assert facts["cpu"] == "AMD EPYC 9B45" and facts["cpu_features"] == ["avx2", "avx512f", "avx512_bf16"]
    missing = machine_facts(tmp_path / "absent")
    assert missing["cpu_features"] == [] and isinstance(missing["cpu"], str)


def test_random_scores_about_0_and_expert_replay_about_100(tiny_suite, tmp_path):
    scores = {}
    for cls in ("RandomActions", "ExpertReplay"):
        assert run_cli("eval", "--agent", f"{REFERENCE}:{cls}", "--task", "hopper-random", "--out", tmp_path) == 0
        record = json.loads((tmp_path / "hopper-random" / cls.lower() / "seed-0.json").read_text())
        scores[cls] = record["final"]["normalized_score"]
    assert abs(scores["RandomActions"]) < 15
    assert abs(scores["ExpertReplay"] - 100) < 15


def test_existing_record_is_not_overwritten(tiny_suite, tmp_path, capsys):
    args = ("eval", "--agent", f"{EXAMPLE}:LinearAgent", "--task", "hopper-medium", "--out", tmp_path)
    assert run_cli(*args) == 0
    path = tmp_path / "hopper-medium" / "linearagent" / "seed-0.json"
    before = path.read_text()
    capsys.readouterr()
    assert run_cli(*args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert path.read_text() == before


@pytest.mark.parametrize(
    "args, message",
    [
        (["eval", "--agent", "bc", "--task", "hoper-mixed"], "did you mean hopper-mixed"),
        (["eval", "--agent", "bcc", "--task", "hopper-mixed"], "unknown agent"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--budget", "huge"], "unknown budget"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--set", "updatez=3"], "did you mean updates"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--set", "updates=many"], "expected int"),
        (["eval", "--agent", "offirl_bench.tasks:TaskSpec", "--task", "hopper-mixed"], "is not an agent"),
        (["leaderboard", "--results", "/nonexistent/results"], "no run records"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tiny_suite, args, message, capsys):
    assert run_cli(*args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_unreadable_agent_checkpoint_is_one_line(tmp_path):
    from baselines.bc import BC
    from offirl_bench.errors import UserError

    bad = tmp_path / "agent.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(UserError, match="cannot load agent checkpoint"):
        BC.load(bad)


def test_bc_resumes_from_its_checkpoint(tiny_suite, tmp_path):
    base = ("eval", "--agent", "bc", "--task", "hopper-mixed", "--budget", "smoke", "--seed", "3")
    assert run_cli(*base, "--out", tmp_path / "full") == 0
    full = json.loads((tmp_path / "full/hopper-mixed/bc@smoke/seed-3.json").read_text())
    partial = tmp_path / "part/hopper-mixed/bc@smoke/seed-3"
    partial.mkdir(parents=True)
    (tmp_path / "full/hopper-mixed/bc@smoke/seed-3/checkpoint.pt").rename(partial / "checkpoint.pt")
    assert run_cli(*base, "--out", tmp_path / "part", "--resume") == 0
    resumed = json.loads((tmp_path / "part/hopper-mixed/bc@smoke/seed-3.json").read_text())
    assert resumed["final"]["returns"] == full["final"]["returns"]


def test_leaderboard_is_rebuilt_from_records(tiny_suite, tmp_path):
    for task in ("hopper-mixed", "hopper-medium", "hopper-random"):
        assert (
            run_cli(
                "eval",
                "--agent",
                "bc",
                "--task",
                task,
                "--budget",
                "smoke",
                "--seed",
                "0",
                "1",
                "--out",
                tmp_path / "results",
            )
            == 0
        )
    assert run_cli("leaderboard", "--results", tmp_path / "results", "--out", tmp_path / "board") == 0
    text = (tmp_path / "board" / "LEADERBOARD.md").read_text()
    assert "bc@smoke" in text and "IQM" in text and "(n=2)" in text
    for figure in ("box-hopper.png", "aggregate.png", "profiles.png"):
        assert (tmp_path / "board" / "figures" / figure).stat().st_size > 1000


def test_console_script_reports_errors_as_one_line():
    result = subprocess.run(
        [sys.executable, "-m", "offirl_bench.cli", "eval", "--agent", "bc", "--task", "nope"],
        capture_output=True,
        text=True,
        env={**os.environ},
    )
    assert result.returncode == 2
    assert result.stderr.strip().startswith("offirl-bench: error: unknown task 'nope'")


INTERRUPTED_AGENT = textwrap.dedent('''
    from dataclasses import dataclass
    from typing import ClassVar

    @dataclass
    class Config:
        """No knobs."""
        BUDGETS: ClassVar[dict] = {"smoke": {}, "standard": {}, "paper": {}}

    class Interrupted:
        """Stops as a user's Ctrl-C would."""
        Config = Config
        def __init__(self, config, *, seed=0, device="cpu"):
            pass
        def fit(self, data, *, logger):
            logger.log(0, {"loss": 1.0})
            raise KeyboardInterrupt
        def act(self, obs):
            return obs
        def save(self, path):
            pass
        @classmethod
        def load(cls, path, device="cpu"):
            return cls(Config())
''')


def test_interrupted_run_is_one_line_and_keeps_what_was_written(tiny_suite, tmp_path, capsys):
    agent_file = tmp_path / "interrupted.py"
    agent_file.write_text(INTERRUPTED_AGENT)
    assert run_cli("eval", "--agent", f"{EXAMPLE}:LinearAgent", "--task", "hopper-medium", "--out", tmp_path) == 0
    kept = (tmp_path / "hopper-medium" / "linearagent" / "seed-0.json").read_text()
    capsys.readouterr()
    assert run_cli("eval", "--agent", f"{agent_file}:Interrupted", "--task", "hopper-medium", "--out", tmp_path) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "interrupted" in err[-1] and "--resume" in err[-1]  # the loading line, then this
    assert (tmp_path / "hopper-medium" / "interrupted" / "seed-0" / "metrics-train.csv").exists()
    assert not (tmp_path / "hopper-medium" / "interrupted" / "seed-0.json").exists()
    assert (tmp_path / "hopper-medium" / "linearagent" / "seed-0.json").read_text() == kept


def test_unreadable_checkpoint_on_resume_is_one_line(tiny_suite, tmp_path, capsys):
    run_dir = tmp_path / "hopper-medium" / "bc@smoke" / "seed-0"
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint.pt").write_bytes(b"truncated")
    assert (
        run_cli("eval", "--agent", "bc", "--task", "hopper-medium", "--budget", "smoke", "--resume", "--out", tmp_path)
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("offirl-bench: error: bc: cannot read checkpoint")


def test_a_checkpoint_of_another_version_is_one_line_and_kept(tiny_suite, tmp_path, capsys):
    import torch

    run_dir = tmp_path / "hopper-medium" / "combo@smoke" / "seed-0"
    run_dir.mkdir(parents=True)
    old = {"agent": {"learner": {"sac": {}, "optim": {}}}, "metrics_rows": {}, "train_s": 1.0}
    torch.save(old, run_dir / "checkpoint.pt")
    before = (run_dir / "checkpoint.pt").read_bytes()
    args = ("eval", "--agent", "combo", "--task", "hopper-medium", "--budget", "smoke", "--resume", "--out", tmp_path)
    assert run_cli(*args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "does not fit this version of the agent" in err[-1] and "without --resume" in err[-1]
    assert (run_dir / "checkpoint.pt").read_bytes() == before


def test_train_policy_stops_at_the_return_asked_for(tmp_path):
    """``--stop-at-return`` ends the run at the first evaluation that reaches it, and the run stays resumable."""
    from offirl_bench.behaviour import read_curve

    workdir = tmp_path / "sac"
    args = [
        "datasets",
        "train-policy",
        "--env",
        "hopper",
        "--total-steps",
        "1200",
        "--start-steps",
        "400",
        "--eval-every",
        "200",
        "--workdir",
        str(workdir),
        "--threads",
        "1",
    ]
    assert main([*args, "--stop-at-return=-1e9"]) == 0
    assert [row["step"] for row in read_curve(workdir / "curve.csv")] == [200]
    assert main([*args, "--resume", "--stop-at-return", "1e9"]) == 0
    assert [row["step"] for row in read_curve(workdir / "curve.csv")] == [200, 400, 600, 800, 1000, 1200]


SMALLEST = EXAMPLE.parent / "smallest_agent.py"


def test_the_smallest_agent_gets_a_run_record(tiny_suite, tmp_path, capsys):
    assert run_cli("eval", "--agent", f"{SMALLEST}:MeanExpertAction", "--task", "hopper-mixed", "--out", tmp_path) == 0
    err = capsys.readouterr().err
    assert err.count("has no Config") == 1 and "no save/load" in err
    record = json.loads((tmp_path / "hopper-mixed" / "meanexpertaction" / "seed-0.json").read_text())
    assert record["config"] == {} and len(record["final"]["returns"]) == 10


def test_learning_curves_leave_the_final_policy_as_it_was(tiny_suite, tmp_path):
    finals = {}
    for every in ("10", "0"):
        out = tmp_path / every
        assert (
            run_cli(
                "eval",
                "--agent",
                "oril",
                "--task",
                "hopper-mixed",
                "--budget",
                "smoke",
                "--out",
                out,
                "--eval-every",
                every,
            )
            == 0
        )
        finals[every] = json.loads((out / "hopper-mixed" / "oril@smoke" / "seed-0.json").read_text())
    curve = finals["10"]["curve"]
    assert [p["updates"] for p in curve] == [10, 20, 30]
    assert {"mean_return", "normalized_score", "cost_saturation", "model_value", "model_cost"} <= set(curve[0])
    assert finals["10"]["best"] == max(curve, key=lambda p: p["normalized_score"])
    assert curve[-1]["normalized_score"] == finals["10"]["final"]["normalized_score"]
    assert finals["10"]["final"] == finals["0"]["final"]
    assert finals["0"]["curve"] == [] and finals["0"]["best"] is None


def test_an_averaged_policy_s_curve_scores_the_raw_actor_beside_it(tiny_suite, tmp_path):
    args = ["eval", "--agent", "oril", "--task", "hopper-mixed", "--budget", "smoke", "--eval-every", "10"]
    assert run_cli(*args, "--out", tmp_path, "--set", "learner.policy_average=0.9") == 0
    record = json.loads(
        (tmp_path / "hopper-mixed" / "oril@smoke+learner.policy_average=0.9" / "seed-0.json").read_text()
    )
    curve = record["curve"]
    assert {"mean_length", "actor_mean_return", "actor_normalized_score", "actor_cost_saturation"} <= set(curve[0])
    assert any(p["actor_mean_return"] != p["mean_return"] for p in curve)
    assert run_cli(*args, "--out", tmp_path) == 0  # the same training stream, acting with the raw actor
    plain = json.loads((tmp_path / "hopper-mixed" / "oril@smoke" / "seed-0.json").read_text())["curve"]
    assert [p["actor_mean_return"] for p in curve] == [p["mean_return"] for p in plain]
    assert curve[-1]["mean_return"] == record["final"]["mean_return"]
    assert curve[-1]["mean_length"] == np.mean(record["final"]["lengths"])


def test_one_set_takes_several_pairs(tiny_suite, tmp_path):
    assert (
        run_cli(
            "eval",
            "--agent",
            "bc",
            "--task",
            "hopper-mixed",
            "--budget",
            "smoke",
            "--out",
            tmp_path,
            "--set",
            "hidden=8",
            "batch_size=16",
        )
        == 0
    )
    assert (tmp_path / "hopper-mixed" / "bc@smoke+batch_size=16+hidden=8" / "seed-0.json").exists()


def test_a_run_whose_set_values_a_budget_adopts_is_relabelled_into_that_row(tiny_suite, tmp_path, monkeypatch, capsys):
    from baselines.bc import BCConfig

    old = tmp_path / "old"
    assert (
        run_cli(
            "eval", "--agent", "bc", "--task", "hopper-mixed", "--budget", "smoke", "--out", old, "--set", "hidden=8"
        )
        == 0
    )
    source = old / "hopper-mixed" / "bc@smoke+hidden=8" / "seed-0.json"
    assert (source.with_suffix("") / "agent.pt").exists()
    new = tmp_path / "new"
    assert run_cli("relabel", source, "--out", new) == 2, "smoke does not set hidden=8 yet: the row stays the same"
    assert "bc@smoke+hidden=8" in capsys.readouterr().err
    monkeypatch.setitem(BCConfig.BUDGETS, "smoke", {**BCConfig.BUDGETS["smoke"], "hidden": 8})
    assert run_cli("relabel", source, "--out", new) == 0
    target = new / "hopper-mixed" / "bc@smoke" / "seed-0.json"
    assert f"{source} -> {target}" in capsys.readouterr().out
    before, after = json.loads(source.read_text()), json.loads(target.read_text())
    assert after["label"] == "bc@smoke" and after["config_identity"] == {}
    assert after["relabelled_from"] == {"label": "bc@smoke+hidden=8", "record": str(source)}
    unchanged = set(before) - {"label", "config_identity"}
    assert {k: after[k] for k in unchanged} == {k: before[k] for k in unchanged}
    assert (target.with_suffix("") / "metrics-train.csv").exists() and not (
        target.with_suffix("") / "agent.pt"
    ).exists()
    assert source.exists() and (source.with_suffix("") / "agent.pt").exists(), "the original run stays as it was"
    assert run_cli("relabel", source, "--out", new) == 2
    assert "exists" in capsys.readouterr().err
    assert json.loads(target.read_text()) == after


def test_a_record_made_before_a_field_was_added_is_relabelled_with_the_field_s_old_default(
    tiny_suite, tmp_path, monkeypatch, capsys
):
    from baselines.bc import BCConfig

    old = tmp_path / "old"
    assert run_cli("eval", "--agent", "bc", "--task", "hopper-mixed", "--budget", "smoke", "--out", old) == 0
    made = old / "hopper-mixed" / "bc@smoke" / "seed-0.json"
    record = json.loads(made.read_text())
    lacking = {**record, "label": "bc@smoke+hidden=8", "config": dict(record["config"])}
    lacking["config"].pop("hidden")
    source = tmp_path / "before" / "seed-0.json"
    source.parent.mkdir()
    source.write_text(json.dumps(lacking))
    assert run_cli("relabel", source, "--out", tmp_path / "new") == 2
    assert "lacks fields" in capsys.readouterr().err
    monkeypatch.setattr(BCConfig, "ADDED_DEFAULTS", {"hidden": 8}, raising=False)
    monkeypatch.setitem(BCConfig.BUDGETS, "smoke", {**BCConfig.BUDGETS["smoke"], "hidden": 8})
    assert run_cli("relabel", source, "--out", tmp_path / "new") == 0
    after = json.loads((tmp_path / "new" / "hopper-mixed" / "bc@smoke" / "seed-0.json").read_text())
    assert after["config"] == lacking["config"], "the record's config is copied as it was written"


def test_a_budget_s_value_for_the_task_s_environment_is_in_the_config_and_not_in_the_row(
    tiny_suite, tmp_path, monkeypatch
):
    from baselines.bc import BCConfig

    monkeypatch.setattr(BCConfig, "ENV_BUDGETS", {"smoke": {"Hopper": {"hidden": 8}}}, raising=False)
    assert run_cli("eval", "--agent", "bc", "--task", "hopper-mixed", "--budget", "smoke", "--out", tmp_path) == 0
    record = json.loads((tmp_path / "hopper-mixed" / "bc@smoke" / "seed-0.json").read_text())
    assert record["config"]["hidden"] == 8 and record["config_identity"] == {}


def test_relabel_refuses_what_it_cannot_place_in_one_line(tiny_suite, tmp_path, capsys):
    assert run_cli("eval", "--agent", "bc", "--task", "hopper-mixed", "--budget", "smoke", "--out", tmp_path) == 0
    record = json.loads((tmp_path / "hopper-mixed" / "bc@smoke" / "seed-0.json").read_text())
    capsys.readouterr()
    lacking = {**record, "config": {k: v for k, v in record["config"].items() if k != "hidden"}}
    extra = {**record, "config": {**record["config"], "width": 3}}
    cases = {"lacking": (lacking, "lacks fields"), "extra": (extra, "does not fit"), "corrupt": ("{", "cannot read")}
    for name, (content, message) in cases.items():
        path = tmp_path / name / "seed-0.json"
        path.parent.mkdir()
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        assert run_cli("relabel", path, "--out", tmp_path / "out") == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_an_agent_that_exits_from_fit_does_not_end_the_run_with_0(tiny_suite, tmp_path, capsys):
    agent = agent_file(tmp_path / "quitter.py", "Quitter", fit="sys.exit(0)", act="obs[:, :3]", imports="sys")
    assert run_cli("eval", "--agent", f"{agent}:Quitter", "--task", "hopper-mixed", "--out", tmp_path / "out") == 2
    assert "sys.exit(0)" in capsys.readouterr().err
    assert not list((tmp_path / "out").rglob("seed-*.json"))


@pytest.mark.parametrize(
    "args, message",
    [
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--set", "lr=inf"], "finite"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--set", "updates=-1"], ">= 0"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--threads", "-1"], "--threads"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--seed", "-1"], "seed"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--eval-every", "-5"], "eval_every"),
        (["sweep", "--tasks", "hopper-mixed"], "--agents"),
    ],
)
def test_bad_values_are_one_line_before_any_work(tiny_suite, args, message, capsys, tmp_path):
    assert run_cli(*args, *(["--out", tmp_path] if args[0] == "eval" else [])) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not list(tmp_path.rglob("*.json"))


def test_names_users_give_stay_inside_the_results_folder_and_out_of_reference_rows(tiny_suite, tmp_path):
    from offirl_bench.results import run_label
    from offirl_bench.runner import agent_name

    assert "/" not in run_label("combo", "standard", {"mode": "../../.."}) and ".." not in run_label(
        "combo", "standard", {"mode": "../../.."}
    )
    assert "|" not in run_label("x", "smoke", {"name": "a|b\nc"})
    assert agent_name("my_agents.py:BC") == "my_agents.bc" and agent_name("bc") == "bc"
    user_bc = tmp_path / "my_agents.py"
    user_bc.write_text((EXAMPLE.parent / "smallest_agent.py").read_text().replace("MeanExpertAction", "BC"))
    assert run_cli("eval", "--agent", f"{user_bc}:BC", "--task", "hopper-mixed", "--out", tmp_path / "out") == 0
    assert (tmp_path / "out" / "hopper-mixed" / "my_agents.bc" / "seed-0.json").exists()


def test_a_run_killed_part_way_resumes_to_the_same_record_and_metrics(tiny_suite, tmp_path, monkeypatch):
    from offirl_bench.logger import Logger

    base = ("eval", "--agent", "combo", "--task", "hopper-mixed", "--budget", "smoke", "--eval-every", "10")
    assert run_cli(*base, "--out", tmp_path / "full") == 0
    run_dir = Path("hopper-mixed/combo@smoke/seed-0")
    original = Logger.log

    def killed_after_update_20(self, step, metrics, section="train"):
        original(self, step, metrics, section)
        if section == "train" and step == 20:  # after the checkpoint at 15: rows 20 are logged, then lost
            raise KeyboardInterrupt

    monkeypatch.setattr(Logger, "log", killed_after_update_20)
    assert run_cli(*base, "--out", tmp_path / "part") == 130
    monkeypatch.undo()
    assert run_cli(*base, "--out", tmp_path / "part", "--resume") == 0
    full, part = (json.loads((tmp_path / d / run_dir.with_suffix(".json")).read_text()) for d in ("full", "part"))
    assert part["final"] == full["final"] and part["curve"] == full["curve"]
    for name in ("metrics-train.csv", "metrics-curve.csv"):
        assert (tmp_path / "part" / run_dir / name).read_text() == (tmp_path / "full" / run_dir / name).read_text()
    assert part["train_s"] > 0


def test_a_second_run_of_the_same_record_refuses_while_the_first_is_alive(tiny_suite, tmp_path):
    sleeper = agent_file(tmp_path / "sleeper.py", "Sleeper", fit="time.sleep(20)", act="obs[:, :3] * 0", imports="time")
    args = [
        sys.executable,
        "-m",
        "offirl_bench.cli",
        "eval",
        "--agent",
        f"{sleeper}:Sleeper",
        "--task",
        "hopper-mixed",
        "--out",
        str(tmp_path / "out"),
    ]
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lock = tmp_path / "out" / "hopper-mixed" / "sleeper" / "seed-0" / "run.lock"
    for _ in range(300):
        if lock.exists() or first.poll() is not None:
            break
        time.sleep(0.1)
    second = subprocess.run(args, capture_output=True, text=True)
    first.kill()
    first.wait()
    assert second.returncode == 2
    err = [line for line in second.stderr.splitlines() if "error" in line]
    assert len(err) == 1 and f"process {first.pid}" in err[0]
    lock.write_text(str(first.pid))  # the first was killed: its lock is stale and is taken over
    from offirl_bench.runner import run_lock

    with run_lock(lock.parent):
        assert lock.read_text() == str(os.getpid())
    assert not lock.exists()


def test_a_run_that_fails_after_training_keeps_what_it_had(tiny_suite, tmp_path, capsys):
    agent = agent_file(tmp_path / "nan_agent.py", "NanAgent", fit="pass", act="np.full((len(obs), 3), np.nan)")
    assert run_cli("eval", "--agent", f"{agent}:NanAgent", "--task", "hopper-mixed", "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "non-finite" in err and "failed-seed-0.json" in err
    failed = json.loads((tmp_path / "out" / "hopper-mixed" / "nanagent" / "failed-seed-0.json").read_text())
    assert failed["status"] == "failed" and "non-finite" in failed["error"]
    assert not (tmp_path / "out" / "hopper-mixed" / "nanagent" / "seed-0.json").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["tasks", "--bogus"], "unrecognized arguments"),
        (["agents", "--show", "bcc"], "unknown agent"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--out", ""], "empty folder name"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--device", "tpu"], "invalid choice"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--set", "mode"], "key=value"),
        (["sweep", "--grid", "/nonexistent/grid.toml"], "cannot read grid"),
        (["sweep", "--agents", "bc", "--tasks", "hopper-mixed", "--workers", "0", "--out", "x"], "at least 1"),
        (["sweep", "--agents", "bc", "--tasks", "hoper-mixed", "--dry-run"], "did you mean hopper-mixed"),
        (["leaderboard", "--out", ""], "empty folder name"),
        (["datasets", "build", "--env", "pendulum"], "invalid choice"),
        (["datasets", "build", "--env", "hopper", "--steps", "0"], "at least 1"),
        (["datasets", "build", "--env", "hopper", "--threads", "zero"], "--threads"),
        (["idle-mmd", "--updates", "-1"], "--updates"),
        (["idle-mmd", "--workers", "0"], "--workers"),
        (["idle-mmd", "--discount", "1.5"], "--discount"),
        (["idle-mmd", "--set", "generator_loss=adversarial"], "--generator-loss"),
        (["idle-mmd", "--set", "clip_scale=0"], "clip_scale"),
        (["idle-mmd", "--set", "conditon=state"], "did you mean condition"),
        (["idle-mmd", "--task", "hoper-mixed"], "did you mean hopper-mixed"),
        (["idle-mmd", "--pick-from", "/nonexistent"], "no training run"),
        (["bench", "--threads", "-2"], "--threads"),
        (["bench", "--repeats", "0"], "--repeats"),
        (["datasets", "pick-policies", "--env", "hopper", "--workdir", "/nonexistent"], "no training run"),
        (["datasets", "train-policy", "--env", "hopper", "--total-steps", "-5"], "--total-steps"),
        (["datasets", "train-policy", "--env", "hopper", "--eval-every", "0"], "--eval-every"),
        (["eval", "--agent", "bc", "--task", "hopper-mixed", "--seed", "0", "0"], "distinct"),
    ],
)
def test_every_subcommand_answers_bad_input_in_one_line(tiny_suite, args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        code = run_cli(*args)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not any(tmp_path.iterdir()), "nothing is written"
