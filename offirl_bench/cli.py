"""The ``offirl-bench`` command line. It calls the library; the library never calls it."""

from __future__ import annotations

import argparse
import signal
import sys
from importlib.metadata import entry_points
from pathlib import Path

from offirl_bench.errors import UserError
from offirl_bench.options import add_overrides_option, add_threads_option, folder, set_threads
from offirl_bench.results import DEFAULT_RESULTS_DIR, LEADERBOARD_RESULTS_DIR, POLICY_WORKDIR
from offirl_bench.tasks import ENVIRONMENTS, dataset_env, dataset_id


def main(argv: list[str] | None = None) -> int:
    """Run one command; a user error prints one line and returns 2.

    Packages add commands through the ``offirl_bench.commands`` entry-point group:
    each loads to a function that adds its subparser (``bench`` and ``idle-mmd``
    come from the baselines this way, so the suite never imports them).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupted)  # a scheduler's kill ends a run as Ctrl-C does
    # and Ctrl-C itself, even where the shell started us with SIGINT ignored (a background job of a script)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return args.func(args) or 0
    except UserError as exc:
        print(f"offirl-bench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "offirl-bench: interrupted; checkpoints and finished run records are kept (continue with --resume)",
            file=sys.stderr,
        )
        return 130


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``offirl-bench eval: error: ...``) and exit 2."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def _interrupted(signum, frame):
    raise KeyboardInterrupt


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = OneLineParser(
        prog="offirl-bench", description="A benchmark suite for offline inverse reinforcement learning."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("tasks", help="list the registered tasks").set_defaults(func=cmd_tasks)
    agents = commands.add_parser("agents", help="list the registered agents")
    agents.add_argument("--show", metavar="AGENT", help="print one agent's config fields and budgets")
    agents.set_defaults(func=cmd_agents)
    _add_eval(commands)
    _add_sweep(commands)
    _add_leaderboard(commands)
    _add_relabel(commands)
    _add_datasets(commands)
    for entry in entry_points(group="offirl_bench.commands"):
        try:
            register = entry.load()
        except ImportError as exc:  # a broken plugin costs its own command, not the others
            print(f"offirl-bench: warning: command {entry.name!r} ({entry.value}) did not load: {exc}", file=sys.stderr)
            continue
        register(commands)
    return parser


def _add_eval(commands) -> None:
    p = commands.add_parser("eval", help="train an agent offline on a task and evaluate it")
    p.add_argument("--agent", required=True, help="entry-point name, module:Class or path/to/file.py:Class")
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, nargs="+", default=[0], help="one or more seeds (one run record each)")
    p.add_argument("--budget", default="standard", help="smoke, standard or paper")
    add_overrides_option(p, "override config fields (--set a=1 b=2, or repeated)")
    p.add_argument(
        "--out",
        type=folder,
        default=DEFAULT_RESULTS_DIR,
        help=f"results folder (default {DEFAULT_RESULTS_DIR}; the published runs use {LEADERBOARD_RESULTS_DIR})",
    )
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--resume", action="store_true", help="continue a killed run from its last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run record")
    p.add_argument("--tensorboard", action="store_true", help="also write TensorBoard logs")
    p.add_argument("--no-cache", action="store_true", help="retrain cached artefacts (the dynamics ensemble)")
    p.add_argument(
        "--eval-every",
        type=int,
        metavar="UPDATES",
        help="learner updates between learning-curve points (default: the config's eval_every; 0: none)",
    )
    add_threads_option(p)
    p.set_defaults(func=cmd_eval)


def _add_sweep(commands) -> None:
    p = commands.add_parser("sweep", help="run a grid of evals as processes, locally or on a Ray cluster")
    p.add_argument("--grid", type=Path, help="a grid file (TOML), e.g. leaderboard/grid.toml, instead of --agents/...")
    p.add_argument("--agents", nargs="+", metavar="AGENT")
    p.add_argument("--tasks", nargs="+", metavar="TASK")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="SEED")
    p.add_argument("--budget", default="standard")
    add_overrides_option(p, "config overrides for every run of the grid (--set a=1 b=2, or repeated)")
    p.add_argument("--out", type=folder, default=DEFAULT_RESULTS_DIR)
    p.add_argument("--workers", type=int, default=1, help="runs at a time (default 1)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (and Ray CPUs) per run (default 1)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--address", help="Ray cluster address (default: a running local cluster, else a new one)")
    p.add_argument("--dry-run", action="store_true", help="list the runs and whether each has a record; run nothing")
    p.set_defaults(func=cmd_sweep)


def _add_leaderboard(commands) -> None:
    p = commands.add_parser("leaderboard", help="regenerate LEADERBOARD.md and figures from run records")
    p.add_argument("--results", type=Path, default=LEADERBOARD_RESULTS_DIR)
    p.add_argument("--out", type=folder, default=Path("leaderboard"))
    p.set_defaults(func=cmd_leaderboard)


def _add_relabel(commands) -> None:
    p = commands.add_parser(
        "relabel",
        help="copy finished runs to the rows their configs have under today's budgets "
        "(a run made with --set values that a budget later adopted joins that budget's row)",
    )
    p.add_argument("records", nargs="+", type=Path, metavar="RECORD", help="run records (seed-<n>.json)")
    p.add_argument("--out", type=folder, required=True, help="the results folder to copy them into")
    p.set_defaults(func=cmd_relabel)


def _add_datasets(commands) -> None:
    p = commands.add_parser("datasets", help="build, list and verify the suite's datasets")
    sub = p.add_subparsers(dest="datasets_command", required=True)
    build = sub.add_parser("build", help="build datasets from the recipes in datasets/")
    build.add_argument("--env", default="all", choices=["all", *ENVIRONMENTS])
    build.add_argument(
        "--kind", action="append", choices=["expert", "medium", "random"], help="only these kinds (repeatable)"
    )
    build.add_argument(
        "--steps",
        type=int,
        help="build smaller copies: at most this many transitions (the expert "
        "recipe is counted in episodes, so there it is at most this many episodes)",
    )
    build.add_argument("--force", action="store_true", help="rebuild datasets that already exist")
    build.add_argument(
        "--record",
        action="store_true",
        help="record the builds in datasets/manifest.json even where they differ from the recorded ones "
        "(runs on the old builds then stop being ranked)",
    )
    add_threads_option(build, default="1")
    build.set_defaults(func=cmd_datasets_build)
    sub.add_parser("list", help="list the suite's datasets and whether they are built").set_defaults(
        func=cmd_datasets_list
    )
    sub.add_parser("verify", help="check built datasets against datasets/manifest.json").set_defaults(
        func=cmd_datasets_verify
    )
    train = sub.add_parser("train-policy", help="train a behaviour policy with online SAC")
    train.add_argument("--env", required=True, choices=list(ENVIRONMENTS))
    train.add_argument("--total-steps", type=int, default=1_000_000)
    train.add_argument("--start-steps", type=int, default=10_000, help="uniform-random steps before learning")
    train.add_argument("--eval-every", type=int, default=10_000, help="steps between evaluations and snapshots")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--stop-at-return",
        type=float,
        help="stop at the first evaluation whose mean return reaches this (resumable later)",
    )
    train.add_argument("--workdir", type=Path, help=f"default {POLICY_WORKDIR}/<env>")
    train.add_argument("--resume", action="store_true")
    train.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    add_threads_option(train)
    train.set_defaults(func=cmd_train_policy)
    pick = sub.add_parser("pick-policies", help="pick expert and medium from a training run, write the recipe")
    pick.add_argument("--env", required=True, choices=list(ENVIRONMENTS))
    pick.add_argument("--workdir", type=Path)
    pick.set_defaults(func=cmd_pick_policies)


def cmd_tasks(args) -> None:
    """Print the task table."""
    from offirl_bench.tasks import registered_tasks

    print(f"{'task':<20} {'env':<16} {'expert eps':>10}  exploratory datasets")
    for task in sorted(registered_tasks().values(), key=lambda t: t.id):
        print(f"{task.id:<20} {task.env_id:<16} {task.expert_episodes:>10}  {', '.join(task.exploratory_datasets)}")


def cmd_agents(args) -> None:
    """Print the agents, or one agent's config."""
    from offirl_bench.agents import agent_description, registered_agents, resolve_agent, uses_true_reward

    if args.show:
        return _show_agent(resolve_agent(args.show))
    print(f"{'agent':<10} {'true reward':<12} description")
    for name in sorted(registered_agents()):
        cls = resolve_agent(name)
        print(f"{name:<10} {'yes' if uses_true_reward(cls) else 'no':<12} {agent_description(cls)}")


