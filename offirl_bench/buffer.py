"""The one replay buffer of the suite and of the reference agents: a ring of tensor rows on one device."""

from __future__ import annotations

import torch


class RingBuffer:
    """A fixed-capacity buffer of rows, one resident tensor per field; once full, new rows overwrite the oldest.

    ``shapes`` gives each field's per-row shape (``()`` for a scalar). Resumable through :meth:`state_dict` and
    :meth:`load_state_dict`, like everything else that a checkpoint holds.
    """

    def __init__(self, capacity: int, shapes: dict[str, tuple[int, ...]], device: torch.device | str = "cpu"):
        self.capacity, self.size, self.pointer = capacity, 0, 0
        self.data = {key: torch.zeros(capacity, *shape, device=device) for key, shape in shapes.items()}

    def add(self, rows: dict[str, torch.Tensor]) -> None:
        """Append a batch of rows (every field, same length)."""
        n = len(next(iter(rows.values())))
        idx = (self.pointer + torch.arange(n)) % self.capacity
        for key, tensor in self.data.items():
            tensor[idx] = torch.as_tensor(rows[key], dtype=tensor.dtype, device=tensor.device)
        self.pointer = (self.pointer + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def rows(self) -> dict[str, torch.Tensor]:
        """The stored rows (views; their order is not the order they came in once the ring has wrapped)."""
        return {key: tensor[: self.size] for key, tensor in self.data.items()}

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """A uniform batch of stored rows, drawn with ``generator``."""
        idx = torch.randint(self.size, (batch_size,), generator=generator, device=generator.device)
        return {key: tensor[idx] for key, tensor in self.data.items()}

    def state_dict(self) -> dict:
        """The stored rows and the write position."""
        return {"size": self.size, "pointer": self.pointer, "rows": {k: v.cpu() for k, v in self.rows().items()}}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned."""
        self.size, self.pointer = state["size"], state["pointer"]
        for key, tensor in self.data.items():
            tensor[: self.size] = state["rows"][key].to(tensor.device)
