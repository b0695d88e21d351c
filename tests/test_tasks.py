"""The task registry: built-in tasks, lookup, typos, plugins."""

import pytest

from offirl_bench import tasks as task_module
from offirl_bench.errors import UserError
from offirl_bench.tasks import TaskSpec, get_task, register_task, registered_tasks


def test_nine_builtin_tasks_with_their_datasets():
    ids = {t for t in registered_tasks() if t.split("-")[0] in ("hopper", "halfcheetah", "ant")}
    assert ids == {f"{e}-{v}" for e in ("hopper", "halfcheetah", "ant") for v in ("mixed", "medium", "random")}
    mixed = get_task("hopper-mixed")
    assert mixed.env_id == "Hopper-v5" and mixed.expert_episodes == 10
    assert mixed.exploratory_datasets == ("offirl/hopper/medium-v0", "offirl/hopper/random-v0")
    assert get_task("ant-random").exploratory_datasets == ("offirl/ant/random-v0",)


def test_typo_suggests_the_close_name():
    with pytest.raises(UserError, match="did you mean hopper-mixed"):
        get_task("hoper-mixed")


def test_register_and_refuse_duplicates(monkeypatch):
    monkeypatch.setattr(task_module, "_REGISTRY", dict(task_module._REGISTRY))
    spec = register_task(
        TaskSpec(
            id="toy-task", env_id="Hopper-v5", expert_dataset="a/b/expert-v0", exploratory_datasets=("a/b/random-v0",)
        )
    )
    assert get_task("toy-task") is spec
    with pytest.raises(UserError, match="already registered"):
        register_task(spec)


def test_plugin_tasks_come_from_entry_points(monkeypatch):
    class FakeEntry:
        def load(self):
            return [
                TaskSpec(id="plugin-task", env_id="Hopper-v5", expert_dataset="p/q/expert-v0", exploratory_datasets=())
            ]

    monkeypatch.setattr(task_module, "_REGISTRY", dict(task_module._REGISTRY))
    monkeypatch.setattr(task_module, "_plugins_loaded", False)
    monkeypatch.setattr(
        task_module, "entry_points", lambda group: [FakeEntry()] if group == "offirl_bench.tasks" else []
    )
    assert "plugin-task" in registered_tasks()


def test_ids_are_parsed_in_one_place():
    from offirl_bench.tasks import dataset_env, env_family, sibling_dataset

    assert dataset_env("offirl/halfcheetah/medium-v0") == "halfcheetah"
    assert sibling_dataset("offirl/ant/random-v0", "expert") == "offirl/ant/expert-v0"
    assert env_family("HalfCheetah-v5") == "HalfCheetah"
    assert env_family("my_namespace/Hopper-v5") == "Hopper"