def _show_agent(cls) -> None:
    from offirl_bench.agents import config_class
    from offirl_bench.config import budgets_of, env_budgets_of, field_docs, leaf_values

    docs = field_docs(config_class(cls))
    for key, default in leaf_values(config_class(cls)()).items():
        print(f"{key} = {default!r}\n    {docs.get(key, '')}")
    per_env = env_budgets_of(config_class(cls))
    for budget, values in budgets_of(config_class(cls)).items():
        print(f"budget {budget}: {values or '(the defaults)'}")
        for env, env_values in per_env.get(budget, {}).items():
            print(f"budget {budget} on {env}: also {env_values}")


def cmd_eval(args) -> None:
    """Run one record per seed and print each summary."""
    from offirl_bench.runner import RunRequest, plan, run

    if any(seed < 0 for seed in args.seed) or len(set(args.seed)) < len(args.seed):
        raise UserError(f"--seed takes distinct whole numbers >= 0, got {' '.join(map(str, args.seed))}")
    set_threads(args)
    requests = [
        RunRequest(
            agent=args.agent,
            task=args.task,
            seed=seed,
            budget=args.budget,
            overrides=args.overrides,
            out_dir=args.out,
            device=args.device,
            resume=args.resume,
            overwrite=args.overwrite,
            tensorboard=args.tensorboard,
            use_cache=not args.no_cache,
            eval_every=args.eval_every,
        )
        for seed in args.seed
    ]
    for request in requests:  # every seed's record is checked before the first one trains
        path = plan(request).path
        if path.exists() and not (request.resume or request.overwrite):
            raise UserError(f"{path} exists; pass --overwrite to replace it (--resume skips finished runs)")
    for request in requests:
        path, record = run(request)
        final = record["final"]
        print(
            f"{record['task']}  {record['label']}  seed {request.seed}: "
            f"normalised score {final['normalized_score']:.1f} "
            f"(return {final['mean_return']:.1f} ± {final['std_return']:.1f} over {len(final['returns'])} episodes)"
            f"  -> {path}"
        )


