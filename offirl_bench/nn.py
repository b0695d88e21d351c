"""The network building blocks every agent shares.

Ensembles (twin critics, dynamics members) are one batched layer of shape
``(members, in, out)`` rather than Python lists of modules, so a forward pass
over all members is a single batched matrix multiply.
"""

from __future__ import annotations

import importlib.util
import math
import os
import shutil
import sys

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from offirl_bench.results import save_torch_atomically

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


def resolve_device(name: str = "auto") -> torch.device:
    """Turn ``auto``, ``cpu`` or ``cuda`` into a torch device (``auto`` takes CUDA when present)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        from offirl_bench.errors import UserError

        raise UserError("--device cuda, but this torch has no CUDA device (use --device auto or cpu)")
    return torch.device(name)


def autocast(device: torch.device | str, precision: str):
    """The forward passes' precision context: bfloat16 autocast for ``precision="bfloat16"``, else a no-op."""
    device_type = device if isinstance(device, str) else device.type
    return torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bfloat16")


def compiler_available(device: torch.device) -> bool:
    """Whether ``torch.compile`` can build kernels for ``device``: Triton for CUDA, a C++ compiler for the CPU."""
    if device.type == "cuda":
        return importlib.util.find_spec("triton") is not None
    return any(shutil.which(name) for name in (os.environ.get("CXX", ""), "g++", "c++", "clang++") if name)


def compile_modules(modules: list[nn.Module], device: torch.device, what: str) -> bool:
    """``torch.compile`` each module's forward in place (the same parameters and ``state_dict`` keys) when a
    compiler for ``device`` is there; else one warning line naming ``what``, and the modules stay eager. Returns
    whether they were compiled."""
    if not compiler_available(device):
        print(
            f"offirl-bench: warning: no compiler for {device.type} (torch.compile), {what} run eagerly", file=sys.stderr
        )
        return False
    for module in modules:
        module.compile(dynamic=False)
    return True


def fused_adam(params, lr: float, weight_decay: float = 0.0) -> torch.optim.Optimizer:
    """Adam with the fused kernel (one kernel for all parameters, on CPU and CUDA)."""
    return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)


class EnsembleLinear(nn.Module):
    """``members`` independent linear layers applied in one batched matmul.

    Input ``(members, batch, in)``; output ``(members, batch, out)``.
    """

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


@torch.no_grad()
def init_parameters(module: nn.Module, generator: torch.Generator) -> nn.Module:
    """Re-draw every linear layer of ``module`` from ``generator`` (PyTorch's default scheme), so a network's
    weights come from the run's one generator and not from the global RNG. Returns ``module``."""
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
            if layer.bias is not None:
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.bias.uniform_(-bound, bound, generator=generator)
        elif isinstance(layer, EnsembleLinear):
            bound = 1.0 / math.sqrt(layer.weight.shape[1])
            layer.weight.uniform_(-bound, bound, generator=generator)
            layer.bias.uniform_(-bound, bound, generator=generator)
    return module


