"""The suite's experiments on the reference agents, in one place: ``bench`` and ``idle-mmd`` (commands of
``offirl-bench``, registered through the ``offirl_bench.commands`` entry points), and the scripts
``python -m baselines.experiments.cost_distribution`` and ``python -m baselines.experiments.dynamics_precision``."""