def cmd_sweep(args) -> int:
    """Expand the grid and run what is missing; 1 if any run failed, 130 if interrupted."""
    from offirl_bench.sweep import expand_grid, read_grid, record_of, run_sweep

    if args.grid:
        runs = read_grid(args.grid)
    elif args.agents and args.tasks:
        runs = expand_grid(args.agents, args.tasks, args.seeds, args.budget, tuple(args.overrides))
    else:
        raise UserError("sweep needs --grid FILE, or --agents and --tasks")
    if args.dry_run:
        for run in runs:
            record = record_of(run, args.out)
            print(f"{'done' if record.exists() else 'to run':<7} {run.describe():<48} {record}")
        print(f"{len(runs)} runs")
        return 0
    report = run_sweep(runs, args.out, args.workers, args.backend, args.address, args.threads)
    print(report.table())
    return 130 if report.interrupted else (1 if report.failed else 0)


def cmd_leaderboard(args) -> None:
    """Regenerate the leaderboard."""
    from offirl_bench.leaderboard import build_leaderboard

    print(f"wrote {build_leaderboard(args.results, args.out)}")


def cmd_relabel(args) -> None:
    """Copy each record to its row of today; all are checked before any is copied."""
    from offirl_bench.relabel import plan_relabelling, relabel

    plans = [plan_relabelling(record, args.out) for record in args.records]
    targets = [plan.target for plan in plans]
    if len(set(targets)) < len(targets):
        raise UserError("two of the records would go to one row and seed; relabel them into different folders")
    for plan in plans:
        print(f"{plan.source} -> {relabel(plan)}")


def cmd_datasets_build(args) -> None:
    """Build the recipes' datasets."""
    import minari

    from offirl_bench.dataset_builder import build_env_datasets, load_recipes

    if args.steps is not None and args.steps < 1:
        raise UserError(f"--steps must be at least 1, got {args.steps}")
    set_threads(args)
    recipes = load_recipes()
    envs = sorted({dataset_env(r.dataset_id) for r in recipes.values()}) if args.env == "all" else [args.env]
    if not envs:
        raise UserError("no recipes in datasets/recipes; train and pick the behaviour policies first")
    local = set(minari.list_local_datasets())
    for env in envs:
        kinds = tuple(args.kind or ("expert", "medium", "random"))
        if not args.force:
            kinds = tuple(k for k in kinds if dataset_id(env, k) not in local)
        if not kinds:
            print(f"{env}: every dataset is already built (--force rebuilds)")
            continue
        for minari_id, entry in build_env_datasets(env, steps=args.steps, kinds=kinds, record=args.record).items():
            print(
                f"{minari_id}: {entry['episodes']} episodes, {entry['steps']} steps, "
                f"mean return {entry['mean_return']:.1f}, sha256 {entry['sha256'][:12]}, "
                f"{entry['throughput']['collect_steps_per_s']:.0f} steps/s collected, "
                f"{entry['throughput']['build_steps_per_s']:.0f} steps/s built"
            )
            if "differs_from" in entry:
                print(f"{minari_id}: {differs_line(entry, args.record)}", file=sys.stderr)