def descend(optimiser: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One optimiser step on ``loss``: clear the gradients, backpropagate, step."""
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()


@torch.no_grad()
def polyak_update(average: nn.Module, online: nn.Module, weight: float) -> None:
    """Move every parameter of ``average`` a fraction ``weight`` of the way to ``online``'s (a target network's
    or a running average's step)."""
    torch._foreach_lerp_(list(average.parameters()), list(online.parameters()), weight)


class EnsembleMLP(nn.Module):
    """An MLP whose every layer is an :class:`EnsembleLinear`.

    A 2-D input ``(batch, in)`` is shared by every member; a 3-D input
    ``(members, batch, in)`` gives each member its own batch. ``layer_norm`` normalises every hidden layer's
    pre-activations (no learned scale or shift, so members share nothing).
    """

    def __init__(
        self,
        members: int,
        in_features: int,
        out_features: int,
        hidden: int,
        layers: int,
        activation: type[nn.Module] = nn.ReLU,
        layer_norm: bool = False,
    ):
        super().__init__()
        sizes = [in_features] + [hidden] * layers
        self.members, self.layer_norm = members, layer_norm
        self.hidden = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.out = EnsembleLinear(members, sizes[-1], out_features)
        self.activation = activation()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        for layer in self.hidden:
            x = layer(x)
            if self.layer_norm:
                x = nn.functional.layer_norm(x, x.shape[-1:])
            x = self.activation(x)
        return self.out(x)

    @torch.no_grad()
    def output_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The least and greatest output any input can give, ``(members, out_features)`` each, for a
        layer-normalised ReLU network (whose last hidden layer outputs a rectified vector of mean 0 and norm
        ``sqrt(hidden)`` before the ReLU). A critic held at its bound cannot order the states it is held on."""
        if not self.layer_norm or not isinstance(self.activation, nn.ReLU):
            raise ValueError("only a layer-normalised ReLU network has a bounded output")
        weight, bias = self.out.weight.double().cpu(), self.out.bias.squeeze(1).double().cpu()
        columns = [[weight[m, :, o] for o in range(weight.shape[2])] for m in range(weight.shape[0])]
        high = torch.tensor([[greatest_rectified_product(w) for w in row] for row in columns])
        low = torch.tensor([[-greatest_rectified_product(-w) for w in row] for row in columns])
        return (bias + low).to(self.out.bias), (bias + high).to(self.out.bias)


def greatest_rectified_product(w: torch.Tensor) -> float:
    """``max w . relu(x)`` over the vectors ``x`` of mean 0 and norm ``sqrt(d)`` (a layer norm's output).

    Where ``x`` is positive on a set ``P`` of ``k`` units, the other ``m = d - k`` share one value ``-beta``, and
    Cauchy-Schwarz gives ``sqrt(m S^2 / k + d ||w_P - mean(w_P)||^2)`` (``S`` the sum of ``w_P``), reached at
    ``x_P`` proportional to ``m S / (k d) + w_P - mean(w_P)``: a maximum only where that is positive. Only the
    ``d - 1`` sets of the ``k`` largest weights are tried: on random weights over 8 units they gave the same
    maximum as every subset did, and the tests check the result against gradient ascent. Where no weight is
    positive, ``0`` bounds it from above."""
    d = w.numel()
    ordered, best = w.sort(descending=True).values, 0.0
    for k in range(1, d):
        top, m = ordered[:k], d - k
        total, spread = top.sum(), top - top.mean()
        if m * total / (k * d) + spread.min() >= 0:
            best = max(best, torch.sqrt(m * total**2 / k + d * spread.square().sum()).item())
    return best


def mlp(
    in_features: int, out_features: int, hidden: int, layers: int, activation: type[nn.Module] = nn.ReLU
) -> nn.Sequential:
    """A plain MLP with ``layers`` hidden layers of ``hidden`` units."""
    sizes = [in_features] + [hidden] * layers
    modules: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        modules += [nn.Linear(a, b), activation()]
    modules.append(nn.Linear(sizes[-1], out_features))
    return nn.Sequential(*modules)


class SquashedGaussianActor(nn.Module):
    """The tanh-squashed Gaussian policy of SAC, scaled to the action bounds."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: int,
        layers: int,
        action_low: torch.Tensor | None = None,
        action_high: torch.Tensor | None = None,
    ):
        super().__init__()
        self.trunk = mlp(obs_dim, 2 * act_dim, hidden, layers)
        low = torch.full((act_dim,), -1.0) if action_low is None else torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.full((act_dim,), 1.0) if action_high is None else torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)
        self.obs_dim, self.act_dim, self.hidden_size, self.layers = obs_dim, act_dim, hidden, layers

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log standard deviation of the pre-squash Gaussian."""
        mean, log_std = self.trunk(obs).float().chunk(2, dim=-1)  # float32 maths under a bfloat16 autocast
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action and its log density (with the tanh correction)."""
        return self._sample_from(*self.distribution(obs), generator)

    def sample_repeated(
        self, obs: torch.Tensor, repeats: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`sample` at ``obs.repeat_interleave(repeats, 0)`` (the same draws), with the network run once per
        state of ``obs`` rather than once per row."""
        mean, log_std = (part.repeat_interleave(repeats, 0) for part in self.distribution(obs))
        return self._sample_from(mean, log_std, generator)

    def _sample_from(
        self, mean: torch.Tensor, log_std: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        pre = mean + log_std.exp() * noise
        return torch.tanh(pre) * self.action_scale + self.action_bias, self._log_density(pre, noise, log_std)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Log density of given (in-bounds) actions under the squashed Gaussian."""
        mean, log_std = self.distribution(obs)
        squashed = ((action - self.action_bias) / self.action_scale).clamp(-0.999999, 0.999999)
        pre = torch.atanh(squashed)
        return self._log_density(pre, (pre - mean) / log_std.exp(), log_std)

    def _log_density(self, pre: torch.Tensor, noise: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
        gaussian = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        tanh_correction = (2 * (math.log(2) - pre - F.softplus(-2 * pre))).sum(-1)
        return gaussian - tanh_correction - torch.log(self.action_scale).sum()

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The squashed mean action."""
        mean, _ = self.distribution(obs)
        return torch.tanh(mean) * self.action_scale + self.action_bias

    def spec(self) -> dict:
        """The constructor arguments, so a checkpoint can rebuild the network."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "hidden": self.hidden_size,
            "layers": self.layers,
            "action_low": (self.action_bias - self.action_scale).tolist(),
            "action_high": (self.action_bias + self.action_scale).tolist(),
        }


class PortableActor:
    """A saved actor's actions in float64 NumPy arithmetic that gives the same bits on every CPU.

    The torch actor's float32 products go through MKL and ATen kernels that the CPU selects (AVX-512, AVX2, ...)
    and that sum in different orders; over a MuJoCo episode the last-bit differences grow into other trajectories
    (measured on an AVX2 AMD EPYC: four settings of one install built the Hopper expert dataset four ways, none of
    them the manifest's). Here each layer sums over its inputs one at a time, every step an elementwise IEEE
    operation (rounded the same at any vector width, with no fused multiply-add), ``exp`` and ``tanh`` are the C
    library's through :mod:`math`, and the noise is NumPy's PCG64 normal draws.
    """

    def __init__(self, actor: SquashedGaussianActor, seed: int):
        if not all(isinstance(m, (nn.Linear, nn.ReLU)) for m in actor.trunk):
            raise ValueError("a portable actor needs a trunk of Linear and ReLU layers")
        linears = [m for m in actor.trunk if isinstance(m, nn.Linear)]
        self.layers = [(m.weight.detach().double().numpy().T.copy(), m.bias.detach().double().numpy()) for m in linears]
        self.scale = actor.action_scale.double().numpy()
        self.bias = actor.action_bias.double().numpy()
        self.rng = np.random.default_rng(seed)

    def deterministic(self, obs: np.ndarray) -> np.ndarray:
        """The squashed mean action, float32."""
        mean, _ = self.distribution(obs)
        return self.squash(mean)

    def sample(self, obs: np.ndarray) -> np.ndarray:
        """A squashed Gaussian action, float32."""
        mean, log_std = self.distribution(obs)
        noise = self.rng.standard_normal(mean.shape)
        return self.squash(mean + elementwise(math.exp, log_std) * noise)

    def distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and (clamped) log standard deviation of the pre-squash Gaussian, float64."""
        x = np.asarray(obs, dtype=np.float64)
        for i, (weight, bias) in enumerate(self.layers):
            x = fixed_order_affine(x, weight, bias)
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        mean, log_std = np.split(x, 2, axis=-1)
        return mean, np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def squash(self, pre: np.ndarray) -> np.ndarray:
        """``tanh`` into the action bounds, float32."""
        return (elementwise(math.tanh, pre) * self.scale + self.bias).astype(np.float32)


def fixed_order_affine(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """``x @ weight + bias`` summed over the inputs in order, one elementwise multiply and add per input."""
    out = np.repeat(bias[None, :], len(x), axis=0)
    for k in range(weight.shape[0]):
        out += x[:, k : k + 1] * weight[k]
    return out


def elementwise(fn, values: np.ndarray) -> np.ndarray:
    """``fn`` (a :mod:`math` function) applied to every entry."""
    return np.array([fn(v) for v in values.ravel().tolist()], dtype=np.float64).reshape(values.shape)


def save_actor(actor: SquashedGaussianActor, path, **extra) -> None:
    """Save an actor as plain tensors and numbers, loadable with ``weights_only=True``."""
    save_torch_atomically({"spec": actor.spec(), "state_dict": actor.state_dict(), **extra}, path)


def load_actor(path, device: str | torch.device = "cpu") -> tuple[SquashedGaussianActor, dict]:
    """Load an actor saved by :func:`save_actor`; returns the actor and the saved extras."""
    blob = torch.load(path, map_location=device, weights_only=True)
    spec = blob["spec"]
    actor = SquashedGaussianActor(
        spec["obs_dim"],
        spec["act_dim"],
        spec["hidden"],
        spec["layers"],
        torch.tensor(spec["action_low"]),
        torch.tensor(spec["action_high"]),
    )
    actor.load_state_dict(blob["state_dict"])
    extras = {k: v for k, v in blob.items() if k not in ("spec", "state_dict")}
    return actor.to(device).eval(), extras
