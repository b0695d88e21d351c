"""The suite's one replay buffer."""

import torch

from offirl_bench.buffer import RingBuffer


def rows(start: int, n: int) -> dict[str, torch.Tensor]:
    values = torch.arange(start, start + n, dtype=torch.float32)
    return {"obs": values[:, None].repeat(1, 2), "done": values}


def test_a_full_ring_keeps_the_newest_rows():
    buffer = RingBuffer(5, {"obs": (2,), "done": ()})
    buffer.add(rows(0, 3))
    assert buffer.size == 3 and sorted(buffer.rows()["done"].tolist()) == [0, 1, 2]
    buffer.add(rows(3, 4))
    assert buffer.size == 5 and sorted(buffer.rows()["done"].tolist()) == [2, 3, 4, 5, 6]
    assert torch.equal(buffer.rows()["obs"][:, 0], buffer.rows()["done"])


def test_samples_come_from_stored_rows_and_repeat_for_one_seed():
    buffer = RingBuffer(10, {"obs": (2,), "done": ()})
    buffer.add(rows(100, 4))
    first = buffer.sample(64, torch.Generator().manual_seed(0))
    again = buffer.sample(64, torch.Generator().manual_seed(0))
    assert set(first["done"].tolist()) <= {100, 101, 102, 103}
    assert torch.equal(first["obs"][:, 1], first["done"]) and torch.equal(first["done"], again["done"])


def test_state_dict_round_trip_resumes_the_ring_where_it_was():
    buffer = RingBuffer(4, {"obs": (2,), "done": ()})
    buffer.add(rows(0, 6))
    restored = RingBuffer(4, {"obs": (2,), "done": ()})
    restored.load_state_dict(buffer.state_dict())
    buffer.add(rows(6, 1))
    restored.add(rows(6, 1))
    assert restored.size == 4 and torch.equal(restored.rows()["done"], buffer.rows()["done"])