def differs_line(entry: dict, recorded: bool) -> str:
    """What a build that differs from the manifest's recorded one did to the manifest, and what follows."""
    if recorded:
        return f"recorded in the manifest in place of sha256 {entry['differs_from'][:12]} (--record)"
    return (
        f"warning: differs from the manifest's build (sha256 {entry['differs_from'][:12]}); the manifest is left "
        "as it is and the leaderboard will not rank runs on this copy (README, 'Datasets': another MuJoCo, or "
        "another CPU's arithmetic in the behaviour policies; --record makes this build the reference)"
    )


def cmd_datasets_list(args) -> None:
    """List every recipe's dataset and its local state."""
    import minari

    from offirl_bench.dataset_builder import load_recipes, read_manifest

    local, manifest = set(minari.list_local_datasets()), read_manifest()
    for minari_id, recipe in sorted(load_recipes().items()):
        state = "built" if minari_id in local else "not built"
        recorded = manifest.get(minari_id)
        size = f"{recorded['steps']} steps, {recorded['episodes']} episodes" if recorded else "not in manifest"
        print(f"{minari_id:<28} {state:<10} {size}  policy={recipe.policy}")


def cmd_datasets_verify(args) -> int:
    """Check every built dataset, one line each, against the manifest, through the same reading a run uses
    (the Minari files' bytes, then the flat cache); 1 if any failed."""
    import minari

    from offirl_bench.data import read_dataset
    from offirl_bench.dataset_builder import read_manifest

    manifest, local = read_manifest(), set(minari.list_local_datasets())
    if not manifest:
        raise UserError("the datasets manifest is missing or empty")
    failures = 0
    for minari_id, entry in manifest.items():
        if minari_id not in local:
            print(f"{minari_id}: not built")
            continue
        try:
            loaded = read_dataset(minari_id)
        except UserError as exc:
            failures += 1
            print(f"{minari_id}: UNREADABLE ({exc})")
            continue
        steps = len(loaded.transitions)
        if loaded.sha256 == entry["sha256"]:
            print(f"{minari_id}: ok")
        elif steps < entry["steps"]:
            print(f"{minari_id}: reduced copy ({steps} of {entry['steps']} steps; not the recorded build)")
        else:
            failures += 1
            print(f"{minari_id}: MISMATCH (sha256 {loaded.sha256[:12]}, the manifest records {entry['sha256'][:12]})")
    return 1 if failures else 0


def cmd_train_policy(args) -> None:
    """Train (or resume) a behaviour policy."""
    from offirl_bench.behaviour import PolicyTrainingConfig, train_policy
    from offirl_bench.nn import resolve_device

    if args.total_steps < 1 or args.start_steps < 0 or args.eval_every < 1 or args.seed < 0:
        raise UserError("train-policy needs --total-steps and --eval-every >= 1, --start-steps and --seed >= 0")
    set_threads(args)
    workdir = args.workdir or POLICY_WORKDIR / args.env
    config = PolicyTrainingConfig(
        total_steps=args.total_steps,
        start_steps=args.start_steps,
        eval_every=args.eval_every,
        seed=args.seed,
        stop_at_return=args.stop_at_return,
    )
    train_policy(ENVIRONMENTS[args.env], workdir, config, resume=args.resume, device=resolve_device(args.device))
    print(f"training run in {workdir}")


def cmd_pick_policies(args) -> None:
    """Pick expert and medium from a run and write the recipe."""
    from offirl_bench.behaviour import pick_policies
    from offirl_bench.dataset_builder import suite_datasets_dir

    picks = pick_policies(
        args.env, ENVIRONMENTS[args.env], args.workdir or POLICY_WORKDIR / args.env, suite_datasets_dir()
    )
    for kind, row in picks.items():
        print(f"{kind}: step {row['step']}, evaluated return {row['eval_return']:.1f}")


if __name__ == "__main__":
    sys.exit(main())
